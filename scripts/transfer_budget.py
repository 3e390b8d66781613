"""Step 15's transfer measure: do the sources' schedules make the target's search cheaper?

    python scripts/transfer_budget.py --targets A5 X-hexagon --seeds 5

The measure, fixed before the run (issue 22): the smallest target budget (search episodes after the
constant scan, which a warm and a cold search both run and share) at which the warm-started search's
held-out return reaches the cold search's held-out return at the full default budget (960), per target
and seed; the median over 5 seeds is the headline (aim: <= 1/3 of the cold budget). Held-out: the 100
evaluation starts (`evaluation_seed`), never the search's or the scan's. Budgets tried, in order: 0 (the
warm start itself, i.e. zero-shot with the target's scan), 48, 144, 288 episodes (whole generations of 48);
the search stops at the first that reaches, and `warm_budget` is null when none does (the transfer saves
less than 3x). The first run listed 320, which no generation ends at: it evaluated 0, 48 and 144 only.
Warm starts: W (Algorithm 1's weights from the step-9 reruns, docs/results/fig7_*.json, seed by seed for
the group targets; for a shape outside the presets Algorithm 1 is run once, seed 0, and used for every
search seed) and equal weights, each from the mixture in units of the stable limit
(`app.learning.schedule_transfer`). Zero-shot (no target episode at all): the W mixture in ETCL units.
Also per target: each source's schedule carried alone (zero-shot, limit units, 100 starts) against its
total Sim (Spearman), and the same against the "transfer" reading: each source's schedule's mean return on
the scan's 16 starts (SRSA's idea, similarity as predicted zero-shot transfer, from target episodes that
are not the evaluation's). A third warm start, added after the first run (its seeds keep their cold, W and
equal searches): the transfer reading's, the source that did best on the scan's starts carried alone,
with the step size of all sources' disagreement around it (`schedule_transfer.transfer_start`, what a job
with `source_reading: transfer` runs). A cold search run here is also evaluated at 240 and 480 episodes
(Fig. 8's cold curve). The sources' schedules are the step-14 searches of their own objects
(docs/results/schedule_objects_960*.json: seed 0, the default 960 episodes, the code a job runs).
Cold searches: the group target A5's five from docs/results/schedule_budget.json (the same scan, seeds
and evaluation starts); for the other targets run here.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "scripts"))

from app.control.schedule import PARAMETERS, GainSchedule, ScheduleBounds  # noqa: E402
from app.learning.envs import peg_in_hole  # noqa: E402
from app.learning.evaluation import evaluate_policy  # noqa: E402
from app.learning.schedule_episodes import ScheduleEpisodes  # noqa: E402
from app.learning.schedule_search import (  # noqa: E402
    ParameterSpace, ScanConfig, ScanResult, ScheduleSearchConfig, SearchCancelled, constant_scan,
    search_schedule)
from app.learning import schedule_transfer as tr  # noqa: E402
from app.presets import load_group, preset  # noqa: E402

RESULTS = REPO / "docs/results"
EVAL_STARTS = 100
COLD_BUDGET = 960
WARM_BUDGETS = (0, 48, 144, 288)  # ends of whole generations (48 episodes each)
COLD_POINTS = (240, 480)  # a cold search run here is also evaluated there (the cold curve of Fig. 8)
#: a shape outside the presets and the group whose sources it takes (hexagon: one convex section like
#: group A's; L-shape: a union of two rectangles like group B's)
OUTSIDE = {"X-hexagon": ("A", "hexagon"), "X-l-shape": ("B", "l-shape")}


def step14_records() -> list[tuple[str, dict]]:
    """(file name, object record) of step 14's 960-episode searches, seed 0 (scripts/schedule_experiments.py)."""
    return [(f.name, o) for f in sorted(RESULTS.glob("schedule_objects_960*.json"))
            for o in json.loads(f.read_text())["objects"]]


def source_schedules() -> dict[str, tr.SourceSchedule]:
    out = {}
    for _, o in step14_records():
        bounds = ScanResult(rows=[], **o["scan"]).bounds()  # the bounds the search ran in
        sched = GainSchedule.from_dict({"parameters": o["schedule_parameters"], "bounds": bounds.to_dict()})
        out[o["object"]] = tr.SourceSchedule(o["object"], sched, float(o["scan"]["stable_limit"]))
    return out


