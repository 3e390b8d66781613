"""`refit worker`: a Celery worker for the configured broker (step 5), and the embedded one of `refit serve`.

Workers run the solo pool (one job at a time per process, in the process itself): a stage is a
long numeric loop, so parallelism comes from more worker processes, and a SIGKILL of the process
is the whole story of its death: `refit serve` frees the dead embedded worker's lease at once, and in
the cluster the other workers' reapers do when its presence row goes stale.

`kill -USR1 <worker pid>` writes every thread's Python stack to the worker's stderr: the first
thing to look at when a worker seems stuck.
"""

from __future__ import annotations

import ctypes
import faulthandler
import logging
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Callable
from typing import Annotated

import typer

log = logging.getLogger("refit.serve")

#: Set by `refit serve` for its embedded worker: the worker ends when the process of this pid does.
PARENT_PID_ENV = "REFIT_WORKER_PARENT_PID"
_PR_SET_PDEATHSIG = 1


def worker_argv(name: str, loglevel: str = "INFO") -> list[str]:
    return ["worker", "--pool=solo", "--concurrency=1", f"--loglevel={loglevel}", "-n", name,
            "--without-gossip", "--without-mingle", "-Q", "refit"]


def _end_with_parent() -> None:
    """Ask Linux to kill this worker when its parent dies, even by SIGKILL (no orphaned embedded worker).
    SIGKILL, not SIGTERM: Celery's warm shutdown on SIGTERM would first finish the running job, for
    minutes, as an orphan; killed, its job goes back to the queue when the next `refit serve` starts."""
    parent = os.environ.get(PARENT_PID_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL) != 0:
        return
    if os.getppid() != int(parent):  # the parent died before the request above took effect
        raise SystemExit(0)


def worker(
    name: Annotated[str, typer.Option(help="Worker node name (celery -n).")] = "refit@%h",
    loglevel: Annotated[str, typer.Option(help="Log level.")] = "INFO",
) -> None:
    """Start a worker for REFIT_BROKER_URL (empty: the embedded filesystem broker under the data folder)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _end_with_parent()
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    from workers.celery_app import celery_app

    celery_app.worker_main(worker_argv(name, loglevel))


class EmbeddedWorker:
    """The one worker process of the embedded default, kept running beside the API.

    A worker that exits while the API runs (a crash, the OOM killer, a `kill`) is started again after
    a pause that doubles up to a minute, so jobs do not sit `queued` behind a dead worker; every exit
    is logged with its status. `stop` ends it within `grace_s` and a moment: SIGTERM (Celery's warm
    shutdown, which an idle worker finishes at once), then SIGKILL to its process group (the worker
    and the processes its stage started), then `on_stop` hands its job back.
    """

    def __init__(self, name: str = "embedded@%h", loglevel: str = "WARNING", max_pause_s: float = 60.0,
                 on_exit: Callable[[int], None] | None = None, on_stop: Callable[[int], None] | None = None):
        self.argv = [sys.executable, "-m", "app.cli", "worker", "--name", name, "--loglevel", loglevel]
        self.max_pause_s = max_pause_s
        #: called with the pid of a worker that exited while the API runs (`refit serve` frees its leases)
        self.on_exit = on_exit
        #: called with the pid of the worker that `stop` ended (`refit serve` hands its job back)
        self.on_stop = on_stop
        self.restarts = 0  # how many times a worker was started again
        self.process: subprocess.Popen | None = None
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._stop_lock = threading.Lock()  # a second `stop` (serve's `finally` after its signal) waits for the first
        self._watcher = threading.Thread(target=self._watch, name="refit-embedded-worker", daemon=True)

    def _spawn(self) -> subprocess.Popen:
        # its own session: its process group is it and what it starts (killed together by `stop`), and a
        # Ctrl-C in serve's terminal reaches serve alone, which then stops the worker
        return subprocess.Popen(self.argv, env={**os.environ, PARENT_PID_ENV: str(os.getpid())}, start_new_session=True)

    def start(self) -> EmbeddedWorker:
        self.process = self._spawn()
        self._watcher.start()
        return self

    def _watch(self) -> None:
        pause = 1.0
        while not self._stopping.is_set():
            status = self.process.wait()
            if self._stopping.is_set():
                return
            log.warning("embedded worker (pid %s) exited with status %s; starting another in %.0f s (restart %d)",
                        self.process.pid, status, pause, self.restarts + 1)
            if self.on_exit is not None:
                try:
                    self.on_exit(self.process.pid)
                except Exception:  # noqa: BLE001 - the reapers free the lease later instead
                    log.exception("freeing the leases of worker %s failed", self.process.pid)
            if self._stopping.wait(pause):
                return
            pause = min(2 * pause, self.max_pause_s)
            with self._lock:
                if self._stopping.is_set():
                    return
                self.process = self._spawn()
                self.restarts += 1

    def stop(self, grace_s: float = 3.0) -> None:
        """End the worker (idempotent, thread-safe): `grace_s` for a warm shutdown, which an idle worker
        finishes at once and a busy one not before its job ends, then SIGKILL to its process group."""
        with self._stop_lock:
            with self._lock:
                self._stopping.set()
                proc = self.process
            if proc is None:  # never started
                return
            if proc.returncode is not None:  # exited and reaped (the watcher waits to restart it): what it
                _kill_group(proc.pid)          # started may still run in its session
                return
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(grace_s)
                except subprocess.TimeoutExpired:
                    log.warning("embedded worker (pid %s) is still busy after %.0f s; killing it", proc.pid, grace_s)
            _kill_group(proc.pid)  # also what it started (evaluation and search pools)
            proc.wait()
            if self.on_stop is not None:
                try:
                    self.on_stop(proc.pid)
                except Exception:  # noqa: BLE001 - the reapers of the next start free the lease instead
                    log.exception("handing back the jobs of worker %s failed", proc.pid)

    def stop_soon(self) -> None:
        """`stop` from a thread of its own: what serve calls from its signal handler, so that the worker
        stops while uvicorn closes its connections."""
        threading.Thread(target=self.stop, name="refit-embedded-worker-stop", daemon=True).start()


def _kill_group(pid: int) -> None:
    """SIGKILL to the process group of the worker `pid` (it runs in a session of its own)."""
    try:
        os.killpg(pid, signal.SIGKILL)
    except ProcessLookupError:  # the group is gone already
        pass


def register(app: typer.Typer) -> None:
    app.command("worker")(worker)
