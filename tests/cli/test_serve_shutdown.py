"""`refit serve --worker` stopped while a job runs (issue 31, item 8): SIGTERM or Ctrl-C (SIGINT) ends the
embedded worker and everything it started within seconds, and the job goes back to the queue for the
next start, which picks it up.

Before: serve waited 15 s for Celery's warm shutdown (which waits for the job to finish), then killed
the worker, and left the job `running` under the dead worker's lease until the lease expired; killed
by a supervisor during those 15 s, serve left the worker running the job as an orphan (parent 1).

One job, a schedule search (no similarity, no training) long enough to be running at each signal:
each server runs it for a moment only.
"""

from __future__ import annotations

import dataclasses
import signal
import sqlite3
import time
from pathlib import Path

import pytest

from app.presets import preset
from app.sim.env import default_gains
from servers import _state_and_parent, pid_alive, start_api, wait_until

pytestmark = pytest.mark.slow

#: what "within a few seconds" means here: the worker's warm-shutdown grace (3 s) and a margin for a
#: loaded 2-core machine
STOP_S = 10.0


def descendants(pid: int) -> list[int]:
    """Every live process below `pid` (children, their children, ...), from /proc."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        info = _state_and_parent(stat)
        if info is not None and info[0] != "Z":
            children.setdefault(info[1], []).append(int(stat.parent.name))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def job_row(database: Path, job_id: int) -> dict:
    with sqlite3.connect(database) as conn:
        conn.row_factory = sqlite3.Row
        return dict(conn.execute("SELECT state, stage, lease_owner, attempts, message FROM jobs WHERE id = ?",
                                 (job_id,)).fetchone())


def stop_while_running(api, how: signal.Signals) -> tuple[float, list[int]]:
    """Send `how` to serve; (seconds until serve exited, its processes still alive STOP_S after the signal)."""
    tree = descendants(api.process.pid)
    assert tree, "serve runs its embedded worker"
    api.process.send_signal(how)
    sent = time.monotonic()
    assert api.process.wait(STOP_S + 20) == 0, api.log()[-3000:]
    exited = time.monotonic() - sent
    wait_until(lambda: not any(pid_alive(p) for p in tree), timeout=max(0.0, STOP_S - exited))
    return exited, [p for p in tree if pid_alive(p)]


def start_schedule_job(api, database: Path) -> int:
    """A schedule search (the cheapest job that runs for minutes: no similarity, no training) for a
    fresh object and source; returns its id once a worker holds it."""
    with api.client(api.admin_key) as client:
        assembly = preset("A", 1).assembly
        obj = client.post("/api/v1/objects", json=assembly.to_dict()).raise_for_status().json()
        source = client.post("/api/v1/controllers", json={
            "object_id": obj["id"], "name": "A1", "gains": dataclasses.asdict(default_gains(assembly))}).raise_for_status().json()
        job = client.post("/api/v1/reconfigurations", json={
            "target_object_id": obj["id"], "source_controller_ids": [source["id"]], "method": "schedule",
            "schedule_episodes": 2000, "scan_starts": 1, "eval_starts": 2}).raise_for_status().json()
    assert wait_until(lambda: job_row(database, job["id"])["lease_owner"] is not None), job_row(database, job["id"])
    return job["id"]


def test_serve_stops_its_worker_and_hands_the_running_job_back(tmp_path):
    database = tmp_path / "refit.sqlite3"
    api = start_api(f"sqlite:///{database}", tmp_path, worker=True, REFIT_BROKER_URL="")
    try:
        job_id = start_schedule_job(api, database)
        exited, survivors = stop_while_running(api, signal.SIGTERM)
        assert not survivors, f"alive {STOP_S:g} s after SIGTERM: {survivors}\n{api.log()[-3000:]}"
        assert exited < STOP_S, exited
        row = job_row(database, job_id)
        # queued, nobody's lease, this start given back (stopping the service is not the job's failure)
        assert row["state"] == "queued" and row["lease_owner"] is None and row["attempts"] == 0, row
        assert "stopped with the service" in row["message"]
        assert f"job {job_id}: re-queued, serve stopped its worker" in api.log()
    finally:
        api.stop()

    # the next start picks the job up (its message waits in the embedded broker's folder); Ctrl-C then
    # stops this one the same way
    again = start_api(f"sqlite:///{database}", tmp_path, worker=True, REFIT_BROKER_URL="")
    try:
        resumed = wait_until(lambda: (row := job_row(database, job_id))["lease_owner"] is not None and row)
        assert resumed and resumed["state"] == "running" and resumed["attempts"] == 1, (resumed, again.log()[-3000:])
        exited, survivors = stop_while_running(again, signal.SIGINT)
        assert not survivors and exited < STOP_S, (exited, survivors, again.log()[-3000:])
        row = job_row(database, job_id)
        assert row["state"] == "queued" and row["lease_owner"] is None and row["attempts"] == 0, row
    finally:
        again.stop()
