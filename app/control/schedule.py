"""Bounded gain schedules: the compliance gains as a smooth function of the measured contact force.

A schedule gives, per dimension group g (lateral x/y, axial z, tilt alpha/beta), a scale of the
target's ETCL gains that moves from a free-motion scale to a contact scale as the filtered contact
force |F| passes a threshold:

    s_g(|F|) = free_g + (contact_g - free_g) * sigmoid((|F| - threshold) / width)

K_gamma keeps its ETCL value (it is neither tuned nor reconfigured, as in `Gains.scaled`). Eight
parameters. A constant scale s is the special case contact_g = free_g = s for every group.

Why this family (docs/method.md, "Step 14"): in free motion only the sensor's noise moves the peg, so
low gains cost nothing and keep the hold quiet; in contact, higher gains correct the error faster.
Step 8's hand-made two-level contact schedule beat the best constant by 19 % on A5. The sigmoid keeps
the gain continuous in the force (no switching chatter at the threshold), and a scale is a statement
about the ETCL gains, so the same parameters mean the same on another geometry.

Bounds: every scale lies in [scale_min, scale_max], where scale_max is the whole-insertion stability
limit measured for the object (`app.learning.schedule_search.constant_scan`: the largest common scale
of the ETCL gains at which every start inserts and holds without force growth), never above 2 (the
revision factors' reach, a = s - 1 in [-1, 1]). Since s_g is a convex combination of two bounded
scales, no force reading can take the gains out of the bounds.

The schedule runs as a policy (observation -> revision factors a = s - 1), so the env, the pipeline's
evaluation and a bundle's ONNX graph (`ScheduleActor`) run it unchanged.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import cached_property
from typing import Any

import numpy as np

from app.control.controller import ObservationScale

#: the dimension groups and the action components each scales (gamma, index 5, stays at a = 0)
GROUPS = {"lateral": (0, 1), "axial": (2,), "tilt": (3, 4)}
#: parameter names in the order of the search vector
PARAMETERS = ("contact_lateral", "free_lateral", "contact_axial", "free_axial", "contact_tilt", "free_tilt",
              "threshold_n", "width_n")
#: the revision factors' reach: a = s - 1 in [-1, 1]
ACTION_REACH = 2.0


class ScheduleError(ValueError):
    """A schedule or its bounds that cannot be used; `field` names the offending part."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"{field}: {reason}")
        self.field, self.reason = field, reason


