"""Job claims, leases, heartbeats, cancellation and the reaper, on a real SQLite and PostgreSQL database."""

from __future__ import annotations

import datetime as dt
import time

import pytest

from app.pipeline import jobs
from app.registry.db import Database
from app.registry.migrate import upgrade
from app.registry.models import Job, utcnow
from servers import database_for, postgres_server  # noqa: F401


@pytest.fixture(params=["sqlite", "postgresql"])
def db(request, tmp_path):
    url = database_for(request, tmp_path, "jobs_test")
    upgrade(url)
    database = Database(url)
    yield database
    database.dispose()


def new_job(db: Database, **kw) -> int:
    with db.session() as s:
        job = Job(kind="reconfigure", state="queued", params={}, **kw)
        s.add(job)
        s.commit()
        return job.id


def test_one_claim_wins(db):
    job_id = new_job(db)
    assert jobs.claim(db, job_id, "w1", 60) is not None
    assert jobs.claim(db, job_id, "w2", 60) is None  # a second delivery cannot run it too
    assert jobs.claim(db, job_id, "w1", 60) is not None  # the holder may claim again (a retry) ...
    with db.session() as s:
        job = s.get(Job, job_id)
        assert (job.state, job.lease_owner, job.attempts) == ("running", "w1", 1)  # ... which is no new attempt
        assert job.started_at is not None


def test_expired_lease_is_reaped_and_claimable(db):
    job_id = new_job(db)
    jobs.claim(db, job_id, "dead-worker", 0.2)
    time.sleep(0.4)
    requeued: list[int] = []
    assert jobs.reap_stale(db, requeued.append) == [job_id] == requeued
    with db.session() as s:
        assert s.get(Job, job_id).state == "queued"
    assert jobs.claim(db, job_id, "w2", 60) is not None


def test_live_lease_is_not_reaped(db):
    job_id = new_job(db)
    jobs.claim(db, job_id, "w1", 60)
    assert jobs.reap_stale(db, lambda _: None) == []


def test_heartbeat_renews_and_reports_cancel(db):
    job_id = new_job(db)
    jobs.claim(db, job_id, "w1", 1)
    jobs.heartbeat(db, job_id, "w1", 60, stage="transfer", progress=0.5)
    with db.session() as s:
        job = s.get(Job, job_id)
        assert job.stage == "transfer" and job.progress == 0.5
        assert job.lease_expires_at > utcnow() + dt.timedelta(seconds=30)
        job.cancel_requested = True
        s.commit()
    with pytest.raises(jobs.JobCancelled):
        jobs.heartbeat(db, job_id, "w1", 60)


def test_heartbeat_of_a_lost_lease_raises(db):
    job_id = new_job(db)
    jobs.claim(db, job_id, "w1", 0.1)
    time.sleep(0.3)
    jobs.reap_stale(db, lambda _: None)
    jobs.claim(db, job_id, "w2", 60)
    with pytest.raises(jobs.LeaseLost):
        jobs.heartbeat(db, job_id, "w1", 60)


def test_parts_heartbeats_keep_the_lease(db):
    job_id = new_job(db)
    jobs.claim(db, job_id, "w1", 60)
    with db.session() as s:
        job = s.get(Job, job_id)
        job.lease_owner, job.lease_expires_at = jobs.PARTS, utcnow() + dt.timedelta(seconds=0.2)
        s.commit()
    jobs.heartbeat(db, job_id, None, 60)  # a similarity part working on the job
    time.sleep(0.3)
    assert jobs.reap_stale(db, lambda _: None) == []


def test_update_result_merges_and_finish_is_final(db):
    job_id = new_job(db)
    jobs.update_result(db, job_id, lambda r: r.update(a=1))
    jobs.update_result(db, job_id, lambda r: r.update(b=2))
    jobs.finish(db, job_id, None, "succeeded")
    jobs.finish(db, job_id, None, "failed", error="late")  # a finished job stays as it is
    with db.session() as s:
        job = s.get(Job, job_id)
        assert job.result == {"a": 1, "b": 2} and job.state == "succeeded" and job.error is None
    assert jobs.claim(db, job_id, "w1", 60) is None


def test_update_result_persists_nested_changes(db):
    """Mutating a nested dict in place must still reach the database."""
    job_id = new_job(db)
    jobs.update_result(db, job_id, lambda r: r.setdefault("timings", {}).__setitem__("a", 1.0))
    jobs.update_result(db, job_id, lambda r: r.setdefault("timings", {}).__setitem__("b", 2.0))
    with db.session() as s:
        assert s.get(Job, job_id).result == {"timings": {"a": 1.0, "b": 2.0}}


