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


def run_bundle(bundle: str | Path, episodes: int, on_episode: Callable[[int, int], None] | None = None,
               supervisor: bool = True, env_config: dict | None = None) -> dict:
    """`episodes` seeded insertions of the bundle's runtime in the simulation; `supervisor=False` switches
    a bundle's supervisor off (`--no-supervisor`); `env_config` overrides the manifest's environment (a
    cell that differs from the declared one). A bundle with a tare block is given the env's tare readings
    first (the robot still in free space, `PegInHoleEnv.tare_readings`), as a robot would give them."""
    from app.learning.seeding import evaluation_seed
    from app.sim.env import EnvConfig, PegInHoleEnv

    ctrl = Controller.load(bundle, supervisor=supervisor)
    m = ctrl.manifest
    cfg = EnvConfig.from_dict(env_config if env_config is not None else m["environment"])
    tare = {"tare": m["tare"]} if m.get("tare") else None  # the env holds the robot for the tare's readings
    env = PegInHoleEnv(m["object"], m["gains"], cfg, safety=tare)
    results = []
    for k in range(episodes):
        env.reset(seed=evaluation_seed(k))
        ctrl.reset()
        for pose, reading in env.tare_readings:
            ctrl.step(pose, reading)  # zero increments: the env held the robot meanwhile
        forces, done, info, total = [], False, {}, 0.0
        while not done:  # the env only judges: the runtime moves the robot from the (noisy) reading
            _, reward, term, trunc, info = env.advance(ctrl.step(env.plant.pose(), env.reading))
            forces.append(float(np.linalg.norm(info["contact_wrench"][:3])))
            total += reward
            done = term or trunc
        report = ctrl.report()
        results.append({"success": bool(info["success"]), "failure": info["failure"], "steps": len(forces),
                        "return": float(total), "mean_force_n": float(np.mean(forces)), "peak_force_n": max(forces),
                        "end_force_rms_n": info["end_force_rms_n"], "report": report})
        if on_episode is not None:
            on_episode(k + 1, episodes)
    env.close()
    holds = [r["end_force_rms_n"] for r in results if r["end_force_rms_n"] is not None]
    summary = {
        "object": m["object"]["name"],
        "episodes": episodes,
        "success_rate": float(np.mean([r["success"] for r in results])),
        "mean_return": float(np.mean([r["return"] for r in results])),
        "mean_force_n": float(np.mean([r["mean_force_n"] for r in results])),
        "peak_force_n": float(np.mean([r["peak_force_n"] for r in results])),
        "mean_steps": float(np.mean([r["steps"] for r in results])),
        "end_force_rms_n": float(np.mean(holds)) if holds else None,
        "failures": sorted({r["failure"] for r in results if r["failure"]}),
    }
    if ctrl.safety is not None:  # step 17: what the tare and the supervisor did, per insertion
        sup = [r["report"]["supervisor"] for r in results]
        summary["safety"] = {
            "supervisor": None if sup[0] is None else {
                "enabled": sup[0]["enabled"],
                "insertions_fired": sum(1 for s in sup if s["fired"]),
                "events": [{"episode": k, **e} for k, s in enumerate(sup) for e in s["events"]],
            },
            "tare_offsets": [r["report"]["tare_offset"] for r in results],
        }
    return summary
