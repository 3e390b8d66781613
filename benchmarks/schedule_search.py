"""Step 14: the schedule search's cost. Episodes are what it spends, so:

1. episodes/s per core for every preset and the four shapes outside them that step 14 measures on:
   8 seeded episodes of a gain schedule (the shape of a searched one) on one reused env, CPU time of this
   process (`time.process_time`: what a core spends, whatever else the machine runs);
2. the pool: wall time of one generation-sized batch (48 episodes, A5) on 1 and 2 processes, in the same
   run (wall time: meaningful only on an otherwise idle machine, printed with the load average).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from app.control.schedule import GainSchedule, ScheduleBounds
from app.learning.schedule_episodes import ScheduleEpisodes, run_one
from app.learning.seeding import search_seed
from app.presets import all_presets, preset

REPO = Path(__file__).resolve().parents[1]
EPISODES = 8
SCHEDULE = GainSchedule(0.5, 0.2, 0.5, 0.15, 0.5, 0.2, 0.2, 0.1, bounds=ScheduleBounds(scale_max=0.71))


def _objects() -> list[dict]:
    sys.path.insert(0, str(REPO / "tests"))
    from sim.shapes import EXTRA_SHAPES

    return [p.assembly.to_dict() for p in all_presets()] + [EXTRA_SHAPES[k] for k in ("hexagon", "scalene", "ellipse", "l-shape")]


def episode_rates() -> list[dict]:
    from app.sim.env import PegInHoleEnv

    rows = []
    for obj in _objects():
        env = PegInHoleEnv(obj)
        run_one(env, SCHEDULE, search_seed(0))  # warm: first-episode allocations
        t0 = time.process_time()
        steps = sum(run_one(env, SCHEDULE, search_seed(i))["steps"] for i in range(EPISODES))
        cpu = time.process_time() - t0
        env.close()
        rows.append({"object": obj["name"], "episodes_per_s_per_core": EPISODES / cpu, "cpu_s_per_episode": cpu / EPISODES,
                     "control_steps_per_episode": steps / EPISODES})
        print(f"  {obj['name']:<24} {EPISODES / cpu:6.2f} episodes/s per core ({cpu / EPISODES:.3f} s, "
              f"{steps / EPISODES:.0f} control steps)", flush=True)
    return rows


def pool_scaling() -> dict:
    obj = preset("A", 5).assembly.to_dict()
    seeds = [search_seed(i) for i in range(6)]
    out = {"episodes": 8 * len(seeds), "load_average": os.getloadavg()[0]}
    for n in (1, 2):
        with ScheduleEpisodes(obj, processes=n) as run:
            run([SCHEDULE], seeds[:2])  # the pool's start (imports) is not the batch's cost
            t0 = time.perf_counter()
            run([SCHEDULE] * 8, seeds)
            out[f"wall_s_{n}"] = time.perf_counter() - t0
    print(f"  48 episodes of A5: {out['wall_s_1']:.1f} s on 1 process, {out['wall_s_2']:.1f} s on 2 "
          f"({out['wall_s_1'] / out['wall_s_2']:.2f}x; load average {out['load_average']:.1f})", flush=True)
    return out


def main() -> None:
    print("episodes per second per core (CPU time, one reused env):")
    rates = episode_rates()
    print("the pool:")
    pool = pool_scaling()
    out = REPO / "docs" / "results" / "schedule_search_cost.json"
    out.write_text(json.dumps({"about": "python -m benchmarks schedule_search", "episodes": EPISODES,
                               "schedule": SCHEDULE.to_dict(), "rates": rates, "pool": pool}, indent=1))
    print(f"-> {out.relative_to(REPO)}")


if __name__ == "__main__":
    main()
