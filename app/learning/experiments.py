"""The paper's experiments (Fig. 6-9) as functions: runs in parallel processes, JSON + PNG + a Markdown summary.

- fig6: transfer to the group's target from its cuboid only (WDPD with one source), the target's
  gains set by ETCL, x0.5 and x2.
- fig7: the dimensional similarity weights of the four sources for the target (both normalisations),
  with their intervals and the spread of total Sim between sources against between seeds; fig8
  writes it too, from the similarity runs it distils with.
- fig8-step8 (`fig8_step8`): step 8's Fig. 8, the five methods (wdpd, equal, most, least, direct)
  distilling the seed registry's DDPG agents, K seeds each; mean and spread; episodes to threshold and
  the ratio direct / WDPD; final evaluation over 100 seeded starts. Written as fig8_step8_<group>.json
  and .png; `refit experiment fig8` is now Fig. 8 on this task (app.learning.fig8_schedules).
- fig9: testing: constant small gains (ETCL x0.5), constant large gains (ETCL x2), and the direct,
  WDPD and equal agents of fig8-step8's first seed: one episode's force/moment and gain curves each, and
  evaluation over the seeded starts.
Source agents come from the seed registry (labels 1-4, or the cuboid for fig6).
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Callable

import numpy as np

from app.learning.ddpg import DDPGConfig
from app.learning.evaluation import episodes_to_threshold, final_return, moving_average, threshold_of
from app.learning.similarity import SimilarityConfig, SimilarityResult
from app.learning.wdpd import METHODS, TransferConfig

RESULTS_DIR = Path(__file__).resolve().parents[2] / "docs" / "results"
RUNS_DIR = Path(__file__).resolve().parents[2] / "data" / "experiments"


@dataclass
class ExperimentConfig:
    """Arguments shared by the experiments."""

    group: str = "A"
    """Preset group, A or B."""
    seeds: int = 3
    """Independent seeds per method (fig8 needs at least 3 for a spread)."""
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    """Training budget and hyper-parameters of every run."""
    similarity: SimilarityConfig = field(default_factory=SimilarityConfig)
    """Algorithm 1's arguments."""
    eval_starts: int = 100
    """Seeded starts of each final evaluation."""
    methods: tuple[str, ...] = METHODS
    """fig8's methods (a subset of wdpd, equal, most, least, direct; direct is always run)."""
    workers: int = 2
    """Parallel processes (one run each)."""
    seed_root: str = ""
    """Seed registry directory ('' = models_store/seed)."""
    results_dir: str = str(RESULTS_DIR)
    """Where JSON, PNG and the Markdown summary go."""
    runs_dir: str = str(RUNS_DIR)
    """Where the trained agents of the experiment go."""


def _gains_dict(group: str, label: int, factor: float) -> dict | None:
    """The target's ETCL gains (as the env uses them) scaled by `factor`; None = the env's default (ETCL)."""
    if factor == 1.0:
        return None
    from app.learning.envs import etcl_gains

    return etcl_gains(group, label).scaled(factor).as_dict()


def _transfer_job(job: dict) -> dict:
    import torch

    from app.control.etcl import Gains
    from app.learning.runs import transfer_to
    from app.presets import preset

    torch.set_num_threads(1)
    p = preset(job["group"], job["label"])
    cfg = DDPGConfig.from_dict(job["ddpg"])
    tcfg = TransferConfig(method=job["method"], similarity=SimilarityConfig(**job["similarity_cfg"]),
                          **job.get("transfer", {}))  # e.g. omega_c for the eq. 22 alternatives
    sim = SimilarityResult.from_dict(job["similarity"]) if job.get("similarity") else None
    gains = Gains.from_dict(job["gains"]) if job.get("gains") else None
    t0 = time.perf_counter()
    rec = transfer_to(p.assembly, job["sources"], job["out"], cfg, tcfg, gains, eval_starts=job["eval_starts"],
                      similarity=sim)
    return {**{k: job[k] for k in ("tag", "method", "seed", "out")}, "returns": rec["episode_returns"],
            "evaluation": rec["evaluation"], "wall_s": time.perf_counter() - t0,
            "similarity_s": rec.get("similarity_s", 0.0), "timing": rec["timing"]}


