"""Episodic search of a bounded gain schedule (step 14): a constant scan, then CMA-ES.

    scan = constant_scan(run, ScanConfig())           # best constant scale and the stable limit
    res = search_schedule(run, ScheduleSearchConfig(episodes=960, seed=0), scan=scan)
    res.schedule                                       # a GainSchedule inside the stable bounds

1. The constant scan (also the job's "best constant"): scales of the ETCL gains on a geometric grid
   (x1/8 to x2 by sqrt 2) on `ScanConfig.starts` seeded starts, extended downwards while the best
   scale is the smallest tried, so that the best constant is inside the range searched. The same
   episodes give the object's whole-insertion stability limit with the insertion tuner's criterion
   (`app.sim.tuner.tune_insertion`): the largest scale, going up, at which every start inserts and
   holds and the hold's RMS contact force grows at most `growth` times when the scale doubles.
2. CMA-ES (pycma) over the schedule's eight parameters, normalised to [0, 1] (scales, threshold and
   width on log axes), started at the best constant. Every candidate of a generation runs on the same
   starts (common random numbers: the comparison within a generation sees the candidates, not the
   starts), a new set each generation, all from `search_seed`, disjoint from the evaluation's starts.
   The objective sees the tail: (1 - w) mean + w CVaR_q (the mean of the worst q of the starts). Why
   CVaR and not a chatter penalty: the tail that made a transferred schedule lose was starts that
   chatter in the hold or fail, and both already cost return; CVaR weights exactly those starts with no
   new coefficient in the reward's units.
3. The result is CMA-ES's distribution mean after the last generation (not the best single candidate,
   whose score on 8 starts is the luckiest of many noisy draws).

Checkpoints are JSON (no pickle): the scan's returns and each generation's fitness. A resumed search
replays them through a fresh CMA-ES with the same seed (its sampling draws from a generator of its
own), so it is bit-identical to one that was never interrupted.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from app.control.schedule import PARAMETERS, GainSchedule, ScheduleBounds
from app.learning.seeding import search_seed

CHECKPOINT = "schedule_search.json"


class EpisodeRunner(Protocol):
    """Runs seeded episodes of schedules on one object: `run(schedules, seeds)` returns, per schedule,
    a list of episode records {"return", "success", "peak_force_n", "end_force_rms_n"} in seed order."""

    def __call__(self, schedules: Sequence[GainSchedule | float], seeds: Sequence[int]) -> list[list[dict]]: ...


#: `on_generation(done_episodes, total_episodes, record)`; returning False cancels the search
OnGeneration = Callable[[int, int, dict], Any]


class SearchCancelled(RuntimeError):
    """The progress callback asked the search to stop (the checkpoint keeps what was done)."""


@dataclass(frozen=True)
class ScanConfig:
    """The constant scan: best constant scale and the object's stable limit."""

    starts: int = 16
    """Seeded starts per scale (the same for every scale)."""
    scales: tuple[float, ...] = tuple(2.0 ** (k / 2) for k in range(-6, 3))
    """Scales of the ETCL gains tried first (x1/8 ... x2 by sqrt 2)."""
    extend_below: int = 4
    """At most this many sqrt-2 steps added below the grid while the best is the smallest tried."""
    growth: float = 2.5
    """Stability: the hold's RMS contact force may grow at most this much when the scale doubles. The
    tuner's rule is 2 (a loop driven by the sensor's noise answers in proportion to its gain); 16 starts
    estimate the RMS within about 10 %, so a proportional loop reads 1.8-2.2 and 2 would call a stable
    scale unstable by chance (A5: x0.71 read 2.01), while a chattering loop reads 10-20x."""
    first_seed: int = 0
    """Index of the scan's first start in the search's seed range (`search_seed`)."""

    def seeds(self) -> list[int]:
        """The scan's starts (every scale runs the same ones)."""
        return [search_seed(self.first_seed + i) for i in range(self.starts)]

    def to_dict(self) -> dict:
        return {**asdict(self), "scales": list(self.scales)}


