"""Robust evaluation (step 17): candidate controllers on a grid of cell scenarios, fixed before the runs.

Every candidate (a constant scale of the declared gains, or a gain schedule) runs on every scenario of the
grid (`app.sim.cell.scenario_grid`) on the same held-out starts: start k of every (candidate, scenario) cell
resets with `evaluation_seed(first_start + k)`, and the env draws the start pose and then the sensor's noise
from that seed's generator, six normals every period, so every candidate meets the same start and the same
noise sequence in a scenario (common random numbers; the paired differences need nothing else).

Per (candidate, scenario) cell (`cell_summary`): mean return, successes with a Wilson 95 % interval, mean
and worst peak contact force, insertions whose peak passes the part's force rating, and the paired
difference to the best constant with its 90 % bootstrap interval (`evaluation.paired_difference`).

The robust score (`ROBUST_SCORE_RULE`; docs/method.md, "Step 17: the cell model", "Robust evaluation"),
written before any run: the mean over scenarios of the relative gain over the best constant; a candidate is
vetoed (not eligible to ship) when on any scenario its paired 90 % interval lies below zero, its peak passes
the force rating on a scenario where the best constant's never does, or its success's Wilson interval lies
wholly below the best constant's.

Records resume: each finished cell is one JSON line of `records_path` (after a header naming the plan's
digest), written as the cell finishes; a rerun after a kill reads them back and runs only the cells that are
missing, so a kill loses at most the scenarios in progress. Episodes run on a spawned pool (one scenario's
candidates a task, so each worker builds that scenario's scene once), through the same `run_one` the
schedule search and the cluster's workers run.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from app.learning.evaluation import paired_difference, terminate_pool
from app.learning.seeding import evaluation_seed

FORMAT = "refit-robust-records/1"
#: the part's force rating when the object names none [N]: the most a contact may push on the parts
DEFAULT_FORCE_RATING_N = 10.0
#: the name of the candidate every other is compared with
BEST_CONSTANT = "best_constant"
#: the robust score and its vetoes, as the results state it
ROBUST_SCORE_RULE = (
    "score: the mean over the grid's scenarios of the relative gain over the best constant (paired mean return "
    "difference / |best constant's mean return|, same starts and noise); vetoed (not eligible to ship) when, on any "
    "scenario, the paired 90 % bootstrap interval of the return difference lies wholly below zero, or the candidate's "
    "peak contact force passes the force rating on some start where the best constant's passes it on none, or its "
    "success's Wilson 95 % interval lies wholly below the best constant's; the robust champion is the eligible "
    "candidate with the highest score (the best constant is always eligible)")
#: z of a two-sided 95 % normal interval
Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (Wilson 1927): good at 0 and n successes, where
    the normal interval collapses to a point."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass(frozen=True)
class RobustConfig:
    """How the robust evaluation runs (part of the plan: records of another config are not resumed)."""

    starts: int = 24
    """Held-out starts per (candidate, scenario) cell."""
    first_start: int = 1000
    """Index of the first start in the evaluation's seed range (`evaluation_seed`): past the job's 100
    evaluation starts and step 8's 10 best-constant starts, so no candidate was chosen on them."""
    force_rating_n: float = DEFAULT_FORCE_RATING_N
    """The part's force rating [N]: an insertion whose peak true contact force passes it counts as above."""
    resamples: int = 2000
    """Bootstrap resamples of the paired difference's interval."""

    def __post_init__(self) -> None:
        if not 1 <= int(self.starts) <= 10_000:
            raise ValueError("starts: 1 to 10000")
        if not (math.isfinite(self.force_rating_n) and self.force_rating_n > 0):
            raise ValueError("force_rating_n: a positive number of newtons")

    def seeds(self) -> list[int]:
        return [evaluation_seed(self.first_start + k) for k in range(self.starts)]

    def to_dict(self) -> dict:
        return asdict(self)


Candidate = Any  # a float (a constant scale of the declared gains) or a GainSchedule dict


def encode_candidate(value: Any) -> float | dict:
    """A candidate as JSON: a number is a constant scale of the gains, a `GainSchedule` (or its dict) a schedule."""
    from app.control.schedule import GainSchedule

    if isinstance(value, GainSchedule):
        return value.to_dict()
    if isinstance(value, dict):
        return GainSchedule.from_dict(value).to_dict()  # checked now, not in a worker
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"candidate: a positive gain scale or a gain schedule, got {value!r}")
    return float(value)


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def run_scenario_cells(task: dict) -> dict[str, list[dict]]:
    """One scenario's cells: each candidate's episodes on the scenario's env (built once in this process,
    `cached_env`), each episode `run_one` as the search runs it, with the MuJoCo warnings it raised.
    task: {"env_spec", "candidates": [[name, encoded], ...], "seeds"}."""
    from app.learning.schedule_episodes import cached_env, decode_schedule, run_one

    spec = task["env_spec"]
    env = cached_env(spec["assembly"], spec.get("gains"), spec.get("config"))
    out = {}
    for name, enc in task["candidates"]:
        schedule, records = decode_schedule(enc), []
        for seed in task["seeds"]:
            rec = run_one(env, schedule, int(seed))  # the search's and the cluster's episode, unchanged
            warnings = env.plant.warnings()  # MuJoCo's counters, cleared by every reset
            if warnings:
                rec["mujoco_warnings"] = warnings
            records.append(rec)
        out[name] = records
    return out