def _similarity_job(job: dict) -> dict:
    import torch

    from app.learning.agent import load_agent
    from app.learning.ddpg import init_networks
    from app.learning.agent import Agent
    from app.learning.envs import agent_domain, peg_in_hole
    from app.learning.similarity import evaluate_similarity
    from app.presets import preset

    torch.set_num_threads(1)
    p = preset(job["group"], job["label"])
    env_fn = peg_in_hole(p.assembly.spec.model_dump(mode="json"), None)
    cfg = DDPGConfig.from_dict(job["ddpg"])
    actor, critic = init_networks(cfg.network(), cfg.seed)
    sources = []
    for d in job["sources"]:
        a = load_agent(d)
        sources.append((a.record["object"]["name"], a.act, agent_domain(a.record)))
    scfg = SimilarityConfig(**{**job["similarity_cfg"], "seed": cfg.seed})
    return evaluate_similarity(env_fn, sources, Agent(actor, critic).act, scfg).as_dict()


def _pool_map(fn: Callable, jobs: list[dict], workers: int, label: str) -> list:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    out: list = [None] * len(jobs)
    with Progress(TextColumn(label), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), TimeRemainingColumn()) as progress:
        task = progress.add_task(label, total=len(jobs))
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(fn, j): k for k, j in enumerate(jobs)}
            from concurrent.futures import as_completed

            for fut in as_completed(futures):
                out[futures[fut]] = fut.result()
                progress.advance(task)
    return out


def _sources(cfg: ExperimentConfig, labels: list[int]) -> list[str]:
    from app.learning.seed_registry import DEFAULT_ROOT, seed_agent_dir

    root = cfg.seed_root or DEFAULT_ROOT
    return [str(seed_agent_dir(cfg.group, lab, root)) for lab in labels]


def _labels(group: str) -> tuple[int, int, list[int]]:
    from app.presets import load_group, target_label, tuned_label

    target = target_label(group)
    return target, tuned_label(group), [p.label for p in load_group(group) if p.label != target]


def _job(cfg: ExperimentConfig, tag: str, method: str, seed: int, sources: list[str], gains=None, similarity=None) -> dict:
    target, _, _ = _labels(cfg.group)
    return {
        "tag": tag, "method": method, "seed": seed, "group": cfg.group, "label": target, "sources": sources,
        "ddpg": {**cfg.ddpg.as_dict(), "seed": seed}, "similarity_cfg": asdict(cfg.similarity),
        "similarity": similarity, "gains": gains, "eval_starts": cfg.eval_starts,
        "out": str(Path(cfg.runs_dir) / cfg.group / tag / f"seed{seed}"),
    }


def _curve_stats(runs: list[dict]) -> dict:
    curves = np.array([moving_average(r["returns"]) for r in runs])
    return {"mean": curves.mean(0).tolist(), "std": curves.std(0).tolist()}


