"""Wall time of one source training, one WDPD transfer and the direct training it beats, default budgets.

A source training of group A's cuboid (label 3, L = 30 mm), then the direct training and the WDPD transfer
on group A's target (label 5, the pentagon), all with the env's ETCL gains (the source's own gains for
the source), seed 0, one process and
one torch thread, one after another in the same run (the direct training is the baseline). The WDPD
transfer distils the four shipped seed agents (labels 1-4 of models_store/seed) and evaluates Algorithm 1
itself; each run ends with the usual 100-start evaluation, timed separately.
Run: `nice .venv/bin/python -m benchmarks learning_walltime` (about 3 minutes on the 2-core machine).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path


def main() -> None:
    import torch

    from app.learning.ddpg import DDPGConfig
    from app.learning.runs import train_source, transfer_to
    from app.learning.seed_registry import seed_agent_dir
    from app.learning.wdpd import TransferConfig
    from app.presets import preset

    torch.set_num_threads(1)
    target = preset("A", 5).assembly
    sources = [seed_agent_dir("A", label) for label in (1, 2, 3, 4)]
    cfg = DDPGConfig(seed=0)
    print(f"budget: {cfg.episodes} episodes ({cfg.warmup_episodes} warm-up), eval 100 starts, torch threads 1")
    with tempfile.TemporaryDirectory() as tmp:
        runs = {
            "source training (A3 cuboid)": lambda: train_source(preset("A", 3).assembly, Path(tmp) / "src", cfg),
            "direct transfer (baseline)": lambda: transfer_to(target, [], Path(tmp) / "direct", cfg,
                                                              TransferConfig(method="direct")),
            "wdpd transfer, 4 sources": lambda: transfer_to(target, sources, Path(tmp) / "wdpd", cfg,
                                                            TransferConfig(method="wdpd")),
        }
        base = None
        for name, run in runs.items():
            t0 = time.perf_counter()
            rec = run()
            wall = time.perf_counter() - t0
            train = rec["timing"]["train_wall_s"]
            sim = rec.get("similarity_s", 0.0)
            base = wall if name.startswith("direct") else base
            ratio = f"  ({wall / base:.2f} x direct)" if base and not name.startswith("direct") else ""
            print(f"{name:28s} wall {wall:6.1f} s: training {train:6.1f} s (similarity {sim:5.1f} s), "
                  f"evaluation + saving {wall - train - sim:5.1f} s; {rec['env_steps']} env steps, "
                  f"{rec['updates']} updates, eval return {rec['evaluation']['mean_return']:.2f}{ratio}", flush=True)
