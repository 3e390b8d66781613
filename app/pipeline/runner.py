"""Driving a job through its stages: `advance` (the next unfinished stages) and `similarity_part`.

A Celery message carries only a job id (and a source id for a part). `advance` claims the job, runs
every unfinished stage in order, and gives the job up when it must wait: for the similarity stage
it sends one part message per source that has no result yet, marks the lease as held by `parts`,
and returns; the part that completes the set sends `advance` again. Exceptions propagate to the
transport (workers/tasks.py), which retries transient ones with backoff and fails the job, with the
message, for the rest.
"""

from __future__ import annotations

import datetime as dt
import logging
import shutil
import time
import traceback

from sqlalchemy import delete, select, update

from app.pipeline import jobs, presence, stages
from app.pipeline.context import PipelineContext
from app.registry.models import IdempotencyRecord, Job, ScheduleChunk, utcnow

log = logging.getLogger("refit.pipeline")


def _configure_torch(ctx: PipelineContext) -> None:
    try:
        import torch

        torch.set_num_threads(ctx.torch_threads)
    except ImportError:  # pragma: no cover
        pass


def advance(ctx: PipelineContext, job_id: int) -> str:
    """Run the job's unfinished stages. Returns what happened: done, waiting, busy, cancelled, failed."""
    job_row = jobs.claim(ctx.db, job_id, ctx.owner, ctx.lease_s, ctx.settings.max_attempts)
    if job_row is None:
        return "busy"
    _configure_torch(ctx)
    with jobs.working_as(ctx.owner), jobs.LeaseRenewer(ctx.db, job_id, ctx.owner, ctx.lease_s):
        return _advance(ctx, job_id)


def _advance(ctx: PipelineContext, job_id: int) -> str:
    try:
        while True:
            job = stages.view(ctx, job_id)
            pending = [s for s in stages.stages_of(job) if stages.DONE_KEY[s] not in job.result]
            if not pending:
                if jobs.finish(ctx.db, job_id, ctx.owner, "succeeded", stage="done", progress=1.0,
                               message="succeeded"):
                    remove_scratch(ctx, job_id)  # checkpoints and the unpacked agent: all is in the store now
                return "done"
            stage = pending[0]
            jobs.heartbeat(ctx.db, job_id, ctx.owner, ctx.lease_s, stage=stage,
                           progress=stages.progress(stage, 0.0), message=f"{stage}: started")
            if stage == "similarity":
                if _similarity(ctx, job):
                    continue
                return "waiting"
            t0 = time.time()
            stages.STAGE_FUNCTIONS[stage](ctx, job)
            _record_timing(ctx, job_id, stage, time.time() - t0)
    except jobs.JobCancelled:
        jobs.finish(ctx.db, job_id, ctx.owner, "cancelled", message="cancelled by the client")
        return "cancelled"
    except jobs.LeaseLost as exc:
        log.warning("job %s: %s; leaving it to the new holder", job_id, exc)
        return "busy"
    except BaseException:
        # The transport decides: retry a transient error, or fail the job with the message.
        jobs.release(ctx.db, job_id, ctx.owner)
        raise


def _record_timing(ctx: PipelineContext, job_id: int, key: str, value: float) -> None:
    """Wall time per stage in `result.timings` (seconds; the similarity stage from its first dispatch)."""
    jobs.update_result(ctx.db, job_id, lambda r: r.setdefault("timings", {}).__setitem__(key, value))


def remove_scratch(ctx: PipelineContext, job_id: int) -> None:
    shutil.rmtree(ctx.work_root / f"job-{job_id}", ignore_errors=True)


def fail(ctx: PipelineContext, job_id: int, message: str) -> None:
    """Fail the job if this worker may (it holds or released the lease, or the job waits on its parts)."""
    if jobs.finish(ctx.db, job_id, ctx.owner, "failed", error=message, message="failed") or \
            jobs.finish(ctx.db, job_id, None, "failed", error=message, message="failed"):
        log.error("job %s failed: %s", job_id, message)


def _similarity(ctx: PipelineContext, job: stages.JobView) -> bool:
    """Combine the parts if all are in (True); otherwise send the missing ones and wait (False)."""
    ids = [int(i) for i in job.params["source_controller_ids"]]
    parts = job.result.get("similarity_parts", {})
    missing = [i for i in ids if str(i) not in parts]
    if not missing:
        stages.set_result(ctx, job.id, "similarity", stages.combine_similarity(job))
        started = job.result.get("timings", {}).get("similarity_started_at")
        if started is not None:
            _record_timing(ctx, job.id, "similarity", time.time() - started)
        return True
    if "similarity_started_at" not in job.result.get("timings", {}):
        _record_timing(ctx, job.id, "similarity_started_at", time.time())
    with ctx.db.session() as s:
        s.execute(update(Job).where(Job.id == job.id, Job.lease_owner == ctx.owner).values(
            lease_owner=jobs.PARTS, lease_expires_at=utcnow() + dt.timedelta(seconds=ctx.lease_s),
            message=f"similarity: evaluating {len(missing)} of {len(ids)} sources"))
        s.commit()
    for source_id in missing:
        ctx.dispatch_part(job.id, source_id)
    return False


