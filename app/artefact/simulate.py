"""Run a bundle's runtime in the MuJoCo simulation: `refit artefact run`, and the step 6 tests.

The runtime itself moves the robot: every control period the plant's TCP pose and wrist reading go
into `Controller.step`, and its TCP increment goes to `Plant.step`, as it would on a robot. The
environment is used only to draw the same seeded start (and sensor noise) as training and evaluation
did, and to judge each period with its own end conditions (`PegInHoleEnv.advance`, configuration
from the manifest): full depth held for the hold time, failure past the force or moment limit, a
step limit.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from app.artefact.manifest import ManifestError, dataclass_schema
from app.artefact.runtime import Controller


def check_simulation(manifest: dict) -> None:
    """What `run_bundle` reads beyond the runtime's schema (app/artefact/manifest.py), which the runtime
    cannot check without the rest of this package: the object's geometry and the environment's
    configuration. Raises ManifestError naming the field."""
    from app.control.geometry import GeometryError, load_assembly_object
    from app.sim.env import EnvConfig

    try:
        load_assembly_object(manifest["object"])
    except GeometryError as exc:  # its errors name the fields inside the object
        if not exc.errors:
            raise ManifestError("object", str(exc)) from None
        raise ManifestError(f"object.{exc.errors[0].field}", exc.errors[0].reason) from None
    except (TypeError, ValueError) as exc:
        raise ManifestError("object", str(exc)) from None
    dataclass_schema(EnvConfig)(manifest["environment"], "environment")


def run_bundle(bundle: str | Path, episodes: int, on_episode: Callable[[int, int], None] | None = None) -> dict:
    from app.learning.seeding import evaluation_seed
    from app.sim.env import EnvConfig, PegInHoleEnv

    ctrl = Controller.load(bundle)
    m = ctrl.manifest
    cfg = EnvConfig.from_dict(m["environment"])
    env = PegInHoleEnv(m["object"], m["gains"], cfg)
    results = []
    for k in range(episodes):
        env.reset(seed=evaluation_seed(k))
        ctrl.reset()
        forces, done, info = [], False, {}
        while not done:  # the env only judges: the runtime moves the robot from the (noisy) reading
            _, _, term, trunc, info = env.advance(ctrl.step(env.plant.pose(), env.reading))
            forces.append(float(np.linalg.norm(info["contact_wrench"][:3])))
            done = term or trunc
        results.append({"success": bool(info["success"]), "failure": info["failure"], "steps": len(forces),
                        "mean_force_n": float(np.mean(forces)), "peak_force_n": max(forces),
                        "end_force_rms_n": info["end_force_rms_n"]})
        if on_episode is not None:
            on_episode(k + 1, episodes)
    env.close()
    holds = [r["end_force_rms_n"] for r in results if r["end_force_rms_n"] is not None]
    return {
        "object": m["object"]["name"],
        "episodes": episodes,
        "success_rate": float(np.mean([r["success"] for r in results])),
        "mean_force_n": float(np.mean([r["mean_force_n"] for r in results])),
        "peak_force_n": float(np.mean([r["peak_force_n"] for r in results])),
        "mean_steps": float(np.mean([r["steps"] for r in results])),
        "end_force_rms_n": float(np.mean(holds)) if holds else None,
        "failures": sorted({r["failure"] for r in results if r["failure"]}),
    }
