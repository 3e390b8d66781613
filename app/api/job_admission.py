"""Admission of new jobs: a per-key quota of queued and running jobs, and a bound on the queue.

A job at the request caps (100k episodes, 20k schedule episodes, 256 scan starts, 1,000 evaluation
starts) runs for hours, so one key could otherwise fill the workers' queue for weeks in seconds
(issue 31: 597 such jobs in 15 s). Both bounds answer with Retry-After: the per-key quota 429 (the
caller's own jobs are in the way), the queue's bound 503 (the service is full for everyone).

The count and the insert are one transaction behind one lock, so two requests at quota - 1 cannot
both pass: on PostgreSQL a transaction-level advisory lock, on SQLite the database's one write lock,
taken by a write statement before the count (`app.registry.db.transaction_lock`, as the bootstrap key). Both
are held only until the request's commit, a few milliseconds.
"""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.api.errors import ApiError
from app.control.geometry import FieldError
from app.registry.db import transaction_lock
from app.registry.models import Job
from app.settings import Settings

#: pg_advisory_xact_lock key of job admission ("refitjob" in ASCII, below 2**63)
_ADMISSION_LOCK = 0x7265666974_6A6F62
UNFINISHED = ("queued", "running")


def admit_job(session: Session, settings: Settings, api_key_id: int) -> None:
    """Lock admission for this transaction and refuse the job when the key is at its quota (429) or the
    queue is full (503); the caller inserts the job (with `api_key_id`) and commits, which frees the lock."""
    transaction_lock(session, _ADMISSION_LOCK)
    retry = {"Retry-After": str(settings.job_retry_after_s)}
    mine = session.scalar(select(func.count()).select_from(Job).where(
        Job.api_key_id == api_key_id, Job.state.in_(UNFINISHED))) or 0
    if mine >= settings.job_quota_per_key:
        raise ApiError(429, f"this API key has {mine} queued or running jobs, its quota "
                            f"(REFIT_JOB_QUOTA_PER_KEY={settings.job_quota_per_key}); wait for one to finish or cancel one",
                       [FieldError("X-API-Key", f"quota of {settings.job_quota_per_key} queued or running jobs reached")],
                       headers=retry)
    queued = session.scalar(select(func.count()).select_from(Job).where(Job.state == "queued")) or 0
    if queued >= settings.job_queue_max:
        raise ApiError(503, f"the job queue is full ({queued} queued jobs, REFIT_JOB_QUEUE_MAX="
                            f"{settings.job_queue_max}); try again later", headers=retry)
