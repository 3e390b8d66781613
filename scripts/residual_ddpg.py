"""Residual DDPG on the searched gain schedule (issue 21, item 7): does training add to the schedule?

    nice -n 5 .venv/bin/python scripts/residual_ddpg.py --processes 2   # docs/results/residual_ddpg.{json,png}

What runs:
- For each group target (A5, B5) the schedule a default job ships: CMA-ES seed 0 at the default 960 search
  episodes, bounded by its constant scan's stable set (A5: `schedule_budget.json`, seed 0's 960-episode point,
  the job's and `make demo`'s schedule; B5: `schedule_objects_960.json`).
- DDPG seeds 0-4 train an actor whose action is a residual on that schedule (`ScheduleResidual`,
  app/learning/residual.py: r = 0 is the schedule exactly; a gain moves by at most x sqrt 2 either way and
  never leaves the stable set), for 200 episodes, with DDPG's defaults except: no random warm-up (uniform
  random residuals would jolt the gains every 10 ms; the first policy is the schedule itself, the
  exploration noise of 0.1 explores around it) and the actor's output layer drawn from U(+-3e-3) (the DDPG
  paper's init), so that training starts at the schedule's return.
- Why 200 episodes: it is what a default job already spends on DDPG (the WDPD stage), so it is the budget a
  residual stage would get in a job; the policy at episode 120 (the Fig. 8 budget) is measured as a second
  budget from the same runs (its checkpoint), at no extra training.
- The trained policy (no exploration noise) and the schedule alone run on the same 100 held-out evaluation
  starts (`evaluation_seed(0..99)`: disjoint from the search's starts and from training's).

The measure, fixed before the run:
- **The paired difference of mean return (residual - schedule) on the 100 starts, its mean over the 5 seeds,
  and the number of seeds where it is positive**, per target, at 200 episodes (120 episodes reported the
  same way).
- **Decision**: residual DDPG adds to the schedule if, at 200 episodes, on both targets the mean over the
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
import tempfile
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


def train_and_evaluate(target: str, seed: int, episodes: int, snapshot: int, starts: int) -> dict:
    """Residual DDPG for one seed; its policy at `snapshot` episodes and at the end on the evaluation's starts."""
    import torch

    torch.set_num_threads(1)
    from app.learning import checkpoint as ckpt
    from app.learning.ddpg import DDPGConfig, train
    from app.learning.envs import peg_in_hole
    from app.learning.networks import Actor
    from app.learning.residual import DEFAULT_REACH, schedule_residual

    obj, schedule = load_schedule(target)
    env_fn = schedule_residual(peg_in_hole(obj, None), schedule, DEFAULT_REACH)
    # the checkpoint is only the way to the actor at `snapshot`: it is written there and at the end
    cfg = DDPGConfig(episodes=episodes, warmup_episodes=0, seed=seed, checkpoint_every=snapshot)
    actors: dict[int, Actor] = {}
    with tempfile.TemporaryDirectory(prefix="residual-ddpg-") as tmp:
        def keep_snapshot(episode: int, total: int, episode_return: float, info: dict) -> None:
            if episode == snapshot and episode < total:
                arrays, _ = ckpt.load(tmp)
                actors[episode] = Actor(cfg.network(12, 5))
                ckpt.restore_module(actors[episode], "actor", arrays)

        cpu0 = time.process_time()
        res = train(env_fn, cfg, on_episode=keep_snapshot, checkpoint_dir=tmp, actor_output_init=ACTOR_OUTPUT_INIT)
        train_cpu = time.process_time() - cpu0
    actors[episodes] = res.actor
    policies = {}
    for at, actor in sorted(actors.items()):
        actor.eval()

        def policy(obs: np.ndarray, actor=actor) -> np.ndarray:
            with torch.no_grad():
                return actor(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()

        policies[str(at)] = _summary(evaluate_policy(env_fn, policy, starts))
    return {"target": target, "seed": seed, "settings": {**cfg.as_dict(), "actor_output_init": ACTOR_OUTPUT_INIT,
                                                         "reach": DEFAULT_REACH},
            "train_wall_s": res.train_wall_s, "train_cpu_s": train_cpu, "updates": res.updates,
            "env_steps": res.env_steps, "training_returns": res.returns, "policies": policies}


def summarise(schedules: dict, runs: list[dict]) -> dict:
    """Per target and budget: each seed's paired difference to the schedule and the measure over seeds."""
    out = {}
    for target, sched in schedules.items():
        base = {"per_start": {"return": sched["evaluation"]["returns"]}}
        mine = sorted((r for r in runs if r["target"] == target), key=lambda r: r["seed"])
        budgets = {}
        for budget in sorted({b for r in mine for b in r["policies"]}, key=int):
            seeds = []
            for r in mine:
                ev = r["policies"][budget]
                d = paired_difference({"per_start": {"return": ev["returns"]}}, base)
                seeds.append({"seed": r["seed"], "schedule_return": sched["evaluation"]["mean_return"],
                              "residual_return": ev["mean_return"], "paired_difference": d["mean_difference"],
                              "interval_90": d["interval_90"], "fraction_better": d["fraction_better"],
                              "success_rate": ev["success_rate"], "schedule_success_rate": sched["evaluation"]["success_rate"],
                              "peak_force_n": ev["peak_force_n"], "schedule_peak_force_n": sched["evaluation"]["peak_force_n"],
                              "end_force_rms_n": ev["end_force_rms_n"], "train_wall_s": r["train_wall_s"],
                              "train_cpu_s": r["train_cpu_s"]})
            diffs = [s["paired_difference"] for s in seeds]
            budgets[budget] = {"seeds": seeds, "mean_paired_difference": float(np.mean(diffs)),
                               "seeds_positive": int(sum(d > 0 for d in diffs)), "of": len(diffs)}
        out[target] = {"schedule_return": sched["evaluation"]["mean_return"], "budgets": budgets}
    return out


def decision(summary: dict, budget: str) -> dict:
    """The rule of the module docstring at `budget` episodes."""
    adds = {t: s["budgets"][budget]["mean_paired_difference"] > 0 and s["budgets"][budget]["seeds_positive"] >= SEEDS_POSITIVE_TO_ADD
            for t, s in summary.items() if budget in s["budgets"]}
    return {"budget": int(budget), "adds_per_target": adds, "adds": bool(adds) and all(adds.values()),
            "rule": f"mean paired difference over seeds > 0 and positive on >= {SEEDS_POSITIVE_TO_ADD} seeds, on every target"}


def plot(schedules: dict, runs: list[dict], summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    targets = list(schedules)
    fig, axes = plt.subplots(2, len(targets), figsize=(6 * len(targets), 8), squeeze=False)
    for col, target in enumerate(targets):
        ax = axes[0][col]
        for r in sorted((r for r in runs if r["target"] == target), key=lambda r: r["seed"]):
            ax.plot(np.arange(1, len(r["training_returns"]) + 1), moving_average(r["training_returns"]),
                    label=f"seed {r['seed']}")
        ax.axhline(schedules[target]["evaluation"]["mean_return"], color="k", ls="--",
                   label="schedule alone (held-out mean)")
        ax.set(title=f"{target}: residual DDPG training (10-episode mean)", xlabel="episode", ylabel="return")
        lo = schedules[target]["evaluation"]["mean_return"]
        ax.set_ylim(lo - 25, lo + 10)
        ax.legend(fontsize=8)
        ax = axes[1][col]
        for k, (budget, b) in enumerate(summary[target]["budgets"].items()):
            x = np.array([s["seed"] for s in b["seeds"]]) + 0.15 * (k - 0.5)
            y = np.array([s["paired_difference"] for s in b["seeds"]])
            err = np.array([[yy - s["interval_90"][0], s["interval_90"][1] - yy] for yy, s in zip(y, b["seeds"])]).T
            ax.errorbar(x, y, yerr=err, fmt="o", capsize=3,
                        label=f"{budget} episodes (mean {b['mean_paired_difference']:+.2f}, {b['seeds_positive']}/{b['of']} > 0)")
        ax.axhline(0, color="k", lw=0.8)
        ax.set(title=f"{target}: residual - schedule, 100 held-out starts (90 % interval)", xlabel="DDPG seed",
               ylabel="paired difference of mean return")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(args, schedules: dict, runs: list[dict], complete: bool) -> None:
    summary = summarise(schedules, runs) if schedules else {}
    data = {"about": f"scripts/residual_ddpg.py {' '.join(sys.argv[1:])}".strip(), "complete": complete,
            "measure": "paired difference of mean return (residual - schedule) on the same held-out starts, mean "
                       "over seeds and the number of seeds where it is positive (module docstring)",
            "episodes": args.episodes, "snapshot": args.snapshot, "eval_starts": args.eval_starts,
            "seeds": list(range(args.seeds)), "schedule_sources": {t: SCHEDULE_SOURCES[t] for t in args.targets},
            "load_average_at_start": args.load_at_start, "processes": args.processes,
            "summary": summary,
            "decision": decision(summary, str(args.episodes)) if complete else None,
            "schedules": schedules, "runs": sorted(runs, key=lambda r: (r["target"], r["seed"]))}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, out)
    if complete:
        plot(schedules, runs, summary, out.with_suffix(".png"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--targets", nargs="*", default=["A5", "B5"], choices=sorted(SCHEDULE_SOURCES))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--snapshot", type=int, default=120, help="also evaluate the policy after this many episodes")
    ap.add_argument("--eval-starts", type=int, default=100)
    ap.add_argument("--processes", type=int, default=1)
    ap.add_argument("--out", default=str(RESULTS / "residual_ddpg.json"))
    args = ap.parse_args()
    args.load_at_start = [round(v, 2) for v in os.getloadavg()]
    import multiprocessing

    schedules: dict = {}
    runs: list[dict] = []
    with ProcessPoolExecutor(args.processes, mp_context=multiprocessing.get_context("spawn")) as pool:
        # the schedules first (short; every partial write can then pair the runs done so far with them),
        # then the trainings, B5's (slower episodes) interleaved with A5's
        jobs = {pool.submit(evaluate_schedule, t, args.eval_starts): ("schedule", t, None) for t in args.targets}
        jobs.update({pool.submit(train_and_evaluate, t, s, args.episodes, args.snapshot, args.eval_starts):
                     ("train", t, s) for s in range(args.seeds) for t in args.targets})
        for fut in as_completed(jobs):
            kind, target, seed = jobs[fut]
            rec = fut.result()
            if kind == "schedule":
                schedules[target] = rec
                print(f"{target} schedule alone: {rec['evaluation']['mean_return']:.2f} "
                      f"({rec['wall_s']:.0f} s)", flush=True)
            else:
                runs.append(rec)
                evs = ", ".join(f"{b}: {p['mean_return']:.2f}" for b, p in rec["policies"].items())
                print(f"{target} seed {seed}: residual {evs} (train {rec['train_wall_s']:.0f} s wall, "
                      f"{rec['train_cpu_s']:.0f} s CPU)", flush=True)
            if len(schedules) == len(args.targets):
                write(args, {t: schedules[t] for t in args.targets}, runs, complete=False)
    schedules = {t: schedules[t] for t in args.targets}
    write(args, schedules, runs, complete=True)
    summary = summarise(schedules, runs)
    for target, s in summary.items():
        for budget, b in s["budgets"].items():
            print(f"{target} at {budget} episodes: schedule {s['schedule_return']:.2f}, residual - schedule "
                  f"{b['mean_paired_difference']:+.2f} (mean of {b['of']} seeds), positive on {b['seeds_positive']}",
                  flush=True)
    print(json.dumps(decision(summary, str(args.episodes))), flush=True)


if __name__ == "__main__":
    main()
