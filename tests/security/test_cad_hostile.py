"""Hostile CAD files (issue 20): parsed in killable worker processes under time, CPU and memory limits.

Against a real `refit serve` (the `hostile_server` fixture): STEP files that segfault or hang
OpenCASCADE (checked first in a subprocess of their own, so that the test exercises a real crash
and a real hang), a DXF bulge arc of radius 1e6 m, 2,000 disjoint circles and a NaN bulge each get
their 422 within the limits while /health answers within `HEALTH_S`; the server stays alive, under
`RSS_MB`, and never loads OpenCASCADE or ezdxf itself; a saturated pool answers 503 with Retry-After.
The CLI turns a crash into exit code 2. A short property-based fuzz of the DXF and mesh readers
asserts that mutated or generated files give a result or a `GeometryError`, nothing else.
"""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.cad import ImportOptions, import_cad
from app.cad.dxf import MAX_POINTS
from app.cad.isolation import CadLimits
from app.control.geometry import GeometryError
from cad.parts import HEXAGON, L_SHAPE, cylinder, dxf_bytes, export, extrude, step_prism

pytestmark = pytest.mark.services

LIMITS = CadLimits()  # the server runs with the default REFIT_CAD_* settings
HEALTH_S = 1.0
RSS_MB = 600
#: A refusal by the wall-clock limit may take this much longer than the limit (kill, answer).
SLACK_S = 1.5
OCTET = "application/octet-stream"

VALID_STEP = step_prism(HEXAGON, 25.0).decode()
#: Three entity references swapped in the hexagonal prism (each of these crashed OpenCASCADE, SIGSEGV).
SWAPS = {
    "swap-a": {"#57": ("#56", "#195"), "#63": ("#60", "#66"), "#182": ("#180", "#167")},
    "swap-b": {"#68": ("#67", "#195"), "#118": ("#115", "#1"), "#225": ("#222", "#125")},
}


def swapped(text: str, swaps: dict[str, tuple[str, str]]) -> str:
    """`text` with, in entity line `#n=...`, the reference `old` replaced by `new`."""
    lines = text.split("\n")
    for k, line in enumerate(lines):
        head, _, body = line.partition("=")
        if head in swaps:
            old, new = swaps[head]
            ref = re.compile(rf"{old}\b")
            assert ref.search(body), (head, old)
            lines[k] = head + "=" + ref.sub(new, body, count=1)
    return "\n".join(lines)


def nan_coordinate(text: str) -> str:
    """The first vertex's y set to NAN (OpenCASCADE spins on it and ignores SIGTERM)."""
    return text.replace("CARTESIAN_POINT('',(8.000000000,0.000000000,0.000000000))", "CARTESIAN_POINT('',(8.000000000,NAN,0.000000000))", 1)


MUTANTS = {**{name: swapped(VALID_STEP, s).encode() for name, s in SWAPS.items()}, "nan": nan_coordinate(VALID_STEP).encode()}

#: Imports trimesh and cascadio once, then loads each mutant in a forked child: a crash is the
#: child's signal, a hang a child still running `HANG_S` after it started (a valid prism takes 0.05 s).
_VERDICT = r"""
import io, os, sys, time, trimesh, cascadio
HANG_S = 6.0
paths, kids = sys.argv[1:], {}
for p in paths:
    data = open(p, "rb").read()
    pid = os.fork()
    if pid == 0:
        trimesh.load(io.BytesIO(data), file_type="step", force="mesh")
        os._exit(0)
    kids[pid] = p
deadline, out = time.monotonic() + HANG_S, {}
while kids and time.monotonic() < deadline:
    pid, status = os.waitpid(-1, os.WNOHANG)
    if pid:
        out[kids.pop(pid)] = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
    else:
        time.sleep(0.05)
for pid, p in kids.items():
    out[p] = "hang"
    os.kill(pid, 9)
print(repr(out))
"""


