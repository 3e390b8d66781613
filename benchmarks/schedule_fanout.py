"""Issue 21, item 5: the schedule search fanned out over the cluster's workers, with 1 and 2 workers in
the same run.

The topology of tests/pipeline/cluster.py with the service's defaults (PostgreSQL with its durable
defaults, Redis, the API, N `refit worker` processes of one process each, REFIT_SEARCH_PROCESSES=1, no
test knobs for leases). For N = 1, then N = 2, on a fresh database each: the seed registry, then one job
of the default shape: A5 from group A's four sources, `method = "schedule"` (ETCL, the constant scan on
16 starts, CMA-ES over `--episodes`, the four-way evaluation on `--eval-starts`, the bundle). Measured,
fixed before the run: the job's wall time (started_at -> finished_at, as the API reports them), the
schedule stage's (`result.timings.schedule`), the worker processes' CPU time over the job (what the
fan-out costs in messaging, claims and waiting, beside the episodes), and the chunks each worker ran
(`result.schedule.fan_out`).
The two runs must ship the same schedule (checked; the run fails otherwise). Wall time is the measure,
so the load average is printed beside it: rerun on an idle machine for the speed-up.

    .venv/bin/python -m benchmarks.schedule_fanout [--episodes 960] [--eval-starts 100] [--method schedule]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the tests' real-server helpers
from pipeline.cluster import REPO, RedisServer, start_cluster, wait_for  # noqa: E402
from servers import PostgresServer  # noqa: E402

from app.presets import preset  # noqa: E402

OUT = REPO / "docs" / "results" / "schedule_fanout.json"


def _seconds(job: dict, a: str, b: str) -> float:
    return (dt.datetime.fromisoformat(job[b]) - dt.datetime.fromisoformat(job[a])).total_seconds()


def cpu_s(pids: list[int]) -> float:
    """User + system CPU seconds of these live processes so far (/proc/<pid>/stat, fields 14 and 15)."""
    total = 0
    for pid in pids:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        total += int(fields[11]) + int(fields[12])
    return total / os.sysconf("SC_CLK_TCK")


def run(pg: PostgresServer, root: Path, workers: int, body: dict) -> dict:
    """One job on a fresh cluster of `workers` worker processes; its times and who ran its chunks."""
    workdir = root / f"workers-{workers}"
    workdir.mkdir(parents=True)
    redis = RedisServer.start()
    cluster = start_cluster(pg.create_database(f"fanout_{workers}"), redis.url, workdir, workers=workers,
                            fast_leases=False, REFIT_SEARCH_PROCESSES="1")
    try:
        subprocess.run([sys.executable, "-m", "app.cli", "seed", "load"], env=cluster.env, cwd=REPO, check=True,
                       capture_output=True, timeout=300)
        with cluster.client() as c:
            target = c.post("/api/v1/objects", json=preset("A", 5).assembly.to_dict()).raise_for_status().json()["id"]
            sources = [x["id"] for x in c.get("/api/v1/controllers", params={"kind": "source", "limit": 100}).json()["items"]
                       if x["name"].startswith("A")]
            pids = [w.process.pid for w in cluster.workers]
            load_before = os.getloadavg()
            cpu_before = cpu_s(pids)
            job = c.post("/api/v1/reconfigurations", json={"target_object_id": target, "source_controller_ids": sources,
                                                           **body}).raise_for_status().json()
            done = wait_for(c, job["id"], timeout=6 * 3600, logs=cluster.logs)
            cpu_after = cpu_s(pids)
    finally:
        cluster.stop()
        redis.stop()
    assert done["state"] == "succeeded", done
    schedule = done["result"]["schedule"]
    return {
        "workers": workers,
        "job_wall_s": round(_seconds(done, "started_at", "finished_at"), 2),
        "schedule_stage_s": round(done["result"]["timings"]["schedule"], 2),
        "timings_s": {k: round(v, 2) for k, v in done["result"]["timings"].items() if not k.endswith("_at")},
        "episodes": {"scan": schedule["scan_episodes"], "search": schedule["episodes"]},
        "chunks_by_worker": sorted(v["chunks"] for v in schedule["fan_out"]["by_worker"].values()),
        "episodes_by_worker": sorted(v["episodes"] for v in schedule["fan_out"]["by_worker"].values()),
        "schedule": schedule["schedule"],
        "champion": done["result"]["evaluation"]["champion"],
        # the worker processes' CPU time while the job ran: what the job cost, whatever else the machine ran
        "workers_cpu_s": round(cpu_after - cpu_before, 1),
        "load_average_at_start": [round(x, 2) for x in load_before],
        "load_average_at_end": [round(x, 2) for x in os.getloadavg()],
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.schedule_fanout", description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=960, help="the search's budget (default 960, a job's default)")
    parser.add_argument("--eval-starts", type=int, default=100, help="evaluation starts (default 100, a job's default)")
    parser.add_argument("--method", default="schedule", help="the job's method (default schedule: no training)")
    args = parser.parse_args(argv or [])
    body = {"method": args.method, "schedule_episodes": args.episodes, "eval_starts": args.eval_starts, "seed": 0}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="refit-fanout-") as tmp:
        pg = PostgresServer.start(durable=True)
        try:
            runs = [run(pg, Path(tmp), n, body) for n in (1, 2)]
        finally:
            pg.stop()
    one, two = runs
    assert one["schedule"] == two["schedule"], "1 and 2 workers shipped different schedules"
    out = {"about": "python -m benchmarks.schedule_fanout " + " ".join(argv or []), "job": body, "runs": runs,
           "speed_up": {"job": round(one["job_wall_s"] / two["job_wall_s"], 3),
                        "schedule_stage": round(one["schedule_stage_s"] / two["schedule_stage_s"], 3)},
           "benchmark_wall_s": round(time.perf_counter() - t0, 1), "cpus": os.cpu_count()}
    for r in runs:
        print(f"{r['workers']} worker(s): job {r['job_wall_s']:.1f} s, schedule stage {r['schedule_stage_s']:.1f} s "
              f"({r['episodes']['scan']} scan + {r['episodes']['search']} search episodes; chunks per worker "
              f"{r['chunks_by_worker']}); load average {r['load_average_at_start'][0]:.1f} -> "
              f"{r['load_average_at_end'][0]:.1f}", flush=True)
    print(f"speed-up with 2 workers: job x{out['speed_up']['job']:.2f}, schedule stage "
          f"x{out['speed_up']['schedule_stage']:.2f} (same schedule shipped: yes)")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(out, indent=1))
    print(f"-> {OUT.relative_to(REPO)}")


if __name__ == "__main__":
    main(sys.argv[1:])