def test_worker_presence_rows(db):
    """One row per worker, refreshed by each beat; alive until `stale_s`; gone on forget or after a day."""
    from app.pipeline import presence
    from app.registry.models import WorkerPresence

    presence.beat(db, "h:1:a", "w1@h", None)
    presence.beat(db, "h:1:a", "w1@h", 7)
    presence.beat(db, "h:2:b", "w2@h", None)
    with db.session() as s:
        listed = presence.workers(s, stale_s=60)
    assert [(w["identity"], w["job_id"], w["alive"]) for w in sorted(listed, key=lambda w: w["identity"])] == [
        ("h:1:a", 7, True), ("h:2:b", None, True)]
    with db.session() as s:
        s.get(WorkerPresence, "h:2:b").last_seen_at = utcnow() - dt.timedelta(seconds=90)
        s.commit()
        assert {w["identity"]: w["alive"] for w in presence.workers(s, stale_s=60)} == {"h:1:a": True, "h:2:b": False}
        s.get(WorkerPresence, "h:2:b").last_seen_at = utcnow() - dt.timedelta(days=2)
        s.commit()
    presence.beat(db, "h:1:a", "w1@h", None)  # any beat drops rows of workers gone for a day
    presence.forget(db, "h:1:a")
    with db.session() as s:
        assert presence.workers(s, stale_s=60) == []


def _expire(db, job_id):
    with db.session() as s:
        s.get(Job, job_id).lease_expires_at = utcnow() - dt.timedelta(seconds=1)
        s.commit()


def test_a_job_that_kills_its_worker_fails_after_max_attempts(db):
    job_id = new_job(db)
    for attempt in range(1, 4):
        assert jobs.claim(db, job_id, f"w{attempt}", 60, max_attempts=3) is not None
        _expire(db, job_id)  # the worker died
        assert jobs.reap_stale(db, lambda _: None) == [job_id]
    assert jobs.claim(db, job_id, "w4", 60, max_attempts=3) is None
    with db.session() as s:
        job = s.get(Job, job_id)
        assert job.state == "failed" and job.finished_at is not None
        assert job.error.startswith("gave up after 3 attempts") and "lease expired" in job.error


def test_a_transient_release_gives_its_attempt_back(db):
    job_id = new_job(db)
    for _ in range(5):
        assert jobs.claim(db, job_id, "w1", 60, max_attempts=2) is not None
        jobs.release(db, job_id, "w1")
    with db.session() as s:
        assert (s.get(Job, job_id).state, s.get(Job, job_id).attempts) == ("queued", 0)


def test_writes_need_the_lease(db):
    """A worker whose lease was taken over can neither write the result nor end the job."""
    job_id = new_job(db)
    jobs.claim(db, job_id, "old", 60)
    _expire(db, job_id)
    jobs.reap_stale(db, lambda _: None)
    jobs.claim(db, job_id, "new", 60)
    with pytest.raises(jobs.LeaseLost):
        jobs.update_result(db, job_id, lambda r: r.update(stale=True), owner="old")
    with jobs.working_as("old"), pytest.raises(jobs.LeaseLost):  # the stages' calls, owner from the context
        jobs.update_result(db, job_id, lambda r: r.update(stale=True))
    assert not jobs.finish(db, job_id, "old", "succeeded")
    assert not jobs.finish(db, job_id, None, "failed")  # nor a similarity part, while a worker holds it
    with jobs.working_as("new"):
        jobs.update_result(db, job_id, lambda r: r.update(fresh=True))
    assert jobs.finish(db, job_id, "new", "succeeded")
    with db.session() as s:
        assert (s.get(Job, job_id).state, s.get(Job, job_id).result) == ("succeeded", {"fresh": True})


def test_the_lease_renewer_keeps_a_quiet_stage_alive(db):
    job_id = new_job(db)
    jobs.claim(db, job_id, "w1", 0.4)
    with jobs.LeaseRenewer(db, job_id, "w1", 0.4):
        time.sleep(1.0)  # a stage that sends no heartbeat for 2.5 leases
        assert jobs.reap_stale(db, lambda _: None) == []
    with db.session() as s:
        assert s.get(Job, job_id).lease_owner == "w1"


