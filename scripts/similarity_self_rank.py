"""Does Algorithm 1 rank the self-source first? (step 9)

For each group, the group's seed agents are the sources and the group's own target object is the
target; one of the sources (the agent trained on that object) is the self-source. For each reading
(graph_domain x shapley) the script reports the self-source's rank by total similarity sum_j Sim_i^j
(1 = most similar) and by total weight, per-dimension ranks, the upsilon used and the cost.
The rollouts are run once per graph_domain and seed; the shapley and upsilon readings are
recomputed from the same per-start values (result_from_samples), so they differ by reading only.

    nice .venv/bin/python scripts/similarity_self_rank.py [--seeds 0 1] [--samples 16] [--groups A B]
        [--targets 1 2 3 4] [--domains source target]

With --targets, the other presets of each group are the targets ("targets the defaults were not
chosen on"); their results go under other_targets.

Writes docs/results/similarity_readings.json.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from app.learning.agent import Agent, load_agent
from app.learning.ddpg import DDPGConfig, init_networks
from app.learning.envs import agent_domain, peg_in_hole
from app.learning.networks import Critic
from app.learning.seed_registry import seed_agent_dir
from app.learning.similarity import (GRAPH_DOMAINS, SHAPLEY_MODES, UPSILON_RULES, SimilarityConfig,
                                     evaluate_similarity, result_from_samples)
from app.presets import load_group, preset, target_label

OUT = Path("docs/results/similarity_readings.json")


def ranks(values: np.ndarray) -> np.ndarray:
    """1 for the largest value along axis 0."""
    return np.argsort(np.argsort(-values, axis=0), axis=0) + 1


def reading_row(res, self_index: int) -> dict:
    sim, w = np.asarray(res.similarity), np.asarray(res.weights)
    total = sim.sum(axis=1)
    return {
        "self_rank_total_sim": int(ranks(total)[self_index]),
        "self_rank_total_weight": int(ranks(w.sum(axis=1))[self_index]),
        "self_rank_per_dimension": ranks(sim)[self_index].tolist(),
        "total_sim": total.round(4).tolist(),
        "total_weight": w.sum(axis=1).round(4).tolist(),
        "self_graph_term": np.asarray(res.graph_term)[self_index].round(4).tolist(),
        "graph_term_range_others": [float(np.delete(np.asarray(res.graph_term), self_index, 0).min().round(4)),
                                    float(np.delete(np.asarray(res.graph_term), self_index, 0).max().round(4))],
        "upsilon_value": round(float(res.settings["upsilon_value"]), 4),
        "similarity_interval": np.asarray(res.intervals.get("similarity", [])).round(4).tolist(),
    }


def rank_on_target(g: str, label: int, seeds: list[int], samples: int, domains: list[str], command: str) -> dict:
    """The group's seed agents as sources, preset `label` of group `g` as the target (its agent is the self-source)."""
    target = preset(g, label)
    env_fn = peg_in_hole(target.assembly.to_dict(), None)
    labels = [p.label for p in load_group(g)]
    agents = [load_agent(seed_agent_dir(g, lab)) for lab in labels]
    sources = [(f"{g}{lab}", a.act, agent_domain(a.record)) for lab, a in zip(labels, agents)]
    self_index = labels.index(label)
    out: dict = {"command": command, "target": target.name, "sources": [s[0] for s in sources],
                 "self": sources[self_index][0], "runs": []}
    for seed in seeds:
        spec = DDPGConfig(seed=seed).network()
        target_actor = Agent(actor=init_networks(spec, seed)[0], critic=Critic(spec)).act
        for domain in domains:
            cfg = SimilarityConfig(samples=samples, graph_domain=domain, seed=seed)
            t0 = time.perf_counter()
            base = evaluate_similarity(env_fn, sources, target_actor, cfg)
            wall = time.perf_counter() - t0
            for shapley in SHAPLEY_MODES:
                for upsilon in (*UPSILON_RULES, 100.0):
                    settings = {**asdict(cfg), "shapley": shapley, "upsilon": upsilon,
                                "contact_fraction": base.settings["contact_fraction"]}
                    res = result_from_samples(base.sources, base.per_start, settings)
                    row = {"seed": seed, "graph_domain": domain, "shapley": shapley, "upsilon": upsilon,
                           "wall_s": round(wall, 1), "wall_s_per_source": round(wall / len(sources), 1),
                           "env_steps": base.env_steps, "contact_fraction": base.settings["contact_fraction"],
                           **reading_row(res, self_index)}
                    out["runs"].append(row)
                    print(target.name, seed, domain, shapley, upsilon, "self rank", row["self_rank_total_sim"],
                          "totals", row["total_sim"], f"{wall:.0f}s", flush=True)
    return out


def main() -> None:
    torch.set_num_threads(1)
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--samples", type=int, default=SimilarityConfig.samples)
    ap.add_argument("--groups", nargs="+", default=["A", "B"])
    ap.add_argument("--targets", type=int, nargs="+", default=None,
                    help="preset labels to use as targets instead of the group's target (kept under other_targets)")
    ap.add_argument("--domains", nargs="+", default=list(GRAPH_DOMAINS), choices=GRAPH_DOMAINS)
    args = ap.parse_args()
    command = "python scripts/similarity_self_rank.py " + " ".join(
        f"--{k} {' '.join(map(str, v)) if isinstance(v, list) else v}" for k, v in vars(args).items() if v is not None)
    out: dict = {"about": __doc__.strip().splitlines()[0], "groups": {}, "other_targets": {}}
    if OUT.is_file():  # a run over some targets keeps the others' figures (each records its own command)
        old = json.loads(OUT.read_text())
        out["groups"], out["other_targets"] = old.get("groups", {}), old.get("other_targets", {})
    for g in args.groups:
        targets = [target_label(g)] if args.targets is None else [t for t in args.targets if t != target_label(g)]
        for label in targets:
            where, key = (out["groups"], g) if args.targets is None else (out["other_targets"], f"{g}{label}")
            where[key] = rank_on_target(g, label, args.seeds, args.samples, args.domains, command)
            OUT.write_text(json.dumps(out, indent=1) + "\n")  # after each target: a long run keeps what it measured


if __name__ == "__main__":
    main()
