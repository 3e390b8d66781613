"""Static probes of the simulated contact against the force-pose mapping (eq. 6, 13-14).

- `stiffness`: the peg held at l = L, displaced along x, y (lateral) or tilted about {A} (alpha,
  beta) by two small amounts of each sign; the stiffness of one sign is the secant slope of the
  true contact force (or moment) in {A} over the true displacement, and the reported value is the
  mean over both signs, E_+-[dF_i/dp_i], as in note 2 of eq. 14. The shape scales are defined in
  the zero-clearance limit, so the probe builds the scene with a clearance of 1 um; the FPM side
  is `fpm.plant_gains` (k R L s_i and k R L^3/12 s_i). Friction is off in this probe: the FPM's
  lateral and tilt stiffness are the normal pressure alone (note 2 of eq. 6 leaves the
  tangential friction out), while in MuJoCo the settling of a freshly placed peg would lock some
  tangential friction in and bias the secant.
- `penetration_at`: with the object's own clearance, the lateral penetration beyond the clearance
  under a given lateral force (found by secant iteration on the robot's target), next to the
  FPM's prediction force / (k R L s_x).
"""

from __future__ import annotations

import math

import numpy as np

from app.control.fpm import plant_gains
from app.control.geometry import Assembly, parse_assembly_object
from app.sim.plant import Plant
from app.sim.scene import SceneConfig, build_scene

PROBE_CLEARANCE_MM = 1e-3
LATERAL_STEP_M = 2e-5
TILT_STEP_M = 2e-5  # displacement of the outermost row for the tilt probe
HOLD_PERIODS = 8

_INDEX = {"x": 0, "y": 1, "alpha": 3, "beta": 4}


def with_contact(asm: Assembly, clearance_mm: float | None = None, friction: float | None = None) -> Assembly:
    """A copy of the object with another clearance and/or friction coefficient."""
    data = asm.to_dict()
    if clearance_mm is not None:
        data["clearance_mm"] = clearance_mm
    if friction is not None:
        data["material"] = {**data["material"], "friction": friction}
    return parse_assembly_object(data)


def _pose_for(component: str, amount: float, depth: float) -> list[float]:
    """TCP pose that displaces the peg by `amount` along `component`, {A} at mid-depth, l = L."""
    h = depth / 2
    if component == "x":
        return [amount, 0.0, -depth, 0.0, 0.0, 0.0]
    if component == "y":
        return [0.0, amount, -depth, 0.0, 0.0, 0.0]
    if component == "alpha":  # rotation about x through {A} = (0, 0, -L/2)
        return [0.0, h * math.sin(amount), -h - h * math.cos(amount), amount, 0.0, 0.0]
    if component == "beta":
        return [-h * math.sin(amount), 0.0, -h - h * math.cos(amount), 0.0, amount, 0.0]
    raise ValueError(component)


def _measure(plant: Plant, pose, component: str) -> tuple[float, float]:
    """(true displacement p_i, true contact wrench component F_i in {A}) after settling."""
    plant.set_pose(pose)
    plant.hold(HOLD_PERIODS)
    i = _INDEX[component]
    return float(plant.true_state()[i]), float(plant.contact_wrench()[i])


def stiffness(asm: Assembly, scene_config: SceneConfig | None = None) -> dict:
    """Measured and FPM stiffness for x, y (N/m) and alpha, beta (N m/rad), plus per-sign values."""
    probe_asm = with_contact(asm, PROBE_CLEARANCE_MM, friction=0.0)
    plant = Plant(build_scene(probe_asm, scene_config))
    depth = asm.depth_m
    rows = plant.scene.elements.row_heights
    arm = float(np.max(np.abs(rows - depth / 2)))
    fpm = plant_gains(asm)
    measured, per_sign = {}, {}
    for comp in ("x", "y", "alpha", "beta"):
        step = LATERAL_STEP_M if comp in ("x", "y") else TILT_STEP_M / arm
        slopes = []
        for sign in (1.0, -1.0):
            p1, f1 = _measure(plant, _pose_for(comp, sign * step, depth), comp)
            p2, f2 = _measure(plant, _pose_for(comp, sign * 2 * step, depth), comp)
            slopes.append(-(f2 - f1) / (p2 - p1))  # restoring: positive stiffness
        measured[comp] = float(np.mean(slopes))
        per_sign[comp] = {"plus": float(slopes[0]), "minus": float(slopes[1])}
    return {
        "stiffness_measured": measured,
        "stiffness_fpm": {c: float(fpm[c]) for c in _INDEX},
        "stiffness_ratio": {c: measured[c] / fpm[c] for c in _INDEX},
        "stiffness_per_sign": per_sign,
        "probe_clearance_mm": PROBE_CLEARANCE_MM,
        "warnings": plant.warnings(),
    }


def penetration_at(asm: Assembly, force_n: float = 10.0, scene_config: SceneConfig | None = None) -> dict:
    """Lateral penetration beyond the clearance under `force_n` along -x (peg pressed to +x)."""
    plant = Plant(build_scene(asm, scene_config))
    depth, c = asm.depth_m, asm.clearance_m
    k_fpm = plant_gains(asm)["x"]
    target = c + force_n / k_fpm
    pts = []
    for _ in range(6):
        plant.set_pose([target, 0.0, -depth, 0.0, 0.0, 0.0])
        plant.hold(HOLD_PERIODS)
        d, f = float(plant.true_state()[0]), -float(plant.contact_wrench()[0])
        pts.append((target, d, f))
        if abs(f - force_n) < 1e-3 * force_n:
            break
        if len(pts) >= 2 and pts[-1][2] != pts[-2][2]:
            (t1, _, f1), (t2, _, f2) = pts[-2], pts[-1]
            target = t2 + (force_n - f2) * (t2 - t1) / (f2 - f1)
        else:
            target += (force_n - f) / k_fpm
    # interpolate the true displacement at exactly force_n between the last two readings
    (_, d1, f1), (_, d2, f2) = pts[-2] if len(pts) > 1 else pts[-1], pts[-1]
    d = d2 if f2 == f1 else d1 + (force_n - f1) * (d2 - d1) / (f2 - f1)
    pen = d - c
    return {
        "force_n": force_n,
        "penetration_mm": pen * 1e3,
        "penetration_fraction_of_clearance": pen / c,
        "penetration_fpm_mm": force_n / k_fpm * 1e3,
        "clearance_mm": asm.spec.clearance_mm,
        "warnings": plant.warnings(),
    }


def probe(asm: Assembly, scene_config: SceneConfig | None = None) -> dict:
    """Everything `refit sim probe` prints."""
    out = stiffness(asm, scene_config)
    pen = penetration_at(asm, 10.0, scene_config)
    out["penetration_mm_at_10n"] = pen["penetration_mm"]
    out["penetration"] = pen
    out["name"] = asm.name
    return out
