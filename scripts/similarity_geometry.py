"""Does Algorithm 1's similarity follow the geometry? (step 9, issue 12 item 4)

For each group, the group's seed agents are the sources; the targets are the group's own target object
and a shape outside the presets. For each target and reading, the Spearman correlation between each
source's total similarity sum_j Sim_i^j and its geometric closeness to the target, -d_i, where

    d_i = || log f(source_i) - log f(target) ||,  f = (s_x, s_y, s_z, R_hat, L)

(the FPM shape-scale vector of app.control.fpm.shape_scales without its repeated alpha = s_y, beta = s_x,
the characteristic radius and the depth; logarithms, so that the distance is about ratios and has no
unit). rho > 0: the sources Sim ranks closest are the geometrically closest. The measure was fixed before
the run; with 5 sources a rho of 0.9 or more is needed for p < 0.05.

The group targets' similarities are read from docs/results/similarity_readings.json (the self-rank run,
scripts/similarity_self_rank.py); the outside shapes' are evaluated here (seed 0, 16 contact starts).

    nice .venv/bin/python scripts/similarity_geometry.py

Writes docs/results/similarity_geometry.json and .png.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from app.cli.sim_cmds import HEXAGON
from app.control.fpm import shape_scales
from app.control.geometry import load_assembly_object
from app.learning.agent import Agent, load_agent
from app.learning.ddpg import DDPGConfig, init_networks
from app.learning.envs import agent_domain, peg_in_hole
from app.learning.networks import Critic
from app.learning.seed_registry import seed_agent_dir
from app.learning.similarity import SimilarityConfig, evaluate_similarity, result_from_samples
from app.presets import load_group, target_label

RESULTS = Path("docs/results")
#: the readings compared: the default (source-domain graphs, signed Shapley, upsilon by the magnitude rule)
#: and the literal one of before step 9 (target-domain graphs, |phi|, upsilon 100)
READINGS = {"default": ("source", "signed", "auto"), "literal": ("target", "abs", 100.0)}
#: shapes outside the presets, one per group (the gain landscape's hexagon; a stadium for the unions of B)
OUTSIDE = {
    "A": HEXAGON,
    "B": {"name": "stadium-outside-presets", "section": {"kind": "union", "parts": [
        {"kind": "circle", "radius_mm": 4.0, "offset_mm": [-6.0, 0.0]},
        {"kind": "circle", "radius_mm": 4.0, "offset_mm": [6.0, 0.0]},
        {"kind": "rectangle", "width_mm": 12.0, "height_mm": 8.0}]}, "depth_mm": 20.0, "clearance_mm": 0.1},
}


def features(assembly) -> np.ndarray:
    s = shape_scales(assembly.section)
    return np.log([s.x, s.y, s.z, assembly.section.R_hat_mm, assembly.depth_m * 1e3])


def correlation(total_sim: list[float], distance: list[float]) -> dict:
    rho, p = spearmanr(total_sim, -np.asarray(distance))
    return {"spearman_rho": round(float(rho), 4), "p_value": round(float(p), 4)}


def main() -> None:
    torch.set_num_threads(1)
    readings = json.loads((RESULTS / "similarity_readings.json").read_text())["groups"]
    out: dict = {"about": __doc__.strip().splitlines()[0] + " python scripts/similarity_geometry.py",
                 "distance": "|| log(s_x, s_y, s_z, R_hat, L)_source - (...)_target ||", "groups": {}}
    for g in ("A", "B"):
        presets = load_group(g)
        agents = [load_agent(seed_agent_dir(g, p.label)) for p in presets]
        names = [f"{g}{p.label}" for p in presets]
        group_target = next(p for p in presets if p.label == target_label(g))
        rows = []
        # the group target: the self-rank run's totals (every seed it ran)
        d_group = [float(np.linalg.norm(features(p.assembly) - features(group_target.assembly))) for p in presets]
        for run in readings[g]["runs"]:
            for name, (domain, shapley, upsilon) in READINGS.items():
                if (run["graph_domain"], run["shapley"], run["upsilon"]) == (domain, shapley, upsilon):
                    rows.append({"target": group_target.name, "seed": run["seed"], "reading": name,
                                 "total_sim": run["total_sim"], "distance": d_group,
                                 **correlation(run["total_sim"], d_group)})
        # the shape outside the presets, evaluated here
        outside = load_assembly_object(OUTSIDE[g])
        d_out = [float(np.linalg.norm(features(p.assembly) - features(outside))) for p in presets]
        env_fn = peg_in_hole(OUTSIDE[g], None)
        sources = [(n, a.act, agent_domain(a.record)) for n, a in zip(names, agents)]
        spec = DDPGConfig(seed=0).network()
        target_actor = Agent(actor=init_networks(spec, 0)[0], critic=Critic(spec)).act
        for name, (domain, shapley, upsilon) in READINGS.items():
            t0 = time.perf_counter()
            cfg = SimilarityConfig(graph_domain=domain, seed=0)
            base = evaluate_similarity(env_fn, sources, target_actor, cfg)
            res = result_from_samples(base.sources, base.per_start,
                                      {**asdict(cfg), "shapley": shapley, "upsilon": upsilon,
                                       "contact_fraction": base.settings["contact_fraction"]})
            total = np.asarray(res.similarity).sum(axis=1).round(4).tolist()
            rows.append({"target": outside.name, "seed": 0, "reading": name, "total_sim": total, "distance": d_out,
                         "wall_s": round(time.perf_counter() - t0, 1), **correlation(total, d_out)})
            print(g, outside.name, name, rows[-1]["spearman_rho"], total, flush=True)
        out["groups"][g] = {"sources": names, "rows": rows}
        (RESULTS / "similarity_geometry.json").write_text(json.dumps(out, indent=1) + "\n")
    plot(out)


def plot(out: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(g, r) for g, d in out["groups"].items() for r in d["rows"] if r["reading"] == "default" and r["seed"] == 0]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.4), squeeze=False)
    for ax, (g, r) in zip(axes[0], panels):
        ax.scatter(r["distance"], r["total_sim"])
        for name, x, y in zip(out["groups"][g]["sources"], r["distance"], r["total_sim"]):
            ax.annotate(name, (x, y), fontsize=8, xytext=(3, 3), textcoords="offset points")
        ax.set_title(f"{r['target']}\nSpearman rho {r['spearman_rho']:+.2f}", fontsize=9)
        ax.set_xlabel("geometric distance d_i")
        ax.set_ylabel("total Sim_i")
    fig.tight_layout()
    fig.savefig(RESULTS / "similarity_geometry.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
