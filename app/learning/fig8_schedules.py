"""Fig. 8 on this task (issue 22 item 4): every way of using the sources, on the same held-out starts.

    refit experiment fig8 --group A --seeds 5      # docs/results/fig8_A.json and .png

Per group (target A5 or B5, sources labels 1-4) and seed:
- DDPG, run here (default DDPGConfig, 120 episodes, seed s): `wdpd` (the actor distilled towards each
  source's searched schedule carried to the target, eq. 22's actor term with Algorithm 1's W of seed s;
  `app.learning.schedule_distillation`), `equal` (the same with W = 1/4) and `direct` (no distillation).
  Each final agent is evaluated on the 100 held-out starts (`evaluate_policy`, `evaluation_seed`).
- The best constant (the target's constant scan's best scale), evaluated here on the same starts.
- The distillation targets, evaluated here as they are (`target_wdpd` per seed's W, `target_equal`):
  per dimension the weighted mean of the teachers' revision factors, the policy at the minimum of the
  actor term; WDPD's student minus its target separates what DDPG adds from what the weights give.
- The searches, read from step 15's measure (`docs/results/transfer_budget.json`, the same scan, seeds,
  W and held-out starts): the cold search (960 episodes, with the points on its way where recorded), the
  warm start with W and with equal weights (held-out return at each budget it was evaluated at, until it
  reached the cold search's return), zero-shot with W (the mixture itself after the scan: the warm start
  at 0 search episodes) and zero-shot with W in ETCL units (no target episode at all).

Target episodes, the x axis: a search's are the constant scan's (144: the best constant and the stable
limit, which both the cold and the warm searches need) plus its search episodes; the best constant's are
the scan's; direct DDPG's its 120; WDPD's (either weights) the scan's plus its 120, since a source's
schedule is carried to the target in units of the limit that the scan measures (a distillation target's:
the scan's).

W is each seed's Algorithm 1 run from the step-9 reruns (`docs/results/fig7_{G}.json`, `per_seed`), the
W the warm start used; Fig. 7 is drawn from the same runs (`refit experiment fig7`). The sources'
schedules are the seed registry's (`refit seed schedules`: step 14's searches of their own objects, the
ones transfer_budget used). Each DDPG run is kept under `runs_dir/fig8/<group>/<method>/seed<s>/` (the
agent and its record); a rerun with the same settings reuses it and only assembles.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.learning.ddpg import DDPGConfig
from app.learning.experiments import RESULTS_DIR, RUNS_DIR, _pool_map, _write

#: the DDPG methods run here
METHODS = ("wdpd", "equal", "direct")
LABELS = {"wdpd": "WDPD, W", "equal": "WDPD, equal weights", "direct": "direct DDPG", "cold": "cold search",
          "warm_w": "warm start, W", "warm_equal": "warm start, equal weights", "warm_transfer":
          "warm start, transfer reading", "zero_shot_w": "zero-shot, W (after the scan)",
          "zero_shot_w_etcl": "zero-shot, W (ETCL units, no scan)", "best_constant": "best constant",
          "target_wdpd": "distillation target, W (no DDPG)", "target_equal": "distillation target, equal (no DDPG)"}


@dataclass
class Fig8Config:
    """Arguments of Fig. 8 on this task."""

    group: str = "A"
    """Preset group, A (target A5) or B (target B5)."""
    seeds: int = 5
    """Seeds 0 .. seeds-1 of every method (the transfer measure must hold them for the searches)."""
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    """Budget and hyper-parameters of every DDPG run (its seed is replaced by the run's)."""
    omega_a: float = 2.0
    """Scale of eq. 22's actor term (the paper's 2)."""
    eval_starts: int = 100
    """Held-out starts of every evaluation (`evaluation_seed(0 ..)`, the transfer measure's)."""
    workers: int = 2
    """Parallel processes (one DDPG run each)."""
    budget_file: str = str(RESULTS_DIR / "transfer_budget.json")
    """Step 15's transfer measure: the target's scan and the searches' held-out returns."""
    similarity_file: str = ""
    """Algorithm 1's runs per seed ('' = fig7_<group>.json beside budget_file)."""
    seed_root: str = ""
    """Seed registry with the sources' schedules ('' = models_store/seed)."""
    results_dir: str = str(RESULTS_DIR)
    """Where fig8_<group>.json and .png go."""
    runs_dir: str = str(RUNS_DIR)
    """Where the DDPG runs are kept (under fig8/<group>/)."""
    partial: bool = False
    """Assemble with the searches of the seeds the transfer measure holds so far (`complete` false, the
    others listed in `search_seeds_missing`) instead of refusing."""


def _target(group: str) -> tuple[str, dict]:
    from app.presets import preset, target_label

    label = target_label(group)
    return f"{group}{label}", preset(group, label).assembly.to_dict()


def registry_sources(group: str, names: list[str], root: str = "") -> list:
    """The sources' searched schedules (`SourceSchedule`) from the seed registry, in the order `names`."""
    from app.control.schedule import GainSchedule
    from app.learning.schedule_transfer import SourceSchedule
    from app.learning.seed_registry import DEFAULT_ROOT, SCHEDULE_FILE
    from app.presets import load_group

    by_name = {p.assembly.name: p.label for p in load_group(group)}
    out = []
    for name in names:
        path = Path(root or DEFAULT_ROOT) / group / str(by_name[name]) / SCHEDULE_FILE
        if not path.is_file():
            raise ValueError(f"source {name}: no {SCHEDULE_FILE} in the seed registry (run `refit seed schedules`)")
        rec = json.loads(path.read_text())
        out.append(SourceSchedule(name, GainSchedule.from_dict(rec["schedule"]), float(rec["scan"]["stable_limit"])))
    return out


def _budget_record(cfg: Fig8Config, name: str) -> dict:
    path = Path(cfg.budget_file)
    targets = json.loads(path.read_text()).get("targets", {}) if path.is_file() else {}
    if name not in targets:
        raise ValueError(f"{path.name}: no target {name} (run scripts/transfer_budget.py --targets {name} first)")
    return targets[name]


def _similarities(cfg: Fig8Config) -> tuple[Path, list[dict]]:
    path = Path(cfg.similarity_file) if cfg.similarity_file else Path(cfg.budget_file).parent / f"fig7_{cfg.group}.json"
    per_seed = json.loads(path.read_text())["per_seed"]
    if len(per_seed) < cfg.seeds:
        raise ValueError(f"{path.name}: Algorithm 1 for {len(per_seed)} seeds, {cfg.seeds} asked "
                         f"(run `refit experiment fig7 --group {cfg.group} --seeds {cfg.seeds}`)")
    return path, per_seed[:cfg.seeds]


def ddpg_jobs(cfg: Fig8Config) -> tuple[list[dict], dict]:
    """The DDPG runs (methods x seeds) and the best constant's evaluation, as jobs for `run_job`; and
    what they were built from (sources, teachers, the scan)."""
    from app.learning.schedule_transfer import carried
    from app.learning.schedule_search import ScanResult

    name, obj = _target(cfg.group)
    record = _budget_record(cfg, name)
    scan = ScanResult(rows=[], **{k: v for k, v in record["scan"].items() if k != "rows"})
    sim_path, sims = _similarities(cfg)
    names = list(sims[0]["sources"])
    sources = registry_sources(cfg.group, names, cfg.seed_root)
    teachers = [carried(s, scan.bounds(), scan.stable_limit).to_dict() for s in sources]
    base = Path(cfg.runs_dir) / "fig8" / cfg.group
    jobs = []
    for method in METHODS:
        for seed in range(cfg.seeds):
            if list(sims[seed]["sources"]) != names:
                raise ValueError(f"{sim_path.name}: seed {seed} lists other sources than seed 0")
            weights = {"wdpd": sims[seed]["weights"], "equal": np.full((len(names), 6), 1.0 / len(names)).tolist(),
                       "direct": None}[method]
            jobs.append({"kind": "ddpg", "method": method, "seed": seed, "object": obj,
                         "ddpg": {**cfg.ddpg.as_dict(), "seed": seed}, "omega_a": cfg.omega_a,
                         "teachers": teachers if weights is not None else [], "weights": weights,
                         "eval_starts": cfg.eval_starts, "out": str(base / method / f"seed{seed}")})
    jobs.append({"kind": "constant", "scale": scan.best_scale, "object": obj, "eval_starts": cfg.eval_starts,
                 "out": str(base / "best_constant")})
    equal = next(j for j in jobs if j.get("method") == "equal")["weights"]
    for tag, seed, weights in [*(("target_wdpd", s, sims[s]["weights"]) for s in range(cfg.seeds)),
                               ("target_equal", None, equal)]:
        jobs.append({"kind": "target", "method": tag, "seed": seed, "object": obj, "teachers": teachers,
                     "weights": weights, "eval_starts": cfg.eval_starts,
                     "out": str(base / tag / (f"seed{seed}" if seed is not None else "all"))})
    built = {"target": name, "sources": names, "similarity_from": sim_path.name, "teachers": teachers,
             "scan": {k: v for k, v in record["scan"].items() if k != "rows"}, "weights": [s["weights"] for s in sims]}
    return jobs, built


def _cached(out: Path, key: dict) -> dict | None:
    path = out / "run.json"
    if path.is_file():
        rec = json.loads(path.read_text())
        if rec.get("job") == key:
            return rec
    return None


def run_job(job: dict) -> dict:
    """One DDPG run (train, then evaluate on the held-out starts) or the best constant's evaluation; the
    result is kept in `out`/run.json (with the agent beside it) and reused when the job is the same."""
    import torch

    from app.control.schedule import GainSchedule
    from app.learning import ddpg
    from app.learning.agent import Agent, save_agent
    from app.learning.envs import peg_in_hole
    from app.learning.evaluation import evaluate_policy
    from app.learning.schedule_distillation import ScheduleDistillation, distillation_target

    torch.set_num_threads(1)
    out = Path(job["out"])
    key = {k: v for k, v in job.items() if k != "out"}
    done = _cached(out, key)
    if done is not None:
        return {**done, "cached": True}
    env_fn = peg_in_hole(job["object"], None)
    t0 = time.perf_counter()
    if job["kind"] == "constant":
        rec = {"job": key, "evaluation": evaluate_policy(env_fn, GainSchedule.constant(job["scale"]).action,
                                                         job["eval_starts"])}
    elif job["kind"] == "target":
        policy = distillation_target([GainSchedule.from_dict(t) for t in job["teachers"]], job["weights"])
        rec = {"job": key, "evaluation": evaluate_policy(env_fn, policy, job["eval_starts"])}
    else:
        cfg = DDPGConfig.from_dict(job["ddpg"])
        distill = None
        if job["weights"] is not None:
            distill = ScheduleDistillation([GainSchedule.from_dict(t) for t in job["teachers"]], job["weights"],
                                           job["omega_a"])
        res = ddpg.train(env_fn, cfg, distillation=distill)
        t_eval = time.perf_counter()
        agent = Agent(actor=res.actor.eval(), critic=res.critic)
        ev = evaluate_policy(env_fn, agent.act, job["eval_starts"])
        rec = {"job": key, "returns": res.returns, "evaluation": ev, "train_wall_s": t_eval - t0,
               "eval_wall_s": time.perf_counter() - t_eval, "env_steps": res.env_steps, "updates": res.updates}
        save_agent(out, res.actor, res.critic, {"object": job["object"], "gains": None, "settings": cfg.as_dict(),
                                                "method": f"fig8 {job['method']}", "episode_returns": res.returns,
                                                "evaluation": {k: v for k, v in ev.items() if k != "per_start"}})
    rec["wall_s"] = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "run.json.tmp"
    tmp.write_text(json.dumps(rec))
    tmp.replace(out / "run.json")
    return {**rec, "cached": False}


def _points(points: list[dict], offset: int) -> list[list[float]]:
    return [[offset + int(p["episodes"]), float(p["mean_return"])] for p in points]


def _cold_points(row: dict, seed: int, budget_dir: Path) -> list[dict]:
    """The cold search's held-out returns on its way to 960 where they were recorded (transfer_budget's
    `cold_points`, or for A5 step 14's budget curve, the same searches), and at 960."""
    pts = list(row.get("cold_points") or [])
    if not pts and row.get("cold_from") == "schedule_budget.json":
        pts = [p for p in json.loads((budget_dir / "schedule_budget.json").read_text())["runs"][seed]["points"]]
    pts = [p for p in pts if p["episodes"] != row["cold_budget"]]
    return [*pts, {"episodes": row["cold_budget"], "mean_return": row["cold_return"]}]


def search_methods(record: dict, seeds: int, budget_dir: Path, partial: bool = False
                   ) -> tuple[dict[str, list[list[list[float]]]], list[int]]:
    """Per search method, per seed, [target episodes, held-out return] points from the transfer measure,
    and the seeds they are of. Raises ValueError naming the seeds the record does not hold yet, unless
    `partial` (then the seeds it holds; at least one)."""
    rows = {r["seed"]: r for r in record["runs"]}
    missing = [s for s in range(seeds) if s not in rows]
    if missing and (not partial or len(missing) == seeds):
        raise ValueError(f"transfer_budget.json: target {record['target']} lacks seeds "
                         f"{', '.join(map(str, missing))} (has {sorted(rows)}); the DDPG runs are kept, rerun "
                         f"this once scripts/transfer_budget.py has measured them (or with --partial)")
    present = [s for s in range(seeds) if s in rows]
    scan = int(record["scan"]["episodes"])
    out: dict[str, list] = {k: [] for k in ("cold", "warm_w", "warm_equal", "zero_shot_w", "zero_shot_w_etcl")}
    for s in present:
        r = rows[s]
        out["cold"].append(_points(_cold_points(r, s, budget_dir), scan))
        out["warm_w"].append(_points(r["warm_points"], scan))
        out["warm_equal"].append(_points(r["equal_warm_points"], scan))
        out["zero_shot_w"].append([[scan, float(r["zero_shot_return"])]])
        out["zero_shot_w_etcl"].append([[0, float(r["zero_shot_etcl_units_return"])]])
        if "transfer_warm_points" in r:
            out.setdefault("warm_transfer", []).append(_points(r["transfer_warm_points"], scan))
    if len(out.get("warm_transfer", [])) not in (0, len(present)):
        out.pop("warm_transfer")  # only on some seeds: not a method of this figure
    return out, present


def paired(runs: dict[str, list[dict]], targets: dict[str, list[dict]], weights: list, rows: dict[int, dict],
           search_seeds: list[int]) -> dict:
    """W minus equal weights, seed by seed: WDPD's held-out return (with the paired interval over the
    starts), its distillation target's, the warm start's return at 0 search episodes (the mixture itself)
    and its budget to reach the cold search; how far W is from equal (largest |W_i^j - 1/n|); and each
    student minus its own distillation target (what the DDPG part of the loss adds). The warm start's
    entries are of `search_seeds` (the seeds the transfer measure holds), the others of every seed."""
    from app.learning.evaluation import paired_difference

    seeds = len(runs["wdpd"])
    ret = lambda r: float(r["evaluation"]["mean_return"])  # noqa: E731
    target_eq = ret(targets["target_equal"][0])
    target_w = [ret(targets["target_wdpd"][s]) - target_eq for s in range(seeds)]
    w = [np.asarray(x, float) for x in weights]
    wdpd = [paired_difference(runs["wdpd"][s]["evaluation"], runs["equal"][s]["evaluation"]) for s in range(seeds)]
    start = [rows[s]["warm_points"][0]["mean_return"] - rows[s]["equal_warm_points"][0]["mean_return"]
             for s in search_seeds]
    d = [w["mean_difference"] for w in wdpd]
    return {
        "seeds": list(range(seeds)), "search_seeds": list(search_seeds),
        "wdpd_minus_equal": d, "wdpd_minus_equal_mean": float(np.mean(d)), "wdpd_wins": int(sum(x > 0 for x in d)),
        "wdpd_minus_equal_per_seed": wdpd,
        "warm_start_minus_equal_at_0": start, "warm_start_minus_equal_at_0_mean": float(np.mean(start)),
        "warm_start_wins_at_0": int(sum(x > 0 for x in start)),
        "warm_budget_w": [rows[s]["warm_budget"] for s in search_seeds],
        "warm_budget_equal": [rows[s]["equal_warm_budget"] for s in search_seeds],
        "target_minus_equal_target": target_w, "target_minus_equal_target_mean": float(np.mean(target_w)),
        "w_largest_distance_from_equal": [float(np.abs(x - 1.0 / len(x)).max()) for x in w],
        "wdpd_minus_its_target": [ret(runs["wdpd"][s]) - ret(targets["target_wdpd"][s]) for s in range(seeds)],
        "equal_minus_its_target": [ret(runs["equal"][s]) - target_eq for s in range(seeds)],
    }


def summarise(methods: dict[str, list[list[list[float]]]], best: float, seeds: dict[str, list[int]]) -> dict:
    """Per method: the last point of each of its seeds (`seeds[m]`: its final held-out return) and its
    target episodes, the mean over seeds, and the difference to the best constant."""
    out = {}
    for m, per_seed in methods.items():
        final = [float(p[-1][1]) for p in per_seed]
        out[m] = {"label": LABELS[m], "seeds": seeds[m], "final_return": final, "final_return_mean": float(np.mean(final)),
                  "target_episodes": [int(p[-1][0]) for p in per_seed],
                  "minus_best_constant": [f - best for f in final],
                  "above_best_constant": int(sum(f > best for f in final)), "of": len(final)}
    return out


def fig8(cfg: Fig8Config) -> dict:
    """Run (or reuse) the DDPG part, then assemble with the transfer measure's searches: JSON + PNG."""
    if cfg.group not in ("A", "B"):
        raise ValueError(f"group: A or B, got {cfg.group!r}")
    from app.learning.evaluation import paired_difference

    jobs, built = ddpg_jobs(cfg)
    t0 = time.perf_counter()
    results = _pool_map(run_job, jobs, cfg.workers, f"fig8 {cfg.group}")
    wall = time.perf_counter() - t0
    record = _budget_record(cfg, built["target"])
    searches, search_seeds = search_methods(record, cfg.seeds, Path(cfg.budget_file).parent, cfg.partial)
    constant = next(r for j, r in zip(jobs, results) if j["kind"] == "constant")
    best = float(constant["evaluation"]["mean_return"])
    runs = {m: [r for j, r in zip(jobs, results) if j.get("method") == m] for m in METHODS}
    targets = {m: [r for j, r in zip(jobs, results) if j.get("method") == m] for m in ("target_wdpd", "target_equal")}
    scan = int(built["scan"]["episodes"])
    episodes = {"wdpd": scan + cfg.ddpg.episodes, "equal": scan + cfg.ddpg.episodes, "direct": cfg.ddpg.episodes}
    ddpg_points = {m: [[[episodes[m], float(r["evaluation"]["mean_return"])]] for r in rs] for m, rs in runs.items()}
    methods = {**searches, **ddpg_points, "best_constant": [[[scan, best]]] * cfg.seeds,
               "target_wdpd": [[[scan, float(r["evaluation"]["mean_return"])]] for r in targets["target_wdpd"]],
               "target_equal": [[[scan, float(targets["target_equal"][0]["evaluation"]["mean_return"])]]] * cfg.seeds}
    rows = {r["seed"]: r for r in record["runs"]}
    data = {
        "about": __doc__.strip().splitlines()[0],
        "group": cfg.group, "target": built["target"], "sources": built["sources"], "seeds": cfg.seeds,
        "held_out_starts": cfg.eval_starts, "scan": built["scan"], "best_constant_scale": built["scan"]["best_scale"],
        "complete": search_seeds == list(range(cfg.seeds)), "search_seeds": search_seeds,
        "search_seeds_missing": [s for s in range(cfg.seeds) if s not in search_seeds],
        "best_constant_return": best,
        "summary": summarise(methods, best, {m: search_seeds if m in searches else list(range(cfg.seeds))
                                             for m in methods}),
        "paired_w_minus_equal": paired(runs, targets, built["weights"], rows, search_seeds), "methods": methods,
        "ddpg": {m: [{"seed": s, "returns": r["returns"], "evaluation": r["evaluation"], "wall_s": r["wall_s"],
                      "train_wall_s": r["train_wall_s"], "updates": r["updates"]} for s, r in enumerate(rs)]
                 for m, rs in runs.items()},
        "best_constant_evaluation": constant["evaluation"],
        "ddpg_vs_best_constant": {m: [paired_difference(r["evaluation"], constant["evaluation"]) for r in rs]
                                  for m, rs in runs.items()},
        "distillation_targets": {"wdpd": [r["evaluation"] for r in targets["target_wdpd"]],
                                 "equal": targets["target_equal"][0]["evaluation"]},
        "weights": built["weights"],
        "weights_equal_transfer_budget": all(rows[s]["weights"] == built["weights"][s] for s in search_seeds),
        "similarity_from": built["similarity_from"], "teachers": built["teachers"],
        "settings": {"ddpg": cfg.ddpg.as_dict(), "omega_a": cfg.omega_a, "critic_term": "omitted (a schedule has no Q)",
                     "budget_file": Path(cfg.budget_file).name, "workers": cfg.workers},
        "wall_s": wall, "cached_runs": int(sum(bool(r.get("cached")) for r in results)),
    }
    _write(cfg, "fig8", data)
    plot(data, Path(cfg.results_dir) / f"fig8_{cfg.group}.png")
    return data


def plot(data: dict, path: Path) -> None:
    """Left: held-out return against target episodes, per method (a line per seed, the mean as a large
    marker at its mean episodes; a value below the axis is drawn on it, with its number); middle: the DDPG
    runs' training curves; right: W - equal per seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from app.learning.evaluation import moving_average

    fig, (ax, ax2, ax3) = plt.subplots(1, 3, figsize=(18, 6.4), gridspec_kw={"width_ratios": [5, 3, 3]})
    cycle = plt.get_cmap("tab20").colors
    colours = {m: cycle[2 * k % 20 + (k >= 10)] for k, m in enumerate(LABELS)}
    markers = {"cold": "o", "warm_w": "s", "warm_equal": "D", "warm_transfer": "v", "zero_shot_w": "P",
               "zero_shot_w_etcl": "X", "wdpd": "^", "equal": "<", "direct": ">", "best_constant": "*",
               "target_wdpd": "h", "target_equal": "H"}
    others = [p[1] for m, per_seed in data["methods"].items() if m != "direct" for pts in per_seed for p in pts]
    lo, hi = min(others) - 1.5, max(max(others), *(p[1] for pts in data["methods"]["direct"] for p in pts)) + 0.5
    for m, per_seed in data["methods"].items():
        c = colours[m]
        for pts in per_seed:
            p = np.asarray(pts, float)
            ax.plot(p[:, 0], np.maximum(p[:, 1], lo), color=c, alpha=0.4, lw=0.8, marker=markers[m], ms=3)
        last = np.asarray([pts[-1] for pts in per_seed], float)
        x, y = last[:, 0].mean(), last[:, 1].mean()
        ax.scatter(x, max(y, lo), color=c, marker=markers[m], s=90, edgecolor="k", zorder=5,
                   label=f"{LABELS[m]}: {y:.2f}")
        if y < lo:
            ax.annotate(f"{LABELS[m]}\n{y:.1f} (below the axis)", (x, lo), xytext=(8, 12), textcoords="offset points",
                        fontsize=7)
    ax.set_ylim(lo - 0.3, hi)
    ax.set_xscale("symlog", linthresh=100, linscale=0.6)  # the 0-300 episodes of most methods, and the cold 1,104
    ax.set_xticks([0, 50, 100, 144, 264, 500, 1000], ["0", "50", "100", "144", "264", "500", "1000"])
    ax.set_xlim(-10, 1400)
    ax.axhline(data["best_constant_return"], color=colours["best_constant"], ls=":", lw=1)
    ax.set_xlabel("target episodes (the scan's 144 counted where a method needs it)")
    ax.set_ylabel(f"held-out mean return ({data['held_out_starts']} starts), higher is better")
    ax.set_title(f"{data['target']}: each method's final, mean over its seeds (large marker; "
                 f"small: per seed, lines: a search's way)", fontsize=9)
    tail = []
    for m, runs in data["ddpg"].items():
        curves = np.array([moving_average(r["returns"]) for r in runs])
        x = np.arange(1, curves.shape[1] + 1)
        mean, std = curves.mean(0), curves.std(0)
        tail.append(mean[min(len(mean) - 1, data["settings"]["ddpg"]["warmup_episodes"] + 10):])
        ax2.plot(x, mean, color=colours[m], label=LABELS[m])
        ax2.fill_between(x, mean - std, mean + std, color=colours[m], alpha=0.15)
    ax2.axhline(data["best_constant_return"], color=colours["best_constant"], ls=":", lw=1,
                label="best constant (held-out)")
    ax2.axvline(data["settings"]["ddpg"]["warmup_episodes"], color="grey", ls=":", lw=1)
    span = np.concatenate(tail)
    ax2.set_ylim(min(span.min(), data["best_constant_return"]) - 3, max(span.max(), data["best_constant_return"]) + 2)
    ax2.set_xlabel("DDPG episode (warm-up: random actions, below the axis)")
    ax2.set_ylabel("training return (moving average of 10, with exploration noise)")
    ax2.set_title("DDPG training, mean +- std over seeds", fontsize=9)
    ax2.legend(fontsize=7)
    p = data["paired_w_minus_equal"]
    n = len(p["seeds"])
    lines = ["W - equal weights, held-out return", "", "seed  WDPD   target  warm@0  budget W/eq"]
    searched = {s: k for k, s in enumerate(p["search_seeds"])}
    for k, s in enumerate(p["seeds"]):
        warm = "  (no search yet)"
        if s in searched:
            i = searched[s]
            bw, be = (("-" if b is None else str(b)) for b in (p["warm_budget_w"][i], p["warm_budget_equal"][i]))
            warm = f"  {p['warm_start_minus_equal_at_0'][i]:+6.2f}  {bw}/{be}"
        lines.append(f"{s:>4}  {p['wdpd_minus_equal'][k]:+5.2f}  {p['target_minus_equal_target'][k]:+6.2f}{warm}")
    lines += [f"mean  {p['wdpd_minus_equal_mean']:+5.2f}  {p['target_minus_equal_target_mean']:+6.2f}  "
              f"{p['warm_start_minus_equal_at_0_mean']:+6.2f}",
              f"W better: WDPD {p['wdpd_wins']}/{n}, warm@0 {p['warm_start_wins_at_0']}/{len(searched)}", "",
              "target: the distillation target run as", "it is (teachers' weighted mean, no DDPG)",
              "warm@0: the warm start's mixture itself", "budget: search episodes to reach the",
              "cold search's return (- = not reached)"]
    ax3.axis("off")
    ax3.text(0.0, 1.0, "\n".join(lines), va="top", family="monospace", fontsize=8, transform=ax3.transAxes)
    ax3.legend(*ax.get_legend_handles_labels(), loc="lower left", fontsize=7, title="left panel: mean final",
               title_fontsize=7)
    pending = "" if data["complete"] else (f" (searches of seeds {', '.join(map(str, data['search_seeds']))} only: "
                                           f"the transfer measure has not run the others yet)")
    fig.suptitle(f"Fig. 8 on this task ({data['group']}): the sources' schedules as search start, as WDPD "
                 f"teachers, against direct DDPG and the best constant{pending}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