def _target(name: str) -> tuple[dict, str]:
    if name in OUTSIDE:
        from sim.shapes import EXTRA_SHAPES

        group, key = OUTSIDE[name]
        return EXTRA_SHAPES[key], group
    return preset(name[0], int(name[1:])).assembly.to_dict(), name[0]


def _algorithm1(target: dict, group: str, seeds: int, cache: Path | None = None) -> list[dict]:
    """W and total Sim per seed: the step-9 reruns' for a group target, else Algorithm 1 once (seed 0),
    kept in `cache` so that runs of other seeds of the same target reuse it."""
    fig7 = RESULTS / f"fig7_{group}.json"
    if target["name"] == preset(group, 5).assembly.name:
        runs = json.loads(fig7.read_text())["per_seed"][:seeds]
        return [{"sources": r["sources"], "weights": r["weights"],
                 "total_sim": np.asarray(r["similarity"]).sum(axis=1).tolist(), "from": fig7.name} for r in runs]
    if cache is not None and cache.is_file():
        return [json.loads(cache.read_text())] * seeds
    import torch

    from app.learning.agent import Agent, load_agent
    from app.learning.ddpg import DDPGConfig, init_networks
    from app.learning.envs import agent_domain
    from app.learning.networks import Critic
    from app.learning.seed_registry import seed_agent_dir
    from app.learning.similarity import SimilarityConfig, evaluate_similarity

    torch.set_num_threads(1)
    presets = [p for p in load_group(group) if p.label != 5]
    agents = [load_agent(seed_agent_dir(group, p.label)) for p in presets]
    spec = DDPGConfig(seed=0).network()
    res = evaluate_similarity(peg_in_hole(target, None),
                              [(p.assembly.name, a.act, agent_domain(a.record)) for p, a in zip(presets, agents)],
                              Agent(actor=init_networks(spec, 0)[0], critic=Critic(spec)).act, SimilarityConfig(seed=0))
    row = {"sources": list(res.sources), "weights": np.asarray(res.weights).tolist(),
           "total_sim": np.asarray(res.similarity).sum(axis=1).tolist(), "from": "Algorithm 1, seed 0, run here"}
    if cache is not None:
        cache.write_text(json.dumps(row))
    return [row] * seeds


def _evaluate(env_fn, schedule: GainSchedule) -> float:
    return float(evaluate_policy(env_fn, schedule.action, EVAL_STARTS)["mean_return"])


def _recorded_cold(target_name: str, seed: int) -> dict | None:
    """A cold search recorded by step 14's experiments with the same code, scan and evaluation starts
    (seed 0 of every preset and outside shape: docs/results/schedule_objects_960*.json; rerunning one
    reproduced X-hexagon's to the printed two decimals, -19.92)."""
    if seed != 0:
        return None
    return next(({"cold_return": o["schedule"]["mean_return"], "cold_schedule": o["schedule_parameters"],
                  "cold_from": name} for name, o in step14_records() if o["object"] == target_name), None)


def _cold(name: str, run, scan: ScanResult, env_fn, seed: int, target_name: str) -> dict:
    recorded = _recorded_cold(target_name, seed)
    if recorded is not None and name != "A5":
        return recorded
    if name == "A5":
        budget = json.loads((RESULTS / "schedule_budget.json").read_text())
        point = next(p for p in budget["runs"][seed]["points"] if p["episodes"] == COLD_BUDGET)
        return {"cold_return": point["mean_return"], "cold_schedule": point["schedule"], "cold_from": "schedule_budget.json"}
    t0 = time.perf_counter()
    points = []

    def on_generation(done: int, _total: int, rec: dict) -> bool:
        if done in COLD_POINTS:  # the curve of Fig. 8 (scripts' fig8 reads it); the mean, as at 960
            sched = GainSchedule.from_dict({"parameters": rec["mean_parameters"], "bounds": scan.bounds().to_dict()})
            points.append({"episodes": done, "mean_return": _evaluate(env_fn, sched), "schedule": rec["mean_parameters"]})
        return True

    res = search_schedule(run, ScheduleSearchConfig(episodes=COLD_BUDGET, seed=seed), scan=scan,
                          on_generation=on_generation)
    return {"cold_return": _evaluate(env_fn, res.schedule), "cold_schedule": res.schedule.to_dict()["parameters"],
            "cold_points": points, "cold_wall_s": time.perf_counter() - t0, "cold_from": "run here"}


