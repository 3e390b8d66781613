"""Jobs and event streams under load (issue 31, items 5 and 6), on one `refit serve` over loopback:

1. cancel latency: a schedule-only job (`"method": "schedule"`, 64 scan starts, so that it is in its
   constant scan when the cancel comes) on the embedded worker; seconds from the cancel's 202 to the
   job's state `cancelled`;
2. /health while N job event streams are open on one read key (the stream caps raised to let them all
   in, so that what is measured is what an open stream costs): /health's median and worst of 20 calls;
3. the same N streams against the default caps: how many are admitted, and the status of the rest.

    .venv/bin/python -m benchmarks job_bounds                                  # this checkout's server
    REFIT_BENCH_CWD=/tmp/refit-before .venv/bin/python -m benchmarks job_bounds  # the same script, older server

(REFIT_BENCH_CWD runs `refit serve` from that tree, so that `app` imports from there.) With
REFIT_BENCH_WRITE=<name> the figures go to docs/results/<name>.json as well.
"""

from __future__ import annotations

import asyncio
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the tests' real-server helpers and inputs
from api.helpers import GAINS, cuboid  # noqa: E402
from servers import start_api  # noqa: E402

STREAM_COUNTS = (400, 1000)
HEALTH_CALLS = 20
CANCEL_WAIT_S = 180


def _server_tree() -> Path | None:
    tree = os.environ.get("REFIT_BENCH_CWD")
    return Path(tree) if tree else None


def _setup(c: httpx.Client) -> tuple[int, int]:
    target = c.post("/api/v1/objects", json=cuboid(side=10.0)).json()
    source = c.post("/api/v1/controllers", json={"object_id": target["id"], "gains": GAINS}).json()
    return target["id"], source["id"]


def cancel_latency() -> dict:
    with tempfile.TemporaryDirectory() as d:
        server = start_api(f"sqlite:///{d}/refit.sqlite3", Path(d), worker=True, cwd=_server_tree())
        try:
            with server.client(server.admin_key) as c:
                target, source = _setup(c)
                job = c.post("/api/v1/reconfigurations", json={
                    "target_object_id": target, "source_controller_ids": [source], "method": "schedule",
                    "scan_starts": 64, "schedule_episodes": 960, "eval_starts": 100}).json()
                deadline = time.monotonic() + 120
                while time.monotonic() < deadline:  # in its schedule stage (the scan), a few seconds in
                    j = c.get(f"/api/v1/reconfigurations/{job['id']}").json()
                    if j["stage"] == "schedule":
                        break
                    time.sleep(0.2)
                time.sleep(3.0)
                stage = c.get(f"/api/v1/reconfigurations/{job['id']}").json()["stage"]
                t0 = time.monotonic()
                assert c.post(f"/api/v1/reconfigurations/{job['id']}/cancel").status_code == 202
                state = None
                while time.monotonic() - t0 < CANCEL_WAIT_S:
                    state = c.get(f"/api/v1/reconfigurations/{job['id']}").json()["state"]
                    if state == "cancelled":
                        break
                    time.sleep(0.1)
                took = time.monotonic() - t0
        finally:
            server.stop()
    print(f"cancel of a running schedule-only job (stage {stage}): {took:.1f} s to state {state}")
    return {"stage_at_cancel": stage, "seconds_to_cancelled": round(took, 2), "state": state}


async def _open_streams(host: str, port: int, path: str, key: str, n: int) -> tuple[list, list]:
    """n raw HTTP/1.1 requests for the stream; each one's status line, and the open writers (to close)."""
    async def one():
        reader, writer = await asyncio.open_connection(host, port)
        writer.write(f"GET {path} HTTP/1.1\r\nHost: {host}\r\nX-API-Key: {key}\r\nAccept: text/event-stream\r\n\r\n".encode())
        await writer.drain()
        try:
            line = await asyncio.wait_for(reader.readline(), 60)
        except TimeoutError:
            line = b"HTTP/1.1 000 timeout"
        return int(line.split()[1]) if line else 0, writer

    out = []
    for lo in range(0, n, 100):  # 100 connections at a time: the listen backlog
        out += await asyncio.gather(*(one() for _ in range(min(100, n - lo))))
    return [s for s, _ in out], [w for _, w in out]


def _health(base: str) -> dict:
    times = []
    with httpx.Client(base_url=base, timeout=60) as c:
        for _ in range(HEALTH_CALLS):
            t0 = time.perf_counter()
            c.get("/api/v1/health")
            times.append(time.perf_counter() - t0)
            time.sleep(0.05)
    return {"p50_s": round(statistics.median(times), 4), "max_s": round(max(times), 4)}


def streams(caps: dict[str, str]) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as d:
        server = start_api(f"sqlite:///{d}/refit.sqlite3", Path(d), cwd=_server_tree(), **caps)
        try:
            with server.client(server.admin_key) as c:
                target, source = _setup(c)
                job = c.post("/api/v1/reconfigurations", json={"target_object_id": target,
                                                               "source_controller_ids": [source]}).json()
                read_key = c.post("/api/v1/keys", json={"scope": "read", "label": "streams"}).json()["key"]
            host, port = server.base_url.removeprefix("http://").split(":")
            path = f"/api/v1/reconfigurations/{job['id']}/events?max_seconds=600"
            for n in STREAM_COUNTS:
                async def run(n=n):
                    statuses, writers = await _open_streams(host, int(port), path, read_key, n)
                    await asyncio.sleep(2.0)  # let the streams settle into their polling
                    health = await asyncio.to_thread(_health, server.base_url)
                    for w in writers:
                        w.close()
                    await asyncio.sleep(1.0)
                    return statuses, health

                statuses, health = asyncio.run(run())
                counts = {str(s): statuses.count(s) for s in sorted(set(statuses))}
                print(f"{n} streams ({'caps ' + ', '.join(f'{k}={v}' for k, v in caps.items()) if caps else 'default caps'}): "
                      f"statuses {counts}; /health p50 {health['p50_s'] * 1000:.0f} ms, max {health['max_s'] * 1000:.0f} ms")
                rows.append({"streams": n, "caps": caps or "default", "statuses": counts, "health": health})
                time.sleep(2.0)
        finally:
            server.stop()
    return rows


def main() -> None:
    raised = {"REFIT_EVENT_STREAMS_PER_KEY": "2000", "REFIT_EVENT_STREAMS_MAX": "2000"}
    out = {"cancel": cancel_latency(), "streams_caps_raised": streams(raised), "streams_default_caps": streams({})}
    if os.environ.get("REFIT_BENCH_WRITE"):
        path = Path(__file__).resolve().parents[1] / "docs" / "results" / f"{os.environ['REFIT_BENCH_WRITE']}.json"
        path.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {path.name}")


if __name__ == "__main__":
    main()