def _plot_curves(path: Path, curves: dict[str, dict], title: str, warmup: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, c in curves.items():
        m, s = np.array(c["mean"]), np.array(c["std"])
        x = np.arange(1, len(m) + 1)
        ax.plot(x, m, label=name)
        ax.fill_between(x, m - s, m + s, alpha=0.15)
    ax.axvline(warmup, color="grey", ls=":", lw=1)
    ax.set_xlabel("episode")
    ax.set_ylabel("return (moving average of 10)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _write(cfg: ExperimentConfig, name: str, data: dict) -> Path:
    d = Path(cfg.results_dir)
    d.mkdir(parents=True, exist_ok=True)
    p = d / f"{name}_{cfg.group}.json"
    # paths inside the repository are written relative to it: the JSON is committed, the machine is not
    root = str(Path(__file__).resolve().parents[2]) + "/"
    p.write_text(json.dumps(data, indent=2).replace(json.dumps(root)[1:-1], ""))
    return p


def fig6(cfg: ExperimentConfig) -> dict:
    target, cuboid, _ = _labels(cfg.group)
    src = _sources(cfg, [cuboid])
    settings = {"etcl": 1.0, "x0.5": 0.5, "x2": 2.0}
    gains = {k: _gains_dict(cfg.group, target, f) for k, f in settings.items()}
    jobs = [_job(cfg, f"fig6_{k}", "wdpd", s, src, gains=gains[k]) for k in settings for s in range(cfg.seeds)]
    runs = _pool_map(_transfer_job, jobs, cfg.workers, f"fig6 {cfg.group}")
    curves, summary = {}, {}
    for k in settings:
        rs = [r for r in runs if r["tag"] == f"fig6_{k}"]
        curves[k] = _curve_stats(rs)
        finals = [final_return(r["returns"]) for r in rs]
        summary[k] = {"final_return_mean": float(np.mean(finals)), "final_return_std": float(np.std(finals)),
                      "success_rate": [r["evaluation"]["success_rate"] for r in rs],
                      "mean_force_n": [r["evaluation"]["mean_force_n"] for r in rs]}
    data = {"group": cfg.group, "target": target, "source": cuboid, "gains": gains, "curves": curves,
            "summary": summary, "runs": runs, "settings": {"ddpg": cfg.ddpg.as_dict(), "seeds": cfg.seeds}}
    _write(cfg, "fig6", data)
    _plot_curves(Path(cfg.results_dir) / f"fig6_{cfg.group}.png", curves,
                 f"Fig. 6 ({cfg.group}): transfer from the cuboid, target gains ETCL / x0.5 / x2",
                 cfg.ddpg.warmup_episodes)
    return data


def _similarities(cfg: ExperimentConfig, sources: list[str]) -> list[dict]:
    target, _, _ = _labels(cfg.group)
    jobs = [_job(cfg, "similarity", "wdpd", s, sources) for s in range(cfg.seeds)]
    return _pool_map(_similarity_job, jobs, cfg.workers, f"similarity {cfg.group}")


def _plot_fig7(path: Path, sims: list[SimilarityResult], title: str) -> None:
    """Left: seed 0's weights W_i^j with their bootstrap interval; right: total Sim per source, one dot per seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = sims[0]
    w = first.weight_matrix()
    lo_hi = np.asarray(first.intervals.get("weights", []), float)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 0.6 * len(first.sources) + 2.0),
                                  gridspec_kw={"width_ratios": [3, 2]})
    im = ax.imshow(w, cmap="viridis", vmin=0, vmax=max(1e-9, w.max()))
    ax.set_xticks(range(len(first.dimensions)), first.dimensions)
    ax.set_yticks(range(len(first.sources)), first.sources)
    for i in range(w.shape[0]):
        for j in range(w.shape[1]):
            text = f"{w[i, j]:.2f}" + (f"\n[{lo_hi[i, j, 0]:.2f}, {lo_hi[i, j, 1]:.2f}]" if lo_hi.size else "")
            ax.text(j, i, text, ha="center", va="center", color="w", fontsize=7)
    fig.colorbar(im, ax=ax)
    ax.set_title("W_i^j, seed 0 (90 % bootstrap interval)", fontsize=9)
    totals = np.array([np.asarray(s.similarity).sum(axis=1) for s in sims])  # seeds x sources
    for k in range(totals.shape[1]):
        ax2.scatter(np.full(totals.shape[0], k), totals[:, k], s=18, alpha=0.7)
        ax2.hlines(totals[:, k].mean(), k - 0.3, k + 0.3, color="k")
    ax2.set_xticks(range(len(first.sources)), first.sources, rotation=20, ha="right")
    ax2.set_ylabel("total similarity sum_j Sim_i^j")
    ax2.set_title(f"total Sim per source, {len(sims)} seeds (line: mean)", fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def source_and_seed_spread(sims: list[dict]) -> dict:
    """Step 9's separation measure: the spread of total Sim between sources (std over sources of the
    seed-mean) against the spread between seeds (mean over sources of the std over seeds).

    `between_seeds_std` is the measure fixed before the first run; `between_seeds_std_centred` first
    removes each seed's mean over the sources: a seed's starts shift every source's Sim alike (common
    random numbers), and eq. 20 only sees the differences between sources, so the centred ratio is the
    one that says whether the weights' order is the sources' or the seed's."""
    totals = np.array([np.asarray(s["similarity"]).sum(axis=1) for s in sims])  # seeds x sources
    between_sources = float(totals.mean(axis=0).std())
    several = len(sims) > 1
    between_seeds = float(totals.std(axis=0).mean()) if several else None
    centred = float((totals - totals.mean(axis=1, keepdims=True)).std(axis=0).mean()) if several else None
    ranks = np.argsort(np.argsort(-totals, axis=1), axis=1) + 1
    return {"total_similarity": totals.tolist(), "between_sources_std": between_sources,
            "between_seeds_std": between_seeds, "ratio": between_sources / between_seeds if between_seeds else None,
            "between_seeds_std_centred": centred, "ratio_centred": between_sources / centred if centred else None,
            "rank_per_seed": ranks.tolist()}