@dataclass(frozen=True)
class ScheduleSearchConfig:
    """CMA-ES over the schedule's parameters (module docstring)."""

    episodes: int = 960
    """Search budget in episodes (the constant scan's are counted apart, in `ScanConfig`)."""
    population: int = 8
    """Candidates per generation (CMA-ES's lambda)."""
    starts_per_candidate: int = 6
    """Seeded starts every candidate of a generation runs (common random numbers)."""
    sigma0: float = 0.2
    """CMA-ES's initial step size in the normalised [0, 1] parameter space."""
    cvar_fraction: float = 0.25
    """q: the worst fraction of a candidate's starts that the CVaR term averages."""
    cvar_weight: float = 0.5
    """w: the objective is (1 - w) mean + w CVaR_q of the candidate's returns."""
    seed: int = 0
    """Seeds CMA-ES's sampling and picks the search's starts."""

    def __post_init__(self) -> None:
        if self.population < 2:
            raise ValueError("population: at least 2")
        if self.starts_per_candidate < 1:
            raise ValueError("starts_per_candidate: at least 1")
        if not 0.0 < self.cvar_fraction <= 1.0:
            raise ValueError("cvar_fraction: in (0, 1]")
        if not 0.0 <= self.cvar_weight <= 1.0:
            raise ValueError("cvar_weight: in [0, 1]")
        if self.episodes < 0:
            raise ValueError("episodes: must be >= 0")

    @property
    def episodes_per_generation(self) -> int:
        return self.population * self.starts_per_candidate

    @property
    def generations(self) -> int:
        return self.episodes // self.episodes_per_generation

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class ScanResult:
    best_scale: float
    stable_limit: float
    rows: list[dict]
    starts: int
    episodes: int

    def bounds(self) -> ScheduleBounds:
        """The schedule's bounds for this object: scales up to the measured stable limit, and down far
        enough below the best constant for a free-motion scale to go lower still."""
        return ScheduleBounds(scale_min=min(0.05, self.best_scale / 4), scale_max=min(self.stable_limit, 2.0))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ScanResult":
        return cls(**d)


@dataclass
class SearchResult:
    schedule: GainSchedule
    scan: ScanResult
    generations: list[dict] = field(default_factory=list)
    episodes: int = 0
    wall_s: float = 0.0
    resumed_from_generation: int = 0

    def to_dict(self) -> dict:
        return {"schedule": self.schedule.to_dict(), "scan": self.scan.to_dict(), "generations": self.generations,
                "episodes": self.episodes, "scan_episodes": self.scan.episodes, "wall_s": self.wall_s,
                "resumed_from_generation": self.resumed_from_generation}


# ------------------------------------------------------------------------------------- objective


def cvar(returns: Sequence[float], fraction: float) -> float:
    """Mean of the worst `fraction` of the returns (at least one)."""
    r = np.sort(np.asarray(returns, dtype=float))
    return float(np.mean(r[: max(1, int(math.ceil(fraction * len(r))))]))


def objective(returns: Sequence[float], cfg: ScheduleSearchConfig) -> float:
    """What the search maximises for one candidate: (1 - w) mean + w CVaR_q."""
    return (1.0 - cfg.cvar_weight) * float(np.mean(returns)) + cfg.cvar_weight * cvar(returns, cfg.cvar_fraction)


# --------------------------------------------------------------------------------- the constant scan


def _stable_limit(rows: list[dict], growth: float) -> float:
    """Largest scale, going up, that succeeds on every start without force growth (tuner's rule); when
    none does, the smallest scale tried (the search may then only go lower, never above what failed)."""
    limit = None
    for r in sorted(rows, key=lambda r: r["scale"]):
        half = next((h for h in rows if math.isclose(2.0 * h["scale"], r["scale"], rel_tol=1e-9)), None)
        grows = half is not None and half["end_force_rms_n"] is not None and r["end_force_rms_n"] is not None and \
            r["end_force_rms_n"] > growth * half["end_force_rms_n"]
        ok = r["success_rate"] == 1.0 and r["end_force_rms_n"] is not None and not grows
        if ok:
            limit = r["scale"]
        elif limit is not None:
            break
    return float(limit if limit is not None else min(r["scale"] for r in rows))