def _run_in_pool(task: dict) -> dict[str, list[dict]]:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return run_scenario_cells(task)


# ------------------------------------------------------------------------------------------------ records


class RecordsError(ValueError):
    """A records file that is not this plan's (another object, grid, candidate set or config)."""


def read_records(path: Path, plan_digest: str) -> dict[tuple[str, str], list[dict]]:
    """The finished cells of `path` ((candidate, scenario) -> episode records); a partial last line (a kill
    mid-write) is cut off the file. An absent file is an empty one; another plan's file is refused."""
    if not path.exists():
        return {}
    raw = path.read_bytes()
    if raw and not raw.endswith(b"\n"):
        raw = raw[: raw.rfind(b"\n") + 1]
        with open(path, "r+b") as f:
            f.truncate(len(raw))
    lines = raw.decode().splitlines()
    if not lines:
        return {}
    head = json.loads(lines[0])
    if head.get("format") != FORMAT or head.get("plan") != plan_digest:
        raise RecordsError(f"{path}: the records of another plan (object, gains, environment, scenarios, candidates or "
                           "config differ); give another records file or delete this one")
    out = {}
    for line in lines[1:]:
        rec = json.loads(line)
        out[(rec["candidate"], rec["scenario"])] = rec["episodes"]
    return out


def _append(path: Path, lines: Sequence[dict]) -> None:
    with open(path, "a") as f:
        for rec in lines:
            f.write(json.dumps(rec, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


# ------------------------------------------------------------------------------------------------ summaries


def cell_summary(episodes: list[dict], best: list[dict] | None, cfg: RobustConfig) -> dict:
    """Mean return, success (Wilson 95 %), mean and worst peak force, starts above the force rating, and the
    paired difference to the best constant's episodes `best` (same seeds, in order)."""
    ret = [e["return"] for e in episodes]
    peaks = [e["peak_force_n"] for e in episodes]
    succ = [bool(e["success"]) for e in episodes]
    k, n = sum(succ), len(succ)
    out = {
        "starts": n,
        "mean_return": float(np.mean(ret)),
        "successes": k,
        "success_rate": k / n,
        "success_wilson95": list(wilson_interval(k, n)),
        "mean_peak_force_n": float(np.mean(peaks)),
        "worst_peak_force_n": float(np.max(peaks)),
        "above_force_rating": int(sum(p > cfg.force_rating_n for p in peaks)),
        "failures": int(sum(bool(e.get("failure")) for e in episodes)),
        "episodes_with_mujoco_warnings": int(sum(bool(e.get("mujoco_warnings")) for e in episodes)),
        "mean_steps": float(np.mean([e["steps"] for e in episodes])),
        "per_start": {"seed": [e["seed"] for e in episodes], "return": ret, "peak_force_n": peaks, "success": succ},
    }
    if best is not None:
        if [e["seed"] for e in best] != out["per_start"]["seed"]:
            raise ValueError("paired difference: the best constant ran other starts")
        out["vs_best_constant"] = paired_difference({"per_start": {"return": ret}},
                                                    {"per_start": {"return": [e["return"] for e in best]}},
                                                    resamples=cfg.resamples)
    return out


def robust_score(cells: dict[str, dict], best_cells: dict[str, dict]) -> dict:
    """The score and vetoes of one candidate (`ROBUST_SCORE_RULE`) from its cells and the best constant's,
    by scenario name."""
    gains, vetoes = {}, []
    for name, c in cells.items():
        b = best_cells[name]
        diff = c["vs_best_constant"]
        gains[name] = diff["relative"] if diff["relative"] is not None else 0.0
        if diff["interval_90"][1] < 0:
            vetoes.append({"scenario": name, "reason": "worse than the best constant beyond its 90 % interval"})
        if c["above_force_rating"] > 0 and b["above_force_rating"] == 0:
            vetoes.append({"scenario": name, "reason": f"passes the force rating on {c['above_force_rating']} starts, "
                                                       "the best constant on none"})
        if c["success_wilson95"][1] < b["success_wilson95"][0]:
            vetoes.append({"scenario": name, "reason": "succeeds less than the best constant beyond the Wilson intervals"})
    values = list(gains.values())
    return {"score": float(np.mean(values)), "worst_gain": float(min(values)),
            "worst_scenario": min(gains, key=gains.get), "gain_by_scenario": gains,
            "nominal_gain": gains.get("nominal"), "vetoes": vetoes, "eligible": not vetoes}


# ------------------------------------------------------------------------------------------------ the run


def robust_evaluation(assembly: Any, candidates: dict[str, Any], scenarios: Sequence[Any], *,
                      gains: Any = None, env_config: Any = None, config: RobustConfig = RobustConfig(),
                      processes: int = 2, records_path: str | Path | None = None,
                      on_cell: Callable[[int, int], None] | None = None, check: Callable[[], None] | None = None,
                      run_cells: Callable[[dict], dict[str, list[dict]]] | None = None) -> dict:
    """Every candidate on every scenario on the same starts; per-cell summaries and each candidate's robust
    score. `candidates`: name -> a constant scale of the declared gains or a gain schedule; one must be named
    `best_constant`. `scenarios`: `CellScenario`s (a grid). `gains`: the declared base gains (default ETCL of
    the object); `env_config`: the declared environment. `records_path`: the JSON-lines records to resume
    from and append to. `on_cell(done, total)` as cells finish (counting resumed ones); `check()` raises to
    stop (a job's cancel); `run_cells` replaces the episode runner (tests)."""
    from app.sim.cell import CellScenario, apply_scenario, declared_gains
    from app.sim.env import EnvConfig

    if BEST_CONSTANT not in candidates:
        raise ValueError(f"candidates: one must be named {BEST_CONSTANT!r} (the comparison)")
    scenarios = [s if isinstance(s, CellScenario) else CellScenario.from_dict(s) for s in scenarios]
    names = [s.name for s in scenarios]
    if len(set(names)) != len(names):
        raise ValueError("scenarios: names must be unique")
    from app.control.geometry import load_assembly_object

    declared = load_assembly_object(assembly)
    cfg_env = env_config if isinstance(env_config, EnvConfig) else (EnvConfig.from_dict(env_config) if env_config else EnvConfig())
    base = declared_gains(declared) if gains is None else gains
    encoded = {name: encode_candidate(v) for name, v in candidates.items()}
    sims = {s.name: apply_scenario(declared, cfg_env, s, base) for s in scenarios}
    seeds = config.seeds()
    plan = {"object": declared.to_dict(), "gains": sims[names[0]].gains.as_dict(), "environment": cfg_env.to_dict(),
            "scenarios": [s.to_dict() for s in scenarios], "candidates": encoded, "config": config.to_dict()}
    # the true cells themselves too: records of a scenario simulated otherwise (another cell model) are not resumed
    digest = _digest({**plan, "true_cells": {name: sim.env_spec() for name, sim in sims.items()}})
    path = Path(records_path) if records_path is not None else None
    done: dict[tuple[str, str], list[dict]] = read_records(path, digest) if path is not None else {}
    if path is not None and (not path.exists() or path.stat().st_size == 0):  # a kill before the header
        path.parent.mkdir(parents=True, exist_ok=True)
        _append(path, [{"format": FORMAT, "plan": digest}])
    total = len(scenarios) * len(encoded)
    resumed = sum(1 for k in done if k[1] in sims and k[0] in encoded)
    tasks = []
    for s in scenarios:
        todo = [[c, encoded[c]] for c in encoded if (c, s.name) not in done]
        if todo:
            tasks.append({"scenario": s.name, "env_spec": sims[s.name].env_spec(), "candidates": todo, "seeds": seeds})
    ran: list[tuple[str, str]] = []

    def finish(task: dict, result: dict[str, list[dict]]) -> None:
        lines = [{"candidate": c, "scenario": task["scenario"], "episodes": result[c]} for c, _ in task["candidates"]]
        if path is not None:
            _append(path, lines)
        for rec in lines:
            done[(rec["candidate"], rec["scenario"])] = rec["episodes"]
            ran.append((rec["candidate"], rec["scenario"]))
        if on_cell is not None:
            on_cell(len(done), total)

    if on_cell is not None:
        on_cell(resumed, total)
    t0 = time.monotonic()
    runner = run_cells or run_scenario_cells
    if processes <= 1 or len(tasks) <= 1 or run_cells is not None:
        for task in tasks:
            finish(task, runner(task))
            if check is not None:
                check()
    else:
        _run_pool(tasks, processes, finish, check)
    wall = time.monotonic() - t0

    cells: dict[str, dict[str, dict]] = {c: {} for c in encoded}
    for s in names:
        best = done[(BEST_CONSTANT, s)]
        for c in encoded:
            cells[c][s] = cell_summary(done[(c, s)], best, config)
    robust = {c: robust_score(cells[c], cells[BEST_CONSTANT]) for c in encoded}
    eligible = [c for c in encoded if robust[c]["eligible"]]
    champion = max(eligible, key=lambda c: (robust[c]["score"], c == BEST_CONSTANT))
    return {
        "about": "robust evaluation (app/learning/robust_evaluation.py): candidates x cell scenarios on the same starts",
        "plan_digest": digest,
        "object": declared.name,
        "object_spec": plan["object"],
        "gains": plan["gains"],
        "environment": plan["environment"],
        "config": config.to_dict(),
        "seeds": seeds,
        "scenarios": [s.describe(declared, cfg_env) for s in scenarios],
        "candidates": encoded,
        "cells": cells,
        "robust": robust,
        "score_rule": ROBUST_SCORE_RULE,
        "robust_champion": champion,
        "episodes": len(scenarios) * len(encoded) * len(seeds),
        "episodes_run": len(ran) * len(seeds),
        "cells_resumed": resumed,
        "cells_run": ran,
        "wall_s": wall,
    }


def _run_pool(tasks: list[dict], processes: int, finish: Callable[[dict, dict], None],
              check: Callable[[], None] | None) -> None:
    """The tasks over a spawned pool of `processes`, each result handed to `finish` as it arrives (so its
    record is written then); on an error or a cancel the pool's processes are ended (as
    `evaluation.evaluate_concurrently` does)."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    pool = ProcessPoolExecutor(min(processes, len(tasks)), mp_context=multiprocessing.get_context("spawn"))
    try:
        futures = {pool.submit(_run_in_pool, t): t for t in tasks}
        pending = set(futures)
        while pending:
            ready, pending = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
            for f in ready:
                finish(futures[f], f.result())
            if check is not None:
                check()
    except BaseException:
        terminate_pool(pool)
        raise
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


# ------------------------------------------------------------------------------------------------ display


def gain_table(result: dict) -> list[dict]:
    """Rows of (scenario, candidate): the gain over the best constant with its interval, success, peaks."""
    rows = []
    for s in [d["name"] for d in result["scenarios"]]:
        best = result["cells"][BEST_CONSTANT][s]
        for c, cells in result["cells"].items():
            cell = cells[s]
            d = cell["vs_best_constant"]
            ref = abs(best["mean_return"]) or 1.0
            rows.append({"scenario": s, "candidate": c, "mean_return": cell["mean_return"],
                         "gain": d["relative"], "gain_interval_90": [v / ref for v in d["interval_90"]],
                         "fraction_better": d["fraction_better"], "successes": cell["successes"],
                         "starts": cell["starts"], "mean_peak_force_n": cell["mean_peak_force_n"],
                         "worst_peak_force_n": cell["worst_peak_force_n"],
                         "above_force_rating": cell["above_force_rating"]})
    return rows


def plot_heatmap(result: dict, path: str | Path, clip: float = 1.0) -> None:
    """Scenario x candidate heatmap of the gain over the best constant (colour clipped at +-`clip`, the
    number written in each cell; a vetoing cell is framed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    scen = [d["name"] for d in result["scenarios"]]
    cands = [c for c in result["cells"] if c != BEST_CONSTANT]
    g = np.array([[result["cells"][c][s]["vs_best_constant"]["relative"] or 0.0 for c in cands] for s in scen])
    fig, ax = plt.subplots(figsize=(3.2 + 1.9 * len(cands), 1.8 + 0.42 * len(scen)))
    im = ax.imshow(np.clip(g, -clip, clip), cmap="RdBu", vmin=-clip, vmax=clip, aspect="auto")
    ax.set_xticks(range(len(cands)), cands)
    ax.set_yticks(range(len(scen)), scen)
    vetoed = {(v["scenario"], c) for c in cands for v in result["robust"][c]["vetoes"]}
    for i, s in enumerate(scen):
        for j, c in enumerate(cands):
            cell = result["cells"][c][s]
            ax.text(j, i, f"{100 * g[i, j]:+.0f} %\n{cell['mean_peak_force_n']:.1f} N",
                    ha="center", va="center", fontsize=7, color="black" if abs(g[i, j]) < 0.6 * clip else "white")
            if (s, c) in vetoed:
                ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, lw=2, ec="black"))
    score = ", ".join(f"{c} {100 * result['robust'][c]['score']:+.0f} %{'' if result['robust'][c]['eligible'] else ' (vetoed)'}"
                      for c in cands)
    ax.set_title(f"{result['object']}: gain over the best constant per scenario\n(mean peak force; framed: a veto)"
                 f"\nrobust score: {score}", fontsize=8)
    bar = fig.colorbar(im, ax=ax, format=matplotlib.ticker.PercentFormatter(1.0), fraction=0.06, pad=0.03)
    bar.set_label(f"gain (colour clipped at +-{100 * clip:.0f} %)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