def without_per_start(sim: dict) -> dict:
    """A similarity record without its per-start values (fig8 keeps the matrices; fig7's JSON holds the rest)."""
    return {k: v for k, v in sim.items() if k != "per_start"}


def _write_fig7(cfg: ExperimentConfig, target: int, labels: list[int], sims: list[dict]) -> dict:
    first = SimilarityResult.from_dict(sims[0])
    data = {"group": cfg.group, "target": target, "sources": labels, "per_seed": sims,
            "mean_weights": np.mean([s["weights"] for s in sims], axis=0).tolist(),
            "per_source_weights": first.reweighted("per_source").weights,
            "spread": source_and_seed_spread(sims)}
    _write(cfg, "fig7", data)
    _plot_fig7(Path(cfg.results_dir) / f"fig7_{cfg.group}.png", [SimilarityResult.from_dict(s) for s in sims],
               f"Fig. 7 ({cfg.group}): dimensional similarity of the sources to the target")
    return data


def fig7(cfg: ExperimentConfig) -> dict:
    target, _, labels = _labels(cfg.group)
    return _write_fig7(cfg, target, labels, _similarities(cfg, _sources(cfg, labels)))


def _methods(cfg: ExperimentConfig) -> list[str]:
    """fig8's methods in METHODS order: the chosen ones, direct always (the others are measured against it)."""
    return [m for m in METHODS if m in cfg.methods or m == "direct"]


def fig8_step8(cfg: ExperimentConfig) -> dict:
    target, _, labels = _labels(cfg.group)
    sources = _sources(cfg, labels)
    sims = _similarities(cfg, sources)
    _write_fig7(cfg, target, labels, sims)  # the same Algorithm 1 runs as fig7's: written once, not run twice
    methods = _methods(cfg)
    jobs = [_job(cfg, f"fig8_{m}", m, s, sources, similarity=sims[s] if m in ("wdpd", "most", "least") else None)
            for m in methods for s in range(cfg.seeds)]
    runs = _pool_map(_transfer_job, jobs, cfg.workers, f"fig8 {cfg.group}")
    curves, summary, headline = summarise_fig8(runs, cfg.ddpg.warmup_episodes)
    constants = target_constant_baselines(cfg, target)
    data = {"group": cfg.group, "target": target, "sources": labels, "headline": headline, "summary": summary,
            "constant_baselines": constants, "adaptive_vs_constant": adaptive_vs_constant(runs, constants),
            "curves": curves, "similarity": [without_per_start(s) for s in sims], "runs": runs,
            "settings": {"ddpg": cfg.ddpg.as_dict(), "similarity": asdict(cfg.similarity), "seeds": cfg.seeds}}
    _write(cfg, "fig8_step8", data)
    _plot_curves(Path(cfg.results_dir) / f"fig8_step8_{cfg.group}.png", curves,
                 f"Fig. 8 ({cfg.group}): five methods, mean +- std over {cfg.seeds} seeds", cfg.ddpg.warmup_episodes)
    return data


def target_constant_baselines(cfg: ExperimentConfig, target: int) -> dict:
    """Step 8's constant controllers (ETCL gains and the best constant scale) on the evaluation's starts."""
    from app.learning.envs import etcl_gains, peg_in_hole
    from app.learning.evaluation import constant_baselines, evaluate_policy
    from app.presets import preset

    obj = preset(cfg.group, target).assembly.spec.model_dump(mode="json")
    gains = etcl_gains(cfg.group, target)
    env_for = lambda g: peg_in_hole(obj, g)  # noqa: E731
    etcl = evaluate_policy(env_for(gains), None, cfg.eval_starts)
    return constant_baselines(env_for, gains, cfg.eval_starts, etcl)["baselines"]


