"""Cost of Algorithm 1 per source: step 9's default reading against step 3's, in the same run.

Group A's target (label 5) with the four shipped seed agents of labels 1-4 as sources, seed 0, one
process and one torch thread. Baseline: step 3's reading (6 starts from the whole insertion, every
graph in the target env, |phi|, upsilon 100, no bootstrap). Default: 16 starts in contact, each source's
graph also in its own domain, signed Shapley values, upsilon by the magnitude rule, 200 bootstrap
resamples. Prints seconds and environment steps per source, and the ratio.
Run: `nice .venv/bin/python -m benchmarks similarity_cost` (about 4 minutes on the 2-core machine).
"""

from __future__ import annotations

import time


def main() -> None:
    import torch

    from app.learning.agent import Agent, load_agent
    from app.learning.ddpg import DDPGConfig, init_networks
    from app.learning.envs import agent_domain, peg_in_hole
    from app.learning.networks import Critic
    from app.learning.seed_registry import seed_agent_dir
    from app.learning.similarity import SimilarityConfig, evaluate_similarity
    from app.presets import preset

    torch.set_num_threads(1)
    env_fn = peg_in_hole(preset("A", 5).assembly.to_dict(), None)
    agents = [load_agent(seed_agent_dir("A", label)) for label in (1, 2, 3, 4)]
    sources = [(f"A{k}", a.act, agent_domain(a.record)) for k, a in zip((1, 2, 3, 4), agents)]
    spec = DDPGConfig().network()
    target = Agent(actor=init_networks(spec, 0)[0], critic=Critic(spec)).act
    readings = {
        "step 3 (baseline)": SimilarityConfig(samples=6, graph_domain="target", shapley="abs", upsilon=100.0,
                                              contact_threshold_n=0.0, bootstrap=0),
        "step 9 (default)": SimilarityConfig(),
    }
    base = None
    for name, cfg in readings.items():
        t0 = time.perf_counter()
        res = evaluate_similarity(env_fn, sources, target, cfg)
        per_source = (time.perf_counter() - t0) / len(sources)
        base = base or per_source
        print(f"{name:18s} {per_source:6.1f} s per source, {res.env_steps / len(sources):8.0f} env steps per source "
              f"({per_source / base:.2f} x baseline)", flush=True)
