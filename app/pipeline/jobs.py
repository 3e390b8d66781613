"""Job state in the database: claiming, heartbeats, progress, cancellation, completion.

The database is the source of truth. A worker *claims* a job before it works on it: the claim is
one conditional UPDATE (state queued or running, and no live lease held by another worker), so two
deliveries of the same message cannot both run a stage. While it works the worker renews the lease
from a thread of its own (`LeaseRenewer`) and with every heartbeat; every write of the job's
result, checkpoint or end checks that the writer still holds the lease (`LeaseLost` otherwise).

A dead worker's lease is freed as soon as its death is known (`free_leases`): by the embedded
supervisor, which sees its child exit, or by any worker's reaper, when a worker's presence row has
not been refreshed for `worker_stale_s`. An expired lease (`reap_stale`) is the last resort. Every
re-queue is one conditional UPDATE per job, so of several reapers exactly one sends the message.
A job started `max_attempts` times without finishing fails with the reason.
"""

from __future__ import annotations

import contextvars
import copy
import datetime as dt
import logging
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from sqlalchemy import and_, case, func, or_, select, update
from sqlalchemy.orm import Session
from sqlalchemy.orm.attributes import flag_modified

from app.registry.db import Database
from app.registry.models import Job, utcnow

TERMINAL_STATES = ("succeeded", "failed", "cancelled")
#: Lease owner while per-source similarity tasks run: their heartbeats keep the lease alive.
PARTS = "parts"
log = logging.getLogger("refit.pipeline")

#: The lease the code running in this context works under (set by the runner around a stage or a
#: part), so that the stages' writes are checked without passing the owner through every call.
current_owner: contextvars.ContextVar[str | None] = contextvars.ContextVar("refit_lease_owner", default=None)


@contextmanager
def working_as(owner: str) -> Iterator[None]:
    token = current_owner.set(owner)
    try:
        yield
    finally:
        current_owner.reset(token)


