"""DDPG and WDPD throughput: env steps/s alone, with updates, and gradient updates/s with 0 and 4 teachers.

Baseline in the same run: the bare environment loop (random actions, no learning). Uses the MuJoCo
peg-in-hole env (group A label 5) when app.sim provides it, else the toy fixture env of
tests/learning (labelled as such: its numbers say what the learner costs, not the simulator).
Run: `nice .venv/bin/python -m benchmarks learning_ddpg`.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch


def _env_fn():
    try:
        from app.learning.envs import peg_in_hole
        from app.presets import preset

        fn = peg_in_hole(preset("A", 5).assembly.spec.model_dump(mode="json"), None)
        fn().close()
        return fn, "MuJoCo refit/PegInHole-v0, group A label 5"
    except Exception as exc:  # the simulation step has not landed: measure the learner on the toy env
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from learning.toy_env import ToyCompliance

        return (lambda: ToyCompliance(gain=0.01, max_steps=200)), f"toy fixture env (app.sim unavailable: {type(exc).__name__})"


def main() -> None:
    from app.learning.agent import Agent
    from app.learning.ddpg import DDPGConfig, init_networks
    from app.learning.wdpd import TransferConfig, transfer

    torch.set_num_threads(1)
    env_fn, what = _env_fn()
    print(f"env: {what}; torch threads 1")
    env = env_fn()
    env.reset(seed=0)
    n, t0 = 0, time.perf_counter()
    rng = np.random.default_rng(0)
    while time.perf_counter() - t0 < 3.0:
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 6).astype(np.float32))
        n += 1
        if term or trunc:
            env.reset(seed=n)
    bare = n / (time.perf_counter() - t0)
    env.close()
    print(f"baseline: bare env loop          {bare:10.0f} steps/s")
    cfg = DDPGConfig(seed=0, episodes=6, warmup_episodes=1)
    sources = [(f"s{k}", Agent(*init_networks(cfg.network(), 100 + k))) for k in range(4)]
    for method, srcs in (("direct", []), ("equal", sources)):
        res = transfer(env_fn, srcs, cfg, TransferConfig(method=method)).train
        t = res.timing
        print(f"{method:7s} ({len(srcs)} teachers): env steps/s with updates {t['env_steps_per_s_with_updates']:8.0f}"
              f"  ({t['env_steps_per_s_with_updates'] / bare:.2f} x bare), gradient updates/s {t['updates_per_s']:7.0f}"
              f"  (train_every={cfg.train_every}, batch {cfg.batch_size}, hidden {cfg.hidden})")


if __name__ == "__main__":
    main()
