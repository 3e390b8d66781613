"""Residual DDPG on the searched gain schedule (issue 21, item 7): does training add to the schedule?

    nice -n 5 .venv/bin/python scripts/residual_ddpg.py --processes 2   # docs/results/residual_ddpg.{json,png}

What runs:
- For each group target (A5, B5) the schedule a default job ships: CMA-ES seed 0 at the default 960 search
  episodes, bounded by its constant scan's stable set (A5: `schedule_budget.json`, seed 0's 960-episode point,
  the job's and `make demo`'s schedule; B5: `schedule_objects_960.json`).
- DDPG seeds 0-4 train an actor whose action is a residual on that schedule (`ScheduleResidual`,
  app/learning/residual.py: r = 0 is the schedule exactly; a gain moves by at most x sqrt 2 either way and
  never leaves the stable set), for 120 episodes, with DDPG's defaults except: no random warm-up (uniform
  random residuals would jolt the gains every 10 ms; the first policy is the schedule itself, the
  exploration noise of 0.1 explores around it) and the actor's output layer drawn from U(+-3e-3) (the DDPG
  paper's init), so that training starts at the schedule's return.
- Why 120 episodes: the budget of every earlier DDPG measurement on this task (the Fig. 8 rerun, the
  anchor probes of "Why the agent loses"), so the residual is judged where direct and anchored DDPG were;
  and on the shared two-core machine one budget of 5 seeds x 2 targets is what fits the time. A second
  budget, 200 episodes (what a default job spends on DDPG in its WDPD stage), continues the same runs from
  their checkpoints (the DDPG configuration says 200 episodes from the start and the first phase stops at
  120, so a continued run is the one a straight 200-episode run would be) when time allows.
- The trained policy (no exploration noise) and the schedule alone run on the same 100 held-out evaluation
  starts (`evaluation_seed(0..99)`: disjoint from the search's starts and from training's).

The measure, fixed before the run:
- **The paired difference of mean return (residual - schedule) on the 100 starts, its mean over the 5 seeds,
  and the number of seeds where it is positive**, per target, at 120 episodes (200 episodes reported the
  same way).
- **Decision**: residual DDPG adds to the schedule if, at 120 episodes, on both targets the mean over the
  seeds is positive and the difference is positive on at least 3 of the 5 seeds. Otherwise a job's default
  stays unchanged.
- Also recorded per target and seed: the schedule's and the residual's mean return, the paired 90 %
  bootstrap interval, the fraction of starts better, success rate, mean peak contact force, the hold's RMS
  force, training wall and CPU time, and every training episode's return (the curve, drawn against the
  schedule's held-out mean return).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from app.control.schedule import GainSchedule  # noqa: E402
from app.learning.evaluation import evaluate_policy, moving_average, paired_difference  # noqa: E402
from app.learning.schedule_search import ScanResult  # noqa: E402

RESULTS = REPO / "docs" / "results"
#: where each target's default-job schedule was measured (module docstring)
SCHEDULE_SOURCES = {"A5": "schedule_budget.json", "B5": "schedule_objects_960.json"}
SEARCH_EPISODES = 960
ACTOR_OUTPUT_INIT = 3e-3
#: at least this many of the 5 seeds must be positive (and the mean over seeds too) on both targets
SEEDS_POSITIVE_TO_ADD = 3


def load_schedule(target: str) -> tuple[dict, GainSchedule]:
    """The target's assembly object and the schedule a default job ships for it, with its scan's bounds."""
    from app.presets import preset

    obj = preset(target[0], int(target[1:])).assembly.to_dict()
    data = json.loads((RESULTS / SCHEDULE_SOURCES[target]).read_text())
    if "runs" in data:  # the budget curve: seed 0's point at the default budget
        scan = ScanResult.from_dict(data["scan"])
        run = next(r for r in data["runs"] if r["seed"] == 0)
        parameters = next(p for p in run["points"] if p["episodes"] == SEARCH_EPISODES)["schedule"]
    else:
        if data["episodes"] != SEARCH_EPISODES:
            raise ValueError(f"{SCHEDULE_SOURCES[target]}: searched with {data['episodes']} episodes")
        row = next(o for o in data["objects"] if o["object"] == obj["name"])
        scan = ScanResult(rows=[], **row["scan"])
        parameters = row["schedule_parameters"]
    return obj, GainSchedule.from_dict({"parameters": parameters, "bounds": scan.bounds().to_dict()})


def _summary(ev: dict) -> dict:
    """An evaluation without its per-start lists, plus the per-start returns the paired figures need."""
    return {**{k: v for k, v in ev.items() if k != "per_start"}, "returns": ev["per_start"]["return"]}


def evaluate_schedule(target: str, starts: int) -> dict:
    """The schedule alone on the evaluation's starts."""
    obj, schedule = load_schedule(target)
    from app.learning.envs import peg_in_hole

    t0 = time.perf_counter()
    ev = evaluate_policy(peg_in_hole(obj, None), schedule.action, starts)
    return {"target": target, "schedule": schedule.to_dict(), "evaluation": _summary(ev),
            "wall_s": time.perf_counter() - t0}