def similarity_part(ctx: PipelineContext, job_id: int, source_id: int) -> str:
    """Algorithm 1 for one source; the part that completes the set hands the job back to `advance`."""
    job = stages.view(ctx, job_id)
    if str(source_id) in job.result.get("similarity_parts", {}) or "similarity" in job.result:
        return "done-before"
    with ctx.db.session() as s:
        state = s.scalar(select(Job.state).where(Job.id == job_id))
    if state in jobs.TERMINAL_STATES:
        return "finished"
    _configure_torch(ctx)
    try:
        jobs.heartbeat(ctx.db, job_id, None, ctx.lease_s)
        part = stages.run_similarity_part(ctx, job, source_id)
    except jobs.JobCancelled:
        jobs.finish(ctx.db, job_id, None, "cancelled", message="cancelled by the client")
        return "cancelled"

    ids = [str(i) for i in job.params["source_controller_ids"]]
    complete: list[bool] = []

    def add(result: dict) -> None:
        result.setdefault("similarity_parts", {})[str(source_id)] = part
        have = result["similarity_parts"]
        complete.append(all(i in have for i in ids))
        done = sum(i in have for i in ids)
        # keep the stage's progress moving as parts come in
        result["live"] = {"similarity_done": done, "similarity_total": len(ids)}

    jobs.update_result(ctx.db, job_id, add)
    if complete and complete[-1]:
        with ctx.db.session() as s:
            s.execute(update(Job).where(Job.id == job_id, Job.lease_owner == jobs.PARTS).values(
                lease_owner=None, lease_expires_at=None))
            s.commit()
        ctx.dispatch_advance(job_id)
    else:
        jobs.heartbeat(ctx.db, job_id, None, ctx.lease_s)
    return "done"


def reap(ctx: PipelineContext) -> list[int]:
    """One reaper round: free the leases of dead workers (presence rows not refreshed), re-queue jobs
    whose lease expired, and re-send jobs left queued too long (a lost message). Each job is re-sent
    by exactly one reaper (conditional UPDATEs)."""
    dead, seen_before = presence.stale(ctx.db, ctx.settings.worker_stale_s)
    freed = jobs.free_leases(ctx.db, [i for i, _ in dead], {j for _, j in dead if j is not None},
                             f"stopped reporting ({ctx.settings.worker_stale_s:g} s)")
    for identity, _ in dead:
        presence.forget(ctx.db, identity, seen_before=seen_before)
    for job_id in freed:
        ctx.dispatch_advance(job_id)
    requeued = jobs.reap_stale(ctx.db, ctx.dispatch_advance)
    cutoff = utcnow() - dt.timedelta(seconds=ctx.settings.queued_redispatch_s)
    stuck = []
    with ctx.db.session() as s:
        for job_id in s.scalars(select(Job.id).where(Job.state == "queued", Job.updated_at < cutoff)):
            res = s.execute(update(Job).where(Job.id == job_id, Job.state == "queued", Job.updated_at < cutoff)
                            .values(updated_at=utcnow()))
            s.commit()
            if res.rowcount == 1:
                stuck.append(job_id)
    for job_id in stuck:
        ctx.dispatch_advance(job_id)
    return freed + requeued + stuck


def clean_up(ctx: PipelineContext) -> dict[str, int]:
    """Scheduled housekeeping: idempotency records past their TTL, the schedule-search chunks of finished
    jobs (a cancelled or failed job's, or a stage's that died before deleting them), scratch folders of
    jobs finished longer than `scratch_ttl_s` ago, and store temporary files as old (a crashed upload's)."""
    now = utcnow()
    with ctx.db.session() as s:
        idem = s.execute(delete(IdempotencyRecord).where(
            IdempotencyRecord.created_at < now - dt.timedelta(seconds=ctx.settings.idempotency_ttl_s))).rowcount
        chunks = s.execute(delete(ScheduleChunk).where(ScheduleChunk.job_id.in_(
            select(Job.id).where(Job.state.in_(jobs.TERMINAL_STATES))))).rowcount
        s.commit()
        finished = set(s.scalars(select(Job.id).where(
            Job.state.in_(jobs.TERMINAL_STATES),
            Job.finished_at < now - dt.timedelta(seconds=ctx.settings.scratch_ttl_s))))
    scratch = 0
    if ctx.work_root.is_dir():
        for d in ctx.work_root.glob("job-*"):
            if d.name[4:].isdigit() and int(d.name[4:]) in finished:
                shutil.rmtree(d, ignore_errors=True)
                scratch += 1
    tmp = ctx.store.remove_stale_temporaries(ctx.settings.scratch_ttl_s)
    return {"idempotency_records": idem, "schedule_chunks": chunks, "scratch_folders": scratch, "store_temporaries": tmp}


def format_exception(exc: BaseException) -> str:
    return "".join(traceback.format_exception_only(type(exc), exc)).strip()
