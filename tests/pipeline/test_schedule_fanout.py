"""The schedule search on the cluster (issue 21, item 5): PostgreSQL, Redis, two real Celery workers and
the API. Its chunks run on both workers, the schedule is the local runner's, a worker killed mid-search
(a helper, then the stage's own worker) changes nothing in what ships, and cancel still stops it."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from app.control.etcl import Gains
from app.learning.schedule_episodes import ScheduleEpisodes
from app.learning.schedule_search import constant_scan, search_schedule
from app.pipeline import jobs, stages
from app.pipeline.sources import load_object
from app.registry.db import Database
from app.registry.models import Job, ScheduleChunk
from pipeline.cluster import Cluster, wait_for
from pipeline.test_cluster import cluster, group_a, redis_server  # noqa: F401  (fixtures: a cluster of two workers)
from servers import postgres_server  # noqa: F401  (fixture)
from servers import wait_until

pytestmark = [pytest.mark.services, pytest.mark.slow]

#: a small job of the default shape: the scan (9 scales x 4 starts), 2 generations of 8 candidates x 6 starts,
#: from the best constant (the seed sources carry schedules: "auto" would start from their mixture, which
#: the local search below does not)
PARAMS = {"method": "schedule", "schedule_episodes": 96, "scan_starts": 4, "eval_starts": 2, "seed": 0,
          "schedule_start": "cold"}


@pytest.fixture(scope="module")
def db(cluster: Cluster):  # noqa: F811
    database = Database(cluster.env["REFIT_DATABASE_URL"])
    yield database
    database.dispose()


def submit(cluster: Cluster, group_a: dict, **kw) -> dict:  # noqa: F811
    with cluster.client() as client:
        r = client.post("/api/v1/reconfigurations", json={
            "target_object_id": group_a["target"], "source_controller_ids": group_a["sources"], **PARAMS, **kw})
        assert r.status_code == 202, r.text
        return r.json()


def finished(cluster: Cluster, job_id: int) -> dict:  # noqa: F811
    with cluster.client() as client:
        done = wait_for(client, job_id, timeout=900, logs=cluster.logs)
    assert done["state"] == "succeeded", (done, cluster.logs())
    return done


@pytest.fixture(scope="module")
def uninterrupted(cluster, group_a, db) -> dict:  # noqa: F811
    """The job run once on the cluster, and the same search run here in one process (the local runner)."""
    done = finished(cluster, submit(cluster, group_a)["id"])
    scan_cfg, cfg = stages.schedule_configs(PARAMS)
    target = load_object(db, group_a["target"]).to_dict()
    gains = Gains.from_dict(done["result"]["etcl"]["gains"]).as_dict()  # what the stage reads (stages.job_gains)
    with ScheduleEpisodes(target, gains) as run:
        local = search_schedule(run, cfg, scan_cfg, scan=constant_scan(run, scan_cfg))
    return {"job": done, "local": local.to_dict()}


def same_search(cluster_result: dict, local: dict) -> None:
    assert cluster_result["schedule"] == local["schedule"]
    assert cluster_result["scan"] == local["scan"]
    assert [g["fitness"] for g in cluster_result["generations"]] == [g["fitness"] for g in local["generations"]]


def worker_of(cluster: Cluster, identity: str):  # noqa: F811
    """The test's handle of the worker process with this identity (host:pid:nonce)."""
    pid = int(identity.rsplit(":", 2)[1])
    return next(w for w in cluster.workers if w.process.pid == pid)


def test_chunks_run_on_both_workers_and_the_schedule_is_the_local_runners(cluster, uninterrupted):  # noqa: F811
    result = uninterrupted["job"]["result"]["schedule"]
    same_search(result, uninterrupted["local"])
    by_worker = result["fan_out"]["by_worker"]
    assert len(by_worker) == 2 and all(v["chunks"] > 0 for v in by_worker.values()), by_worker
    assert {worker_of(cluster, identity).name for identity in by_worker} == {"w0", "w1"}
    # every episode once: the scan's (9 scales and any extension below, 4 starts) and the search's 96
    assert sum(v["episodes"] for v in by_worker.values()) == result["scan"]["episodes"] + 96


def _open_claims(db: Database, job_id: int) -> tuple[str | None, list[str], int]:
    """(the job's lease holder, workers holding an unfinished chunk of it, episodes of the search done)."""
    with db.session() as s:
        job = s.get(Job, job_id)
        claims = list(s.scalars(select(ScheduleChunk.claimed_by).where(
            ScheduleChunk.job_id == job_id, ScheduleChunk.records.is_(None), ScheduleChunk.claimed_by.is_not(None))))
        return job.lease_owner, claims, ((job.result or {}).get("live") or {}).get("schedule_episode", 0)


def test_workers_killed_mid_search_change_nothing_that_ships(cluster, group_a, db, uninterrupted):  # noqa: F811
    """A helper killed while it runs a scan chunk (the stage's worker takes the chunk back), then the
    stage's own worker killed in the last generation (the job is re-queued; the next worker resumes from
    the checkpoint and the chunks in the database): the same schedule as the uninterrupted run."""
    job_id = submit(cluster, group_a)["id"]

    def helper_busy():
        holder, claims, _ = _open_claims(db, job_id)
        return next((c for c in claims if holder not in (None, jobs.PARTS) and c != holder), None)

    helper = wait_until(helper_busy, timeout=600, interval=0.05)
    assert helper, cluster.logs()
    worker_of(cluster, helper).kill()
    cluster.start_worker("w-helper")

    def coordinator_busy():
        holder, claims, done = _open_claims(db, job_id)
        return holder if done >= 48 and holder in claims else None

    coordinator = wait_until(coordinator_busy, timeout=600, interval=0.05)
    assert coordinator, cluster.logs()
    worker_of(cluster, coordinator).kill()
    cluster.start_worker("w-coordinator")

    done = finished(cluster, job_id)
    result = done["result"]["schedule"]
    same_search(result, uninterrupted["local"])
    assert result["resumed_from_generation"] == 1 and done["attempts"] >= 2
    ev, ev0 = done["result"]["evaluation"], uninterrupted["job"]["result"]["evaluation"]
    assert ev["champion"] == ev0["champion"] and ev["baselines"]["schedule"]["schedule"] == ev0["baselines"]["schedule"]["schedule"]


def test_cancel_stops_the_search_at_the_next_generation(cluster, group_a, db):  # noqa: F811
    job = submit(cluster, group_a, schedule_episodes=960, seed=1)
    with cluster.client() as client:
        live = lambda j: ((j["result"] or {}).get("live") or {}).get("schedule_episode", 0)  # noqa: E731
        wait_for(client, job["id"], until=lambda j: live(j) >= 48, timeout=600, logs=cluster.logs)
        at_cancel = live(client.get(f"/api/v1/jobs/{job['id']}").json())
        assert client.post(f"/api/v1/reconfigurations/{job['id']}/cancel").status_code == 202
        done = wait_for(client, job["id"], timeout=300, logs=cluster.logs)
    assert done["state"] == "cancelled"
    # the generation under way ends (the one after, if one ended between the reading and the cancel)
    assert live(done) <= at_cancel + 2 * 48, (at_cancel, done["result"]["live"])
    # and the other worker stopped taking its chunks: none is left claimed and unfinished for long
    assert wait_until(lambda: not _open_claims(db, job["id"])[1], timeout=60), _open_claims(db, job["id"])
