"""What heavy geometry costs `refit serve` (issue 31, item 2) and which object numbers give a 500 (item 4).

One `refit serve` (SQLite in a temporary folder, no worker, started as the tests start it). While each
case runs, hostile_input's `Watch` sends GET /api/v1/health every 100 ms (10 s timeout; the slowest
answer and the failures are kept) and samples the API's RSS. The cases:

- POST /objects/preview of a union of 1,024 and of 4,096 identical circles (nested unions of 64, as
  the contract allows), and POST /objects of the 4,096; on this checkout also the 1 MiB body of
  29,000 circles (the old code would spend about 75 s of its event loop on it);
- 48 parallel GET /ui/objects/{id}/section.svg of a stored heavy object: a union of 256 circles
  (stored where the server accepts it) and a 4,096-vertex star polygon (the heaviest object within
  the bound of `app.control.geometry.MAX_VERTICES`);
- GET /objects/{id}/etcl for the numeric variants that answered 500: a modulus of 1e-300 on the
  target or the reference, a reference with gains of 1e308, a target with a friction of 0;
- in process: the time to resolve (and take the features of) the heaviest shapes within the bound.

Only loopback, only this process's own server; every loop is bounded in count and time.

    .venv/bin/python -m benchmarks geometry_cost                       # this checkout ("after")
    .venv/bin/python -c "import benchmarks.geometry_cost as b; b.main(label='before', cwd='/tmp/refit-before')"
"""

from __future__ import annotations

import json
import math
import os
import statistics
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the tests' real-server helpers
from servers import BOOTSTRAP_KEY, ApiServer, start_api  # noqa: E402

from benchmarks.hostile_input import Watch  # noqa: E402

OUT = Path("docs/results/step19_geometry-cost.json")
GAINS = {"x": 3.39e-5, "y": 3.39e-5, "z": 5.0e-5, "alpha": 1.2e-2, "beta": 1.2e-2, "gamma": 8.0e-3}


def circles_union(n: int, per_union: int = 64) -> dict:
    """n identical circles as nested unions of at most `per_union` parts (the contract's fan-out)."""
    parts: list[dict] = [{"kind": "circle", "radius_mm": 5.0}] * n
    while len(parts) > per_union:
        parts = [{"kind": "union", "parts": parts[i:i + per_union]} for i in range(0, len(parts), per_union)]
    return {"kind": "union", "parts": parts}


def star(n: int, r_out: float = 50.0, r_in: float = 40.0) -> dict:
    """A star polygon of n vertices (non-convex: the slowest kind of outline to check and resolve)."""
    pts = [[round((r_out if i % 2 == 0 else r_in) * math.cos(2 * math.pi * i / n), 6),
            round((r_out if i % 2 == 0 else r_in) * math.sin(2 * math.pi * i / n), 6)] for i in range(n)]
    return {"kind": "polygon", "vertices_mm": pts}


def obj(name: str, section: dict, **material: float) -> dict:
    body = {"name": name, "section": section, "depth_mm": 20.0}
    if material:
        body["material"] = material
    return body


def timed(server: ApiServer, fn) -> dict:  # noqa: ANN001 - a callable of the client
    """Run `fn(client)` while /health is polled every 100 ms and the RSS sampled (hostile_input's `Watch`):
    its status (or the error), its time, the slowest /health, its failures and the API's peak RSS."""
    with httpx.Client(base_url=server.base_url, headers={"X-API-Key": BOOTSTRAP_KEY}, timeout=120) as client, \
            Watch(server, 0.1) as watch:
        start = time.perf_counter()
        try:
            out = fn(client)
        except httpx.HTTPError as exc:
            out = {"status": type(exc).__name__}
        out["answer_s"] = round(time.perf_counter() - start, 3)
    lat = watch.health_s or [math.nan]
    return {**out, "health_max_s": round(max(lat), 3), "health_p50_s": round(statistics.median(lat), 4),
            "health_probes": len(watch.health_s), "health_failures": watch.health_failures,
            "api_peak_rss_mb": round(watch.api_peak_kib / 1024, 1)}