@dataclass(frozen=True)
class ScheduleBounds:
    """The box every schedule parameter must lie in."""

    #: smallest gain scale (of ETCL) in any group; above 0: a zero gain is no compliance at all
    scale_min: float = 0.05
    #: largest gain scale: the object's measured whole-insertion limit, at most ACTION_REACH
    scale_max: float = 1.0
    #: range of the contact-force threshold [N]
    threshold_min_n: float = 0.05
    threshold_max_n: float = 3.0
    #: range of the sigmoid's width [N]: below 0.02 N the blend is a switch the sensor's noise toggles
    width_min_n: float = 0.02
    width_max_n: float = 1.0

    def __post_init__(self) -> None:
        for name, lo, hi in (("scale", self.scale_min, self.scale_max),
                             ("threshold", self.threshold_min_n, self.threshold_max_n),
                             ("width", self.width_min_n, self.width_max_n)):
            if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo <= hi):
                raise ScheduleError(f"bounds.{name}", f"need 0 < min <= max, finite (got {lo}, {hi})")
        if self.scale_max > ACTION_REACH:
            raise ScheduleError("bounds.scale_max", f"at most {ACTION_REACH:g} (the revision factors' reach)")

    def low_high(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bound of each parameter, in `PARAMETERS` order."""
        lo = [self.scale_min] * 6 + [self.threshold_min_n, self.width_min_n]
        hi = [self.scale_max] * 6 + [self.threshold_max_n, self.width_max_n]
        return np.array(lo), np.array(hi)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Any) -> "ScheduleBounds":
        if not isinstance(d, dict):
            raise ScheduleError("bounds", "must be an object")
        unknown = sorted(set(d) - set(cls.__dataclass_fields__))
        if unknown:
            raise ScheduleError(f"bounds.{unknown[0]}", "unknown field")
        try:
            return cls(**{k: float(v) for k, v in d.items()})
        except (TypeError, ValueError) as exc:
            if isinstance(exc, ScheduleError):
                raise
            raise ScheduleError("bounds", "numbers only") from None


@dataclass(frozen=True)
class GainSchedule:
    """A contact-force gain schedule (module docstring), with the bounds it was checked against."""

    contact_lateral: float
    free_lateral: float
    contact_axial: float
    free_axial: float
    contact_tilt: float
    free_tilt: float
    threshold_n: float
    width_n: float
    bounds: ScheduleBounds = ScheduleBounds()
    #: forces [N] per unit of the observation's F components (`ObservationScale.force_n`)
    force_unit_n: float = ObservationScale().force_n

    def __post_init__(self) -> None:
        lo, hi = self.bounds.low_high()
        for name, v, a, b in zip(PARAMETERS, self.vector(), lo, hi):
            if not math.isfinite(v):
                raise ScheduleError(name, "must be a finite number")
            # a relative tolerance: a vector clipped to the bounds and read back from JSON passes
            if v < a * (1 - 1e-12) or v > b * (1 + 1e-12):
                raise ScheduleError(name, f"{v:.6g} is outside the stable bounds [{a:.6g}, {b:.6g}]")
        if not (math.isfinite(self.force_unit_n) and self.force_unit_n > 0):
            raise ScheduleError("force_unit_n", "must be a positive number")

    # -- constructors ------------------------------------------------------------------------------
    @classmethod
    def from_vector(cls, theta: Any, bounds: ScheduleBounds = ScheduleBounds(), **kw: Any) -> "GainSchedule":
        theta = np.asarray(theta, dtype=float).reshape(-1)
        if theta.shape != (len(PARAMETERS),):
            raise ScheduleError("parameters", f"need {len(PARAMETERS)} numbers, got {theta.size}")
        return cls(*(float(v) for v in theta), bounds=bounds, **kw)

    @classmethod
    def constant(cls, scale: float, bounds: ScheduleBounds | None = None, **kw: Any) -> "GainSchedule":
        """The constant scale `scale` of the ETCL gains as a schedule (threshold and width mid-range);
        without `bounds`, the default ones widened to hold `scale`."""
        if bounds is None:
            bounds = ScheduleBounds(scale_min=min(float(scale), ScheduleBounds.scale_min),
                                    scale_max=min(max(float(scale), ScheduleBounds.scale_max), ACTION_REACH))
        mid_t = math.sqrt(bounds.threshold_min_n * bounds.threshold_max_n)
        mid_w = math.sqrt(bounds.width_min_n * bounds.width_max_n)
        return cls(*([float(scale)] * 6), mid_t, mid_w, bounds=bounds, **kw)

    def vector(self) -> np.ndarray:
        return np.array([getattr(self, p) for p in PARAMETERS], dtype=float)

    def to_dict(self) -> dict:
        return {"parameters": {p: getattr(self, p) for p in PARAMETERS}, "bounds": self.bounds.to_dict(),
                "force_unit_n": self.force_unit_n}

    @classmethod
    def from_dict(cls, d: Any) -> "GainSchedule":
        """Read `to_dict`'s form back; every problem is a ScheduleError naming the field."""
        if not isinstance(d, dict):
            raise ScheduleError("schedule", "must be an object")
        unknown = sorted(set(d) - {"parameters", "bounds", "force_unit_n"})
        if unknown:
            raise ScheduleError(unknown[0], "unknown field")
        params = d.get("parameters")
        if not isinstance(params, dict):
            raise ScheduleError("parameters", "must be an object of the eight parameters")
        missing = [p for p in PARAMETERS if p not in params]
        if missing:
            raise ScheduleError(f"parameters.{missing[0]}", "missing")
        extra = sorted(set(params) - set(PARAMETERS))
        if extra:
            raise ScheduleError(f"parameters.{extra[0]}", "unknown parameter")
        values = []
        for p in PARAMETERS:
            v = params[p]
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ScheduleError(f"parameters.{p}", "must be a number")
            values.append(float(v))
        bounds = ScheduleBounds.from_dict(d["bounds"]) if "bounds" in d else ScheduleBounds()
        unit = d.get("force_unit_n", ObservationScale().force_n)
        if isinstance(unit, bool) or not isinstance(unit, (int, float)):
            raise ScheduleError("force_unit_n", "must be a number")
        try:
            return cls(*values, bounds=bounds, force_unit_n=float(unit))
        except ScheduleError as exc:
            raise ScheduleError(exc.field if exc.field.startswith(("bounds", "force")) else f"parameters.{exc.field}",
                                exc.reason) from None

    # -- the schedule itself -----------------------------------------------------------------------
    def contact_weight(self, force_n: float | np.ndarray) -> np.ndarray:
        """How far the gains have moved from free motion towards contact at filtered force |F| [N]."""
        z = (np.asarray(force_n, dtype=float) - self.threshold_n) / self.width_n
        return 0.5 * (1.0 + np.tanh(0.5 * z))  # the logistic sigmoid, without overflow for large |z|

    @cached_property
    def per_dimension(self) -> tuple[np.ndarray, np.ndarray]:
        """The contact and free-motion scales of x, y, z, alpha, beta, gamma (gamma at x1), built once:
        `action` runs every control period."""
        contact = np.array([self.contact_lateral] * 2 + [self.contact_axial] + [self.contact_tilt] * 2 + [1.0])
        free = np.array([self.free_lateral] * 2 + [self.free_axial] + [self.free_tilt] * 2 + [1.0])
        return contact, free

    def scales(self, force_n: float | np.ndarray) -> np.ndarray:
        """Gain scales (..., 6) of the ETCL gains at filtered contact force |F| [N]."""
        contact, free = self.per_dimension
        return free + (contact - free) * self.contact_weight(force_n)[..., None]

    def observed_scales(self, observation: np.ndarray) -> np.ndarray:
        """Gain scales (6,) for a normalised observation (the env's): the contact force is |F| of its
        force components, in `force_unit_n`."""
        obs = np.asarray(observation, dtype=float)
        force = math.sqrt(float(obs[6] ** 2 + obs[7] ** 2 + obs[8] ** 2)) * self.force_unit_n
        return self.scales(force)

    def action(self, observation: np.ndarray) -> np.ndarray:
        """Revision factors a = s - 1 for a normalised observation (the env's), float32 (6,)."""
        return (self.observed_scales(observation) - 1.0).astype(np.float32)

    __call__ = action

    def is_constant(self) -> bool:
        v = self.vector()[:6]
        return bool(np.all(v == v[0]))


def schedule_actor(schedule: GainSchedule):
    """The schedule as a torch module on normalised observations (N, 12) -> revision factors (N, 6),
    for the bundle's ONNX graph (`app.artefact.bundle.PolicyGraph` adds normalisation and clipping)."""
    import torch
    from torch import nn

    class ScheduleActor(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            v = schedule.vector()
            contact, free = schedule.per_dimension
            self.register_buffer("contact", torch.tensor(contact, dtype=torch.float32))
            self.register_buffer("free", torch.tensor(free, dtype=torch.float32))
            self.register_buffer("parameters_", torch.tensor(v, dtype=torch.float32))  # stored in safetensors
            self.threshold, self.width, self.unit = float(v[6]), float(v[7]), float(schedule.force_unit_n)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            force = torch.linalg.vector_norm(x[:, 6:9], dim=1, keepdim=True) * self.unit
            w = torch.sigmoid((force - self.threshold) / self.width)
            return self.free + (self.contact - self.free) * w - 1.0

    return ScheduleActor()
