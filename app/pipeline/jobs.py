"""Job state in the database: claiming, heartbeats, progress, cancellation, completion.

The database is the source of truth. A worker *claims* a job before it works on it: the claim is
one conditional UPDATE (state queued or running, and no live lease held by another worker), so two
deliveries of the same message cannot both run a stage. While it works the worker renews the
lease with every heartbeat; a worker killed with SIGKILL simply stops renewing, and the reaper
(`reap_stale`) puts the job back in the queue once the lease has expired.
"""

from __future__ import annotations

import copy
import datetime as dt
import os
import socket
import uuid
from collections.abc import Callable
from typing import Any

from sqlalchemy import func, or_, select, update
from sqlalchemy.orm.attributes import flag_modified

from app.registry.db import Database
from app.registry.models import Job, utcnow

TERMINAL_STATES = ("succeeded", "failed", "cancelled")
#: Lease owner while per-source similarity tasks run: their heartbeats keep the lease alive.
PARTS = "parts"


def worker_identity() -> str:
    """host:pid:random, unique per process lifetime."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


class JobCancelled(Exception):
    """Raised inside a stage when the client asked to cancel the job."""


class LeaseLost(Exception):
    """Raised when another worker took the job over (our lease had expired)."""


def claim(db: Database, job_id: int, owner: str, lease_s: float) -> Job | None:
    """Take the job for `owner` for `lease_s` seconds; None when it is finished or held by a live lease."""
    now = utcnow()
    with db.session() as s:
        res = s.execute(
            update(Job)
            .where(
                Job.id == job_id,
                Job.state.in_(("queued", "running")),
                or_(Job.lease_owner.is_(None), Job.lease_owner == owner, Job.lease_expires_at < now),
            )
            .values(
                state="running",
                lease_owner=owner,
                lease_expires_at=now + dt.timedelta(seconds=lease_s),
                heartbeat_at=now,
                started_at=func.coalesce(Job.started_at, now),
                attempts=Job.attempts + 1,
            )
            .execution_options(synchronize_session=False)
        )
        s.commit()
        if res.rowcount != 1:
            return None
        return s.get(Job, job_id)


def release(db: Database, job_id: int, owner: str) -> None:
    """Give the lease up without finishing: the job is queued again (a retry or the reaper picks it up)."""
    with db.session() as s:
        s.execute(
            update(Job)
            .where(Job.id == job_id, Job.lease_owner == owner, Job.state == "running")
            .values(lease_owner=None, lease_expires_at=None, state="queued")
        )
        s.commit()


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


def update_result(db: Database, job_id: int, mutate: Callable[[dict[str, Any]], None]) -> dict[str, Any]:
    """Read-modify-write of the job's `result` JSON under a row lock (PostgreSQL) or the SQLite write lock."""
    with db.session() as s:
        if db.engine.dialect.name == "sqlite":
            s.connection().exec_driver_sql("BEGIN IMMEDIATE")
        job = s.get(Job, job_id, with_for_update=db.engine.dialect.name == "postgresql", populate_existing=True)
        if job is None:
            raise LeaseLost(f"job {job_id} no longer exists")
        # a deep copy: mutating nested dicts in place would leave SQLAlchemy seeing no change
        result = copy.deepcopy(job.result or {})
        mutate(result)
        job.result = result
        flag_modified(job, "result")
        s.commit()
        return result


def finish(db: Database, job_id: int, owner: str | None, state: str, **fields: Any) -> None:
    assert state in TERMINAL_STATES
    with db.session() as s:
        job = s.get(Job, job_id)
        if job is None or job.state in TERMINAL_STATES:
            return
        job.state = state
        job.finished_at = utcnow()
        job.lease_owner = None
        job.lease_expires_at = None
        for k, v in fields.items():
            setattr(job, k, v)
        s.commit()


def reap_stale(db: Database, requeue: Callable[[int], None]) -> list[int]:
    """Put running jobs whose lease expired back in the queue and send their messages again."""
    now = utcnow()
    with db.session() as s:
        stale = list(
            s.scalars(
                select(Job.id).where(Job.state == "running", Job.lease_owner.is_not(None), Job.lease_expires_at < now)
            )
        )
        if stale:
            s.execute(
                update(Job)
                .where(Job.id.in_(stale), Job.lease_expires_at < now)
                .values(state="queued", lease_owner=None, lease_expires_at=None, message="re-queued: worker lease expired")
            )
            s.commit()
    for job_id in stale:
        requeue(job_id)
    return stale