def post(path: str, body: dict):  # noqa: ANN201
    def run(client: httpx.Client) -> dict:
        raw = json.dumps(body, separators=(",", ":"))
        r = client.post(path, content=raw, headers={"Content-Type": "application/json"})
        return {"status": r.status_code, "bytes": len(raw), "detail": r.json().get("detail") if r.status_code >= 400 else None}
    return run


def parallel_get(path: str, n: int = 48):  # noqa: ANN201
    def run(client: httpx.Client) -> dict:
        def one(_: int) -> int:
            try:
                return client.get(path).status_code
            except httpx.HTTPError:
                return 0
        with ThreadPoolExecutor(n) as pool:
            codes = list(pool.map(one, range(n)))
        return {"status": {str(c): codes.count(c) for c in sorted(set(codes))}}
    return run


def etcl_variants(base_url: str) -> dict:
    """Each numeric variant: the status of storing its object/controller and of GET /etcl."""
    out = {}
    with httpx.Client(base_url=base_url, headers={"X-API-Key": BOOTSTRAP_KEY}, timeout=30) as c:
        ok = c.post("/api/v1/objects", json=obj("etcl-ok", {"kind": "circle", "radius_mm": 5.0})).json()["id"]
        ok_ctrl = c.post("/api/v1/controllers", json={"object_id": ok, "name": "ok", "gains": GAINS}).json()["id"]
        variants = {
            "target modulus 1e-300": (obj("t-k", {"kind": "circle", "radius_mm": 0.2}, foundation_modulus_n_per_m3=1e-300), None, GAINS),
            "reference modulus 1e-300": (None, obj("r-k", {"kind": "circle", "radius_mm": 0.2}, foundation_modulus_n_per_m3=1e-300), GAINS),
            "reference gains 1e308": (None, None, {**GAINS, "x": 1e308, "alpha": 1e308}),
            "target friction 0": (obj("t-mu", {"kind": "circle", "radius_mm": 5.0}, friction=0.0), None, GAINS),
        }
        for name, (target, ref_obj, gains) in variants.items():
            row: dict = {}

            def stored(r: httpx.Response, what: str) -> int | None:
                row[what] = r.status_code
                return r.json()["id"] if r.status_code == 201 else None

            target_id = stored(c.post("/api/v1/objects", json=target), "store_object") if target else ok
            ctrl_id: int | None = ok_ctrl
            if ref_obj is not None or gains is not GAINS:
                ref_id = stored(c.post("/api/v1/objects", json=ref_obj), "store_object") if ref_obj else ok
                ctrl_id = ref_id and stored(c.post("/api/v1/controllers", json={"object_id": ref_id, "name": name, "gains": gains}),
                                            "store_controller")
            if target_id is not None and ctrl_id is not None:
                r = c.get(f"/api/v1/objects/{target_id}/etcl", params={"reference": ctrl_id})
                row["etcl"] = r.status_code
                row["etcl_field"] = (r.json().get("errors") or [{}])[0].get("field") if r.status_code >= 400 else None
            out[name] = row
    return out


def resolution_at_bound(repeat: int = 7) -> dict:
    """Median ms (wall and CPU: the machine may be shared) to resolve and take the features of the heaviest
    shapes within the bound (in process, this checkout's code)."""
    from app.control.etcl import features
    from app.control.geometry import MAX_VERTICES, AssemblyObject, parse_assembly_object, section_cost

    shapes = {
        f"star polygon, {MAX_VERTICES} vertices": star(MAX_VERTICES),
        f"regular polygon, {MAX_VERTICES} sides": {"kind": "regular_polygon", "sides": MAX_VERTICES, "circumradius_mm": 50.0},
        "3 identical circles and a 64-gon": {"kind": "union", "parts": [{"kind": "circle", "radius_mm": 5.0}] * 3 + [
            {"kind": "regular_polygon", "sides": 64, "circumradius_mm": 5.0, "rotation_deg": 0.1}]},
        "2 interleaved combs of 59 vertices": {"kind": "union", "parts": [_comb(14), _comb(14, vertical=True)]},
    }
    out = {}
    for name, section in shapes.items():
        spec = AssemblyObject.model_validate(obj(name, section))
        wall, cpu = [], []
        for _ in range(repeat):
            start, start_cpu = time.perf_counter(), time.process_time()
            features(parse_assembly_object(spec))
            wall.append(time.perf_counter() - start)
            cpu.append(time.process_time() - start_cpu)
        out[name] = {"cost": section_cost(spec.section), "median_ms": round(1e3 * statistics.median(wall), 2),
                     "median_cpu_ms": round(1e3 * statistics.median(cpu), 2)}
    return out