@pytest.fixture(scope="module")
def cascadio_verdicts(tmp_path_factory) -> dict[str, object]:
    """What OpenCASCADE itself does with each mutant, outside the server: -11 or "hang"."""
    folder = tmp_path_factory.mktemp("mutants")
    paths = {}
    for name, data in MUTANTS.items():
        paths[name] = folder / f"{name}.step"
        paths[name].write_bytes(data)
    proc = subprocess.run([sys.executable, "-c", _VERDICT, *map(str, paths.values())], capture_output=True, text=True, timeout=120)
    by_path = eval(proc.stdout.strip().splitlines()[-1])  # noqa: S307 - our own subprocess's repr of a dict
    return {name: by_path[str(p)] for name, p in paths.items()}


@pytest.fixture(scope="module")
def read_key(hostile_server) -> str:
    """A read key: enough for POST /objects/preview, the way in of the reported attacks."""
    with hostile_server.client(hostile_server.admin_key) as c:
        r = c.post("/api/v1/keys", json={"scope": "read", "label": "hostile cad"})
    assert r.status_code == 201, r.text
    return r.json()["key"]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


class Watch:
    """While a hostile request runs: /health's slowest answer and the server's peak RSS."""

    def __init__(self, base_url: str, pid: int):
        self.base_url, self.pid = base_url, pid
        self.health: list[tuple[float, int]] = []
        self.peak_mb = 0.0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._poll_health), threading.Thread(target=self._poll_rss)]

    def _poll_health(self) -> None:
        while not self._stop.is_set():
            start = time.monotonic()
            status = httpx.get(f"{self.base_url}/api/v1/health", timeout=10).status_code
            self.health.append((time.monotonic() - start, status))
            self._stop.wait(0.1)

    def _poll_rss(self) -> None:
        while not self._stop.is_set():
            self.peak_mb = max(self.peak_mb, rss_mb(self.pid))
            self._stop.wait(0.05)

    def __enter__(self) -> "Watch":
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(15)

    @property
    def slowest_health_s(self) -> float:
        assert self.health, "no /health answer while the request ran"
        assert all(status == 200 for _, status in self.health), self.health
        return max(s for s, _ in self.health)


def preview(hostile_server, key: str, filename: str, data: bytes, **form: str) -> tuple[httpx.Response, float, Watch]:
    """POST /objects/preview with the file; (answer, seconds, what the watch saw meanwhile)."""
    with Watch(hostile_server.base_url, hostile_server.server.process.pid) as watch, hostile_server.client(key, timeout=30) as c:
        start = time.monotonic()
        r = c.post("/api/v1/objects/preview", files={"file": (filename, data, OCTET)}, data=form)
        seconds = time.monotonic() - start
        time.sleep(0.15)  # one more /health after the answer
    return r, seconds, watch


def warm(hostile_server, key: str) -> None:
    """A valid import first: it returns once a worker is up, so that a timed case measures its job
    and not a worker's start (a killed worker's replacement starts at once but takes seconds here)."""
    with hostile_server.client(key, timeout=90) as c:
        r = c.post("/api/v1/objects/preview", files={"file": ("hex.step", VALID_STEP.encode(), OCTET)})
    assert r.status_code == 200, r.text[:500]


def assert_refused(r: httpx.Response, *words: str) -> str:
    assert r.status_code == 422, r.text[:500]
    (err,) = r.json()["errors"]
    assert err["field"] == "file" and all(w in err["reason"] for w in words), err
    return err["reason"]


def test_step_mutants_are_refused_within_the_limits(hostile_server, read_key, cascadio_verdicts):
    # outside the server, OpenCASCADE really crashes on the swaps and hangs on the NaN
    assert cascadio_verdicts == {"swap-a": -11, "swap-b": -11, "nan": "hang"}, cascadio_verdicts
    for name, data in MUTANTS.items():
        warm(hostile_server, read_key)
        r, seconds, watch = preview(hostile_server, read_key, "part.step", data)
        if name == "nan":
            assert_refused(r, "STEP import of part.step", f"exceeded the {LIMITS.time_s:g} s")
        else:
            assert_refused(r, "STEP import of part.step crashed (signal 11, SIGSEGV)")
        assert seconds < LIMITS.time_s + SLACK_S, f"{name}: {seconds:.1f} s"
        assert watch.slowest_health_s < HEALTH_S, f"{name}: /health took {watch.slowest_health_s:.2f} s"
        assert watch.peak_mb < RSS_MB, f"{name}: the server reached {watch.peak_mb:.0f} MB"
        assert hostile_server.server.process.poll() is None
    warm(hostile_server, read_key)  # the pool replaced its workers: a valid STEP file is read as before