def _warm(run, scan: ScanResult, env_fn, seed: int, start: GainSchedule, sigma0: float, cold_return: float) -> dict:
    """The warm search, evaluated at each budget of WARM_BUDGETS until it reaches the cold return."""
    points = [{"episodes": 0, "mean_return": _evaluate(env_fn, start)}]
    if points[0]["mean_return"] >= cold_return:
        return {"warm_budget": 0, "points": points}
    cfg = ScheduleSearchConfig(episodes=max(WARM_BUDGETS), seed=seed, sigma0=sigma0)
    reached: list[int] = []

    def on_generation(done: int, _total: int, rec: dict) -> bool:
        if done not in WARM_BUDGETS:
            return True
        sched = GainSchedule.from_dict({"parameters": rec["mean_parameters"], "bounds": scan.bounds().to_dict()})
        points.append({"episodes": done, "mean_return": _evaluate(env_fn, sched), "schedule": rec["mean_parameters"]})
        if points[-1]["mean_return"] >= cold_return:
            reached.append(done)
            return False
        return True

    try:
        search_schedule(run, cfg, scan=scan, start=start, on_generation=on_generation)
    except SearchCancelled:
        pass
    return {"warm_budget": reached[0] if reached else None, "points": points}


def measure(name: str, seeds: list[int], scan_cfg: ScanConfig = ScanConfig(), cache: Path | None = None,
            save=None, existing: dict | None = None) -> dict:
    """The target's measure for `seeds`; `save(partial)` after every seed (a long run keeps what it did).
    `existing` is the target's record of an earlier run: its seeds keep their cold, W and equal searches
    and get only what they lack (the transfer reading's warm start, added after the first run)."""
    target, group = _target(name)
    env_fn = peg_in_hole(target, None)
    library = source_schedules()
    sims = _algorithm1(target, group, max(seeds) + 1, cache)
    sources = [library[n] for n in sims[0]["sources"]]
    n = len(sources)
    from similarity_geometry import features  # the geometric distance of step 9 (log shape scales, R, L)
    from app.control.geometry import parse_assembly_object

    tgt_features = features(parse_assembly_object(target))
    distance = [float(np.linalg.norm(features(preset(group, int(s.name[1])).assembly) - tgt_features)) for s in sources]
    t0 = time.perf_counter()
    with ScheduleEpisodes(target, processes=1) as run:
        scan = constant_scan(run, scan_cfg)
        bounds, limit = scan.bounds(), scan.stable_limit
        space = ParameterSpace(bounds)
        cold_sigma = ScheduleSearchConfig.sigma0
        # each source alone, carried in limit units: zero-shot on the evaluation starts and on the scan's
        on_scan = tr.transfer_reading(run, sources, bounds, limit, scan_cfg.seeds())
        alone = []
        for k, s in enumerate(sources):
            sched = tr.carried(s, bounds, limit)
            alone.append({"source": s.name, "zero_shot_return": _evaluate(env_fn, sched), "scan_starts_return": on_scan[k],
                          "distance": distance[k]})
        transfer_sched, transfer_sigma, transfer_pick = tr.transfer_start(sources, on_scan, space, limit, cold_sigma)
        equal = tr.parameter_weights(tr.equal_weights(n))
        equal_start = tr.mixture(sources, equal, bounds, limit)
        equal_sigma = tr.spread(sources, equal, space, limit, cold_sigma)
        done = {r["seed"]: r for r in (existing or {}).get("runs", [])}
        runs = [r for s, r in sorted(done.items()) if s not in seeds]
        for seed in seeds:
            if seed in done:
                row = done[seed]
                if "transfer_warm_budget" not in row:
                    row.update(_transfer_row(run, scan, env_fn, seed, transfer_sched, transfer_sigma,
                                             sources[transfer_pick].name, row["cold_return"]))
                runs.append(row)
                _saved(name, row, t0, save, _record(target, group, sources, scan, sims, alone, runs, t0))
                continue
            W = tr.parameter_weights(sims[seed]["weights"])
            start = tr.mixture(sources, W, bounds, limit)
            sigma = tr.spread(sources, W, space, limit, cold_sigma)
            zero_etcl = tr.mixture(sources, W, ScheduleBounds(scale_min=0.05, scale_max=1.0), unit="etcl")
            cold = _cold(name, run, scan, env_fn, seed, target["name"])
            warm = _warm(run, scan, env_fn, seed, start, sigma, cold["cold_return"])
            warm_eq = _warm(run, scan, env_fn, seed, equal_start, equal_sigma, cold["cold_return"])
            total = sims[seed]["total_sim"]
            row = {"target": target["name"], "seed": seed, "cold_budget": COLD_BUDGET, **cold,
                   "warm_budget": warm["warm_budget"], "warm_points": warm["points"], "warm_sigma0": sigma,
                   "zero_shot_return": warm["points"][0]["mean_return"],
                   "zero_shot_etcl_units_return": _evaluate(env_fn, zero_etcl),
                   "equal_warm_budget": warm_eq["warm_budget"], "equal_warm_points": warm_eq["points"],
                   "equal_sigma0": equal_sigma, "weights": sims[seed]["weights"], "total_sim": total,
                   "most_similar": sources[int(np.argmax(total))].name,
                   "most_similar_zero_shot_return": alone[int(np.argmax(total))]["zero_shot_return"],
                   "closest_by_geometry": sources[int(np.argmin(distance))].name,
                   "closest_zero_shot_return": alone[int(np.argmin(distance))]["zero_shot_return"],
                   "spearman_sim_vs_zero_shot": _rho(total, [a["zero_shot_return"] for a in alone]),
                   **_transfer_row(run, scan, env_fn, seed, transfer_sched, transfer_sigma, sources[transfer_pick].name,
                                   cold["cold_return"])}
            runs.append(row)
            _saved(name, row, t0, save, _record(target, group, sources, scan, sims, alone, runs, t0))
    return _record(target, group, sources, scan, sims, alone, runs, t0)


