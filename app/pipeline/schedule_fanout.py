"""The schedule search's episodes shared out over the cluster's workers (issue 21, item 5).

A batch of the search (the constant scan's scales, a CMA-ES generation's candidates, each on the same
seeded starts) is independent episodes. On the cluster (REFIT_BROKER_URL set) the worker that runs the
job's schedule stage, the *coordinator*, turns each batch into chunks, rows of `schedule_chunks`, one
per schedule and at most CHUNK_EPISODES of its starts; it sends one `refit.schedule_chunks` message per
other live worker and runs chunks itself until none is left to start, then waits only for the chunks
that other live workers are running. A worker that gets the message does the same for that job's open
chunks until none is left, and goes back to its queue. So no task waits on another task's result (no
`result.get()`), and a stage on a cluster of one worker runs every chunk itself.

Why the claim lives in the database (one conditional UPDATE per chunk), not in Redis: the records must
reach the database anyway, so that a restarted stage finds them, and a claim in the same row as its
result cannot disagree with it (a Redis claim could outlive a row or be lost with a Redis restart
that the rows survive). It is the same pattern as the job's lease.

A claim is live while its worker renews `renewed_at` (after every episode) within a lease
(`job_lease_s`) and its presence row is fresh (`worker_stale_s`); any other claim is taken back by
the next worker that looks for work, so a SIGKILLed worker's chunk is run again, by the coordinator
if nobody else. Records are written once (`records IS NULL`): the same episodes give the same numbers
whoever ran them, so a chunk run twice (its first worker was only slow) changes nothing.

The records, and so the CMA-ES path and the schedule shipped, are the numbers the local runner gives:
every episode resets from its own seed, and a schedule goes through JSON bit for bit.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

from sqlalchemy import and_, delete, func, or_, select, update
from sqlalchemy.exc import IntegrityError

from app.learning.schedule_episodes import encode_schedule, run_episodes
from app.pipeline.context import PipelineContext
from app.registry.db import Database
from app.registry.models import Job, ScheduleChunk, WorkerPresence, utcnow

log = logging.getLogger("refit.pipeline")

#: Most episodes in one chunk. A chunk is one schedule on at most this many of the batch's starts: a
#: generation's candidate (6 starts) is one chunk, a scanned scale (16 starts) two. At A5's 0.14 s per
#: episode that is about a second of work per message, against milliseconds of messaging and claims
#: (docs/benchmarks.md, "Scale out").
CHUNK_EPISODES = 8
#: How often a coordinator with nothing left to start looks whether the other workers' chunks are in.
WAIT_POLL_S = 0.05


class ChunkLost(Exception):
    """Another worker took this chunk back (ours looked dead): it runs it; we stop."""


def chunk_specs(env_spec: dict, schedules: Sequence[Any], seeds: Sequence[int],
                chunk_episodes: int = CHUNK_EPISODES) -> list[dict]:
    """The batch `schedules` x `seeds` as chunk specs, in the local runner's order (schedule-major)."""
    out = []
    for schedule in schedules:
        encoded = encode_schedule(schedule)
        for lo in range(0, len(seeds), chunk_episodes):
            out.append({"env": env_spec, "episodes": [[encoded, int(s)] for s in seeds[lo:lo + chunk_episodes]]})
    return out


def digest(spec: dict) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True, allow_nan=False).encode()).hexdigest()


def ensure_chunks(db: Database, job_id: int, specs: Sequence[dict]) -> list[int]:
    """The ids of the chunk rows for `specs` (in order), creating those that do not exist yet."""
    digests = [digest(s) for s in specs]
    with db.session() as s:
        have = dict(s.execute(select(ScheduleChunk.digest, ScheduleChunk.id).where(
            ScheduleChunk.job_id == job_id, ScheduleChunk.digest.in_(sorted(set(digests))))).all())
        for d, spec in zip(digests, specs):
            if d not in have:
                row = ScheduleChunk(job_id=job_id, digest=d, spec=spec)
                s.add(row)
                try:
                    s.flush()
                except IntegrityError:  # a restarted coordinator that raced its predecessor: take theirs
                    s.rollback()
                    return ensure_chunks(db, job_id, specs)
                have[d] = row.id
        s.commit()
    return [have[d] for d in digests]


