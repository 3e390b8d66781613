"""Thin Celery tasks over app/pipeline: each message carries a job id (and a source id for a part):
`refit.advance`, `refit.similarity_part` and `refit.schedule_chunks` (a share of a schedule search).

Transient errors (the database or Redis briefly unreachable) are retried with exponential backoff;
any other error ends the job `failed` with a readable message and the worker takes the next job.
Each worker process also runs a thread that writes the worker's presence row every few seconds
(app/pipeline/presence.py), frees the leases of workers that stopped writing theirs, re-queues jobs
whose lease expired, and cleans up old idempotency records and scratch files.
"""

from __future__ import annotations

import logging
import threading
import time

import redis.exceptions
from celery import signals
from kombu.exceptions import OperationalError as KombuOperationalError
from sqlalchemy.exc import DBAPIError, OperationalError

from app.pipeline import jobs, presence, runner, schedule_fanout
from app.pipeline.context import PipelineContext
from app.registry.gc import collect_garbage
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
            dispatch_chunks=lambda job_id: schedule_chunks_task.apply_async(args=[job_id]),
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


@celery_app.task(name="refit.schedule_chunks", bind=True, base=JobTask, **RETRY)
def schedule_chunks_task(self, job_id: int) -> str:
    """Help with a job's schedule search: run its open chunks until none is left (the cluster's fan-out).
    A chunk that fails here is given back, so the stage's own worker meets the error and fails the job."""
    try:
        return f"ran {schedule_fanout.help_with(context(), job_id)} chunks"
    except TRANSIENT:
        raise
    except Exception:  # noqa: BLE001 - the stage's worker runs the chunk again and reports the error
        log.exception("job %s: a schedule chunk failed", job_id)
        return "failed"


class CeleryDispatcher:
    """The API's `JobDispatcher`: sends the job id to the workers.

    A send that fails (the broker is down) is kept and tried again every `retry_s` from a thread of
    its own until it goes through, so a job submitted while Redis is down starts as soon as Redis is
    back; the reapers' `queued_redispatch_s` timer stays the fallback (e.g. after an API restart).
    """

    def __init__(self, retry_s: float = 1.0):
        self.retry_s = retry_s
        self._pending: set[int] = set()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def _send(self, job_id: int) -> None:
        advance_task.apply_async(args=[job_id], retry=False)

    def dispatch(self, job_id: int) -> None:
        try:
            self._send(job_id)
        except Exception:
            with self._lock:
                self._pending.add(job_id)
                if self._thread is None or not self._thread.is_alive():
                    self._thread = threading.Thread(target=self._retry, name="refit-dispatch-retry", daemon=True)
                    self._thread.start()
            raise

    def pending(self) -> list[int]:
        with self._lock:
            return sorted(self._pending)

    def _retry(self) -> None:
        while True:
            time.sleep(self.retry_s)
            with self._lock:
                todo = sorted(self._pending)
                if not todo:
                    self._thread = None
                    return
            for job_id in todo:
                try:
                    self._send(job_id)
                except Exception:  # noqa: BLE001 - still down; the next round tries again
                    break
                log.warning("job %s dispatched after a failed first try", job_id)
                with self._lock:
                    self._pending.discard(job_id)


#: Housekeeping (`runner.clean_up`) runs every this many seconds in each worker.
CLEAN_UP_S = 600.0


def _collect_store_garbage() -> None:
    try:
        collect_garbage(context().db, context().store, get_settings().store_gc_grace_s)
    except Exception:  # noqa: BLE001 - the next interval tries again
        log.exception("store garbage collection failed")


def _reaper_loop(stop: threading.Event) -> None:
    """Presence every `presence_interval_s`; a reaper round every `reaper_interval_s`; housekeeping
    every CLEAN_UP_S; the store's garbage collection every `store_gc_interval_s`. One thread, so that the
    worker's shutdown stops them at once; the collection alone runs on a thread of its own, because a large
    store's scan could outlast `worker_stale_s` and the presence beats must go on meanwhile (it is safe to
    end at any point: each deletion is atomic, and its lock goes with the process)."""
    settings = get_settings()
    next_reap = next_clean = next_gc = 0.0
    collector: threading.Thread | None = None
    while True:
        now = time.monotonic()
        try:
            presence.beat(context().db, _owner, _node["name"], _node["job_id"])
            if now >= next_reap:
                next_reap = now + settings.reaper_interval_s
                requeued = runner.reap(context())
                if requeued:
                    log.warning("reaper re-queued jobs %s", requeued)
            if now >= next_clean:
                next_clean = now + CLEAN_UP_S
                removed = runner.clean_up(context())
                if any(removed.values()):
                    log.info("clean-up removed %s", removed)
            if now >= next_gc and (collector is None or not collector.is_alive()):
                next_gc = now + settings.store_gc_interval_s
                collector = threading.Thread(target=_collect_store_garbage, name="refit-store-gc", daemon=True)
                collector.start()
        except Exception:  # noqa: BLE001 - keep reaping; the next round may reach the database
            log.exception("reaper round failed")
        if stop.wait(settings.presence_interval_s):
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