def adaptive_vs_constant(runs: list[dict], constants: dict) -> dict:
    """Each learned run's evaluation return against the best constant's on the same starts, by seed."""
    best = constants["best_constant"]["mean_return"]
    out = {}
    for m in sorted({r["method"] for r in runs}):
        rs = sorted((r for r in runs if r["method"] == m), key=lambda r: r["seed"])
        diff = [r["evaluation"]["mean_return"] - best for r in rs]
        out[m] = {"seeds": [r["seed"] for r in rs], "minus_best_constant": diff, "mean": float(np.mean(diff)),
                  "wins": int(sum(d > 0 for d in diff)), "of": len(diff)}
    return {"best_constant_scale": constants["best_constant"]["gain_scale"], "best_constant_return": best, "by_method": out}


def _ratio(num: int | None, den: int | None) -> float | None:
    return num / den if num and den else None


def summarise_fig8(runs: list[dict], warmup: int) -> tuple[dict, dict, dict]:
    """Curves, per-method summary and headline of fig8 from its runs (also usable on a saved fig8 JSON).

    Three readings of "episodes to threshold" (trailing mean of 10): the issue's (`threshold` =
    direct final - 10 % of |direct final|, any window), the same threshold counted only over windows after
    the warm-up (`_after_warmup`), and the direct agent's final return itself after the warm-up
    (`_to_direct_final`): with these rewards the random warm-up already reaches the issue's threshold.
    """
    by_method = {m: [r for r in runs if r["method"] == m] for m in METHODS if any(r["method"] == m for r in runs)}
    curves = {m: _curve_stats(rs) for m, rs in by_method.items()}
    direct_final = float(np.mean([final_return(r["returns"]) for r in by_method["direct"]]))
    thr = threshold_of(direct_final)
    summary = {}
    for m, rs in by_method.items():
        mean = _mean_returns(rs)
        summary[m] = {
            "episodes_to_threshold_mean_curve": episodes_to_threshold(mean, thr),
            "episodes_to_threshold_per_seed": [episodes_to_threshold(r["returns"], thr) for r in rs],
            "episodes_to_threshold_after_warmup_mean_curve": episodes_to_threshold(mean, thr, after=warmup),
            "episodes_to_threshold_after_warmup_per_seed": [episodes_to_threshold(r["returns"], thr, after=warmup)
                                                            for r in rs],
            "episodes_to_direct_final_mean_curve": episodes_to_threshold(mean, direct_final, after=warmup),
            "episodes_to_direct_final_per_seed": [episodes_to_threshold(r["returns"], direct_final, after=warmup)
                                                  for r in rs],
            "final_return_mean": float(np.mean([final_return(r["returns"]) for r in rs])),
            "final_return_std": float(np.std([final_return(r["returns"]) for r in rs])),
            "eval_return": [r["evaluation"]["mean_return"] for r in rs],
            "success_rate": [r["evaluation"]["success_rate"] for r in rs],
            "mean_force_n": [r["evaluation"]["mean_force_n"] for r in rs],
            "wall_s": [r["wall_s"] for r in rs],
        }
    sd, sw = summary["direct"], summary["wdpd"]
    # step 8's reading: 80 % of the way from the warm-up's mean return to the direct agent's final
    # return, counted per run after the warm-up; the ratio of the per-seed medians
    warm = float(np.mean([np.mean(r["returns"][:warmup]) for r in by_method["direct"]])) if warmup else float("nan")
    thr80 = warm + 0.8 * (direct_final - warm)
    per_run = {m: [episodes_to_threshold(r["returns"], thr80, after=warmup) for r in rs] for m, rs in by_method.items()}

    def median(v: list) -> float | None:  # a run that never reaches it counts as its whole budget + 1
        vals = [x if x is not None else len(by_method["direct"][0]["returns"]) + 1 for x in v]
        return float(np.median(vals)) if vals else None

    step8 = {"warmup_mean_return": warm, "threshold": thr80, "episodes_per_run": per_run,
             "median": {m: median(v) for m, v in per_run.items()}}
    step8["ratio_direct_over_wdpd"] = (step8["median"]["direct"] / step8["median"]["wdpd"]
                                       if step8["median"]["direct"] and step8["median"]["wdpd"] else None)
    headline = {
        "step8_threshold_80": step8,
        "threshold": thr, "direct_final_return": direct_final,
        "episodes_direct": sd["episodes_to_threshold_mean_curve"],
        "episodes_wdpd": sw["episodes_to_threshold_mean_curve"],
        "ratio_direct_over_wdpd": _ratio(sd["episodes_to_threshold_mean_curve"],
                                         sw["episodes_to_threshold_mean_curve"]),
        "ratio_direct_over_wdpd_after_warmup": _ratio(sd["episodes_to_threshold_after_warmup_mean_curve"],
                                                      sw["episodes_to_threshold_after_warmup_mean_curve"]),
        "ratio_direct_over_wdpd_to_direct_final": _ratio(sd["episodes_to_direct_final_mean_curve"],
                                                         sw["episodes_to_direct_final_mean_curve"]),
        "wdpd_final_ge_direct": sw["final_return_mean"] >= direct_final,
        "wdpd_success_rate_mean": float(np.mean(sw["success_rate"])),
    }
    return curves, summary, headline


