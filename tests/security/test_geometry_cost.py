"""Heavy geometry and out-of-range numbers against a real `refit serve` (issue 31, items 2 and 4).

A union of identical circles cost nothing in the old vertex budget, and resolving 4,096 of them held
the event loop for 10 s; a stored heavy object was resolved again on every drawing, so 48 parallel
reads took the threads /health needs. A foundation modulus of 1e-300, gains of 1e308 or a friction of
0 were stored and then made GET /objects/{id}/etcl answer 500. Here (the `hostile_server` fixture):

- a union over the cost bound is a 422 naming `section` and the bound, within a second, while /health
  answers within a second;
- the heaviest object within the bound, drawn 48 times in parallel: every drawing the same, /health
  within a second throughout;
- every numeric variant is a 422 naming its field where it enters; one stored before the bounds
  (written into the database directly, as an older version stored it), and a friction of 0 (valid,
  but ETCL's theorem law cannot scale K_z for it), are a 409 naming the field on GET /etcl and on the
  drawing: the request is valid, the stored state cannot answer it; never a 500.
"""

from __future__ import annotations

import json
import math
import sqlite3
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from app.control.geometry import MAX_VERTICES
from security.conftest import HostileServer
from servers import start_api

pytestmark = pytest.mark.services

ANSWER_S = 1.0
HEALTH_S = 1.0
GAINS = {"x": 3.39e-5, "y": 3.39e-5, "z": 5.0e-5, "alpha": 1.2e-2, "beta": 1.2e-2, "gamma": 8.0e-3}


def circles_union(n: int) -> dict:
    """n identical circles as nested unions of 64 parts (the most one union may have)."""
    parts: list[dict] = [{"kind": "circle", "radius_mm": 5.0}] * n
    while len(parts) > 64:
        parts = [{"kind": "union", "parts": parts[i:i + 64]} for i in range(0, len(parts), 64)]
    return {"kind": "union", "parts": parts}


def star(n: int) -> dict:
    """A non-convex polygon of n vertices: the slowest outline to check and resolve."""
    return {"kind": "polygon", "vertices_mm": [
        [round((50 if i % 2 == 0 else 40) * math.cos(2 * math.pi * i / n), 6),
         round((50 if i % 2 == 0 else 40) * math.sin(2 * math.pi * i / n), 6)] for i in range(n)]}


def obj(name: str, section: dict | None = None, **material: float) -> dict:
    body = {"name": name, "section": section or {"kind": "circle", "radius_mm": 5.0}, "depth_mm": 20.0}
    if material:
        body["material"] = material
    return body


@pytest.fixture(scope="module")
def hostile_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[HostileServer]:
    """The package's server, without prestarted CAD workers (no CAD file here: 5 s of CPU saved)."""
    workdir = tmp_path_factory.mktemp("geometry-cost")
    server = start_api(f"sqlite:///{workdir / 'refit.sqlite3'}", workdir)
    yield HostileServer(server.base_url, server.admin_key, server)
    alive = server.process.poll() is None
    server.stop()
    assert alive, f"the server died under heavy geometry:\n{server.log()[-4000:]}"


class HealthWatch:
    """GET /health every 100 ms in a thread while the `with` block runs; the slowest answer is `worst_s`."""

    def __init__(self, base_url: str):
        self.base_url = base_url
        self.times: list[float] = []
        self.codes: list[int] = []
        self._stop = threading.Event()

    def _run(self) -> None:
        with httpx.Client(base_url=self.base_url, timeout=10) as client:
            for _ in range(2_000):  # bounded whatever the block does
                start = time.monotonic()
                try:
                    self.codes.append(client.get("/api/v1/health").status_code)
                except httpx.HTTPError:
                    self.codes.append(0)
                self.times.append(time.monotonic() - start)
                if self._stop.wait(0.1):
                    return

    def __enter__(self) -> "HealthWatch":
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        time.sleep(0.05)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(15)

    @property
    def worst_s(self) -> float:
        assert self.times and set(self.codes) == {200}, self.codes
        return max(self.times)


@pytest.mark.parametrize(("circles", "reason"), [
    (33, "costs 34,848 vertices, more than the bound of 4,096 (a circle counts 1,024"),  # 33 x 1,024 + 528 pairs x 2
    (4096, "holds more than 256 sections (parts and unions in all)"),  # 133 kB; 10 s of the event loop before
])
@pytest.mark.parametrize("path", ["/api/v1/objects/preview", "/api/v1/objects", "/ui/section-preview.svg"])
def test_a_union_of_circles_over_the_bound_is_refused_at_once(hostile_server, path, circles, reason):
    body = json.dumps(obj("circles", circles_union(circles)))
    with hostile_server.client(hostile_server.admin_key) as c, HealthWatch(hostile_server.base_url) as health:
        start = time.monotonic()
        r = c.post(path, content=body, headers={"Content-Type": "application/json"})
        seconds = time.monotonic() - start
    assert r.status_code == 422, r.text[:300]
    assert [(e["field"], reason in e["reason"]) for e in r.json()["errors"]] == [("section", True)], r.text[:300]
    assert seconds < ANSWER_S, f"{seconds:.2f} s"
    assert health.worst_s < HEALTH_S, f"/health took {health.worst_s:.2f} s meanwhile"


