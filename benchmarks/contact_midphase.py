"""Step 14 (issue 21 item 2): MuJoCo's midphase work per physics step, counted (not timed), per scene layout.

Timings on the shared machine move by +-20 % with its load; the number of bounding-box tests MuJoCo's
midphase makes in a given state does not. This replays `mj_collideTree` (MuJoCo 3-4,
engine_collision_driver.c: body:body pairs, oriented-box test of the two nodes, at two leaves the
bounding-sphere filter and the geoms' own boxes, the larger node split first) in Python over the
compiled model's bounding-volume trees and counts, per step: node tests, leaf tests, and leaf pairs
that reach the narrow phase (their boxes overlap and their collision bits match). Every body pair that
MuJoCo's filters allow is walked, as if the broadphase passed it (an upper bound where sweep-and-prune
would drop a pair: such a pair costs one failed root test here). MuJoCo has no API that reports these
counts. Writes docs/results/contact_midphase.json.
"""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np

from app.presets import preset
from app.sim.plant import Plant
from app.sim.scene import build_scene
from benchmarks.contact_cost import LAYOUTS, OBJECTS

REPO = Path(__file__).resolve().parents[1]


def _boxes_overlap(box1, box2, pos1, mat1, pos2, mat2) -> bool:
    """MuJoCo's mj_collideOBB: boxes (centre, half sizes) in frames (pos, 3x3), tested on both boxes' face axes."""
    c1, c2 = mat1 @ box1[:3] + pos1, mat2 @ box2[:3] + pos2
    for axes in (mat1, mat2):
        for n in axes.T:
            r1 = np.abs(box1[3:] * (mat1.T @ n)).sum()
            r2 = np.abs(box2[3:] * (mat2.T @ n)).sum()
            if r1 + r2 < abs(n @ (c2 - c1)):
                return False
    return True


def _walk(m, d, b1: int, b2: int) -> np.ndarray:
    """(node tests, leaf tests, narrow-phase pairs) of mj_collideTree for bodies b1, b2."""
    adr1, adr2 = m.body_bvhadr[b1], m.body_bvhadr[b2]
    child, box, geom_of = m.bvh_child.reshape(-1, 2), m.bvh_aabb.reshape(-1, 6), m.bvh_nodeid
    frame1 = (d.xipos[b1], d.ximat[b1].reshape(3, 3))
    frame2 = (d.xipos[b2], d.ximat[b2].reshape(3, 3))
    counts = np.zeros(3, int)
    stack = [(0, 0)]
    while stack:
        n1, n2 = stack.pop()
        leaf1, leaf2 = (child[adr1 + n1] < 0).all(), (child[adr2 + n2] < 0).all()
        if leaf1 and leaf2:
            g1, g2 = geom_of[adr1 + n1], geom_of[adr2 + n2]
            if np.linalg.norm(d.geom_xpos[g1] - d.geom_xpos[g2]) > m.geom_rbound[g1] + m.geom_rbound[g2]:
                continue
            counts[1] += 1
            if _boxes_overlap(m.geom_aabb[g1], m.geom_aabb[g2], d.geom_xpos[g1], d.geom_xmat[g1].reshape(3, 3),
                              d.geom_xpos[g2], d.geom_xmat[g2].reshape(3, 3)):
                counts[2] += bool((m.geom_contype[g1] & m.geom_conaffinity[g2]) | (m.geom_contype[g2] & m.geom_conaffinity[g1]))
            continue
        counts[0] += 1
        if not _boxes_overlap(box[adr1 + n1], box[adr2 + n2], *frame1, *frame2):
            continue
        s1, s2 = box[adr1 + n1][3:], box[adr2 + n2][3:]
        split_first = not leaf1 and (leaf2 or s1 @ np.roll(s1, 1) > s2 @ np.roll(s2, 1))  # larger surface first
        if split_first:
            stack += [(c, n2) for c in child[adr1 + n1] if c != -1]
        else:
            stack += [(n1, c) for c in child[adr2 + n2] if c != -1]
    return counts


def midphase_counts(m, d) -> dict:
    """Counts over every body pair that MuJoCo's body filters let through (same weld, both static, bits)."""
    bodies = [b for b in range(m.nbody) if m.body_bvhadr[b] >= 0 and (m.body_contype[b] or m.body_conaffinity[b])]
    total, pairs = np.zeros(3, int), 0
    for i, b1 in enumerate(bodies):
        for b2 in bodies[i + 1:]:
            w1, w2 = m.body_weldid[b1], m.body_weldid[b2]
            static = m.body_dofnum[w1] == 0 and m.body_dofnum[w2] == 0
            bits = (m.body_contype[b1] & m.body_conaffinity[b2]) | (m.body_contype[b2] & m.body_conaffinity[b1])
            if w1 == w2 or static or not bits:
                continue
            pairs += 1
            total += _walk(m, d, b1, b2)
    return {"body_pairs": pairs, "node_tests": int(total[0]), "leaf_tests": int(total[1]),
            "box_tests": int(total[0] + total[1]), "narrow_phase_pairs": int(total[2])}


def main() -> None:
    rows = {}
    for label, (g, n) in OBJECTS.items():
        asm = preset(g, n).assembly
        depth, c = asm.depth_m, asm.clearance_m
        states = {"l = L/2, centred": [0, 0, -depth / 2, 0, 0, 0], "l = 0.95 L, centred": [0, 0, -0.95 * depth, 0, 0, 0],
                  "pressed at l = L": [c + 4e-5, 0, -depth, 0, 0, 0], "entering, 0.4 mm off": [4e-4, 0, -2e-3, 0, 0, 0]}
        rows[label] = {}
        for name, cfg in LAYOUTS.items():
            plant = Plant(build_scene(asm, cfg))
            rows[label][name] = {}
            for state, pose in states.items():
                plant.set_pose(pose)
                rows[label][name][state] = midphase_counts(plant.model, plant.data) | {"contacts": int(plant.data.ncon)}
            print(f"  {label:<22} {name:<20} box tests: " + ", ".join(
                f"{s} {r['box_tests']} ({r['narrow_phase_pairs']} to the narrow phase)" for s, r in rows[label][name].items()), flush=True)
    out = REPO / "docs" / "results" / "contact_midphase.json"
    out.write_text(json.dumps({"about": "python -m benchmarks contact_midphase (MuJoCo's midphase replayed and counted, "
                               f"mujoco {mujoco.__version__})", "counts": rows}, indent=1))
    print(f"-> {out.relative_to(REPO)}")


if __name__ == "__main__":
    main()