def worker_identity() -> str:
    """host:pid:random, unique per process lifetime."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


class JobCancelled(Exception):
    """Raised inside a stage when the client asked to cancel the job."""


class LeaseLost(Exception):
    """Raised when another worker took the job over (our lease had expired)."""


def claim(db: Database, job_id: int, owner: str, lease_s: float, max_attempts: int | None = None) -> Job | None:
    """Take the job for `owner` for `lease_s` seconds; None when it is finished or held by a live lease.

    `attempts` counts the starts from `queued` (a similarity continuation does not count, a transient
    error's release gives its start back); past `max_attempts` the job fails instead of starting.
    """
    now = utcnow()
    from_queue = Job.state == "queued"
    with db.session() as s:
        conditions = [
            Job.id == job_id,
            Job.state.in_(("queued", "running")),
            or_(Job.lease_owner.is_(None), Job.lease_owner == owner, Job.lease_expires_at < now),
        ]
        if max_attempts is not None:
            conditions.append(or_(~from_queue, Job.attempts < max_attempts))
        res = s.execute(
            update(Job)
            .where(*conditions)
            .values(
                state="running",
                lease_owner=owner,
                lease_expires_at=now + dt.timedelta(seconds=lease_s),
                heartbeat_at=now,
                started_at=func.coalesce(Job.started_at, now),
                attempts=Job.attempts + case((from_queue, 1), else_=0),
            )
            .execution_options(synchronize_session=False)
        )
        s.commit()
        if res.rowcount == 1:
            return s.get(Job, job_id)
        if max_attempts is not None:
            _fail_if_out_of_attempts(s, job_id, max_attempts)
        return None


def _fail_if_out_of_attempts(s: Session, job_id: int, max_attempts: int) -> None:
    job = s.get(Job, job_id, populate_existing=True)
    if job is None or job.state != "queued" or job.attempts < max_attempts or job.lease_owner is not None:
        return
    reason = (f"gave up after {job.attempts} attempts: each start ended without finishing (the worker died "
              f"or lost the job); last: {job.message or 'no message'}")
    res = s.execute(update(Job).where(Job.id == job_id, Job.state == "queued", Job.lease_owner.is_(None)).values(
        state="failed", error=reason, message="failed", finished_at=utcnow()))
    s.commit()
    if res.rowcount:
        log.error("job %s: %s", job_id, reason)


def release(db: Database, job_id: int, owner: str) -> None:
    """Give the lease up without finishing (a transient error: the transport retries): the job is
    queued again, and this start does not count against `max_attempts`."""
    with db.session() as s:
        s.execute(
            update(Job)
            .where(Job.id == job_id, Job.lease_owner == owner, Job.state == "running")
            .values(lease_owner=None, lease_expires_at=None, state="queued",
                    attempts=case((Job.attempts > 0, Job.attempts - 1), else_=0))
        )
        s.commit()


def renew(db: Database, job_id: int, owner: str, lease_s: float) -> bool:
    """Extend the lease if `owner` still holds it; False when it does not."""
    with db.session() as s:
        res = s.execute(update(Job).where(Job.id == job_id, Job.lease_owner == owner, Job.state == "running").values(
            lease_expires_at=utcnow() + dt.timedelta(seconds=lease_s)))
        s.commit()
        return res.rowcount == 1


class LeaseRenewer:
    """Renews a job's lease every `lease_s / 4` from its own thread while the block runs, whatever the
    stage does between its heartbeats (a long ONNX export, a slow evaluation)."""

    def __init__(self, db: Database, job_id: int, owner: str, lease_s: float):
        self.db, self.job_id, self.owner, self.lease_s = db, job_id, owner, lease_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"refit-lease-{job_id}", daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.lease_s / 4):
            try:
                if not renew(self.db, self.job_id, self.owner, self.lease_s):
                    return  # lost or given up: the stage's next write raises LeaseLost
            except Exception:  # noqa: BLE001 - the database may be back at the next round
                log.warning("job %s: lease renewal failed", self.job_id, exc_info=True)

    def __enter__(self) -> "LeaseRenewer":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def heartbeat(
    db: Database,
    job_id: int,
    owner: str | None,
    lease_s: float,
    **fields: Any,
) -> None:
    """Renew the lease (if `owner` holds it), record progress fields; raise JobCancelled / LeaseLost.

    `owner=None` is for helper tasks that work on part of a job without holding its lease (the
    per-source similarity tasks): they only refresh `heartbeat_at`.
    """
    now = utcnow()
    with db.session() as s:
        job = s.get(Job, job_id, with_for_update=db.engine.dialect.name == "postgresql")
        if job is None:
            raise LeaseLost(f"job {job_id} no longer exists")
        if owner is not None:
            if job.lease_owner != owner:
                raise LeaseLost(f"job {job_id} is now held by {job.lease_owner}")
            job.lease_expires_at = now + dt.timedelta(seconds=lease_s)
        elif job.lease_owner == PARTS:
            job.lease_expires_at = now + dt.timedelta(seconds=lease_s)
        job.heartbeat_at = now
        for k, v in fields.items():
            setattr(job, k, v)
        cancel = job.cancel_requested
        s.commit()
    if cancel:
        raise JobCancelled(f"job {job_id} was cancelled")


#: How often a stage's inner loop looks at the cancel flag (`CancelCheck`): a cancel takes effect within
#: about this long plus the episode or batch that is running (issue 31: it took 75 s in the constant scan)
CANCEL_CHECK_S = 1.0


def check_cancel(db: Database, job_id: int, owner: str | None) -> None:
    """Raise JobCancelled when the client asked the job to stop, LeaseLost when `owner` (if given) no longer
    holds it: one read, no write (a heartbeat also writes progress and renews the lease)."""
    with db.session() as s:
        row = s.execute(select(Job.cancel_requested, Job.lease_owner, Job.state).where(Job.id == job_id)).one_or_none()
    if row is None:
        raise LeaseLost(f"job {job_id} no longer exists")
    if row.cancel_requested:
        raise JobCancelled(f"job {job_id} was cancelled")
    if owner is not None and row.lease_owner != owner:
        raise LeaseLost(f"job {job_id} is now held by {row.lease_owner}")


class CancelCheck:
    """`check_cancel` for a stage's inner loops (after every episode, every result of a pool, every wait):
    call it as often as you like, it reads the job at most every `interval_s`."""

    def __init__(self, db: Database, job_id: int, owner: str | None, interval_s: float = CANCEL_CHECK_S):
        self.db, self.job_id, self.owner, self.interval_s = db, job_id, owner, interval_s
        self._next = time.monotonic() + interval_s
        self.reads = 0

    def __call__(self, *_: object) -> None:
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + self.interval_s
        self.reads += 1
        check_cancel(self.db, self.job_id, self.owner)


def _holds(job: Job, owner: str | None) -> bool:
    """Whether `owner` may write this job: a worker only while it holds the lease; `None` (a similarity
    part, or the transport failing a job whose lease was given back) while the parts share the lease or
    nobody holds it."""
    return job.lease_owner == owner if owner else job.lease_owner in (None, PARTS)


def update_result(db: Database, job_id: int, mutate: Callable[[dict[str, Any]], None],
                  owner: str | None = None) -> dict[str, Any]:
    """Read-modify-write of the job's `result` JSON under a row lock (PostgreSQL) or the SQLite write lock.

    The writer must hold the lease (`owner`, by default the context's `current_owner`): a worker whose
    lease was taken over gets LeaseLost instead of overwriting the new holder's result.
    """
    owner = owner or current_owner.get()
    with db.session() as s:
        if db.engine.dialect.name == "sqlite":
            s.connection().exec_driver_sql("BEGIN IMMEDIATE")
        job = s.get(Job, job_id, with_for_update=db.engine.dialect.name == "postgresql", populate_existing=True)
        if job is None:
            raise LeaseLost(f"job {job_id} no longer exists")
        if not _holds(job, owner):
            raise LeaseLost(f"job {job_id} is now held by {job.lease_owner}; not writing its result")
        # a deep copy: mutating nested dicts in place would leave SQLAlchemy seeing no change
        result = copy.deepcopy(job.result or {})
        mutate(result)
        job.result = result
        flag_modified(job, "result")
        s.commit()
        return result


def finish(db: Database, job_id: int, owner: str | None, state: str, **fields: Any) -> bool:
    """End the job in `state` if it is not finished and `owner` may write it (see `_holds`); True if it did."""
    assert state in TERMINAL_STATES
    with db.session() as s:
        job = s.get(Job, job_id, with_for_update=db.engine.dialect.name == "postgresql")
        if job is None or job.state in TERMINAL_STATES:
            return False
        if not _holds(job, owner):
            log.warning("job %s: not ending it %s; it is held by %s", job_id, state, job.lease_owner)
            return False
        job.state = state
        job.finished_at = utcnow()
        job.lease_owner = None
        job.lease_expires_at = None
        for k, v in fields.items():
            setattr(job, k, v)
        s.commit()
        return True


def request_cancel(session: Session, job_id: int) -> bool:
    """Ask the job to stop, in one UPDATE: a queued job nobody holds is cancelled at once, a running one
    stops at its next heartbeat. False when there is no unfinished job with this id. Atomic against a
    claim: whichever commits first, the other sees its row."""
    idle = and_(Job.state == "queued", Job.lease_owner.is_(None))
    res = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.state.not_in(TERMINAL_STATES))
        .values(cancel_requested=True,
                state=case((idle, "cancelled"), else_=Job.state),
                message=case((idle, "cancelled by the client"), else_=Job.message),
                finished_at=case((idle, utcnow()), else_=Job.finished_at))
        .execution_options(synchronize_session=False)
    )
    session.commit()
    return res.rowcount == 1


def _requeue(s: Session, job_id: int, holder: str, message: str, expired_before: dt.datetime | None = None,
             give_back_attempt: bool = False) -> bool:
    """Put one running job held by `holder` back in the queue; True for the one caller whose UPDATE did it.
    `give_back_attempt`: that start is not counted against `max_attempts` (in the same UPDATE, so that no
    worker can claim the job between the two)."""
    conditions = [Job.id == job_id, Job.state == "running", Job.lease_owner == holder]
    if expired_before is not None:  # not if the holder renewed since it was seen expired
        conditions.append(Job.lease_expires_at < expired_before)
    values: dict[str, Any] = {"state": "queued", "lease_owner": None, "lease_expires_at": None, "message": message}
    if give_back_attempt:
        values["attempts"] = case((Job.attempts > 0, Job.attempts - 1), else_=Job.attempts)
    res = s.execute(update(Job).where(*conditions).values(**values))
    s.commit()
    return res.rowcount == 1


def free_leases(db: Database, identities: list[str], part_jobs: set[int], why: str,
                give_back_attempt: bool = False) -> list[int]:
    """Re-queue the jobs leased by these (dead) workers, and the jobs whose similarity parts one of them
    was running (the missing parts are sent again by the next `advance`). Returns the ids re-queued
    here; the caller sends each one's message."""
    if not identities and not part_jobs:
        return []
    out = []
    with db.session() as s:
        held = list(s.execute(select(Job.id, Job.lease_owner).where(Job.state == "running", or_(
            Job.lease_owner.in_(identities), and_(Job.lease_owner == PARTS, Job.id.in_(part_jobs))))))
        for job_id, holder in held:
            who = "a similarity part's worker" if holder == PARTS else f"worker {holder}"
            if _requeue(s, job_id, holder, f"re-queued: {who} {why}", give_back_attempt=give_back_attempt):
                out.append(job_id)
    return out


def free_process_leases(db: Database, hostname: str, pid: int, why: str = "exited",
                        give_back_attempt: bool = False) -> list[int]:
    """`free_leases` for the worker process `pid` on this host, which has exited (the embedded
    supervisor's call): its identity is host:pid:nonce, its presence row names its job."""
    from app.registry.models import WorkerPresence

    prefix = f"{hostname}:{pid}:"
    with db.session() as s:
        owners = set(s.scalars(select(Job.lease_owner).where(Job.lease_owner.startswith(prefix, autoescape=True))))
        rows = list(s.execute(select(WorkerPresence.identity, WorkerPresence.job_id).where(
            WorkerPresence.hostname == hostname, WorkerPresence.pid == pid)))
    owners |= {identity for identity, _ in rows}
    freed = free_leases(db, sorted(o for o in owners if o), {j for _, j in rows if j is not None},
                        f"(pid {pid}) {why}", give_back_attempt)
    from app.pipeline.presence import forget

    for identity, _ in rows:
        forget(db, identity)
    return freed


def hand_back_process_jobs(db: Database, hostname: str, pid: int) -> list[int]:
    """`free_process_leases` for a worker that `refit serve` stopped because it was itself stopped
    (SIGTERM, Ctrl-C): its jobs are queued again, and, as with `release`, that start is not counted
    against `max_attempts` (restarting the service is not the job's failure). Returns the ids."""
    return free_process_leases(db, hostname, pid, "was stopped with the service", give_back_attempt=True)


def reap_stale(db: Database, requeue: Callable[[int], None]) -> list[int]:
    """Put running jobs whose lease expired back in the queue and send their messages again (once each)."""
    now = utcnow()
    out = []
    with db.session() as s:
        stale = list(s.execute(
            select(Job.id, Job.lease_owner).where(Job.state == "running", Job.lease_owner.is_not(None),
                                                  Job.lease_expires_at < now)))
        for job_id, holder in stale:
            if _requeue(s, job_id, holder, "re-queued: worker lease expired", expired_before=now):
                out.append(job_id)
    for job_id in out:
        requeue(job_id)
    return out
