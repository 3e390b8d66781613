"""Step 2: physics steps/s of the square and circle scenes, and the environment's overhead.

For each scene: one constant-gain insertion (seed 0) through the environment, timed per control
step, and the same physics replayed as a raw loop on the same model in the same run (the recorded
servo commands, `mujoco.mj_step(model, data, nstep)` per control period with the sensor stage off,
nothing else). The
overhead ratio is env time per control step / raw time per control step (aim < 1.25). Also the
physics rate in two fixed states (peg free above the hole; pressed into a wall at full depth), and
the tuner's time for one object. CPU time of this process (`time.process_time`), best of 3.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from app.presets import preset
from app.sim.env import PegInHoleEnv
from app.sim.tuner import tune

SCENES = {"square (A3 cuboid)": ("A", 3), "circle (A1 cylinder)": ("A", 1)}
REPEATS = 3


def _episode(env: PegInHoleEnv) -> tuple[float, int, list]:
    """CPU seconds of one seeded constant-gain episode through env.step, its steps and the ctrl record."""
    env.reset(seed=0)
    ctrls = []
    t0 = time.process_time()
    steps = 0
    while True:
        obs, r, term, trunc, info = env.step(np.zeros(6))
        steps += 1
        if term or trunc:
            break
    elapsed = time.process_time() - t0
    env.reset(seed=0)
    while True:  # record the servo commands of the same episode (deterministic)
        dr = env.controller.step(env._pose, env._wrench, np.zeros(6), decoupled=env._dec)
        ctrls.append(dr / env.plant._ramp_time)
        obs, r, term, trunc, info = env.step(np.zeros(6))
        if term or trunc:
            break
    return elapsed, steps, ctrls


def _raw(env: PegInHoleEnv, ctrls: list, sensors: bool = False) -> float:
    """CPU seconds of the bare physics of the same episode: ctrl then mj_step(nstep) per period.

    `sensors=False` switches the sensor stage off altogether (the strict baseline: physics only);
    `sensors=True` steps the model as compiled, whose sensor stage runs on every physics step (the
    plain `mj_step` loop an integrator would write; the env runs it on the last step of a period only).
    """
    m = env.plant.model
    d = mujoco.MjData(m)
    env.reset(seed=0)
    mujoco.mj_copyData(d, m, env.plant.data)
    n = env.plant.n_substeps
    off = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    flags = m.opt.disableflags
    if sensors:
        m.opt.disableflags &= ~off
    else:
        m.opt.disableflags |= off
    t0 = time.process_time()
    for c in ctrls:
        d.ctrl[:6] = c
        mujoco.mj_step(m, d, nstep=n)
    elapsed = time.process_time() - t0
    m.opt.disableflags = flags
    return elapsed


def _fixed(env: PegInHoleEnv, pose, n: int = 3000) -> float:
    p = env.plant
    p.set_pose(pose)
    p.hold(3)
    best = float("inf")
    for _ in range(REPEATS):
        t0 = time.process_time()
        mujoco.mj_step(p.model, p.data, nstep=n)
        best = min(best, (time.process_time() - t0) / n)
    return 1.0 / best


def main() -> None:
    rows = []
    for label, (g, l) in SCENES.items():
        asm = preset(g, l).assembly
        env = PegInHoleEnv(asm)
        n_sub = env.plant.n_substeps
        env_best, raw_best, sensed_best, steps = float("inf"), float("inf"), float("inf"), 0
        for _ in range(REPEATS):
            elapsed, steps, ctrls = _episode(env)
            env_best = min(env_best, elapsed / steps)
            raw_best = min(raw_best, _raw(env, ctrls) / len(ctrls))
            sensed_best = min(sensed_best, _raw(env, ctrls, sensors=True) / len(ctrls))
        depth, c = asm.depth_m, asm.clearance_m
        rows.append(
            {
                "scene": label,
                "geoms": env.plant.model.ngeom,
                "elements": len(env.scene.elements.radius),
                "steps": steps,
                "physics_steps_per_s_episode": n_sub / raw_best,
                "env_control_steps_per_s": 1.0 / env_best,
                "raw_control_steps_per_s": 1.0 / raw_best,
                "overhead_ratio": env_best / raw_best,
                "overhead_ratio_vs_compiled": env_best / sensed_best,
                "physics_free": _fixed(env, [0, 0, 0.002, 0, 0, 0]),
                "physics_pressed": _fixed(env, [c + 4e-5, 0, -depth, 0, 0, 0]),
            }
        )
        env.close()
    print(f"control period 10 ms = {n_sub} physics steps of {env.scene.config.timestep_s * 1e3:.1f} ms")
    print("| scene | geoms (elements) | physics steps/s, insertion | free | pressed at l = L | env control steps/s | raw loop control steps/s | env / raw | env / raw loop with its sensor stage |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['scene']} | {r['geoms']} ({r['elements']}) | {r['physics_steps_per_s_episode']:,.0f} | {r['physics_free']:,.0f} | "
            f"{r['physics_pressed']:,.0f} | {r['env_control_steps_per_s']:,.0f} | {r['raw_control_steps_per_s']:,.0f} | "
            f"{r['overhead_ratio']:.2f} | {r['overhead_ratio_vs_compiled']:.2f} |"
        )
    t0 = time.process_time()
    res = tune(preset("A", 3).assembly)
    print(f"critical-gain tuner, A3 cuboid: {time.process_time() - t0:.1f} s CPU, {sum(v['per_direction'][k]['trials'] for v in res.components.values() for k in v['per_direction'])} trials")


if __name__ == "__main__":
    main()