def _transfer_row(run, scan, env_fn, seed, start, sigma, source: str, cold_return: float) -> dict:
    """The transfer reading's warm start (the source that did best on the scan's starts, alone)."""
    warm = _warm(run, scan, env_fn, seed, start, sigma, cold_return)
    return {"transfer_source": source, "transfer_sigma0": sigma, "transfer_warm_budget": warm["warm_budget"],
            "transfer_warm_points": warm["points"], "transfer_zero_shot_return": warm["points"][0]["mean_return"]}


def _record(target, group, sources, scan, sims, alone, runs, t0) -> dict:
    return {"target": target["name"], "group": group, "sources": [s.name for s in sources],
            "scan": scan.to_dict(), "similarity_from": sims[0]["from"], "alone": alone,
            "runs": sorted(runs, key=lambda r: r["seed"]),
            "spearman_transfer_reading_vs_zero_shot":
                _rho([a["scan_starts_return"] for a in alone], [a["zero_shot_return"] for a in alone]),
            "wall_s": time.perf_counter() - t0}


def _saved(name: str, row: dict, t0: float, save, record: dict) -> None:
    print(f"{name} seed {row['seed']}: cold {row['cold_return']:.2f}, zero-shot {row['zero_shot_return']:.2f}, "
          f"warm W {row['warm_budget']}, warm equal {row['equal_warm_budget']}, "
          f"warm transfer {row['transfer_warm_budget']} ({time.perf_counter() - t0:.0f} s)", flush=True)
    if save is not None:
        save(record)


def _rho(a, b) -> float | None:
    rho = spearmanr(a, b)[0]
    return None if not np.isfinite(rho) else float(rho)


def merge(parts: list[Path], out: Path) -> dict:
    """Targets measured by separate runs (one process per target) into one file, with the summary."""
    data: dict = {"targets": {}}
    for p in parts:
        d = json.loads(p.read_text())
        data["about"], data["measure"] = d["about"], d["measure"]
        data["targets"].update(d["targets"])
    data["runs"] = [r for t in data["targets"].values() for r in t["runs"]]
    data["summary"] = summary(data)
    out.write_text(json.dumps(data, indent=1) + "\n")
    plot(data, out.with_suffix(".png"))
    return data


