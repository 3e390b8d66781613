"""Residual control on a gain schedule: the agent's action revises the searched schedule's gains.

    env = ScheduleResidual(peg_in_hole(obj)(), schedule)   # agent action r in [-1, 1]^5; r = 0 is the schedule

Why (docs/results.md, "Why the agent loses"): the env's revision factors act on the ETCL gains, so an
agent's a = 0 is x1, at the chattering limit, and what it must find is a narrow ridge beside a cliff.
Here the agent starts on the ridge: r = 0 is the searched schedule (step 14), and its action only
corrects it, inside the stable set the schedule was searched in.

The map, per scheduled gain j (x, y, z, alpha, beta), at the filtered contact force |F| the schedule reads:

    s_j = clip(s_schedule_j(|F|) * reach ** r_j, scale_min, scale_max)        (scales of the ETCL gains)

and the wrapped env gets the revision factors a = s - 1. Choices, and why:
- **Multiplicative, on a log axis**: the schedule's gains span 20x (free motion x0.05, contact near the
  limit), and the constant scan and the search both move gains by factors; the same r means the same
  relative change in free motion and in contact, so DDPG's exploration noise (0.1 in r) is about 3.5 %
  of whichever gain is acting.
- **reach = sqrt 2** (`DEFAULT_REACH`): one step of the constant scan's grid, the resolution at which the
  stable limit and the best constant were measured. At r = +-1 a gain can reach its neighbour on that
  grid, not beyond: the schedule is already a searched optimum and the residual a correction to it.
  A range as wide as the stable set would let DDPG's early actor throw away what the search found.
- **Clipped to the schedule's `ScheduleBounds`** (the stable set: scale_max is the object's measured
  whole-insertion limit): no action can take a gain past it. The clip's bounds include the schedule's own
  value, so r = 0 is never clipped (a schedule on its bound, read back in floating point, may sit 1 ulp
  outside it) and reproduces the schedule's episode exactly.
- **Five components, not six**: K_gamma keeps its ETCL value in every schedule and in the constant scan,
  so the stable set says nothing about it; the residual leaves it at the schedule's x1.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from app.control.schedule import GainSchedule

#: the scheduled gains a residual revises (x, y, z, alpha, beta; gamma, index 5, stays at the schedule's x1)
RESIDUAL_DIMENSIONS = 5
#: the factor a residual of +-1 multiplies a gain by: one step of the constant scan's grid (module docstring)
DEFAULT_REACH = math.sqrt(2.0)


class ScheduleResidual(gym.Wrapper):
    """`refit/PegInHole-v0` (or any env whose action is the six revision factors of the ETCL gains and whose
    observation is the env's normalised one) driven by a residual on `schedule` (module docstring)."""

    def __init__(self, env: gym.Env, schedule: GainSchedule, reach: float = DEFAULT_REACH):
        super().__init__(env)
        if not (math.isfinite(reach) and reach > 1.0):
            raise ValueError(f"reach: must be a finite factor above 1, got {reach}")
        self.schedule, self.reach = schedule, float(reach)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(RESIDUAL_DIMENSIONS,), dtype=np.float32)
        self._scale_min, self._scale_max = schedule.bounds.scale_min, schedule.bounds.scale_max
        self._observation: np.ndarray | None = None

    def revision_factors(self, residual: Any, observation: np.ndarray) -> np.ndarray:
        """The wrapped env's action (revision factors a = s - 1 of the ETCL gains, float32 (6,)) for the
        agent's residual at this observation."""
        r = np.clip(np.asarray(residual, dtype=float).reshape(-1), -1.0, 1.0)
        if r.shape != (RESIDUAL_DIMENSIONS,) or not np.all(np.isfinite(r)):
            raise ValueError(f"residual: need {RESIDUAL_DIMENSIONS} finite numbers, got {residual!r}")
        scales = self.schedule.observed_scales(observation)
        scheduled = scales[:RESIDUAL_DIMENSIONS]
        scales[:RESIDUAL_DIMENSIONS] = np.clip(scheduled * self.reach ** r, np.minimum(self._scale_min, scheduled),
                                               np.maximum(self._scale_max, scheduled))
        return (scales - 1.0).astype(np.float32)

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self._observation = obs
        return obs, info

    def step(self, action: Any):
        if self._observation is None:
            raise RuntimeError("reset the env before stepping it")
        obs, reward, terminated, truncated, info = self.env.step(self.revision_factors(action, self._observation))
        self._observation = obs
        return obs, reward, terminated, truncated, info


def schedule_residual(env_fn: Callable[[], gym.Env], schedule: GainSchedule,
                      reach: float = DEFAULT_REACH) -> Callable[[], gym.Env]:
    """A factory of `env_fn`'s env driven by a residual on `schedule` (for `ddpg.train`, `evaluate_policy`)."""
    return lambda: ScheduleResidual(env_fn(), schedule, reach)
