"""Step 5: wall time per stage of a reconfiguration job, the similarity stage with one and with two
worker processes, and the API's latency while a job trains (against the idle API, same run).

Embedded topology (SQLite, the filesystem broker): `refit serve --no-worker` plus `refit worker`
processes, all real. Budgets: REFIT_BENCH_EPISODES (default 40) episodes, 20 evaluation starts.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from pipeline.cluster import start_cluster, wait_for  # noqa: E402

from app.presets import preset  # noqa: E402

EPISODES = int(os.environ.get("REFIT_BENCH_EPISODES", "40"))


def latency(client: httpx.Client, path: str, seconds: float) -> dict:
    samples = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        t0 = time.perf_counter()
        client.get(path).raise_for_status()
        samples.append((time.perf_counter() - t0) * 1e3)
        time.sleep(0.02)
    samples.sort()
    return {"n": len(samples), "p50_ms": statistics.median(samples), "p95_ms": samples[int(0.95 * (len(samples) - 1))]}


def run_job(client, target: int, sources: list[int], seed: int) -> dict:
    job = client.post("/api/v1/reconfigurations", json={"target_object_id": target, "source_controller_ids": sources,
                                                       "episodes": EPISODES, "seed": seed, "eval_starts": 20}).json()
    return wait_for(client, job["id"], timeout=3600)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        cluster = start_cluster(f"sqlite:///{workdir / 'refit.sqlite3'}", "", workdir, workers=1)
        try:
            assert cluster.cli("seed", "load").returncode == 0
            with cluster.client() as client:
                target = client.post("/api/v1/objects", json=preset("A", 5).assembly.to_dict()).json()["id"]
                sources = [c["id"] for c in client.get("/api/v1/controllers", params={"kind": "source", "limit": 100}).json()["items"]
                           if c["name"].startswith("A")]
                idle = {p: latency(client, p, 5) for p in ("/api/v1/health", "/api/v1/objects?limit=50")}
                job = client.post("/api/v1/reconfigurations", json={"target_object_id": target, "source_controller_ids": sources,
                                                                   "episodes": EPISODES, "seed": 0, "eval_starts": 20}).json()
                wait_for(client, job["id"], until=lambda j: j["stage"] == "transfer", timeout=3600)
                busy = {p: latency(client, p, 5) for p in ("/api/v1/health", "/api/v1/objects?limit=50")}
                one = wait_for(client, job["id"], timeout=3600)
                cluster.start_worker("second")
                two = run_job(client, target, sources, seed=1)
        finally:
            cluster.stop()
    t1, t2 = one["result"]["timings"], two["result"]["timings"]
    print(f"target A5-pentagon from 4 sources, {EPISODES} episodes, 20 evaluation starts")
    print("wall time per stage [s], one worker:", json.dumps({k: round(v, 1) for k, v in t1.items() if k != "similarity_started_at"}))
    print("wall time per stage [s], two workers:", json.dumps({k: round(v, 1) for k, v in t2.items() if k != "similarity_started_at"}))
    print(f"similarity stage: one worker {t1['similarity']:.1f} s, two workers {t2['similarity']:.1f} s "
          f"(speed-up x{t1['similarity'] / t2['similarity']:.2f})")
    for p in idle:
        print(f"GET {p}: idle p50 {idle[p]['p50_ms']:.1f} ms p95 {idle[p]['p95_ms']:.1f} ms; while training "
              f"p50 {busy[p]['p50_ms']:.1f} ms p95 {busy[p]['p95_ms']:.1f} ms (p95 x{busy[p]['p95_ms'] / idle[p]['p95_ms']:.2f})")


if __name__ == "__main__":
    main()
