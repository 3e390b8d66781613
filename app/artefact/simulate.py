"""Run a bundle's runtime in the MuJoCo simulation: `refit artefact run`, and the step 6 tests.

The runtime itself moves the robot: every control period the plant's TCP pose and wrist reading go
into `Controller.step`, and its TCP increment goes to `Plant.step`, as it would on a robot. The
environment is used only to draw the same seeded start as training and evaluation did, and its
configuration (from the manifest) gives the end conditions: success when the true inserted length
reaches L - tolerance, failure past the force or moment limit, a step limit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from app.artefact.runtime import Controller


def run_bundle(bundle: str | Path, episodes: int, on_episode: Callable[[int, int], None] | None = None) -> dict:
    from app.learning.seeding import evaluation_seed
    from app.sim.env import EnvConfig, PegInHoleEnv

    ctrl = Controller.load(bundle)
    m = ctrl.manifest
    cfg = EnvConfig.from_dict(m["environment"])
    env = PegInHoleEnv(m["object"], m["gains"], cfg)
    depth = env.scene.depth_m
    success_l = depth - cfg.success_tolerance_mm * 1e-3
    results = []
    for k in range(episodes):
        env.reset(seed=evaluation_seed(k))
        ctrl.reset()
        plant = env.plant
        forces, steps, peak, success, failure = [], 0, 0.0, False, ""
        while steps < cfg.max_steps:
            dr = ctrl.step(plant.pose(), plant.sensor_wrench())
            plant.step(dr)
            steps += 1
            f_dec = ctrl.mhcc.last.f_dec  # what the controller estimated in {A} from this reading
            f = float(np.linalg.norm(plant.contact_wrench()[:3]))
            forces.append(f)
            peak = max(peak, f)
            if plant.true_state()[2] >= success_l:
                success = True
                break
            if math.hypot(*f_dec[:3]) > cfg.force_limit_n:
                failure = "force limit"
                break
            if math.hypot(*f_dec[3:]) > cfg.moment_limit_nm:
                failure = "moment limit"
                break
        results.append({"success": success, "failure": failure, "steps": steps, "mean_force_n": float(np.mean(forces)),
                         "peak_force_n": peak})
        if on_episode is not None:
            on_episode(k + 1, episodes)
    env.close()
    return {
        "object": m["object"]["name"],
        "episodes": episodes,
        "success_rate": float(np.mean([r["success"] for r in results])),
        "mean_force_n": float(np.mean([r["mean_force_n"] for r in results])),
        "peak_force_n": float(np.mean([r["peak_force_n"] for r in results])),
        "mean_steps": float(np.mean([r["steps"] for r in results])),
        "failures": sorted({r["failure"] for r in results if r["failure"]}),
    }
