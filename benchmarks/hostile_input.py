"""Hostile input against `refit serve` on loopback (issue 20): what each case costs the server.

One `refit serve` process (SQLite in a temporary folder, the production size limits, no worker),
started exactly as the tests start it. For each case of issue 20 the request is sent once, with a
timeout, while a second thread sends GET /api/v1/health every 100 ms and a third samples the RSS of
the server and its child processes (the CAD workers) from /proc every 50 ms. Per case: the answer's
status, its time, the slowest /health answer meanwhile (and how many failed), the API process's peak
RSS (what issue 20 bounds at 600 MB) and its VmHWM (lifetime peak) afterwards, the peak of the whole
tree (API and CAD workers, each of which has its own memory limit), and whether the server is alive
and healthy afterwards; a server that is not is replaced by a fresh one for the next case. Before each
CAD case one valid STEP import waits until a CAD worker is ready (its time is `warmup_s`): a case
measures its own cost, not the restart of a worker that the previous case had killed.

Only loopback, only this process's own server; every loop is bounded in count and time.

    .venv/bin/python -m benchmarks hostile_input
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the tests' real-server helpers and inputs
from servers import BOOTSTRAP_KEY, ApiServer, child_pids, start_api  # noqa: E402

#: What issue 20 asks of every case: a 4xx within 5 s, /health under 1 s meanwhile, under 600 MB.
ANSWER_S, HEALTH_S, RSS_MB = 5.0, 1.0, 600.0


@dataclass
class Args:
    """Settings of one benchmark run."""

    timeout_s: float = 30.0
    """How long one hostile request may take before the client gives up (the case then reads `timeout`)."""
    health_every_s: float = 0.1
    """Period of the /health probe while a case runs."""
    out: Path = Path("docs/results/hostile_input.json")
    """Where the figures go."""


@dataclass
class Case:
    """One hostile request: who sends what where."""

    name: str
    item: int
    """The item of issue 20 it comes from."""
    method: str
    path: str
    key: str | None = None
    """None: anonymous; else the scope of the key sent ("read", "write")."""
    content: bytes | None = None
    headers: dict[str, str] = field(default_factory=dict)
    files: dict | None = None
    data: dict | None = None

    def size(self) -> int:
        if self.content is not None:
            return len(self.content)
        return sum(len(f[1]) for f in (self.files or {}).values()) + sum(len(str(v)) for v in (self.data or {}).values())


def _tree(pid: int) -> list[int]:
    """The process and its descendants, from /proc."""
    out, todo = [], [pid]
    while todo and len(out) < 256:
        p = todo.pop()
        out.append(p)
        todo.extend(child_pids(p))
    return out


def _status_kib(pid: int, key: str) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except OSError:  # the process ended between listing and reading
        pass
    return 0


class Watch:
    """While a case runs: /health's answers (latency, status) and the process tree's RSS."""

    def __init__(self, server: ApiServer, every_s: float):
        self.server, self.every_s = server, every_s
        self.health_s: list[float] = []
        self.health_failures = 0
        self.api_peak_kib = 0
        self.tree_peak_kib = 0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._health, daemon=True), threading.Thread(target=self._rss, daemon=True)]

    def _health(self) -> None:
        with httpx.Client(base_url=self.server.base_url, timeout=10) as c:
            for _ in range(10_000):  # bounded: 10,000 probes at most (over 16 minutes at 100 ms)
                if self._stop.is_set():
                    break
                start = time.monotonic()
                try:
                    ok = c.get("/api/v1/health").status_code == 200
                except httpx.HTTPError:
                    ok = False
                self.health_s.append(time.monotonic() - start)
                self.health_failures += not ok
                self._stop.wait(self.every_s)

    def _rss(self) -> None:
        for _ in range(100_000):
            if self._stop.is_set():
                break
            self.api_peak_kib = max(self.api_peak_kib, _status_kib(self.server.process.pid, "VmRSS"))
            self.tree_peak_kib = max(self.tree_peak_kib, sum(_status_kib(p, "VmRSS") for p in _tree(self.server.process.pid)))
            self._stop.wait(0.05)

    def __enter__(self) -> "Watch":
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc) -> None:
        time.sleep(self.every_s * 1.5)  # one more /health after the answer
        self._stop.set()
        for t in self._threads:
            t.join(15)


def cases(object_id: int) -> list[Case]:
    """Every case of issue 20, items 1 to 5, built from the tests' generators."""
    from api.helpers import GAINS, weights
    from security.test_cad_hostile import MUTANTS, bulge_arcs, disjoint_circles, nan_bulge

    octet = "application/octet-stream"
    json_ct = {"content-type": "application/json"}
    deep = b"[" * 4000 + b"]" * 4000

    def quoted(n: int) -> bytes:  # `"\"\"\"...`: the scanner restarted at every quote
        return b'"' + b'\\"' * ((n - 1) // 2)

    def cad(name: str, filename: str, data: bytes, **form: str) -> Case:
        return Case(name, 2 if filename.endswith(".step") else 3, "POST", "/api/v1/objects/preview", "read",
                    files={"file": (filename, data, octet)}, data=form or None)

    tiny = weights(1, hidden=(4,)), weights(2, "critic", hidden=(4,))
    return [
        Case("quadratic JSON, 40 kB, anonymous, unknown path", 1, "POST", "/nothing-here", None, quoted(40_000), json_ct),
        Case("quadratic JSON, 1 MiB, anonymous, unknown path", 1, "POST", "/nothing-here", None, quoted(1 << 20), json_ct),
        cad("STEP, three references swapped (a)", "part.step", MUTANTS["swap-a"]),
        cad("STEP, three references swapped (b)", "part.step", MUTANTS["swap-b"]),
        cad("STEP, a NAN coordinate", "part.step", MUTANTS["nan"]),
        cad("DXF, bulge arcs of radius 1e6 m", "part.dxf", bulge_arcs(1e9), depth_mm="10"),
        cad("DXF, 2,000 disjoint circles", "part.dxf", disjoint_circles(2000), depth_mm="10"),
        Case("controller, metrics.network.hidden [9000, 9000], tiny weights", 4, "POST", "/api/v1/controllers", "write",
             files={"actor": ("actor.safetensors", tiny[0], octet), "critic": ("critic.safetensors", tiny[1], octet)},
             data={"object_id": str(object_id), "gains": json.dumps(GAINS), "metrics": json.dumps({"network": {"hidden": [9000, 9000]}})}),
        Case("4,000-level JSON as text/json", 5, "POST", "/api/v1/objects", "write", deep, {"content-type": "text/json"}),
        Case("4,000-level JSON, no content type", 5, "POST", "/api/v1/objects", "write", deep),
        cad("DXF, a NaN bulge", "part.dxf", nan_bulge(), depth_mm="10"),
    ]


def _alive(server: ApiServer) -> bool:
    if server.process.poll() is not None:
        return False
    try:
        return httpx.get(f"{server.base_url}/api/v1/health", timeout=5).status_code == 200
    except httpx.HTTPError:
        return False


def _detail(r: httpx.Response, scrub: str) -> str:
    try:
        text = str(r.json().get("detail", ""))
    except ValueError:
        text = r.text
    return text.replace(scrub, "<tmp>")[:200]


def _warm(server: ApiServer, keys: dict[str, str]) -> float:
    """Seconds until a valid STEP import answers (it returns once a CAD worker is up)."""
    from cad.parts import HEXAGON, step_prism

    start = time.monotonic()
    with httpx.Client(base_url=server.base_url, headers={"X-API-Key": keys["read"]}, timeout=90) as c:
        c.post("/api/v1/objects/preview", files={"file": ("hex.step", step_prism(HEXAGON, 25.0), "application/octet-stream")})
    return time.monotonic() - start


def run_case(case: Case, server: ApiServer, keys: dict[str, str], args: Args, scrub: str) -> dict:
    headers = {**case.headers, **({"X-API-Key": keys[case.key]} if case.key else {})}
    warmup_s = _warm(server, keys) if case.path == "/api/v1/objects/preview" else None
    with Watch(server, args.health_every_s) as watch, httpx.Client(base_url=server.base_url, timeout=args.timeout_s) as c:
        start = time.monotonic()
        try:
            r = c.request(case.method, case.path, content=case.content, headers=headers, files=case.files, data=case.data)
            status, detail = r.status_code, _detail(r, scrub)
        except httpx.TimeoutException:
            status, detail = "timeout", f"no answer within {args.timeout_s:g} s"
        except httpx.TransportError as exc:
            status, detail = "connection lost", type(exc).__name__
        seconds = time.monotonic() - start
    health = watch.health_s or [float("nan")]
    row = {
        "case": case.name, "issue_item": case.item, "request": f"{case.method} {case.path}",
        "key": case.key or "none", "body_bytes": case.size(), "status": status, "seconds": round(seconds, 3),
        "health_worst_ms": round(max(health) * 1e3, 1), "health_probes": len(watch.health_s), "health_failures": watch.health_failures,
        "api_rss_peak_mb": round(watch.api_peak_kib / 1024, 1), "api_hwm_mb": round(_status_kib(server.process.pid, "VmHWM") / 1024, 1),
        "tree_rss_peak_mb": round(watch.tree_peak_kib / 1024, 1), "alive": _alive(server), "detail": detail,
        "warmup_s": None if warmup_s is None else round(warmup_s, 2),
    }
    row["meets_issue"] = (isinstance(status, int) and 400 <= status < 500 and seconds < ANSWER_S and max(health) < HEALTH_S
                          and watch.health_failures == 0 and row["api_rss_peak_mb"] < RSS_MB and row["alive"])
    return row


def _start(workdir: Path) -> tuple[ApiServer, dict[str, str], int]:
    """A fresh server with a read and a write key and one object (for the controller case)."""
    workdir.mkdir(parents=True)
    server = start_api(f"sqlite:///{workdir / 'refit.sqlite3'}", workdir)
    keys = {}
    with httpx.Client(base_url=server.base_url, headers={"X-API-Key": BOOTSTRAP_KEY}, timeout=30) as c:
        for scope in ("read", "write"):
            keys[scope] = c.post("/api/v1/keys", json={"scope": scope, "label": f"bench {scope}"}).raise_for_status().json()["key"]
        obj = c.post("/api/v1/objects", json={"name": "bench-cuboid", "section": {"kind": "rectangle", "width_mm": 10, "height_mm": 10},
                                              "depth_mm": 20.0}).raise_for_status().json()
    return server, keys, obj["id"]


def main(args: Args | None = None) -> list[dict]:
    args = args or Args()
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="refit-hostile-") as tmp, Progress(
        TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn()
    ) as progress:
        starts = 0
        server, keys, object_id = _start(Path(tmp) / f"server-{starts}")
        try:
            _warm(server, keys)
            rest_mb = {"api": _status_kib(server.process.pid, "VmRSS") / 1024,
                       "tree": sum(_status_kib(p, "VmRSS") for p in _tree(server.process.pid)) / 1024}
            todo = cases(object_id)
            task = progress.add_task("hostile input", total=len(todo))
            for case in todo:
                progress.update(task, description=case.name[:48])
                row = run_case(case, server, keys, args, tmp)
                if not row["alive"]:  # the next case gets a server of its own
                    server.stop()
                    starts += 1
                    server, keys, object_id = _start(Path(tmp) / f"server-{starts}")
                    row["server_replaced"] = True
                rows.append(row)
                progress.advance(task)
        finally:
            server.stop()
    print(f"refit serve on loopback (SQLite, production limits); at rest: API {rest_mb['api']:.0f} MB, with its CAD workers "
          f"{rest_mb['tree']:.0f} MB; /health every {args.health_every_s * 1e3:.0f} ms; aim: 4xx within {ANSWER_S:g} s, "
          f"/health < {HEALTH_S:g} s, API < {RSS_MB:.0f} MB")
    print(f"{'#':<2} {'case':<62}{'status':>8}{'time s':>8}{'health max ms':>14}{'API peak MB':>12}{'API HWM':>8}{'tree MB':>8}"
          f"{'alive':>6}{'ok':>4}")
    for r in rows:
        print(f"{r['issue_item']:<2} {r['case']:<62}{r['status']!s:>8}{r['seconds']:>8.2f}{r['health_worst_ms']:>14.0f}"
              f"{r['api_rss_peak_mb']:>12.0f}{r['api_hwm_mb']:>8.0f}{r['tree_rss_peak_mb']:>8.0f}{'yes' if r['alive'] else 'NO':>6}"
              f"{'yes' if r['meets_issue'] else 'no':>4}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "command": "python -m benchmarks hostile_input",
        "server": "refit serve, SQLite, production limits (1 MiB JSON, 64 MiB uploads), no worker, loopback",
        "cpus": os.cpu_count(), "args": {k: str(v) for k, v in vars(args).items()}, "rss_at_rest_mb": {k: round(v, 1) for k, v in rest_mb.items()},
        "aims": {"answer_s": ANSWER_S, "health_s": HEALTH_S, "rss_mb": RSS_MB}, "cases": rows,
    }, indent=2) + "\n")
    print(f"written {args.out}")
    return rows


if __name__ == "__main__":
    main()