def test_the_heaviest_accepted_object_drawn_48_times_leaves_health_fast(hostile_server):
    with hostile_server.client(hostile_server.admin_key) as c:
        r = c.post("/api/v1/objects", json=obj("star", star(MAX_VERTICES)))
        assert r.status_code == 201, r.text[:300]
        url = f"/ui/objects/{r.json()['id']}/section.svg"

        def read(_: int) -> tuple[int, str]:
            answer = c.get(url)
            return answer.status_code, answer.text

        with HealthWatch(hostile_server.base_url) as health, ThreadPoolExecutor(48) as pool:
            answers = list(pool.map(read, range(48)))
    assert {code for code, _ in answers} == {200}
    assert len({text for _, text in answers}) == 1 and "<polygon" in answers[0][1]
    assert health.worst_s < HEALTH_S, f"/health took {health.worst_s:.2f} s during 48 drawings"


@pytest.mark.parametrize(("body", "field"), [
    (obj("k-tiny", foundation_modulus_n_per_m3=1e-300), "material.foundation_modulus_n_per_m3"),
    (obj("k-huge", foundation_modulus_n_per_m3=1e308), "material.foundation_modulus_n_per_m3"),
    (obj("size-tiny", {"kind": "circle", "radius_mm": 1e-300}), "section.radius_mm"),
    (obj("size-huge", {"kind": "rectangle", "width_mm": 1e308, "height_mm": 5}), "section.width_mm"),
])
def test_an_object_number_out_of_range_is_refused_naming_it(hostile_server, body, field):
    with hostile_server.client(hostile_server.admin_key) as c:
        for path in ("/api/v1/objects", "/api/v1/objects/preview"):
            r = c.post(path, json=body)
            assert r.status_code == 422, r.text[:300]
            assert [e["field"] for e in r.json()["errors"]] == [field]


def test_gains_of_1e308_are_refused_at_upload(hostile_server):
    with hostile_server.client(hostile_server.admin_key) as c:
        oid = c.post("/api/v1/objects", json=obj("gains-ref")).json()["id"]
        r = c.post("/api/v1/controllers", json={"object_id": oid, "name": "huge", "gains": {**GAINS, "x": 1e308}})
    assert r.status_code == 422, r.text[:300]
    assert r.json()["errors"][0]["field"] == "gains.x"


def _sqlite_path(hostile_server) -> str:
    return hostile_server.server.database_url.removeprefix("sqlite:///")


def _store_as_before(hostile_server, table: str, row_id: int, column: str, value: dict) -> None:
    """Overwrite a stored JSON column directly, as a version without the bounds stored it."""
    with sqlite3.connect(_sqlite_path(hostile_server)) as db:
        db.execute(f"UPDATE {table} SET {column} = ? WHERE id = ?", (json.dumps(value), row_id))


def test_numbers_stored_before_the_bounds_are_a_409_naming_them(hostile_server):
    """Every variant that gave GET /etcl a 500: a 1e-300 modulus on the target and on the reference,
    gains of 1e308, and (still accepted: the simulator uses it) a target with a friction of 0."""
    with hostile_server.client(hostile_server.admin_key) as c:
        ids = {name: c.post("/api/v1/objects", json=obj(name)).json()["id"] for name in ("good", "tiny-k-target", "tiny-k-ref", "frictionless")}
        ctrl = {name: c.post("/api/v1/controllers", json={"object_id": ids[o], "name": name, "gains": GAINS}).json()["id"]
                for name, o in (("good", "good"), ("tiny-k-ref", "tiny-k-ref"), ("huge-gains", "good"))}
        for name in ("tiny-k-target", "tiny-k-ref"):
            _store_as_before(hostile_server, "objects", ids[name], "geometry", obj(name, foundation_modulus_n_per_m3=1e-300))
        _store_as_before(hostile_server, "controllers", ctrl["huge-gains"], "gains", {**GAINS, "x": 1e308, "alpha": 1e308})
        frictionless = c.post("/api/v1/objects", json=obj("mu0", friction=0.0))
        assert frictionless.status_code == 201  # a valid object: only the theorem law's K_z cannot be scaled for it

        cases = [
            (ids["tiny-k-target"], ctrl["good"], "theorem", "material.foundation_modulus_n_per_m3"),
            (ids["good"], ctrl["tiny-k-ref"], "theorem", "reference.0.material.foundation_modulus_n_per_m3"),
            (ids["good"], ctrl["huge-gains"], "paper", "reference.0"),
            (frictionless.json()["id"], ctrl["good"], "theorem", "material.friction"),
        ]
        for target, reference, law, field in cases:
            r = c.get(f"/api/v1/objects/{target}/etcl", params={"reference": reference, "law": law})
            assert r.status_code == 409, (field, r.status_code, r.text[:300])
            assert [e["field"] for e in r.json()["errors"]] == [field], r.text[:300]
        assert c.get(f"/api/v1/objects/{frictionless.json()['id']}/etcl", params={"reference": ctrl["good"], "law": "paper"}).status_code == 200
        drawing = c.get(f"/ui/objects/{ids['tiny-k-target']}/section.svg")
        assert drawing.status_code == 409 and drawing.json()["errors"][0]["field"] == "material.foundation_modulus_n_per_m3"
