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

from suite_order import CAD_MODULES, SLOW_MODULES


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
