"""Step 14 (issue 21 item 2): what the contact of circles and unions costs, before and after.

Scene layouts, all built and timed in this one run (interleaved round by round, so that the machine's
load falls on each alike):

- `before`: the scene as it was (`hidden_block_collides=True`: byte-identical MJCF);
- `hidden block off`: the wall layer's pieces behind the band no longer collide (no element reaches
  them; the default scene);
- `+ tip ring body`: and the tip ring in a welded body of its own;
- `+ side sectors 4`, `+ side sectors 8`: and, instead, the side elements in 4 or 8 welded sector bodies.

Per object and layout: physics steps/s over one seeded constant-gain insertion replayed as a bare
`mj_step` loop (as `benchmarks/sim_physics.py` does), and episodes/s per core of the schedule search's
episode (`run_one` with `schedule_search.SCHEDULE`, seeds 0-3). CPU time of this process
(`time.process_time`), best of `ROUNDS`. Then the fidelity measure fixed before the run: step 2/11's
probes (`probes.probe`: lateral and tilt stiffness against the FPM, penetration under 10 N) for `before`
and the default layout, their relative change (aim: every one within 3 %), and the search episodes'
returns and steps on the same seeds. Writes docs/results/contact_cost.json.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from app.learning.schedule_episodes import run_one
from app.learning.seeding import search_seed
from app.presets import preset
from app.sim.env import EnvConfig, PegInHoleEnv
from app.sim.probes import probe
from app.sim.scene import SceneConfig
from benchmarks.schedule_search import SCHEDULE
from benchmarks.sim_physics import _episode, _raw

REPO = Path(__file__).resolve().parents[1]
OBJECTS = {"A1": ("A", 1), "B1": ("B", 1), "B2": ("B", 2), "B5": ("B", 5), "A3 (square, control)": ("A", 3)}
LAYOUTS = {
    "before": SceneConfig(hidden_block_collides=True),
    "hidden block off": SceneConfig(),
    "+ tip ring body": SceneConfig(tip_ring_body=True),
    "+ side sectors 4": SceneConfig(contact_sectors=4),
    "+ side sectors 8": SceneConfig(contact_sectors=8),
}
SEEDS = 4
ROUNDS = 4
PROBE_KEYS = ("x", "y", "alpha", "beta")


def _time_layouts(label: str, asm) -> dict:
    envs = {name: PegInHoleEnv(asm, config=EnvConfig(scene=cfg)) for name, cfg in LAYOUTS.items()}
    best = {name: {"physics": float("inf"), "episodes": float("inf")} for name in envs}
    episodes = {}
    for _ in range(ROUNDS):
        for name, env in envs.items():
            _, _, ctrls = _episode(env)
            physics = _raw(env, ctrls) / (len(ctrls) * env.plant.n_substeps)
            run_one(env, SCHEDULE, search_seed(0))  # warm
            t0 = time.process_time()
            eps = [run_one(env, SCHEDULE, search_seed(i)) for i in range(SEEDS)]
            cpu = time.process_time() - t0
            best[name]["physics"] = min(best[name]["physics"], physics)
            best[name]["episodes"] = min(best[name]["episodes"], cpu / SEEDS)
            episodes[name] = eps
    out = {}
    for name, env in envs.items():
        out[name] = {
            "physics_steps_per_s": 1.0 / best[name]["physics"],
            "episodes_per_s_per_core": 1.0 / best[name]["episodes"],
            "bodies": env.plant.model.nbody,
            "episodes": [{k: e[k] for k in ("seed", "return", "steps", "success", "peak_force_n")} for e in episodes[name]],
        }
        env.close()
    base = out["before"]
    for name, row in out.items():
        row["physics_speedup"] = row["physics_steps_per_s"] / base["physics_steps_per_s"]
        row["episode_speedup"] = row["episodes_per_s_per_core"] / base["episodes_per_s_per_core"]
        print(f"  {label:<22} {name:<17} physics {row['physics_steps_per_s']:8,.0f} steps/s ({row['physics_speedup']:.2f}x)  "
              f"episodes {row['episodes_per_s_per_core']:5.2f}/s ({row['episode_speedup']:.2f}x)", flush=True)
    return out


def _probe_change(asm, layout: str) -> dict:
    before, after = probe(asm, LAYOUTS["before"]), probe(asm, LAYOUTS[layout])
    figures = {f"stiffness_{k}": (before["stiffness_measured"][k], after["stiffness_measured"][k]) for k in PROBE_KEYS}
    figures["penetration_mm_at_10n"] = (before["penetration_mm_at_10n"], after["penetration_mm_at_10n"])
    change = {k: a / b - 1.0 for k, (b, a) in figures.items()}
    return {"before": {k: b for k, (b, _) in figures.items()}, "after": {k: a for k, (_, a) in figures.items()},
            "relative_change": change, "max_abs_relative_change": max(abs(v) for v in change.values()),
            "ratio_to_fpm_before": before["stiffness_ratio"], "ratio_to_fpm_after": after["stiffness_ratio"],
            "warnings_after": {"stiffness": after["warnings"], "penetration": after["penetration"]["warnings"]}}


def main() -> None:
    layout = next(n for n, c in LAYOUTS.items() if c == SceneConfig())  # the default scene's layout
    load = os.getloadavg()
    print(f"load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}; default layout: {layout}")
    timing, fidelity = {}, {}
    for label, (g, n) in OBJECTS.items():
        asm = preset(g, n).assembly
        timing[label] = _time_layouts(label, asm)
        fidelity[label] = _probe_change(asm, layout)
        ch = fidelity[label]["relative_change"]
        print(f"  {label:<22} probes, {layout} against before: " + ", ".join(f"{k} {v * 100:+.3f} %" for k, v in ch.items()), flush=True)
    out = REPO / "docs" / "results" / "contact_cost.json"
    out.write_text(json.dumps({
        "about": "python -m benchmarks contact_cost (CPU time of one process, best of rounds; probes: app.sim.probes.probe)",
        "load_average_start": load, "load_average_end": os.getloadavg(), "rounds": ROUNDS, "seeds": SEEDS,
        "layouts": {n: {k: getattr(c, k) for k in ("hidden_block_collides", "tip_ring_body", "contact_sectors")} for n, c in LAYOUTS.items()},
        "default_layout": layout, "timing": timing, "probes": fidelity,
    }, indent=1))
    print(f"-> {out.relative_to(REPO)}")


if __name__ == "__main__":
    main()