def _comb(teeth: int, width: float = 0.8, length: float = 40.0, vertical: bool = False) -> dict:
    """A comb outline: a bar with `teeth` teeth (4 teeth + 4 vertices); two crossed combs interleave."""
    pts = [(0.0, 0.0), (teeth * 2 * width, 0.0)]
    for i in reversed(range(teeth)):
        x0 = i * 2 * width
        pts += [(x0 + 2 * width, 1.0), (x0 + 2 * width, length), (x0 + width, length), (x0 + width, 1.0)]
    pts.append((0.0, 1.0))
    pts = list(dict.fromkeys(pts))
    return {"kind": "polygon", "vertices_mm": [[y, x] if vertical else [x, y] for x, y in pts]}


def main(label: str = "after", cwd: str | None = None, out: Path = OUT) -> dict:
    results: dict = {"load_average_1min_at_start": os.getloadavg()[0], "cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        server = start_api(f"sqlite:///{tmp}/refit.sqlite3", Path(tmp), cwd=Path(cwd) if cwd else None)
        try:
            base = server.base_url
            results["idle"] = timed(server, lambda c: {"status": c.get("/api/v1/health").status_code})
            for n in (1024, 4096):
                results[f"preview {n} circles"] = timed(server, post("/api/v1/objects/preview", obj(f"c{n}", circles_union(n))))
                print(f"preview {n} circles", results[f"preview {n} circles"], flush=True)
            results["create 4096 circles"] = timed(server, post("/api/v1/objects", obj("c4096", circles_union(4096))))
            print("create 4096 circles", results["create 4096 circles"], flush=True)
            for name, section in (("256 circles", circles_union(256)), ("star 4096", star(4096))):
                with httpx.Client(base_url=base, headers={"X-API-Key": BOOTSTRAP_KEY}, timeout=120) as c:
                    r = c.post("/api/v1/objects", json=obj(name, section))
                row = {"store": r.status_code}
                if r.status_code == 201:
                    oid = r.json()["id"]
                    row.update(timed(server, parallel_get(f"/ui/objects/{oid}/section.svg")))
                    row["again"] = timed(server, parallel_get(f"/ui/objects/{oid}/section.svg"))  # the second burst: cached
                    # the same burst of a light read: what 48 requests at once cost this server on this machine
                    row["control: 48 GET /objects/{id}"] = timed(server, parallel_get(f"/api/v1/objects/{oid}"))
                results[f"48 svg reads, {name}"] = row
                print(f"48 svg reads, {name}", row, flush=True)
            results["etcl variants"] = etcl_variants(base)
            print("etcl variants", results["etcl variants"], flush=True)
            if cwd is None:  # the 1 MiB body of issue 31 (before: about 75 s of the event loop, not run again)
                results["preview 29000 circles (1 MiB)"] = timed(server, post("/api/v1/objects/preview", obj("c29000", circles_union(29_000))))
                print("preview 29000 circles (1 MiB)", results["preview 29000 circles (1 MiB)"], flush=True)
        finally:
            server.stop()
    if cwd is None:
        results["resolution at the bound"] = resolution_at_bound()
        print("resolution at the bound", results["resolution at the bound"], flush=True)
    data = json.loads(out.read_text()) if out.exists() else {}
    data[label] = results
    data["command"] = {"after": ".venv/bin/python -m benchmarks geometry_cost",
                       "before": ".venv/bin/python -c \"import benchmarks.geometry_cost as b; b.main(label='before', cwd='<checkout of the commit before>')\""}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data, indent=2) + "\n")
    return results
