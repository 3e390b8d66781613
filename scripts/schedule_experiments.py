"""Step 14's measurements of the gain-schedule search (docs/results.md, "Step 14").

    python scripts/schedule_experiments.py budget  --target A5 --seeds 5   # the budget curve
    python scripts/schedule_experiments.py objects --seeds 1               # presets + 4 shapes outside them

Measures fixed before the runs:
- budget: held-out mean return (100 evaluation starts, `evaluation_seed`, never the search's) of the
  CMA-ES distribution mean after 96, 240, 480 and 960 search episodes, per seed, against the best
  constant on the same starts; the default budget is the smallest whose median gain over seeds is
  within 1 percentage point of the largest budget's.
- objects: what a default job's schedule stage and evaluation do (constant scan on 16 starts, 480
  search episodes, seed 0), then the schedule against the best constant on 100 held-out starts:
  relative gain in mean return, the fraction of starts better (paired), success and mean peak force.
  The WDPD policy of a default job is not run here: it has never beaten the best constant (step 9,
  10 of 10 seeds), so it cannot change the champion; `make demo` runs the whole job.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from app.learning.evaluation import evaluate_policy, paired_difference  # noqa: E402
from app.learning.envs import peg_in_hole  # noqa: E402
from app.learning.schedule_episodes import ScheduleEpisodes  # noqa: E402
from app.learning.schedule_search import (  # noqa: E402
    ScanConfig, ScheduleSearchConfig, constant_scan, search_schedule)
from app.control.schedule import GainSchedule  # noqa: E402
from app.presets import all_presets, preset  # noqa: E402

OUTSIDE = ("hexagon", "scalene", "ellipse", "l-shape")  # tests/sim/shapes.py: none of them is a preset
BUDGETS = (96, 240, 480, 960)
EVAL_STARTS = 100


def _objects(names: list[str] | None) -> list[dict]:
    from sim.shapes import EXTRA_SHAPES

    objs = [p.assembly.to_dict() for p in all_presets()] + [EXTRA_SHAPES[k] for k in OUTSIDE]
    return [o for o in objs if not names or o["name"] in names or o["name"].split("-")[0] in names]


def _summary(ev: dict) -> dict:
    return {k: v for k, v in ev.items() if k != "per_start"}


def _compare(obj: dict, schedule: GainSchedule, best_scale: float, starts: int) -> dict:
    env_fn = peg_in_hole(obj, None)
    sched = evaluate_policy(env_fn, schedule.action, starts)
    const = evaluate_policy(env_fn, GainSchedule.constant(best_scale).action, starts)
    return {"schedule": _summary(sched), "best_constant": {**_summary(const), "gain_scale": best_scale},
            "schedule_vs_best_constant": paired_difference(sched, const)}


def budget(args) -> dict:
    group, label = args.target[0], int(args.target[1:])
    obj = preset(group, label).assembly.to_dict()
    runs = []
    with ScheduleEpisodes(obj, processes=args.processes) as run:
        t0 = time.perf_counter()
        scan = constant_scan(run, ScanConfig())
        scan_s = time.perf_counter() - t0
        env_fn = peg_in_hole(obj, None)
        const = evaluate_policy(env_fn, GainSchedule.constant(scan.best_scale).action, EVAL_STARTS)
        for seed in range(args.seeds):
            cfg = ScheduleSearchConfig(episodes=max(BUDGETS), seed=seed)
            t0 = time.perf_counter()
            res = search_schedule(run, cfg, scan=scan)
            wall = time.perf_counter() - t0
            points = []
            for b in BUDGETS:
                g = b // cfg.episodes_per_generation - 1
                sched = GainSchedule.from_dict({"parameters": res.generations[g]["mean_parameters"],
                                                "bounds": scan.bounds().to_dict()})
                ev = evaluate_policy(env_fn, sched.action, EVAL_STARTS)
                diff = paired_difference(ev, const)
                points.append({"episodes": b, "schedule": sched.to_dict()["parameters"], **_summary(ev),
                               "vs_best_constant": diff})
                print(f"seed {seed} budget {b}: {ev['mean_return']:.2f} vs {const['mean_return']:.2f} "
                      f"({100 * diff['relative']:+.1f} %, better on {diff['fraction_better']:.0%})", flush=True)
            runs.append({"seed": seed, "search_wall_s": wall, "points": points})
    return {"target": obj["name"], "budgets": list(BUDGETS), "eval_starts": EVAL_STARTS, "scan": scan.to_dict(),
            "scan_wall_s": scan_s, "best_constant": _summary(const), "runs": runs}


def objects(args) -> dict:
    rows = []
    for obj in _objects(args.only):
        with ScheduleEpisodes(obj, processes=args.processes) as run:
            t0 = time.perf_counter()
            scan = constant_scan(run, ScanConfig())
            res = search_schedule(run, ScheduleSearchConfig(episodes=args.episodes, seed=0), scan=scan)
            wall = time.perf_counter() - t0
            episodes = run.episodes
        row = {"object": obj["name"], "search_wall_s": wall, "search_episodes": episodes,
               "episodes_per_s": episodes / wall, "scan": {k: v for k, v in scan.to_dict().items() if k != "rows"},
               "schedule_parameters": res.schedule.to_dict()["parameters"],
               **_compare(obj, res.schedule, scan.best_scale, EVAL_STARTS)}
        d = row["schedule_vs_best_constant"]
        print(f"{obj['name']}: x{scan.best_scale:.3g} (limit x{scan.stable_limit:.3g}) {row['best_constant']['mean_return']:.2f} "
              f"-> schedule {row['schedule']['mean_return']:.2f} ({100 * d['relative']:+.1f} %, better on "
              f"{d['fraction_better']:.0%}), peak {row['best_constant']['peak_force_n']:.2f} -> {row['schedule']['peak_force_n']:.2f} N, "
              f"{wall:.0f} s", flush=True)
        rows.append(row)
        _write(args, {"episodes": args.episodes, "eval_starts": EVAL_STARTS, "objects": rows})
    return {"episodes": args.episodes, "eval_starts": EVAL_STARTS, "objects": rows}


def _write(args, data: dict) -> None:
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    data = {"about": f"scripts/schedule_experiments.py {' '.join(sys.argv[1:])}", **data}
    out.write_text(json.dumps(data, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    b = sub.add_parser("budget")
    b.add_argument("--target", default="A5")
    b.add_argument("--seeds", type=int, default=5)
    b.add_argument("--out", default=str(REPO / "docs/results/schedule_budget.json"))
    o = sub.add_parser("objects")
    o.add_argument("--episodes", type=int, default=480)
    o.add_argument("--only", nargs="*")
    o.add_argument("--out", default=str(REPO / "docs/results/schedule_objects.json"))
    for p in (b, o):
        p.add_argument("--processes", type=int, default=1)
    args = ap.parse_args()
    data = budget(args) if args.what == "budget" else objects(args)
    _write(args, data)


if __name__ == "__main__":
    main()