def _mean_returns(runs: list[dict]) -> list[float]:
    return np.mean([r["returns"] for r in runs], axis=0).tolist()


def fig9(cfg: ExperimentConfig) -> dict:
    """Testing (needs fig8-step8's agents of seed 0 under runs_dir)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from app.learning.agent import load_agent
    from app.learning.envs import peg_in_hole
    from app.learning.evaluation import evaluate_policy
    from app.learning.seeding import evaluation_seed
    from app.presets import preset

    target, _, _ = _labels(cfg.group)
    obj = preset(cfg.group, target).assembly.spec.model_dump(mode="json")
    from app.learning.envs import etcl_gains

    etcl = etcl_gains(cfg.group, target)
    controllers: dict[str, tuple[float, object]] = {  # gains as a multiple of ETCL's, policy
        "constant small (ETCL x0.5)": (0.5, None),
        "constant large (ETCL x2)": (2.0, None),
    }
    for m in ("direct", "wdpd", "equal"):
        d = Path(cfg.runs_dir) / cfg.group / f"fig8_{m}" / "seed0"
        if m in _methods(cfg):
            controllers[m] = (1.0, load_agent(d).act)
    results, traces = {}, {}
    for name, (factor, policy) in controllers.items():
        gains = etcl.scaled(factor)
        env_fn = peg_in_hole(obj, gains)
        results[name] = evaluate_policy(env_fn, policy, cfg.eval_starts)
        env = env_fn()
        obs, _ = env.reset(seed=evaluation_seed(0))
        tr = {"force": [], "moment": [], "gain_scale": [], "tcp": []}
        done = False
        while not done:
            a = np.zeros(6, np.float32) if policy is None else np.asarray(policy(obs), np.float32)
            obs, _, term, trunc, info = env.step(a)
            w = np.asarray(info["contact_wrench"], float)
            tr["force"].append(w[:3].tolist())
            tr["moment"].append(w[3:].tolist())
            tr["gain_scale"].append((factor * (1.0 + a)).tolist())  # K_eff / K_ETCL
            tr["tcp"].append(np.asarray(info["p"], float).tolist())
            done = term or trunc
        env.close()
        traces[name] = tr
    fig, axes = plt.subplots(3, len(traces), figsize=(3.2 * len(traces), 7), sharex="col")
    for c, (name, tr) in enumerate(traces.items()):
        t = np.arange(len(tr["force"]))
        axes[0, c].plot(t, np.array(tr["force"]))
        axes[0, c].set_title(name, fontsize=8)
        axes[1, c].plot(t, np.array(tr["moment"]))
        axes[2, c].plot(t, np.array(tr["gain_scale"]), label=["x", "y", "z", "alpha", "beta", "gamma"])
        axes[2, c].set_xlabel("control step")
    axes[0, 0].legend(["x", "y", "z"], fontsize=7)
    axes[1, 0].legend(["x", "y", "z"], fontsize=7)
    axes[2, 0].legend(fontsize=7, ncol=2)
    axes[0, 0].set_ylabel("contact F (N), {A}")
    axes[1, 0].set_ylabel("contact M (N m), {A}")
    axes[2, 0].set_ylabel("K_eff / K_ETCL")
    fig.tight_layout()
    fig.savefig(Path(cfg.results_dir) / f"fig9_{cfg.group}.png", dpi=100)
    plt.close(fig)
    data = {"group": cfg.group, "target": target, "evaluation": results, "traces": traces}
    _write(cfg, "fig9", data)
    return data


EXPERIMENTS = {"fig6": fig6, "fig7": fig7, "fig8-step8": fig8_step8, "fig9": fig9}