def _open(now: dt.datetime, lease_s: float, stale_s: float):
    """A chunk nobody runs: no records, and unclaimed or its claim dead (not renewed within a lease, or
    its worker's presence row stale or gone)."""
    live_workers = select(WorkerPresence.identity).where(
        WorkerPresence.last_seen_at >= now - dt.timedelta(seconds=stale_s))
    return and_(ScheduleChunk.records.is_(None), or_(
        ScheduleChunk.claimed_by.is_(None),
        ScheduleChunk.renewed_at < now - dt.timedelta(seconds=lease_s),
        ScheduleChunk.claimed_by.not_in(live_workers)))


def claim_next(db: Database, job_id: int, owner: str, lease_s: float, stale_s: float,
               among: Sequence[int] | None = None) -> ScheduleChunk | None:
    """Claim the job's first open chunk (of `among`, if given) for `owner`; None when none is open.
    One conditional UPDATE per try: of two workers that pick the same row, one changes it."""
    while True:
        now = utcnow()
        with db.session() as s:
            query = select(ScheduleChunk.id).where(ScheduleChunk.job_id == job_id, _open(now, lease_s, stale_s))
            if among is not None:
                query = query.where(ScheduleChunk.id.in_(list(among)))
            chunk_id = s.scalar(query.order_by(ScheduleChunk.id).limit(1))
            if chunk_id is None:
                return None
            taken = s.execute(update(ScheduleChunk).where(ScheduleChunk.id == chunk_id, _open(now, lease_s, stale_s))
                              .values(claimed_by=owner, renewed_at=now)
                              .execution_options(synchronize_session=False)).rowcount
            s.commit()
            if taken == 1:
                return s.get(ScheduleChunk, chunk_id, populate_existing=True)


def renew(db: Database, chunk_id: int, owner: str) -> None:
    """Renew our claim; ChunkLost when another worker took the chunk back."""
    with db.session() as s:
        kept = s.execute(update(ScheduleChunk).where(
            ScheduleChunk.id == chunk_id, ScheduleChunk.claimed_by == owner, ScheduleChunk.records.is_(None))
            .values(renewed_at=utcnow())).rowcount
        s.commit()
    if kept != 1:
        raise ChunkLost(f"schedule chunk {chunk_id} was taken back")


def save(db: Database, chunk_id: int, owner: str, records: list[dict]) -> bool:
    """Write the chunk's records unless another worker's are already in (the same numbers)."""
    with db.session() as s:
        done = s.execute(update(ScheduleChunk).where(ScheduleChunk.id == chunk_id, ScheduleChunk.records.is_(None))
                         .values(records=records, claimed_by=owner, finished_at=utcnow())).rowcount
        s.commit()
    return done == 1


def release(db: Database, chunk_id: int, owner: str) -> None:
    """Give a claim up at once (this worker failed on it), so the coordinator meets the error itself."""
    with db.session() as s:
        s.execute(update(ScheduleChunk).where(ScheduleChunk.id == chunk_id, ScheduleChunk.claimed_by == owner,
                                              ScheduleChunk.records.is_(None)).values(claimed_by=None, renewed_at=None))
        s.commit()


def run_chunk(db: Database, chunk: ScheduleChunk, owner: str) -> bool:
    """Run a claimed chunk's episodes (renewing the claim after each) and save them; False if lost."""
    try:
        records = run_episodes(chunk.spec["env"], chunk.spec["episodes"], lambda _done: renew(db, chunk.id, owner))
    except ChunkLost:
        return False
    except BaseException:
        release(db, chunk.id, owner)
        raise
    return save(db, chunk.id, owner, records)


def _job_open_for_work(db: Database, job_id: int) -> bool:
    with db.session() as s:
        row = s.execute(select(Job.state, Job.cancel_requested).where(Job.id == job_id)).one_or_none()
    return row is not None and row.state == "running" and not row.cancel_requested


