"""Equivalent Theory of Compliance Law (eq. 13-16): gains for a new geometry from tuned references.

Two laws (method.md section 3):

- ``theorem`` (default, eq. 13): K_i * plant_gain_i = const_i, with the plant gain of `fpm.plant_gains`
  (k R L s for forces, mu k R L s_z for z, k R L^3/12 s for moments).
- ``paper`` (eq. 14 read literally, as in Table 1): K_i * k * R * L * s_i = const_i for every
  component, moments included.

K_gamma is never reconfigured: M_z depends on static tangential friction, which has no model.
With several references, each one's prediction is reported and the gains are their geometric mean
(the predictions are ratios, so the geometric mean treats a x2 and a x0.5 error alike).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Sequence

import numpy as np

from app.control.fpm import COMPONENTS, DIMENSIONS, plant_gains, shape_scales
from app.control.geometry import Assembly, FieldError, GeometryError

Law = Literal["theorem", "paper"]
LAWS: tuple[str, ...] = ("theorem", "paper")


@dataclass(frozen=True)
class Gains:
    """Compliance gains K: m/N for x, y, z; rad/(N m) for alpha, beta, gamma."""

    x: float
    y: float
    z: float
    alpha: float
    beta: float
    gamma: float

    @classmethod
    def from_dict(cls, d: dict[str, float]) -> "Gains":
        missing = [k for k in DIMENSIONS if k not in d]
        if missing:
            raise ValueError(f"gains: missing {', '.join(missing)}")
        unknown = sorted(set(d) - set(DIMENSIONS))
        if unknown:
            raise ValueError(f"gains: unknown field {', '.join(unknown)}")
        for k in DIMENSIONS:
            v = d[k]
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                raise ValueError(f"gains.{k}: must be a positive finite number, got {v!r}")
        return cls(**{k: float(d[k]) for k in DIMENSIONS})

    def as_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in DIMENSIONS}

    def as_array(self) -> np.ndarray:
        return np.array([getattr(self, k) for k in DIMENSIONS])

    def scaled(self, factor: float | Sequence[float]) -> "Gains":
        """x, y, z, alpha, beta times `factor` (one number or five); K_gamma is kept (it is not tuned
        or reconfigured, and a gain scale is a statement about the tuned gains)."""
        f = np.broadcast_to(np.asarray(factor, dtype=float), (5,))
        k = self.as_dict()
        return Gains(*(float(k[c] * fc) for c, fc in zip(("x", "y", "z", "alpha", "beta"), f)), gamma=k["gamma"])


@dataclass(frozen=True)
class Reference:
    """A source object and the gains tuned for it."""

    assembly: Assembly
    gains: Gains


def law_gain(assembly: Assembly, law: Law) -> dict[str, float]:
    """The quantity that K_i multiplies to give the law's constant."""
    if law == "theorem":
        return plant_gains(assembly)
    if law == "paper":
        s = shape_scales(assembly.section).as_dict()
        base = assembly.k * assembly.section.R_hat_mm * 1e-3 * assembly.depth_m
        return {c: base * s[c] for c in COMPONENTS}
    raise ValueError(f"law: must be one of {', '.join(LAWS)}, got {law!r}")


@dataclass
class EtclResult:
    law: str
    gains: Gains
    per_reference: list[dict] = field(default_factory=list)
    #: per component, (max - min) / mean of the references' predictions (0 with one reference)
    spread: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {
            "law": self.law,
            "gains": self.gains.as_dict(),
            "per_reference": self.per_reference,
            "spread": self.spread,
        }


def _usable_law_gain(assembly: Assembly, law: Law, field: str) -> dict[str, float]:
    """`law_gain`, refused naming `field` (a prefix) where a component is zero or not finite: ETCL
    divides by the target's and multiplies by the reference's, so either would make inf or NaN.

    Within the contract's bounds only a friction of 0 gives a zero (the theorem law's z plant gain is
    mu k R L s_z); an object stored before the bounds (a modulus of 1e-300) can give an underflow."""
    gains = law_gain(assembly, law)
    for c, v in gains.items():
        if not (math.isfinite(v) and v > 0):
            if c == "z" and law == "theorem" and assembly.mu == 0:
                raise GeometryError([FieldError(f"{field}material.friction", "0 gives a zero z plant gain (mu k R L s_z), "
                                                "from which the theorem law cannot scale K_z: use a friction above 0 or law=paper")])
            raise GeometryError([FieldError(f"{field}material.foundation_modulus_n_per_m3",
                                            f"the {c} plant gain is {v!r}, outside float range: the object's numbers "
                                            f"(k = {assembly.k!r} N/m^3) are outside the contract's bounds")])
    return gains


def reconfigure(target: Assembly, references: list[Reference], law: Law = "theorem", reference_field: str = "references") -> EtclResult:
    """Predict the target's critically stable gains from one or more tuned references.

    A zero or non-finite plant gain, or a prediction that is not a positive finite number (gains
    stored before their bounds), is a `GeometryError` naming the target's field or
    ``{reference_field}.{i}``, never an inf or NaN in the answer."""
    if not references:
        raise ValueError("references: at least one reference (object with tuned gains) is needed")
    g_target = _usable_law_gain(target, law, "")
    predictions = []
    per_reference = []
    for i, ref in enumerate(references):
        g_ref = _usable_law_gain(ref.assembly, law, f"{reference_field}.{i}.")
        k_ref = ref.gains.as_dict()
        pred = {c: k_ref[c] * g_ref[c] / g_target[c] for c in COMPONENTS}
        pred["gamma"] = k_ref["gamma"]
        if bad := [d for d, v in pred.items() if not (math.isfinite(v) and v > 0)]:
            raise GeometryError([FieldError(f"{reference_field}.{i}", f"the gains of reference {ref.assembly.name!r} "
                                            f"predict {', '.join(f'{d} = {pred[d]!r}' for d in bad)} for this object: "
                                            "its stored gains are outside what an upload accepts now")])
        predictions.append(pred)
        per_reference.append(
            {
                "reference": ref.assembly.name,
                "constant": {c: k_ref[c] * g_ref[c] for c in COMPONENTS},
                "gains": pred,
            }
        )
    stacked = {d: np.array([p[d] for p in predictions]) for d in DIMENSIONS}
    gains = Gains(**{d: float(v[0] if len(v) == 1 else np.exp(np.mean(np.log(v)))) for d, v in stacked.items()})
    # (max - min) / mean as max / mean - min / mean: finite for any positive finite predictions
    spread = {d: float(v.max() / v.mean() - v.min() / v.mean()) for d, v in stacked.items()}
    return EtclResult(law=law, gains=gains, per_reference=per_reference, spread=spread)


def features(assembly: Assembly) -> dict:
    """The geometric features every client sees (CLI `--json`, API object responses)."""
    sec = assembly.section
    return {
        "name": assembly.name,
        "R_hat_mm": sec.R_hat_mm,
        "area_mm2": sec.area_mm2,
        "centroid_mm": list(sec.centroid_mm),
        "depth_mm": assembly.spec.depth_mm,
        "shape_scale": shape_scales(sec).as_dict(),
        "plant_gain": plant_gains(assembly),
    }