def test_a_dead_workers_leases_are_freed_once(db):
    """Two reapers see the same dead worker: the job is re-queued and sent by exactly one of them."""
    held, parted, other = new_job(db), new_job(db), new_job(db)
    jobs.claim(db, held, "h:41:x", 60)
    jobs.claim(db, parted, "w1", 60)
    jobs.claim(db, other, "h:9:y", 60)
    with db.session() as s:
        s.get(Job, parted).lease_owner = jobs.PARTS  # waiting on similarity parts, one of them ran on h:41
        s.commit()
    first = jobs.free_leases(db, ["h:41:x"], {parted}, "stopped")
    second = jobs.free_leases(db, ["h:41:x"], {parted}, "stopped")
    assert sorted(first) == sorted([held, parted]) and second == []
    with db.session() as s:
        assert [s.get(Job, j).state for j in (held, parted, other)] == ["queued", "queued", "running"]
        assert "worker h:41:x stopped" in s.get(Job, held).message


def test_free_process_leases_by_pid(db):
    from app.pipeline import presence

    job_id = new_job(db)
    jobs.claim(db, job_id, "host-a:77:nonce", 60)
    presence.beat(db, "host-a:77:nonce", "embedded@host-a", job_id)
    with db.session() as s:  # presence rows carry this process's host and pid; make it the dead one's
        from app.registry.models import WorkerPresence

        row = s.get(WorkerPresence, "host-a:77:nonce")
        row.hostname, row.pid = "host-a", 77
        s.commit()
    assert jobs.free_process_leases(db, "host-a", 78) == []
    assert jobs.free_process_leases(db, "host-a", 77) == [job_id]
    with db.session() as s:
        assert s.get(Job, job_id).state == "queued" and presence.workers(s, 60) == []


def test_cancel_is_one_update(db):
    queued, running = new_job(db), new_job(db)
    jobs.claim(db, running, "w1", 60)
    with db.session() as s:
        assert jobs.request_cancel(s, queued) and jobs.request_cancel(s, running)
        assert not jobs.request_cancel(s, queued)  # already cancelled
        assert not jobs.request_cancel(s, 10**6)
    with db.session() as s:
        assert (s.get(Job, queued).state, s.get(Job, queued).finished_at is not None) == ("cancelled", True)
        assert (s.get(Job, running).state, s.get(Job, running).cancel_requested) == ("running", True)
    assert jobs.claim(db, queued, "w2", 60) is None


def test_clean_up_removes_old_records_and_scratch(db, tmp_path):
    from app.pipeline import runner
    from app.pipeline.context import PipelineContext
    from app.registry.keys import create_key
    from app.registry.models import IdempotencyRecord, ScheduleChunk
    from app.registry.store import LocalArtefactStore
    from app.settings import Settings

    settings = Settings(_env_file=None, store_dir=tmp_path / "store", idempotency_ttl_s=3600, scratch_ttl_s=3600)
    ctx = PipelineContext(settings=settings, db=db, store=LocalArtefactStore(settings.store_dir),
                          work_root=tmp_path / "store" / "jobs", owner="w1")
    old, recent, running = new_job(db), new_job(db), new_job(db)
    long_ago = utcnow() - dt.timedelta(hours=2)
    with db.session() as s:
        key, _ = create_key(s, "write")
        for name, at in (("old", long_ago), ("new", utcnow())):
            s.add(IdempotencyRecord(api_key_id=key.id, route="POST /x", key=name, body_hash="h", status_code=201,
                                    response_body={}, created_at=at))
        for job_id, at in ((old, long_ago), (recent, utcnow())):
            job = s.get(Job, job_id)
            job.state, job.finished_at = "succeeded", at
        s.commit()
    for job_id in (old, recent, running):
        (ctx.job_dir(job_id) / "checkpoint").mkdir()
    from app.pipeline.schedule_fanout import chunk_specs, ensure_chunks

    for job_id in (recent, running):  # a finished job's schedule chunks go at once, a running job's stay
        ensure_chunks(db, job_id, chunk_specs({"assembly": {}, "gains": None, "config": None}, [0.5], [1, 2]))
    assert runner.clean_up(ctx) == {"idempotency_records": 1, "schedule_chunks": 1, "scratch_folders": 1,
                                    "store_temporaries": 0}
    assert sorted(p.name for p in ctx.work_root.iterdir()) == sorted(f"job-{j}" for j in (recent, running))
    with db.session() as s:
        assert [r.key for r in s.query(IdempotencyRecord)] == ["new"]
        assert [c.job_id for c in s.query(ScheduleChunk)] == [running]