def summary(data: dict) -> dict:
    """Per target: the median warm budget (W, equal), the ratio to the cold budget, the zero-shot gaps."""
    out = {}
    for name, t in data["targets"].items():
        runs = sorted(t["runs"], key=lambda r: r["seed"])

        def median_budget(key: str):
            b = [r[key] if r[key] is not None else max(WARM_BUDGETS) + 1 for r in runs]
            return float(np.median(b))

        mw, me = median_budget("warm_budget"), median_budget("equal_warm_budget")
        with_transfer = all("transfer_warm_budget" in r for r in runs)
        out[name] = {
            "seeds": len(runs), "median_warm_budget": mw, "median_equal_warm_budget": me,
            "warm_budgets": [r["warm_budget"] for r in runs], "equal_warm_budgets": [r["equal_warm_budget"] for r in runs],
            # episodes a job runs, the scan's 144 included in both
            "total_episodes_cold": COLD_BUDGET + t["scan"]["episodes"], "total_episodes_warm": mw + t["scan"]["episodes"],
            "zero_shot_minus_cold": [r["zero_shot_return"] - r["cold_return"] for r in runs],
            "zero_shot_etcl_units_minus_cold": [r["zero_shot_etcl_units_return"] - r["cold_return"] for r in runs],
            "spearman_sim_vs_zero_shot": [r["spearman_sim_vs_zero_shot"] for r in runs],
            "spearman_transfer_reading_vs_zero_shot": t["spearman_transfer_reading_vs_zero_shot"],
        }
        if with_transfer:
            out[name].update({
                "median_transfer_warm_budget": median_budget("transfer_warm_budget"),
                "transfer_warm_budgets": [r["transfer_warm_budget"] for r in runs],
                "transfer_source": runs[0]["transfer_source"],
                "transfer_zero_shot_minus_w": [r["transfer_zero_shot_return"] - r["zero_shot_return"] for r in runs]})
    return out


def plot(data: dict, path: Path) -> None:
    """Held-out return of the cold search at 960 and of each start (zero-shot W, equal, ETCL units,
    each source alone), per target: the picture of the table in docs/results.md."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(data["targets"])
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.8), squeeze=False)
    for ax, name in zip(axes[0], names):
        t = data["targets"][name]
        rows = {"cold search, 960": [r["cold_return"] for r in t["runs"]],
                "zero-shot, W": [r["zero_shot_return"] for r in t["runs"]],
                "zero-shot, equal": [r["equal_warm_points"][0]["mean_return"] for r in t["runs"]],
                "zero-shot, transfer reading": [r["transfer_zero_shot_return"] for r in t["runs"]
                                                if "transfer_zero_shot_return" in r],
                "zero-shot, W, ETCL units": [r["zero_shot_etcl_units_return"] for r in t["runs"]]}
        for a in t["alone"]:
            rows[f"{a['source'].split('-')[0]} alone"] = [a["zero_shot_return"]]
        for k, (label, v) in enumerate(rows.items()):
            ax.scatter([k] * len(v), v, s=18)
            ax.hlines(np.mean(v), k - 0.3, k + 0.3)
        ax.set_xticks(range(len(rows)), list(rows), rotation=60, ha="right", fontsize=8)
        ax.set_title(f"{t['target']} ({len(t['runs'])} seeds)", fontsize=9)
        ax.set_ylabel("held-out mean return, higher is better", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    global EVAL_STARTS
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--targets", nargs="+", default=["A5", "X-hexagon"])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--only-seeds", type=int, nargs="+", help="these seeds instead of 0 .. seeds-1 (one process each)")
    ap.add_argument("--out", default=str(RESULTS / "transfer_budget.json"))
    ap.add_argument("--eval-starts", type=int, default=EVAL_STARTS, help="a smoke test's smaller evaluation")
    ap.add_argument("--scan-starts", type=int, default=ScanConfig.starts, help="a smoke test's smaller scan")
    ap.add_argument("--merge", nargs="+", type=Path, help="merge these runs' files into --out (and the PNG) instead")
    args = ap.parse_args()
    if args.merge:
        print(json.dumps(merge(args.merge, Path(args.out))["summary"], indent=1))
        return
    EVAL_STARTS = args.eval_starts
    out = Path(args.out)
    data = json.loads(out.read_text()) if out.is_file() else {"targets": {}}
    data["about"] = __doc__.strip().splitlines()[0] + " python scripts/transfer_budget.py"
    data["measure"] = __doc__.split("The measure, fixed before the run (issue 22): ")[1].split("\n\n")[0]
    seeds = args.only_seeds or list(range(args.seeds))

    def save(name: str, record: dict) -> None:
        data["targets"][name] = record
        data["runs"] = [r for t in data["targets"].values() for r in t["runs"]]
        out.write_text(json.dumps(data, indent=1) + "\n")

    for name in args.targets:
        measure(name, seeds, ScanConfig(starts=args.scan_starts), cache=out.parent / f"similarity_{name}.json",
                save=lambda rec, name=name: save(name, rec),
                existing=data["targets"].get(name))


if __name__ == "__main__":
    main()
