"""Thin Celery tasks over app/pipeline: each message carries a job id (and a source id for a part).

Transient errors (the database or Redis briefly unreachable) are retried with exponential backoff;
any other error ends the job `failed` with a readable message and the worker takes the next job.
Each worker process also runs a reaper thread that re-queues jobs whose lease expired and, every
round, writes the worker's presence row (app/pipeline/presence.py).
"""

from __future__ import annotations

import logging
import threading

import redis.exceptions
from celery import signals
from kombu.exceptions import OperationalError as KombuOperationalError
from sqlalchemy.exc import DBAPIError, OperationalError

from app.pipeline import jobs, presence, runner
from app.pipeline.context import PipelineContext
from app.settings import get_settings
from workers.celery_app import celery_app

log = logging.getLogger("refit.worker")
TRANSIENT = (OperationalError, redis.exceptions.ConnectionError, redis.exceptions.TimeoutError, KombuOperationalError)
RETRY = {"autoretry_for": TRANSIENT, "retry_backoff": 2, "retry_backoff_max": 120, "retry_jitter": True,
         "max_retries": 10}

_ctx: PipelineContext | None = None
_owner = jobs.worker_identity()
#: The Celery node name (set when the worker is ready) and the job its task works on now.
_node = {"name": _owner, "job_id": None}


def context() -> PipelineContext:
    """One context (engine, store) per worker process."""
    global _ctx
    if _ctx is None:
        _ctx = PipelineContext.from_settings(
            get_settings(), _owner,
            dispatch_advance=lambda job_id: advance_task.apply_async(args=[job_id]),
            dispatch_part=lambda job_id, source_id: similarity_part_task.apply_async(args=[job_id, source_id]),
        )
    return _ctx


def _fail_unless_transient(job_id: int, exc: Exception) -> None:
    if isinstance(exc, TRANSIENT) or (isinstance(exc, DBAPIError) and exc.connection_invalidated):
        raise exc
    log.exception("job %s: stage failed", job_id)
    runner.fail(context(), job_id, runner.format_exception(exc))


class JobTask(celery_app.Task):
    """Records the job a task works on (for the presence row); fails the job when the transport gives
    up on a message (retries exhausted). Every task's first argument is the job id."""

    def before_start(self, task_id, args, kwargs) -> None:  # noqa: ANN001
        _node["job_id"] = int(args[0]) if args else None

    def after_return(self, status, retval, task_id, args, kwargs, einfo) -> None:  # noqa: ANN001
        _node["job_id"] = None

    def on_failure(self, exc, task_id, args, kwargs, einfo) -> None:  # noqa: ANN001
        if args:
            runner.fail(context(), int(args[0]), f"gave up after retries: {runner.format_exception(exc)}")


@celery_app.task(name="refit.advance", bind=True, base=JobTask, **RETRY)
def advance_task(self, job_id: int) -> str:
    try:
        return runner.advance(context(), job_id)
    except Exception as exc:  # noqa: BLE001 - the job records it
        _fail_unless_transient(job_id, exc)
        return "failed"


@celery_app.task(name="refit.similarity_part", bind=True, base=JobTask, **RETRY)
def similarity_part_task(self, job_id: int, source_id: int) -> str:
    try:
        return runner.similarity_part(context(), job_id, source_id)
    except Exception as exc:  # noqa: BLE001
        _fail_unless_transient(job_id, exc)
        return "failed"


class CeleryDispatcher:
    """The API's `JobDispatcher`: sends the job id to the workers."""

    def dispatch(self, job_id: int) -> None:
        advance_task.apply_async(args=[job_id])


def _reaper_loop(stop: threading.Event) -> None:
    interval = get_settings().reaper_interval_s
    while True:
        try:
            presence.beat(context().db, _owner, _node["name"], _node["job_id"])
            requeued = runner.reap(context())
            if requeued:
                log.warning("reaper re-queued jobs %s", requeued)
        except Exception:  # noqa: BLE001 - keep reaping; the next round may reach the database
            log.exception("reaper round failed")
        if stop.wait(interval):
            return


_stop_reaper = threading.Event()
_reaper = threading.Thread(target=_reaper_loop, args=(_stop_reaper,), name="refit-reaper", daemon=True)


@signals.worker_ready.connect
def _start_reaper(sender=None, **_kw) -> None:  # noqa: ANN001 - Celery's consumer
    _node["name"] = getattr(sender, "hostname", None) or _owner
    _reaper.start()


@signals.worker_shutdown.connect
def _stop(**_kw) -> None:
    _stop_reaper.set()
    if _reaper.is_alive():
        _reaper.join(10)  # so that its last beat cannot come after the row is gone
    try:
        presence.forget(context().db, _owner)
    except Exception:  # noqa: BLE001 - the row goes stale instead
        log.warning("could not remove this worker's presence row", exc_info=True)