def checkpoint_dir(target: str, seed: int) -> Path:
    """Where a run's DDPG checkpoint lives between its budgets (data/ is not committed)."""
    return REPO / "data" / "residual_ddpg" / f"{target}-seed{seed}"


def train_and_evaluate(target: str, seed: int, budget: int, total: int, starts: int, fresh: bool) -> dict:
    """Residual DDPG for one seed up to `budget` of `total` episodes (from scratch when `fresh`, else
    continuing the run's checkpoint), then its policy on the evaluation's starts."""
    import shutil

    import torch

    torch.set_num_threads(1)
    from app.learning.ddpg import DDPGConfig, train
    from app.learning.envs import peg_in_hole
    from app.learning.residual import DEFAULT_REACH, schedule_residual

    obj, schedule = load_schedule(target)
    env_fn = schedule_residual(peg_in_hole(obj, None), schedule, DEFAULT_REACH)
    cfg = DDPGConfig(episodes=total, warmup_episodes=0, seed=seed, checkpoint_every=total)
    directory = checkpoint_dir(target, seed)
    if fresh:
        shutil.rmtree(directory, ignore_errors=True)
    cpu0 = time.process_time()
    res = train(env_fn, cfg, on_episode=lambda episode, *_: episode < budget, checkpoint_dir=directory,
                actor_output_init=ACTOR_OUTPUT_INIT)
    train_cpu = time.process_time() - cpu0
    if len(res.returns) != budget:
        raise RuntimeError(f"{directory}: the run is at episode {len(res.returns)}, not {budget}")
    res.actor.eval()

    def policy(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return res.actor(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()

    ev = _summary(evaluate_policy(env_fn, policy, starts))
    return {"target": target, "seed": seed, "budget": budget, "resumed_from": res.resumed_from,
            "settings": {**cfg.as_dict(), "actor_output_init": ACTOR_OUTPUT_INIT, "reach": DEFAULT_REACH},
            "train_wall_s": res.train_wall_s, "phase_train_cpu_s": train_cpu, "updates": res.updates,
            "env_steps": res.env_steps, "training_returns": res.returns, "evaluation": ev}


def summarise(schedules: dict, runs: list[dict]) -> dict:
    """Per target and budget: each seed's paired difference to the schedule and the measure over seeds."""
    out = {}
    for target, sched in schedules.items():
        base = {"per_start": {"return": sched["evaluation"]["returns"]}}
        budgets = {}
        for budget in sorted({r["budget"] for r in runs if r["target"] == target}):
            seeds = []
            for r in sorted((r for r in runs if r["target"] == target and r["budget"] == budget), key=lambda r: r["seed"]):
                ev = r["evaluation"]
                d = paired_difference({"per_start": {"return": ev["returns"]}}, base)
                cpu = sum(q["phase_train_cpu_s"] for q in runs
                          if q["target"] == target and q["seed"] == r["seed"] and q["budget"] <= budget)
                seeds.append({"seed": r["seed"], "schedule_return": sched["evaluation"]["mean_return"],
                              "residual_return": ev["mean_return"], "paired_difference": d["mean_difference"],
                              "interval_90": d["interval_90"], "fraction_better": d["fraction_better"],
                              "success_rate": ev["success_rate"], "schedule_success_rate": sched["evaluation"]["success_rate"],
                              "peak_force_n": ev["peak_force_n"], "schedule_peak_force_n": sched["evaluation"]["peak_force_n"],
                              "end_force_rms_n": ev["end_force_rms_n"],
                              "schedule_end_force_rms_n": sched["evaluation"]["end_force_rms_n"],
                              "train_wall_s": r["train_wall_s"], "train_cpu_s": cpu,
                              "train_first10_mean": float(np.mean(r["training_returns"][:10])),
                              "train_last10_mean": float(np.mean(r["training_returns"][-10:]))})
            diffs = [s["paired_difference"] for s in seeds]
            budgets[str(budget)] = {"seeds": seeds, "mean_paired_difference": float(np.mean(diffs)),
                                    "seeds_positive": int(sum(d > 0 for d in diffs)), "of": len(diffs)}
        out[target] = {"schedule_return": sched["evaluation"]["mean_return"], "budgets": budgets}
    return out


def decision(summary: dict, budget: int, seeds: int) -> dict | None:
    """The rule of the module docstring at `budget` episodes; None until every seed of every target is in."""
    rows = {t: s["budgets"].get(str(budget)) for t, s in summary.items()}
    if not rows or any(b is None or b["of"] < seeds for b in rows.values()):
        return None
    adds = {t: b["mean_paired_difference"] > 0 and b["seeds_positive"] >= SEEDS_POSITIVE_TO_ADD for t, b in rows.items()}
    return {"budget": budget, "adds_per_target": adds, "adds": all(adds.values()),
            "rule": f"mean paired difference over seeds > 0 and positive on >= {SEEDS_POSITIVE_TO_ADD} seeds, on every target"}


def plot(schedules: dict, runs: list[dict], summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    targets = list(schedules)
    fig, axes = plt.subplots(2, len(targets), figsize=(6 * len(targets), 8), squeeze=False)
    for col, target in enumerate(targets):
        ax = axes[0][col]
        longest = {}
        for r in runs:  # each seed's curve as far as it has run
            if r["target"] == target and len(r["training_returns"]) > len(longest.get(r["seed"], [])):
                longest[r["seed"]] = r["training_returns"]
        for seed, returns in sorted(longest.items()):
            ax.plot(np.arange(1, len(returns) + 1), moving_average(returns), label=f"seed {seed}")
        mean = schedules[target]["evaluation"]["mean_return"]
        ax.axhline(mean, color="k", ls="--", label="schedule alone (held-out mean)")
        ax.set(title=f"{target}: residual DDPG training returns (10-episode mean)", xlabel="episode",
               ylabel="return", ylim=(mean - 25, mean + 10))
        ax.legend(fontsize=8)
        ax = axes[1][col]
        for k, (budget, b) in enumerate(summary[target]["budgets"].items()):
            x = np.array([s["seed"] for s in b["seeds"]]) + 0.15 * (k - 0.5)
            y = np.array([s["paired_difference"] for s in b["seeds"]])
            err = np.array([[yy - s["interval_90"][0], s["interval_90"][1] - yy] for yy, s in zip(y, b["seeds"])]).T
            ax.errorbar(x, y, yerr=err, fmt="o", capsize=3,
                        label=f"{budget} episodes (mean {b['mean_paired_difference']:+.2f}, {b['seeds_positive']}/{b['of']} > 0)")
        ax.axhline(0, color="k", lw=0.8)
        ax.set(title=f"{target}: residual - schedule, {len(schedules[target]['evaluation']['returns'])} held-out "
                     "starts (90 % interval)", xlabel="DDPG seed", ylabel="paired difference of mean return")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(args, schedules: dict, runs: list[dict]) -> dict:
    summary = summarise(schedules, runs)
    data = {"about": f"scripts/residual_ddpg.py {' '.join(sys.argv[1:])}".strip(),
            "measure": "paired difference of mean return (residual - schedule) on the same held-out starts, mean "
                       "over seeds and the number of seeds where it is positive (module docstring)",
            "budgets": args.budgets, "decision_budget": args.budgets[0], "eval_starts": args.eval_starts,
            "seeds": list(range(args.seeds)), "schedule_sources": {t: SCHEDULE_SOURCES[t] for t in args.targets},
            "load_average_at_start": args.load_at_start, "processes": args.processes, "wall_s": time.time() - args.t0,
            "resumed_runs": args.resumed_runs,
            "decision": decision(summary, args.budgets[0], args.seeds), "summary": summary,
            "schedules": schedules, "runs": sorted(runs, key=lambda r: (r["target"], r["seed"], r["budget"]))}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, out)
    if runs:
        plot(schedules, runs, summary, out.with_suffix(".png"))
    return data


def resumed(args) -> tuple[dict, list[dict]]:
    """The schedules and runs of an earlier run of the same measurement (`--out`, same starts, seeds and
    budgets), so that an interrupted run goes on where it was: each record is what a run from scratch
    would compute (every run is seeded, one thread), and a run's next budget continues its checkpoint."""
    out = Path(args.out)
    if not out.is_file():
        return {}, []
    old = json.loads(out.read_text())
    if (old["budgets"], old["eval_starts"], old["seeds"]) != (args.budgets, args.eval_starts, list(range(args.seeds))):
        raise SystemExit(f"{out}: made with other budgets, starts or seeds; remove it or drop --resume")
    runs = [r for r in old["runs"] if r["target"] in args.targets]
    for r in runs:  # a run's next budget needs its checkpoint at the last budget recorded
        last = max(q["budget"] for q in runs if (q["target"], q["seed"]) == (r["target"], r["seed"]))
        if r["budget"] == last and last < args.budgets[-1] and not checkpoint_dir(r["target"], r["seed"]).is_dir():
            raise SystemExit(f"{checkpoint_dir(r['target'], r['seed'])}: missing, cannot continue {r['target']} seed {r['seed']}")
    args.resumed_runs = sorted(f"{r['target']}-seed{r['seed']}@{r['budget']}" for r in runs)
    return {t: v for t, v in old["schedules"].items() if t in args.targets}, runs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--targets", nargs="*", default=["A5", "B5"], choices=sorted(SCHEDULE_SOURCES))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--budgets", type=int, nargs="+", default=[120, 200],
                    help="training episodes at which the policy is evaluated; the first decides")
    ap.add_argument("--eval-starts", type=int, default=100)
    ap.add_argument("--processes", type=int, default=1)
    ap.add_argument("--out", default=str(RESULTS / "residual_ddpg.json"))
    ap.add_argument("--resume", action="store_true", help="keep the schedules and runs already in --out")
    args = ap.parse_args()
    args.resumed_runs = []
    if args.budgets != sorted(set(args.budgets)):
        ap.error("--budgets: increasing, no repeats")
    args.load_at_start, args.t0 = [round(v, 2) for v in os.getloadavg()], time.time()
    total = args.budgets[-1]
    import multiprocessing

    schedules, runs = resumed(args) if args.resume else ({}, [])
    with ProcessPoolExecutor(args.processes, mp_context=multiprocessing.get_context("spawn")) as pool:
        def submit_training(target: str, seed: int, k: int):
            fut = pool.submit(train_and_evaluate, target, seed, args.budgets[k], total, args.eval_starts, k == 0)
            jobs[fut] = ("train", target, seed, k)

        # the schedules first (short), then every run's first budget (B5's slower episodes interleaved with
        # A5's); a run's next budget is queued when its last one is done, behind every first budget
        jobs = {pool.submit(evaluate_schedule, t, args.eval_starts): ("schedule", t, None, None)
                for t in args.targets if t not in schedules}
        done = {(r["target"], r["seed"]): args.budgets.index(r["budget"]) for r in runs}  # the last budget run
        for s in range(args.seeds):
            for t in args.targets:
                if (t, s) not in done:
                    submit_training(t, s, 0)
        for (t, s), k in sorted(done.items()):
            if k + 1 < len(args.budgets):
                submit_training(t, s, k + 1)
        while jobs:
            fut = next(as_completed(jobs))
            kind, target, seed, k = jobs.pop(fut)
            rec = fut.result()
            if kind == "schedule":
                schedules[target] = rec
                print(f"{target} schedule alone: {rec['evaluation']['mean_return']:.2f} ({rec['wall_s']:.0f} s)", flush=True)
            else:
                runs.append(rec)
                print(f"{target} seed {seed} at {rec['budget']} episodes: residual {rec['evaluation']['mean_return']:.2f} "
                      f"(train {rec['train_wall_s']:.0f} s wall, {rec['phase_train_cpu_s']:.0f} s CPU this phase)", flush=True)
                if k + 1 < len(args.budgets):
                    submit_training(target, seed, k + 1)
            if len(schedules) == len(args.targets):
                data = write(args, {t: schedules[t] for t in args.targets}, runs)
    if not jobs and len(schedules) == len(args.targets):
        data = write(args, {t: schedules[t] for t in args.targets}, runs)
    for target, s in data["summary"].items():
        for budget, b in s["budgets"].items():
            print(f"{target} at {budget} episodes: schedule {s['schedule_return']:.2f}, residual - schedule "
                  f"{b['mean_paired_difference']:+.2f} (mean of {b['of']} seeds), positive on {b['seeds_positive']}",
                  flush=True)
    print(json.dumps(data["decision"]), flush=True)


if __name__ == "__main__":
    main()
