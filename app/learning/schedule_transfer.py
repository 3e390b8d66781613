"""Transfer of searched gain schedules from source objects to a new one (step 15).

    sources = [SourceSchedule("A1", schedule_a1, stable_limit=1.0), ...]
    weights = parameter_weights(W)                      # Algorithm 1's W (sources x 6 dimensions)
    start = mixture(sources, weights, target_scan.bounds(), target_scan.stable_limit)
    sigma0 = spread(sources, weights, ParameterSpace(target_scan.bounds()), target_scan.stable_limit)
    search_schedule(run, replace(cfg, sigma0=sigma0), scan=target_scan, start=start)

Why the mixture is taken in units of each object's stable limit: a schedule's scales are scales of its
own object's ETCL gains, and ETCL's x1 is not the same distance from the limit on every object (A5 is
stable to x0.71, X-scalene to x0.5, A3 to x1). Step 14's searched schedules look alike once divided by
their object's measured limit (contact scales 0.78-1.0 of it, free-motion scales 0.1-0.3), not in ETCL's
units (contact 0.39-1.0). So a source's scales are divided by its limit, mixed, and multiplied by the
target's; the force threshold and width are forces and are mixed as they are. `unit="etcl"` mixes the
raw scales instead: the zero-shot reading that needs no target episode at all (no scan, so no limit).

The mixture is geometric (a weighted mean of logarithms): the search moves on log axes
(`schedule_search.ParameterSpace`), and a scale half of one source's and twice another's should mix to
the same distance from both. Weights per parameter come from Algorithm 1's W per action dimension:
the lateral scales from x and y, the axial from z, the tilt from alpha and beta, the threshold and
width (shared by every group) from all five; gamma's W is unused (its gain is not scheduled).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from app.control.schedule import PARAMETERS, GainSchedule, ScheduleBounds

#: which of Algorithm 1's action dimensions (x, y, z, alpha, beta, gamma) weigh each schedule parameter
PARAMETER_DIMENSIONS = {"contact_lateral": (0, 1), "free_lateral": (0, 1), "contact_axial": (2,),
                        "free_axial": (2,), "contact_tilt": (3, 4), "free_tilt": (3, 4),
                        "threshold_n": (0, 1, 2, 3, 4), "width_n": (0, 1, 2, 3, 4)}
SCALES = 6  # the first six parameters are gain scales, the last two forces
#: the search's step size from the sources' disagreement is kept in [SIGMA_MIN, cold sigma0]
SIGMA_MIN = 0.05


@dataclass(frozen=True)
class SourceSchedule:
    """A source object's searched schedule and the stable limit its constant scan measured."""

    name: str
    schedule: GainSchedule
    stable_limit: float

    def relative(self, unit: str = "limit") -> np.ndarray:
        """The parameters with the scales divided by the stable limit (`unit="limit"`) or as they are."""
        v = self.schedule.vector()
        if unit == "limit":
            v[:SCALES] /= self.stable_limit
        elif unit != "etcl":
            raise ValueError(f"unit: 'limit' or 'etcl', not {unit!r}")
        return v


def parameter_weights(dimension_weights: Sequence[Sequence[float]]) -> np.ndarray:
    """Weights (sources x 8 parameters, each column summing to 1) from W (sources x 6 dimensions)."""
    w = np.asarray(dimension_weights, dtype=float)
    if w.ndim != 2 or w.shape[1] != 6 or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("weights: need a non-negative finite (sources x 6) array")
    out = np.stack([w[:, list(PARAMETER_DIMENSIONS[p])].mean(axis=1) for p in PARAMETERS], axis=1)
    total = out.sum(axis=0, keepdims=True)
    # a parameter no source has weight for falls back to equal weights
    return np.where(total > 0, out / np.where(total > 0, total, 1.0), 1.0 / len(w))


def equal_weights(n_sources: int) -> np.ndarray:
    return np.full((n_sources, 6), 1.0 / n_sources)