def _row(scale: float, eps: list[dict]) -> dict:
    rms = [e["end_force_rms_n"] for e in eps]
    return {"scale": float(scale), "mean_return": float(np.mean([e["return"] for e in eps])),
            "success_rate": float(np.mean([e["success"] for e in eps])),
            # None when a start never reached full depth (JSON has no infinity; such a row is not stable)
            "end_force_rms_n": float(np.mean(rms)) if all(v is not None for v in rms) else None,
            "peak_force_n": float(np.mean([e["peak_force_n"] for e in eps]))}


def constant_scan(run: EpisodeRunner, cfg: ScanConfig = ScanConfig(),
                  on_progress: Callable[[int, int], Any] | None = None) -> ScanResult:
    """The best constant scale and the stable limit (module docstring, 1)."""
    seeds = cfg.seeds()
    scales = sorted(cfg.scales)
    rows = [_row(s, eps) for s, eps in zip(scales, run(scales, seeds))]
    done = len(scales) * cfg.starts
    if on_progress:
        on_progress(done, done)
    for _ in range(cfg.extend_below):
        best = max(rows, key=lambda r: r["mean_return"])
        if best["scale"] != min(r["scale"] for r in rows):
            break
        lower = best["scale"] / math.sqrt(2.0)
        rows.insert(0, _row(lower, run([lower], seeds)[0]))
        done += cfg.starts
    best = max(rows, key=lambda r: r["mean_return"])
    return ScanResult(best_scale=best["scale"], stable_limit=_stable_limit(rows, cfg.growth),
                      rows=rows, starts=cfg.starts, episodes=done)


# ---------------------------------------------------------------------------------- parameter space


class ParameterSpace:
    """[0, 1]^8 <-> schedule parameters: scales, threshold and width each on a log axis within bounds."""

    def __init__(self, bounds: ScheduleBounds):
        self.bounds = bounds
        lo, hi = bounds.low_high()
        self.log_lo, self.log_span = np.log(lo), np.log(hi) - np.log(lo)

    def to_schedule(self, u: np.ndarray) -> GainSchedule:
        u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        theta = np.exp(self.log_lo + u * self.log_span)
        lo, hi = self.bounds.low_high()
        return GainSchedule.from_vector(np.clip(theta, lo, hi), self.bounds)

    def to_unit(self, schedule: GainSchedule) -> np.ndarray:
        span = np.where(self.log_span > 0, self.log_span, 1.0)
        return np.clip((np.log(schedule.vector()) - self.log_lo) / span, 0.0, 1.0)


# ------------------------------------------------------------------------------------- the search


def _cma(x0: np.ndarray, cfg: ScheduleSearchConfig):
    import cma

    rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), 0x5C4ED]))
    opts = {"popsize": cfg.population, "bounds": [0.0, 1.0], "seed": float("nan"), "verbose": -9,
            "randn": lambda *shape: rng.standard_normal(shape), "CMA_diagonal": False,
            "tolfun": 0.0, "tolx": 0.0, "tolfunhist": 0.0, "tolflatfitness": 10**9, "tolstagnation": 10**9}
    return cma.CMAEvolutionStrategy(list(x0), cfg.sigma0, opts)


def _load_checkpoint(directory: Path | None, cfg: ScheduleSearchConfig) -> dict | None:
    if directory is None or not (directory / CHECKPOINT).is_file():
        return None
    state = json.loads((directory / CHECKPOINT).read_text())
    if state.get("config") != cfg.to_dict():
        raise ValueError(f"{directory / CHECKPOINT}: written by a search with other settings; remove it to start over")
    return state


def _save_checkpoint(directory: Path | None, state: dict) -> None:
    if directory is None:
        return
    directory.mkdir(parents=True, exist_ok=True)
    tmp = directory / (CHECKPOINT + ".tmp")
    tmp.write_text(json.dumps(state))
    os.replace(tmp, directory / CHECKPOINT)


