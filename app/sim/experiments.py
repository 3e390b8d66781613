"""Simulation experiments of step 2: ETCL validation and constant-gain insertion.

- `etcl_validation(group)`: tune the group's cuboid with the critical-gain tuner, predict every
  other object's critical gains from it with both ETCL laws (theorem, eq. 13; paper, eq. 14 as
  in Table 1), tune those objects directly, and report each law's prediction error per component
  (predicted / tuned - 1).
- `constant_gain_insertion(objects, episodes)`: the environment with the default ETCL gains and
  a = 0 over seeded starts: success rate, mean and peak |F| and |M| (F_dec), insertion time.
"""

from __future__ import annotations

import math
import time
from typing import Iterable

import numpy as np

from app.control.etcl import LAWS, Reference, reconfigure
from app.sim.env import EnvConfig, PegInHoleEnv
from app.sim.tuner import COMPONENTS, TunerConfig, tune


def etcl_validation(group: str, env_config: EnvConfig | None = None, tuner_config: TunerConfig | None = None) -> dict:
    from app.presets import load_group, tuned_label

    t0 = time.perf_counter()
    presets = load_group(group)
    ref_label = tuned_label(group)
    tuned = {p.label: tune(p.assembly, env_config, tuner_config) for p in presets}
    ref_preset = next(p for p in presets if p.label == ref_label)
    reference = Reference(assembly=ref_preset.assembly, gains=tuned[ref_label].gains)
    objects = []
    errors: dict[str, dict[str, list[float]]] = {law: {c: [] for c in COMPONENTS} for law in LAWS}
    for p in presets:
        row = {
            "label": p.label,
            "name": p.name,
            "shape": p.shape_status,
            "role": "reference" if p.label == ref_label else "target",
            "tuned": {c: tuned[p.label].gains.as_dict()[c] for c in COMPONENTS},
            "tuning_seconds": tuned[p.label].seconds,
            "tuning": tuned[p.label].components,
        }
        if p.label != ref_label:
            row["predicted"], row["error"] = {}, {}
            for law in LAWS:
                pred = reconfigure(p.assembly, [reference], law).gains.as_dict()  # type: ignore[arg-type]
                row["predicted"][law] = {c: pred[c] for c in COMPONENTS}
                row["error"][law] = {c: pred[c] / row["tuned"][c] - 1.0 for c in COMPONENTS}
                for c in COMPONENTS:
                    errors[law][c].append(row["error"][law][c])
        objects.append(row)
    summary = {
        law: {c: {"mean_abs_error": float(np.mean(np.abs(v))), "max_abs_error": float(np.max(np.abs(v)))} for c, v in errs.items()}
        for law, errs in errors.items()
    }
    better = {}
    for c in COMPONENTS:
        t, p_ = summary["theorem"][c]["mean_abs_error"], summary["paper"][c]["mean_abs_error"]
        better[c] = "same" if math.isclose(t, p_, rel_tol=1e-9, abs_tol=1e-12) else ("theorem" if t < p_ else "paper")
    return {
        "group": group,
        "reference": {"label": ref_label, "name": ref_preset.name, "gains": tuned[ref_label].gains.as_dict()},
        "objects": objects,
        "summary": summary,
        "better_law": better,
        "tuner": (tuner_config or TunerConfig()).to_dict(),
        "seconds": time.perf_counter() - t0,
    }


def run_episode(env: PegInHoleEnv, seed: int, policy=None, keep_trace: bool = False) -> dict:
    """One episode (a = 0 unless `policy(obs) -> action`); its statistics (and infos if kept)."""
    obs, info = env.reset(seed=seed)
    forces, moments, trace = [], [], []
    total = 0.0
    while True:
        action = np.zeros(6) if policy is None else policy(obs)
        obs, r, term, trunc, info = env.step(action)
        total += r
        f = info["f_dec"]
        forces.append(math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2))
        moments.append(math.sqrt(f[3] ** 2 + f[4] ** 2 + f[5] ** 2))
        if keep_trace:
            trace.append(info)
        if term or trunc:
            break
    steps = len(forces)
    return {
        "seed": seed,
        "success": bool(info["success"]),
        "failure": info["failure"],
        "truncated": bool(trunc),
        "steps": steps,
        "time_s": steps * env.config.control_period_s,
        "return": total,
        "mean_force_n": float(np.mean(forces)),
        "peak_force_n": float(np.max(forces)),
        "mean_moment_nm": float(np.mean(moments)),
        "peak_moment_nm": float(np.max(moments)),
        "warnings": env.plant.warnings(),
        "trace": trace,
    }


def constant_gain_insertion(objects: Iterable, episodes: int = 100, env_config: EnvConfig | None = None, first_seed: int = 0) -> dict:
    """Constant-gain (a = 0) insertions with the default ETCL gains for each object (Assembly)."""
    rows = []
    t_all = time.perf_counter()
    for asm in objects:
        env = PegInHoleEnv(asm, None, env_config)
        t0 = time.perf_counter()
        eps = [run_episode(env, first_seed + i) for i in range(episodes)]
        seconds = time.perf_counter() - t0
        ok = [e for e in eps if e["success"]]
        warnings: dict[str, int] = {}
        for e in eps:
            for k, v in e["warnings"].items():
                warnings[k] = warnings.get(k, 0) + v
        rows.append(
            {
                "name": asm.name,
                "episodes": episodes,
                "success_rate": len(ok) / episodes,
                "failures": {k: sum(1 for e in eps if e["failure"] == k) for k in {e["failure"] for e in eps} if k},
                "truncated": sum(1 for e in eps if e["truncated"]),
                "mean_force_n": float(np.mean([e["mean_force_n"] for e in eps])),
                "peak_force_n": float(np.max([e["peak_force_n"] for e in eps])),
                "mean_peak_force_n": float(np.mean([e["peak_force_n"] for e in eps])),
                "mean_moment_nm": float(np.mean([e["mean_moment_nm"] for e in eps])),
                "peak_moment_nm": float(np.max([e["peak_moment_nm"] for e in eps])),
                "mean_peak_moment_nm": float(np.mean([e["peak_moment_nm"] for e in eps])),
                "insertion_time_s": float(np.mean([e["time_s"] for e in ok])) if ok else None,
                "insertion_time_max_s": float(np.max([e["time_s"] for e in ok])) if ok else None,
                "gains": env.gains.as_dict(),
                "warnings": warnings,
                "seconds": seconds,
                "control_steps": int(sum(e["steps"] for e in eps)),
            }
        )
    return {"episodes": episodes, "first_seed": first_seed, "rows": rows, "seconds": time.perf_counter() - t_all}
