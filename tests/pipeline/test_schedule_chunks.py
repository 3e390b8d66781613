"""The schedule search's chunks (app/pipeline/schedule_fanout.py) on SQLite and PostgreSQL: one claim
wins, a dead worker's claim is taken back, a restarted stage finds its chunks, and the cluster runner's
records are the local runner's, number for number (real MuJoCo episodes)."""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import update

from app.control.schedule import GainSchedule, ScheduleBounds
from app.learning.schedule_episodes import ScheduleEpisodes
from app.learning.seeding import search_seed
from app.pipeline import presence
from app.pipeline.context import PipelineContext
from app.pipeline.schedule_fanout import (ChunkLost, ClusterEpisodes, chunk_specs, claim_next, ensure_chunks, help_with,
                                          renew, save)
from app.presets import preset
from app.registry.models import Job, ScheduleChunk, WorkerPresence, utcnow
from app.registry.store import LocalArtefactStore
from app.settings import Settings
from pipeline.test_jobs import db, new_job  # noqa: F401  (fixture: a migrated database per backend)
from servers import postgres_server  # noqa: F401  (fixture)

LEASE_S, STALE_S = 60.0, 10.0
ENV = {"assembly": preset("A", 5).assembly.to_dict(), "gains": None, "config": None}


def running_job(db) -> int:  # noqa: F811
    job_id = new_job(db)
    with db.session() as s:
        s.execute(update(Job).where(Job.id == job_id).values(state="running"))
        s.commit()
    return job_id


def _alive(db, *identities: str) -> None:  # noqa: F811
    for identity in identities:
        presence.beat(db, identity, identity, None)


def _age(db, model, column, where, seconds: float) -> None:  # noqa: F811
    with db.session() as s:
        s.execute(update(model).where(where).values({column: utcnow() - dt.timedelta(seconds=seconds)}))
        s.commit()


def test_chunks_split_each_schedule_and_are_found_again(db):  # noqa: F811
    job = running_job(db)
    specs = chunk_specs(ENV, [0.5, 0.25], [11, 12, 13], chunk_episodes=2)
    assert [[e[1] for e in s["episodes"]] for s in specs] == [[11, 12], [13], [11, 12], [13]]
    ids = ensure_chunks(db, job, specs)
    assert len(set(ids)) == 4
    assert ensure_chunks(db, job, specs) == ids  # a restarted stage gets the same rows back
    assert ensure_chunks(db, new_job(db), specs) != ids  # chunks belong to their job


def test_one_claim_per_chunk_while_its_worker_lives(db):  # noqa: F811
    job = running_job(db)
    first, second = ensure_chunks(db, job, chunk_specs(ENV, [0.5, 0.25], [1, 2]))
    _alive(db, "w1", "w2", "w3")
    assert claim_next(db, job, "w1", LEASE_S, STALE_S).id == first
    assert claim_next(db, job, "w2", LEASE_S, STALE_S).id == second
    assert claim_next(db, job, "w3", LEASE_S, STALE_S) is None
    renew(db, first, "w1")
    assert save(db, first, "w1", [{"seed": 1}, {"seed": 2}])
    assert claim_next(db, job, "w3", LEASE_S, STALE_S) is None  # done stays done


@pytest.mark.parametrize("death", ["presence stale", "presence gone", "claim not renewed"])
def test_a_dead_workers_claim_is_taken_back(db, death):  # noqa: F811
    job = running_job(db)
    (chunk,) = ensure_chunks(db, job, chunk_specs(ENV, [0.5], [1, 2]))
    _alive(db, "w1", "w2")
    assert claim_next(db, job, "w1", LEASE_S, STALE_S).id == chunk
    assert claim_next(db, job, "w2", LEASE_S, STALE_S) is None
    if death == "presence stale":
        _age(db, WorkerPresence, "last_seen_at", WorkerPresence.identity == "w1", STALE_S + 1)
    elif death == "presence gone":
        presence.forget(db, "w1")
    else:  # alive, but stuck: its claim is older than a lease
        _age(db, ScheduleChunk, "renewed_at", ScheduleChunk.id == chunk, LEASE_S + 1)
    assert claim_next(db, job, "w2", LEASE_S, STALE_S).id == chunk
    with pytest.raises(ChunkLost):
        renew(db, chunk, "w1")  # the first worker, if it was only slow, stops at its next episode
    assert save(db, chunk, "w2", [{"seed": 1}, {"seed": 2}])
    assert not save(db, chunk, "w1", [{"seed": 1}, {"seed": 2}])  # written once


def test_cluster_runner_gives_the_local_runners_records(db, tmp_path):  # noqa: F811
    """A helper worker runs the chunks (here called in the coordinator's dispatch, so one process does
    both sides in turn), and the coordinator's records are the local runner's, number for number."""
    job = running_job(db)
    settings = Settings(_env_file=None, store_dir=tmp_path / "store", worker_stale_s=STALE_S)

    def context(owner: str, **kw) -> PipelineContext:
        return PipelineContext(settings=settings, db=db, store=LocalArtefactStore(settings.store_dir),
                               work_root=tmp_path / "jobs", owner=owner, lease_s=LEASE_S, **kw)

    helper = context("helper")
    dispatched: list[int] = []
    coordinator = context("coordinator", dispatch_chunks=lambda j: dispatched.append(help_with(helper, j)))
    _alive(db, "coordinator", "helper")
    schedules = [GainSchedule(0.5, 0.2, 0.5, 0.15, 0.5, 0.2, 0.2, 0.1, bounds=ScheduleBounds(scale_max=0.71)), 0.354]
    seeds = [search_seed(i) for i in range(3)]
    runner = ClusterEpisodes(coordinator, job, ENV["assembly"], None, chunk_episodes=2)
    got = runner(schedules, seeds)
    with ScheduleEpisodes(ENV["assembly"], None) as local:
        assert got == local(schedules, seeds)
    assert dispatched == [4]  # one message (one other live worker), and it ran all four chunks
    assert runner.tally()["by_worker"] == {"helper": {"chunks": 4, "episodes": 6}}
    assert runner(schedules, seeds) == got and dispatched == [4]  # found in the database, not run again