def one_source_weights(n_sources: int, index: int) -> np.ndarray:
    """All weight on one source (the most similar, or the closest by geometry)."""
    w = np.zeros((n_sources, 6))
    w[int(index)] = 1.0
    return w


def mixed_vector(sources: Sequence[SourceSchedule], weights: np.ndarray, unit: str = "limit") -> np.ndarray:
    """The weighted geometric mean of the sources' parameters (in the chosen unit), one per parameter."""
    logs = np.log(np.stack([s.relative(unit) for s in sources]))
    return np.exp((np.asarray(weights) * logs).sum(axis=0))


def mixture(sources: Sequence[SourceSchedule], weights: np.ndarray, bounds: ScheduleBounds,
            target_limit: float | None = None, unit: str = "limit") -> GainSchedule:
    """The sources' mixture as a schedule of the target: scales times the target's stable limit
    (`unit="limit"`), clipped to the target's bounds."""
    v = mixed_vector(sources, weights, unit)
    if unit == "limit":
        if target_limit is None:
            raise ValueError("target_limit: needed to carry scales in units of the stable limit")
        v[:SCALES] *= float(target_limit)
    lo, hi = bounds.low_high()
    return GainSchedule.from_vector(np.clip(v, lo, hi), bounds)


def carried(source: SourceSchedule, bounds: ScheduleBounds, target_limit: float | None = None,
            unit: str = "limit") -> GainSchedule:
    """One source's schedule alone, carried to the target (`mixture` with all the weight on it)."""
    return mixture([source], np.ones((1, len(PARAMETERS))), bounds, target_limit, unit)


def spread(sources: Sequence[SourceSchedule], weights: np.ndarray, space, target_limit: float,
           cold_sigma: float, unit: str = "limit", center: GainSchedule | None = None) -> float:
    """CMA-ES's initial step size from the sources' disagreement: the weighted RMS distance of each
    source's schedule (carried to the target) from the mixture (or from `center`, the start the search
    takes when it is not the mixture), in the search's [0, 1] space, kept in [SIGMA_MIN, cold_sigma].
    Sources that agree give a narrow start; a lone source gives SIGMA_MIN."""
    bounds = space.bounds
    mix = space.to_unit(center if center is not None else mixture(sources, weights, bounds, target_limit, unit))
    w = np.asarray(weights)
    sq = [w[k] * (space.to_unit(carried(s, bounds, target_limit, unit)) - mix) ** 2 for k, s in enumerate(sources)]
    rms = float(np.sqrt(np.mean(np.sum(sq, axis=0))))
    return float(np.clip(rms, SIGMA_MIN, cold_sigma))


def transfer_reading(run, sources: Sequence[SourceSchedule], bounds: ScheduleBounds, target_limit: float,
                     seeds: Sequence[int]) -> list[float]:
    """Each source's schedule carried alone to the target, its mean return on the starts `seeds` (the
    constant scan's: target episodes the search's objective already pays for, never the evaluation's).
    `run(schedules, seeds)` is an episode runner (`app.learning.schedule_episodes`). Step 15 measured it
    against Algorithm 1's total Sim as a predictor of each source's held-out zero-shot return
    (docs/results/transfer_budget.json)."""
    alone = [carried(s, bounds, target_limit) for s in sources]
    return [float(np.mean([e["return"] for e in eps])) for eps in run(alone, list(seeds))]


def transfer_start(sources: Sequence[SourceSchedule], scores: Sequence[float], space, target_limit: float,
                   cold_sigma: float) -> tuple[GainSchedule, float, int]:
    """The transfer reading's start: the source whose schedule did best on the target's starts, carried
    alone (SRSA picks one source), and a step size from all sources' disagreement around it."""
    best = int(np.argmax(scores))
    start = carried(sources[best], space.bounds, target_limit)
    sigma = spread(sources, parameter_weights(equal_weights(len(sources))), space, target_limit, cold_sigma,
                   center=start)
    return start, sigma, best
