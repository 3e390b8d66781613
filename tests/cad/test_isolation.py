"""`CadPool` refuses what needs no parsing (a DXF without its depth, an unknown unit or file type)
before it starts a worker: such a refusal costs no interpreter and no OpenCASCADE load."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from app.cad import CadError, ImportOptions
from app.cad.isolation import CadLimits, CadPool

from .parts import cylinder, dxf_bytes, export


def cad_workers_of(pid: int) -> list[int]:
    """Live CAD worker processes whose parent is `pid` (from /proc)."""
    found = []
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == pid and b"app.cad.isolation" in (proc / "cmdline").read_bytes():
                found.append(int(proc.name))
        except (OSError, IndexError, ValueError):
            continue
    return found


@pytest.mark.parametrize(("data", "filename", "options", "field"), [
    (dxf_bytes(lambda m: m.add_circle((0, 0), 5)), "disc.dxf", ImportOptions(), "depth_mm"),
    (dxf_bytes(lambda m: m.add_circle((0, 0), 5)), "disc.dxf", ImportOptions(depth_mm=20, axis="x"), "axis"),
    (export(cylinder(), "stl"), "pin.stl", ImportOptions(units="furlong"), "units"),
    (export(cylinder(), "stl"), "pin.iges", ImportOptions(), "file"),
])
def test_option_errors_are_refused_before_a_worker_starts(data, filename, options, field):
    before = set(cad_workers_of(os.getpid()))  # earlier tests' pools in this process may still have theirs
    pool = CadPool(CadLimits())
    try:
        with pytest.raises(CadError) as refused:
            pool.run(data, filename, options)
        assert [e.field for e in refused.value.errors] == [field]
        assert set(cad_workers_of(os.getpid())) - before == set()  # this pool started none
    finally:
        pool.close()


@pytest.mark.parametrize("prestart", [True, False])
def test_the_api_starts_its_cad_workers_with_it_unless_told_to_wait_for_an_upload(tmp_path, prestart):
    """REFIT_CAD_PRESTART (default true): the workers load their libraries beside the API's start; false:
    they start on the first upload, which then waits for one and is read as usual."""
    import httpx

    from servers import start_api

    server = start_api(f"sqlite:///{tmp_path / 'refit.sqlite3'}", tmp_path, cad_prestart=prestart)
    try:
        assert len(cad_workers_of(server.process.pid)) == (CadLimits().workers if prestart else 0)
        with httpx.Client(base_url=server.base_url, headers={"X-API-Key": server.admin_key}, timeout=120) as c:
            r = c.post("/api/v1/objects/preview", files={"file": ("pin.stl", export(cylinder(), "stl"), "application/octet-stream")})
        assert r.status_code == 200, r.text[:500]
        assert len(cad_workers_of(server.process.pid)) == CadLimits().workers
    finally:
        server.stop()