def generation_seeds(cfg: ScheduleSearchConfig, scan_cfg: ScanConfig, generation: int) -> list[int]:
    """The starts of one generation: after the scan's, a fresh block per generation and seed."""
    base = scan_cfg.first_seed + scan_cfg.starts + 1_000_000 * (1 + int(cfg.seed)) + generation * cfg.starts_per_candidate
    return [search_seed(base + i) for i in range(cfg.starts_per_candidate)]


def search_schedule(run: EpisodeRunner, cfg: ScheduleSearchConfig = ScheduleSearchConfig(),
                    scan_cfg: ScanConfig = ScanConfig(), *, checkpoint_dir: str | Path | None = None,
                    on_generation: OnGeneration | None = None, scan: ScanResult | None = None,
                    start: GainSchedule | None = None) -> SearchResult:
    """The constant scan (unless `scan` is given), then CMA-ES from the best constant (module docstring),
    or from `start` (a warm start, e.g. the sources' mixture of `app.learning.schedule_transfer`; its
    spread is `cfg.sigma0`), clipped to the scan's bounds."""
    t0 = time.perf_counter()
    directory = Path(checkpoint_dir) if checkpoint_dir is not None else None
    state = _load_checkpoint(directory, cfg)
    if state is not None:
        scan = ScanResult.from_dict(state["scan"])
    elif scan is None:
        scan = constant_scan(run, scan_cfg)
    space = ParameterSpace(scan.bounds())
    if start is None:
        start = GainSchedule.constant(min(scan.best_scale, scan.bounds().scale_max), scan.bounds())
    x0 = space.to_unit(start)
    if state is not None and not np.allclose(state.get("start", x0), x0, rtol=0, atol=1e-12):
        raise ValueError(f"{directory / CHECKPOINT}: written by a search from another start; remove it to start over")
    state = state or {"config": cfg.to_dict(), "scan": scan.to_dict(), "start": [float(u) for u in x0],
                      "generations": []}
    _save_checkpoint(directory, state)
    es = _cma(x0, cfg)
    resumed = len(state["generations"])
    total = cfg.generations * cfg.episodes_per_generation
    for g in range(cfg.generations):
        candidates = es.ask()
        if g < resumed:  # replay: the same draws, the recorded fitness
            rec = state["generations"][g]
            if not np.allclose(np.asarray(candidates), np.asarray(rec["candidates"]), rtol=0, atol=1e-12):
                raise ValueError(f"{CHECKPOINT}: generation {g} does not replay (other code or library version)")
            es.tell(candidates, [-f for f in rec["fitness"]])
            continue
        schedules = [space.to_schedule(u) for u in candidates]
        episodes = run(schedules, generation_seeds(cfg, scan_cfg, g))
        returns = [[e["return"] for e in eps] for eps in episodes]
        fitness = [objective(r, cfg) for r in returns]
        es.tell(candidates, [-f for f in fitness])
        mean_schedule = space.to_schedule(es.result.xfavorite)
        rec = {"generation": g, "candidates": [list(map(float, u)) for u in candidates], "fitness": fitness,
               "mean_return": [float(np.mean(r)) for r in returns],
               "success_rate": [float(np.mean([e["success"] for e in eps])) for eps in episodes],
               "best_fitness": float(max(fitness)), "mean_parameters": mean_schedule.to_dict()["parameters"],
               "episodes_done": (g + 1) * cfg.episodes_per_generation}
        state["generations"].append(rec)
        _save_checkpoint(directory, state)
        if on_generation is not None and on_generation(rec["episodes_done"], total, rec) is False:
            raise SearchCancelled(f"cancelled after generation {g + 1} of {cfg.generations}")
    schedule = space.to_schedule(es.result.xfavorite) if cfg.generations else space.to_schedule(x0)
    return SearchResult(schedule=schedule, scan=scan, generations=state["generations"], episodes=total,
                        wall_s=time.perf_counter() - t0, resumed_from_generation=resumed)