def help_with(ctx: PipelineContext, job_id: int) -> int:
    """A worker's share (the `refit.schedule_chunks` task): run the job's open chunks until none is
    left, or the job ends or is cancelled. Returns how many chunks it ran."""
    ran = 0
    while _job_open_for_work(ctx.db, job_id):
        chunk = claim_next(ctx.db, job_id, ctx.owner, ctx.lease_s, ctx.settings.worker_stale_s)
        if chunk is None:
            break
        ran += run_chunk(ctx.db, chunk, ctx.owner)
    return ran


def live_workers(db: Database, stale_s: float, besides: str) -> int:
    """Workers other than `besides` whose presence row is fresh."""
    with db.session() as s:
        return int(s.scalar(select(func.count()).select_from(WorkerPresence).where(
            WorkerPresence.identity != besides,
            WorkerPresence.last_seen_at >= utcnow() - dt.timedelta(seconds=stale_s))) or 0)


def _records(db: Database, chunk_ids: Sequence[int]) -> dict[int, list[dict]]:
    with db.session() as s:
        return dict(s.execute(select(ScheduleChunk.id, ScheduleChunk.records).where(
            ScheduleChunk.id.in_(list(chunk_ids)), ScheduleChunk.records.is_not(None))).all())


class ClusterEpisodes:
    """The search's `EpisodeRunner` on the cluster: the coordinator's side (module docstring)."""

    def __init__(self, ctx: PipelineContext, job_id: int, assembly: dict, gains: dict | None,
                 chunk_episodes: int = CHUNK_EPISODES, check: Callable[[], Any] | None = None):
        self.ctx, self.job_id = ctx, job_id
        self.check = check or (lambda: None)  # the job's cancel check, after each chunk and each wait
        self.env_spec = {"assembly": assembly, "gains": gains, "config": None}
        self.chunk_episodes = chunk_episodes
        self.episodes = 0

    def __call__(self, schedules: Sequence[Any], seeds: Sequence[int]) -> list[list[dict]]:
        ctx = self.ctx
        specs = chunk_specs(self.env_spec, schedules, seeds, self.chunk_episodes)
        ids = ensure_chunks(ctx.db, self.job_id, specs)
        done = _records(ctx.db, ids)
        waiting = len(set(ids) - set(done))
        for _ in range(min(waiting - 1, live_workers(ctx.db, ctx.settings.worker_stale_s, ctx.owner))):
            ctx.dispatch_chunks(self.job_id)
        while len(done) < len(set(ids)):
            chunk = claim_next(ctx.db, self.job_id, ctx.owner, ctx.lease_s, ctx.settings.worker_stale_s, among=ids)
            if chunk is not None:
                run_chunk(ctx.db, chunk, ctx.owner)
            else:  # the rest is running on other live workers
                time.sleep(WAIT_POLL_S)
            self.check()
            done = _records(ctx.db, ids)
        flat = [record for chunk_id in ids for record in done[chunk_id]]
        self.episodes += len(flat)
        n = len(seeds)
        return [flat[i * n:(i + 1) * n] for i in range(len(schedules))]

    def tally(self) -> dict:
        """Which workers ran the job's chunks (identity host:pid:nonce -> chunks, episodes)."""
        with self.ctx.db.session() as s:
            rows = s.execute(select(ScheduleChunk.claimed_by, ScheduleChunk.spec).where(
                ScheduleChunk.job_id == self.job_id, ScheduleChunk.records.is_not(None))).all()
        chunks, episodes = Counter(), Counter()
        for who, spec in rows:
            chunks[who] += 1
            episodes[who] += len(spec["episodes"])
        return {"chunks": len(rows), "chunk_episodes": self.chunk_episodes,
                "by_worker": {w: {"chunks": chunks[w], "episodes": episodes[w]} for w in sorted(chunks)}}

    def close(self) -> None:
        """Nothing to stop: the envs stay cached in the process for the next chunk."""

    def __enter__(self) -> "ClusterEpisodes":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def forget(db: Database, job_ids: Sequence[int]) -> int:
    """Delete the chunk rows of these jobs (finished: their records are in the stage's result)."""
    if not job_ids:
        return 0
    with db.session() as s:
        n = s.execute(delete(ScheduleChunk).where(ScheduleChunk.job_id.in_(list(job_ids)))).rowcount
        s.commit()
    return int(n or 0)