def test_the_api_process_never_loads_opencascade_or_ezdxf(hostile_server, read_key):
    for filename, data, form in (("hex.step", VALID_STEP.encode(), {}),
                                 ("l.dxf", dxf_bytes(lambda m: m.add_lwpolyline(L_SHAPE, close=True)), {"depth_mm": "10"})):
        r, _, _ = preview(hostile_server, read_key, filename, data, **form)
        assert r.status_code == 200, r.text[:500]
    maps = Path(f"/proc/{hostile_server.server.process.pid}/maps").read_text()
    assert not re.search(r"cascadio|libTK|ezdxf", maps), "the API process mapped OpenCASCADE or ezdxf"


def test_a_saturated_pool_answers_503_with_retry_after(hostile_server, read_key):
    # every worker hangs on the NaN STEP; a third import waits the queue wait, then gets 503
    def send(i: int) -> tuple[httpx.Response, float]:
        time.sleep(0.5 * (i == LIMITS.workers))  # the hanging ones first
        with hostile_server.client(read_key, timeout=30) as c:
            start = time.monotonic()
            r = c.post("/api/v1/objects/preview", files={"file": (f"part{i}.step", MUTANTS["nan"], OCTET)})
            return r, time.monotonic() - start

    warm(hostile_server, read_key)
    warm(hostile_server, read_key)
    with ThreadPoolExecutor(LIMITS.workers + 1) as ex:
        answers = list(ex.map(send, range(LIMITS.workers + 1)))
    *hung, (busy, busy_s) = answers
    assert all(r.status_code == 422 for r, _ in hung), [r.text[:200] for r, _ in hung]
    assert busy.status_code == 503, busy.text[:500]
    assert int(busy.headers["Retry-After"]) >= 1 and "busy" in busy.json()["detail"]
    assert LIMITS.queue_wait_s - 0.1 < busy_s < LIMITS.queue_wait_s + SLACK_S


def bulge_arcs(radius_mm: float, chord_mm: float = 10.0) -> bytes:
    """A closed LWPOLYLINE of two bulge arcs of this radius over a short chord (nearly full circles)."""
    import math

    bulge = math.tan((2 * math.pi - 2 * math.asin(chord_mm / (2 * radius_mm))) / 4)
    return dxf_bytes(lambda m: m.add_lwpolyline([(0, 0, bulge), (chord_mm, 0, bulge)], format="xyb", close=True))


