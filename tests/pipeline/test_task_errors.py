"""How the Celery tasks treat errors: transient ones go back to Celery for a retry with backoff,
anything else fails the job with its message (real SQLite database, tasks called in process)."""

from __future__ import annotations

import pytest
import redis.exceptions
from sqlalchemy.exc import OperationalError

import workers.tasks as tasks
from app.pipeline.context import PipelineContext
from app.registry.migrate import upgrade
from app.registry.models import Job
from app.settings import Settings


@pytest.fixture
def ctx(tmp_path, monkeypatch):
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'db.sqlite3'}", store_dir=tmp_path / "store",
                        data_dir=tmp_path / "data")
    upgrade(settings.sqlalchemy_url)
    context = PipelineContext.from_settings(settings, "test-worker")
    monkeypatch.setattr(tasks, "_ctx", context)
    yield context
    context.db.dispose()


def new_job(ctx) -> int:
    with ctx.db.session() as s:
        job = Job(kind="reconfigure", state="running", params={})
        s.add(job)
        s.commit()
        return job.id


@pytest.mark.parametrize("exc", [OperationalError("SELECT 1", {}, Exception("server closed the connection")),
                                 redis.exceptions.ConnectionError("Redis went away")])
def test_transient_errors_are_raised_for_celery_to_retry(ctx, exc):
    job_id = new_job(ctx)
    with pytest.raises(type(exc)):
        tasks._fail_unless_transient(job_id, exc)
    with ctx.db.session() as s:
        assert s.get(Job, job_id).state == "running"  # untouched: the retry will carry on


def test_other_errors_fail_the_job_with_their_message(ctx):
    job_id = new_job(ctx)
    tasks._fail_unless_transient(job_id, ValueError("section: the outline has a corner too sharp"))
    with ctx.db.session() as s:
        job = s.get(Job, job_id)
        assert job.state == "failed" and job.error == "ValueError: section: the outline has a corner too sharp"


def test_tasks_retry_transient_errors_with_backoff_and_the_app_is_configured_for_reliability():
    for task in (tasks.advance_task, tasks.similarity_part_task):
        assert set(tasks.TRANSIENT) <= set(task.autoretry_for)
        assert task.retry_backoff and task.max_retries == 10
    conf = tasks.celery_app.conf
    assert conf.task_acks_late and conf.task_reject_on_worker_lost and conf.worker_prefetch_multiplier == 1
    assert conf.accept_content == ["json"] and conf.task_serializer == "json"


def test_retries_exhausted_fail_the_job(ctx):
    job_id = new_job(ctx)
    tasks.JobTask().on_failure(OperationalError("x", {}, Exception("down for good")), "task-id", [job_id], {}, None)
    with ctx.db.session() as s:
        job = s.get(Job, job_id)
        assert job.state == "failed" and "gave up after retries" in job.error
