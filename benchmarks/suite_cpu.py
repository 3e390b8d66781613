"""Where the test suite's CPU goes: sums the per-test log of `REFIT_TEST_CPU_LOG` (tests/conftest.py) by module.

    REFIT_TEST_CPU_LOG=/tmp/cpu make test        # one JSON-lines file per xdist worker
    .venv/bin/python benchmarks/suite_cpu.py /tmp/cpu [--top 25] [--json docs/results/suite_cpu.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import defaultdict
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, nargs="?", help="the REFIT_TEST_CPU_LOG folder (default: $REFIT_TEST_CPU_LOG)")
    ap.add_argument("--top", type=int, default=25, help="modules and tests to print")
    ap.add_argument("--json", type=Path, help="write the sums here")
    args = ap.parse_args(sys.argv[1:] if __name__ == "__main__" else [])
    logged = os.environ.get("REFIT_TEST_CPU_LOG")
    folder = args.folder or (Path(logged) if logged else None)
    if folder is None or not folder.is_dir():
        print("no per-test log to sum: run `REFIT_TEST_CPU_LOG=DIR make test`, then this with DIR")
        return
    rows = [json.loads(line) for f in sorted(folder.glob("*.jsonl")) for line in f.read_text().splitlines() if line]
    modules: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0, 0])
    for r in rows:
        m = modules[r["test"].split("::", 1)[0]]
        m[0] += r["wall_s"]
        m[1] += r["cpu_s"]
        m[2] += 1
    total_cpu = sum(r["cpu_s"] for r in rows)
    print(f"{len(rows)} tests, {total_cpu:.0f} CPU s, {sum(r['wall_s'] for r in rows):.0f} wall s (summed over workers)")
    print(f"{'CPU s':>8} {'wall s':>8} {'tests':>5}  module")
    for name, (wall, cpu, n) in sorted(modules.items(), key=lambda kv: -kv[1][1])[: args.top]:
        print(f"{cpu:8.1f} {wall:8.1f} {n:5d}  {name}")
    print(f"\n{'CPU s':>8} {'wall s':>8}  test")
    for r in sorted(rows, key=lambda r: -r["cpu_s"])[: args.top]:
        print(f"{r['cpu_s']:8.1f} {r['wall_s']:8.1f}  {r['test']}")
    if args.json:
        out = {"tests": len(rows), "cpu_s": round(total_cpu, 1),
               "modules": {k: {"cpu_s": round(v[1], 1), "wall_s": round(v[0], 1), "tests": v[2]} for k, v in modules.items()},
               "rows": rows}
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
