"""Suite-wide collection order: the slowest modules first, the CAD modules last (issue 23, item 11).

`make test` runs the suite under pytest-xdist with `--dist loadfile` (Makefile, PYTEST_XDIST): each module
goes whole to one worker, so its module-scoped servers start once. xdist hands the modules out in
collection order when `--no-loadscope-reorder` is given (its own default orders them by their number of
tests, which puts the README's four long tests last), so the longest modules go first and the short ones
fill in beside them; a long module started last would run alone at the end. The order inside a module
is pytest's (fixture scopes and parameters group its tests), so serial runs are unchanged but for the
order of the modules.
"""

from __future__ import annotations

import json
import os
import resource
import time
from pathlib import Path

import pytest

#: Modules by their wall time, longest first (pytest's JUnit times in the first `-n 4` run, at load 15;
#: docs/benchmarks.md, "The test suite"). A module not listed keeps its place after these; the list need
#: not be exact, only long enough that nothing much longer than its last entry is left out.
SLOW_MODULES = [
    "tests/pipeline/test_cluster.py",
    "tests/pipeline/test_embedded.py",
    "tests/test_readme.py",
    "tests/pipeline/test_schedule_fanout.py",
    "tests/api/test_security.py",
    "tests/sim/test_sim_cli.py",
    "tests/cli/test_service_cli.py",
    "tests/learning/test_schedule.py",
    "tests/api/test_schemathesis.py",
    "tests/browser/test_live_job.py",
    "tests/artefact/test_runtime_in_simulation.py",
    "tests/learning/test_on_mujoco.py",
    "tests/deploy/test_wheel.py",
]

#: Modules that upload or import CAD files, run last. The API's CAD workers run at nice 5 (10 until this stop) and must load
#: OpenCASCADE within 60 s (app/cad/isolation.py, START_TIMEOUT_S); beside the MuJoCo-heavy modules above
#: on 2 cores they got too little CPU for that (every failure of the first `-n 4` run, at load 15, was a
#: CAD worker that did not start or an upload that timed out waiting for one). Last, they run beside
#: each other and the short modules.
CAD_MODULES = [
    "tests/api/test_objects_cad.py",
    "tests/security/test_cad_hostile.py",
    "tests/cli/test_geometry_import_cli.py",
    "tests/browser/test_cad_form.py",
    "tests/browser/test_object_page.py",
    "tests/cad/test_isolation.py",
    "tests/cad/test_import.py",
]


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {m: i for i, m in enumerate(SLOW_MODULES)}
    rank.update({m: len(SLOW_MODULES) + 1 + i for i, m in enumerate(CAD_MODULES)})

    def module_rank(item: pytest.Item) -> int:
        path = item.nodeid.split("::", 1)[0]
        return rank.get(path, len(SLOW_MODULES))

    items[:] = sorted(items, key=module_rank)  # stable: every module's own order stays


#: `REFIT_TEST_CPU_LOG=FOLDER`: every test's wall and CPU seconds (this process and every process it
#: waited for: servers, CLI subprocesses) as JSON lines, one file per xdist worker; benchmarks/suite_cpu.py
#: sums them by module. A module-scoped server's CPU lands on the test whose teardown stops it.
CPU_LOG = os.environ.get("REFIT_TEST_CPU_LOG")


def _cpu_s() -> float:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


if CPU_LOG:

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
        wall, cpu = time.perf_counter(), _cpu_s()
        yield
        row = {"test": item.nodeid, "wall_s": round(time.perf_counter() - wall, 3), "cpu_s": round(_cpu_s() - cpu, 3)}
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        with open(Path(CPU_LOG) / f"{worker}.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
