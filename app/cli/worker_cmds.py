"""`refit worker`: a Celery worker for the configured broker (step 5).

Workers run the solo pool (one job at a time per process, in the process itself): a stage is a
long numeric loop, so parallelism comes from more worker processes, and a SIGKILL of the process
is the whole story of its death (the job's lease expires and the reaper re-queues it).
"""

from __future__ import annotations

import os
import subprocess
import sys
from typing import Annotated

import typer


def worker_argv(name: str, loglevel: str = "INFO") -> list[str]:
    return ["worker", "--pool=solo", "--concurrency=1", f"--loglevel={loglevel}", "-n", name,
            "--without-gossip", "--without-mingle", "-Q", "refit"]


def worker(
    name: Annotated[str, typer.Option(help="Worker node name (celery -n).")] = "refit@%h",
    loglevel: Annotated[str, typer.Option(help="Log level.")] = "INFO",
) -> None:
    """Start a worker for REFIT_BROKER_URL (empty: the embedded filesystem broker under the data folder)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from workers.celery_app import celery_app

    celery_app.worker_main(worker_argv(name, loglevel))


def spawn_worker(name: str = "embedded@%h", loglevel: str = "WARNING", env: dict | None = None) -> subprocess.Popen:
    """A worker in a child process (the embedded default of `refit serve`)."""
    return subprocess.Popen([sys.executable, "-m", "app.cli", "worker", "--name", name, "--loglevel", loglevel],
                            env={**os.environ, **(env or {})})


def register(app: typer.Typer) -> None:
    app.command("worker")(worker)
