"""Issue 23 item 11: the slow tests, before and after their speed-ups, back to back in one run.

Each selected test runs twice in a row: in a copy of the tree at `--rev` (`git archive`, with this
tree's .venv linked in, PYTHONPATH pointing at the copy so that its `app` is the one imported) and in
a copy at `--after` (or this working tree itself). Other engineers change the same working tree, so a
commit and its parent compare exactly one change. Per run: wall seconds of each test case (setup +
call + teardown, from pytest's JUnit XML), wall seconds of the whole pytest process, and CPU seconds of
it and every process it waited for (servers, CLI subprocesses: `RUSAGE_CHILDREN`), with the load
average before it. The machine is shared, so read the ratio of the pair, not the absolute figures.

    .venv/bin/python -m benchmarks test_suite                   # every test of SLOW_TESTS, BASELINE vs CHANGE
    .venv/bin/python benchmarks/test_suite.py --rev C^ --after C -k schedule   # those whose id contains "schedule"
    .venv/bin/python benchmarks/test_suite.py --rev HEAD --after ''            # HEAD against the working tree
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tarfile
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: Item 11's speed-ups (one commit) and the tree before them: the defaults rerun docs/benchmarks.md's table.
BASELINE, CHANGE = "9f2efd1^", "9f2efd1"
#: The tests this work changed, or the code under them, as pytest node ids.
SLOW_TESTS = [
    "tests/learning/test_schedule.py::test_cli_search_killed_mid_search_resumes_to_the_same_schedule",
    "tests/cli/test_geometry_import_cli.py",
    "tests/artefact/test_standalone_bundle.py",
    "tests/deploy/test_wheel.py",
    "tests/test_readme.py::test_quick_start_make_demo_then_the_printed_way_back_to_the_dashboard",
    "tests/cli/test_service_cli.py::test_demo_in_a_terminal_keeps_its_dashboard_up_until_ctrl_c",
]
#: Tests run without PYTHONPATH: the wheel test's server must import `app` from the wheel, and its
#: `start_api` passes this environment on (pytest's own `python -m` still imports the copy's `app`).
WITHOUT_PYTHONPATH = {"tests/deploy/test_wheel.py"}
RESULTS = REPO / "docs" / "results" / "test_suite.json"


def tree_at(rev: str, into: Path) -> Path:
    """The tracked files at `rev` in a new folder under `into`, with this tree's virtual environment linked in."""
    archive = subprocess.run(["git", "archive", "--format=tar", rev], cwd=REPO, check=True, capture_output=True).stdout
    tar_path = into / f"{rev}.tar"
    tar_path.write_bytes(archive)
    tree = into / f"tree-{rev}"
    with tarfile.open(tar_path) as tar:
        tar.extractall(tree, filter="data")
    (tree / ".venv").symlink_to(REPO / ".venv")
    # setup.py maps migrations/ into the package, so the copy imports this tree's (the editable install's)
    if subprocess.run(["git", "diff", "--quiet", rev, "--", "migrations"], cwd=REPO).returncode != 0:
        raise SystemExit(f"migrations/ differ between {rev} and this working tree: the copy would run this tree's")
    return tree


def run_pytest(tree: Path, node: str, junit: Path) -> tuple[dict, str]:
    """One pytest process on `node` in `tree`: its exit status, wall and CPU seconds and the cases' times
    (no paths: the JSON is committed), and what pytest printed."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if node.split("::")[0] not in WITHOUT_PYTHONPATH:
        env["PYTHONPATH"] = str(tree)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load = os.getloadavg()
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", node, "-q", "-p", "no:cacheprovider", "-o", "addopts=",
                           f"--junitxml={junit}"], cwd=tree, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cases = {}
    if junit.is_file():
        for case in ET.parse(junit).getroot().iter("testcase"):
            failed = any(child.tag in ("failure", "error") for child in case)
            cases[f"{case.get('classname')}::{case.get('name')}"] = {"s": float(case.get("time", 0)), "failed": failed}
    return {"returncode": proc.returncode, "wall_s": round(wall, 2),
            "cpu_s": round((after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), 2),
            "load_average_before": [round(x, 2) for x in load], "cases": cases}, proc.stdout


def short(rev: str) -> str:
    return subprocess.run(["git", "rev-parse", "--short", rev], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()


def save(pair: dict, out: Path) -> None:
    """Add one measured pair to `out`, replacing an earlier row of the same test (so a run of some of the
    tests keeps the others' rows, and a run killed half-way keeps what it measured)."""
    record = json.loads(out.read_text()) if out.is_file() else {"cpus": os.cpu_count(), "rows": []}
    record["load_note"] = "the machine was shared: read each pair's ratio, not the absolute seconds"
    record["rows"] = [r for r in record["rows"] if r["node"] != pair["node"]] + [pair]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1) + "\n")


def measure(nodes: list[str], out: Path, rev: str = BASELINE, after: str | None = None) -> list[dict]:
    """Before (`rev`) then after (`after`, or the working tree) for each node, back to back; each pair is
    saved to `out` as soon as it is measured."""
    rev = short(rev)
    after_label = short(after) if after else f"{short('HEAD')} + working tree"
    rows = []
    with tempfile.TemporaryDirectory(prefix="refit-test-suite-") as tmp:
        base = tree_at(rev, Path(tmp))
        current = tree_at(short(after), Path(tmp)) if after else REPO
        for i, node in enumerate(nodes):
            pair = {"node": node, "before_rev": rev, "after_rev": after_label}
            for label, tree in (("before", base), ("after", current)):
                pair[label], output = run_pytest(tree, node, Path(tmp) / f"{i}-{label}.xml")
                if pair[label]["returncode"]:
                    print(output[-3000:])
                print(f"{label:6} {pair[label]['wall_s']:7.1f} s wall {pair[label]['cpu_s']:7.1f} s CPU "
                      f"(load {pair[label]['load_average_before'][0]:.1f}, exit {pair[label]['returncode']}) {node}", flush=True)
            save(pair, out)
            rows.append(pair)
    return rows


def print_table(rows: list[dict]) -> None:
    print("\n| test | before s | after s | before CPU s | after CPU s |\n|---|---|---|---|---|")
    for row in rows:
        b, a = row["before"], row["after"]
        for case in sorted(set(b["cases"]) | set(a["cases"])):
            bs, as_ = b["cases"].get(case, {}).get("s"), a["cases"].get(case, {}).get("s")
            print(f"| {case} | {bs if bs is None else f'{bs:.1f}'} | {as_ if as_ is None else f'{as_:.1f}'} | | |")
        print(f"| (pytest process: {row['node']}) | {b['wall_s']:.1f} | {a['wall_s']:.1f} | {b['cpu_s']:.1f} | {a['cpu_s']:.1f} |")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-k", default="", help="only the node ids containing this text")
    parser.add_argument("--rev", default=BASELINE, help="the revision before")
    parser.add_argument("--after", default=CHANGE, help="the revision after ('': this working tree)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv if argv is not None else [])
    print_table(measure([n for n in SLOW_TESTS if args.k in n], args.out, args.rev, args.after or None))
    print(f"-> {args.out.relative_to(REPO) if args.out.is_relative_to(REPO) else args.out}")


if __name__ == "__main__":
    main(sys.argv[1:])