def disjoint_circles(n: int) -> bytes:
    def draw(m):
        for i in range(n):
            m.add_circle(((i % 50) * 12.0, (i // 50) * 12.0), 5)
    return dxf_bytes(draw)


def nan_bulge() -> bytes:
    text = dxf_bytes(lambda m: m.add_lwpolyline([(0, 0, 0.5), (10, 0, 0.0), (10, 10, 0.0)], format="xyb", close=True)).decode()
    assert text.count("\n 42\n0.5\n") == 1
    return text.replace("\n 42\n0.5\n", "\n 42\nnan\n").encode()


@pytest.mark.parametrize(("case", "data", "words", "seconds"), [
    ("bulge radius 1e6 m", bulge_arcs(1e9), ("LWPOLYLINE #", "spans", "more than the 1000 mm"), 2.0),
    ("2,000 disjoint circles", disjoint_circles(2000), (f"more than {MAX_POINTS} points", "CIRCLE #"), 5.0),
    ("NaN bulge", nan_bulge(), ("LWPOLYLINE #", "not a finite number"), 2.0),
])
def test_hostile_drawings_are_refused_at_once(hostile_server, read_key, case, data, words, seconds):
    warm(hostile_server, read_key)
    r, took, watch = preview(hostile_server, read_key, "drawing.dxf", data, depth_mm="10")
    assert_refused(r, "drawing.dxf", *words)
    assert took < seconds, f"{case}: {took:.1f} s"
    assert watch.slowest_health_s < HEALTH_S, f"{case}: /health took {watch.slowest_health_s:.2f} s"
    assert watch.peak_mb < RSS_MB, f"{case}: the server reached {watch.peak_mb:.0f} MB"


def test_the_cli_reports_a_crash_and_exits_2(tmp_path):
    part = tmp_path / "part.step"
    part.write_bytes(MUTANTS["swap-a"])
    proc = subprocess.run([sys.executable, "-c", "from app.cli import main; main()", "geometry", "import", str(part)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "STEP import of part.step crashed (signal 11, SIGSEGV)" in proc.stderr + proc.stdout


# Fuzz: the readers in this process, on mutated and generated files --------------------------------

FUZZ = settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
SEED_DXF = dxf_bytes(lambda m: (m.add_lwpolyline([(0, 0, 0.3), (12, 0, 0), (12, 8, -0.2), (0, 8, 0)], format="xyb", close=True),
                                m.add_circle((4, 4), 1.5), m.add_line((20, 0), (30, 0)), m.add_arc((30, 5), 5, -90, 90)))
COORD = st.one_of(st.floats(-100, 100), st.floats())  # mostly drawable, sometimes anything (NaN, inf, 1e308)
NUMBERS = st.sampled_from(["nan", "inf", "-inf", "1e308", "-1e308", "0", "1e-300", "4e8", "-7", "1e6", "x", ""])


def read_cleanly(data: bytes, filename: str, **options) -> None:
    """import_cad gives a result or a GeometryError (a CadError is one); anything else fails."""
    try:
        import_cad(data, filename, ImportOptions(**options))
    except GeometryError:
        pass


@FUZZ
@given(st.lists(st.tuples(st.integers(0, 10**6), NUMBERS), min_size=1, max_size=6))
def test_fuzz_dxf_numbers(edits):
    lines = SEED_DXF.decode().split("\n")
    entities = lines.index("ENTITIES")
    numeric = [k for k in range(entities, len(lines)) if re.fullmatch(r"-?[0-9.]+(e[-+]?\d+)?", lines[k].strip())
               and lines[k - 1].strip() in {"10", "20", "40", "42", "50", "51", "11", "21", "90"}]
    for where, value in edits:
        lines[numeric[where % len(numeric)]] = value
    read_cleanly("\n".join(lines).encode(), "fuzz.dxf", depth_mm=10)


@FUZZ
@given(st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 10**6), st.binary(max_size=8)), min_size=1, max_size=4))
def test_fuzz_dxf_bytes(cuts):
    data = bytearray(SEED_DXF)
    for where, length, insert in cuts:
        at = where % len(data)
        data[at:at + length % 64] = insert
    read_cleanly(bytes(data), "fuzz.dxf", depth_mm=10)


@FUZZ
@given(st.lists(st.tuples(COORD, COORD, COORD), min_size=1, max_size=8))
def test_fuzz_generated_polylines(points):
    read_cleanly(dxf_bytes(lambda m: m.add_lwpolyline(points, format="xyb", close=True)), "gen.dxf", depth_mm=10)


SEED_MESHES = {f: export(extrude(HEXAGON, 10.0), t) for f, t in (("m.stl", "stl"), ("a.stl", "stl_ascii"), ("m.obj", "obj"),
                                                                    ("m.ply", "ply"))}
SEED_MESHES["c.ply"] = export(cylinder(3.0, 8.0, 16), "ply")


@FUZZ
@given(st.sampled_from(sorted(SEED_MESHES)), st.lists(st.tuples(st.integers(0, 10**7), st.binary(min_size=1, max_size=8)), min_size=1, max_size=4))
def test_fuzz_meshes(filename, edits):
    data = bytearray(SEED_MESHES[filename])
    for where, insert in edits:
        at = where % len(data)
        data[at:at + len(insert)] = insert
    read_cleanly(bytes(data), filename)


@pytest.mark.parametrize(("filename", "header"), [
    ("lie.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\nproperty float y\n"
                b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"),
    ("lie.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nelement face 900000000\n"
                b"property list uchar int vertex_indices\nend_header\n0\n0\n0\n3 0 1 2\n"),
])
def test_mesh_headers_that_lie_are_refused_before_loading(filename, header):
    with pytest.raises(GeometryError) as info:
        import_cad(header + b"\0" * 64, filename, ImportOptions())
    assert "PLY header announces" in str(info.value.errors[0])
