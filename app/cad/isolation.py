"""CAD parsing in a small pool of separate, killable worker processes (docs/api.md, "CAD limits").

OpenCASCADE (cascadio), ezdxf and trimesh read untrusted bytes: a STEP file with swapped entity
references segfaults OpenCASCADE, one with a NaN coordinate spins in native code that ignores
SIGTERM, and a small drawing can ask for gigabytes. None of that may reach the API process (which
never imports cascadio or ezdxf), so `CadPool.run` sends each import to a worker:

- workers are fresh interpreters started with `subprocess` (not forks of the API with its threads,
  sockets and database connections), started when the first job comes and then reused; a worker
  that is killed is replaced at once, so the next job does not wait for a start;
- a worker lowers its priority (nice 5), limits its address space (RLIMIT_AS), turns core dumps
  off, and before every job
  moves its CPU-time soft limit (RLIMIT_CPU): SIGXCPU then ends it even inside native code;
- the parent waits for the answer at most the wall-clock limit, then kills the worker (SIGKILL).

A crash, an overrun or exhausted memory is a `CadError` naming the file and the limit; all workers
busy for longer than the queue wait (or too many callers waiting) is `CadPoolBusy` (the API answers
503 with Retry-After).
"""

from __future__ import annotations

import atexit
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import traceback
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path, PurePath
from typing import Any

from app.cad import CadError, ImportOptions, ImportResult, check_options, file_format, import_cad
from app.control.geometry import FieldError, GeometryError

log = logging.getLogger(__name__)

#: A worker that has not finished importing its libraries after this long is given up.
START_TIMEOUT_S = 60.0
#: A worker is replaced after this many jobs (bounds what a slow leak in a native library can hold).
MAX_JOBS_PER_WORKER = 200
#: Workers run at this niceness above the API's: the API keeps 3x a worker's CPU share (CFS weights
#: 1024 : 335) while a worker spins, and a worker still gets a fifth of a core beside three busy nice-0
#: processes (an embedded job's search pool). At 10 (weight 110) it got 7 %: a 2,000-circle DXF that
#: takes 0.47 s of CPU was refused by the 4 s wall-clock limit beside three busy loops, 3 of 3 times
#: (at 5: read and refused by its point cap, 3 of 3; `python -m benchmarks cad_under_load`).
WORKER_NICENESS = 5
#: One BLAS/OpenMP thread and two malloc arenas: an address-space limit then measures the job, not
#: the per-thread reservations (64 MiB each) that glibc and OpenBLAS make.
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MALLOC_ARENA_MAX": "2"}


class CadPoolBusy(Exception):
    """No worker became free within the queue wait (or could be started); try again after `retry_after_s`."""

    def __init__(self, detail: str, retry_after_s: float):
        super().__init__(detail)
        self.detail = detail
        self.retry_after_s = retry_after_s


@dataclass(frozen=True)
class CadLimits:
    """What one import may use, and how many run at once (app/settings.py: REFIT_CAD_*)."""

    workers: int = 2
    time_s: float = 4.0  # wall clock of one job in the worker
    cpu_s: float = 4.0  # CPU time of one job
    memory_mb: int = 1024  # address space of a worker (its libraries take about 500 MiB of it)
    queue_wait_s: float = 2.0  # how long a job waits for a free worker before 503
    queue_max: int = 8  # jobs waiting beyond the running ones; more are refused at once

    @classmethod
    def from_settings(cls, settings: Any) -> "CadLimits":
        return cls(workers=settings.cad_workers, time_s=settings.cad_time_limit_s, cpu_s=settings.cad_cpu_limit_s,
                   memory_mb=settings.cad_memory_limit_mb, queue_wait_s=settings.cad_queue_wait_s,
                   queue_max=settings.cad_queue_max)


def _what(filename: str) -> str:
    """'STEP import of part.step': how refusals of the worker name the job."""
    return f"{file_format(filename).upper()} import of {PurePath(filename).name}"


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


class _Worker:
    """One worker process and the parent's end of its socket."""

    def __init__(self, limits: CadLimits):
        parent_end, child_end = socket.socketpair()
        app_root = str(Path(__file__).resolve().parents[2])  # the folder holding the `app` package
        env = {**os.environ, **WORKER_ENV, "PYTHONPATH": os.pathsep.join(p for p in (app_root, os.environ.get("PYTHONPATH")) if p)}
        cmd = [sys.executable, "-c", "from app.cad.isolation import worker_main; worker_main()",
               str(child_end.fileno()), str(limits.memory_mb)]
        try:
            # OpenCASCADE prints its complaints to stdout: nothing of the worker's goes to the caller's streams
            self.process = subprocess.Popen(cmd, pass_fds=(child_end.fileno(),), env=env, stdin=subprocess.DEVNULL,
                                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        finally:
            child_end.close()
        self.conn = Connection(parent_end.detach())
        self.ready = False
        self.jobs = 0

    def poll_ready(self, timeout: float) -> bool:
        """Whether the worker has imported its libraries (waiting up to `timeout`)."""
        if not self.ready and self.conn.poll(timeout):
            try:
                self.ready = self.conn.recv() == "ready"
            except (EOFError, OSError):
                self.ready = False
        return self.ready

    def kill(self) -> None:
        self.process.kill()
        self.process.wait()
        self.conn.close()


class CadPool:
    """Workers that run `import_cad` under `limits`; thread-safe, started on the first job."""

    def __init__(self, limits: CadLimits):
        self.limits = limits
        self._lock = threading.Lock()
        self._idle: list[_Worker] = []
        self._busy: set[_Worker] = set()  # running a job now (`close` ends them too)
        self._started = False
        self._free = threading.Semaphore(limits.workers)
        self._admitted = threading.BoundedSemaphore(limits.workers + limits.queue_max)

    def run(self, data: bytes, filename: str, options: ImportOptions = ImportOptions()) -> ImportResult:
        """`import_cad(data, filename, options)` in a worker: its result, its `GeometryError`, a
        `CadError` for a crash or an overrun, or `CadPoolBusy`."""
        what = _what(filename)  # an unknown suffix is refused here, before any worker is used
        if not data:
            raise CadError("file", f"{filename} is empty")
        check_options(file_format(filename), options)  # and so are options that need no parsing (a DXF's depth)
        retry = max(1, math.ceil(self.limits.time_s))
        if not self._admitted.acquire(blocking=False):
            raise CadPoolBusy(f"all {self.limits.workers} CAD import workers are busy and {self.limits.queue_max} imports wait; try again", retry)
        try:
            if not self._free.acquire(timeout=self.limits.queue_wait_s):
                raise CadPoolBusy(f"all {self.limits.workers} CAD import workers stayed busy for {self.limits.queue_wait_s:g} s; try again", retry)
            try:
                return self._run_on(self._take(), data, filename, options, what)
            finally:
                self._free.release()
        finally:
            self._admitted.release()

    def start(self) -> None:
        """Start the workers now (they warm up in the background), so that the first import does not wait
        for a worker's interpreter and OpenCASCADE to load (seconds; much more on a loaded machine)."""
        with self._lock:
            self._start_locked()

    def _start_locked(self) -> None:
        if not self._started:
            self._started = True
            self._idle.extend(_Worker(self.limits) for _ in range(self.limits.workers))

    def _take(self) -> _Worker:
        with self._lock:
            self._start_locked()  # all at once: the others warm up while this job runs
            ready = [w for w in self._idle if w.poll_ready(0)]
            if not self._idle:  # a replacement failed to start (Popen raised): start one for this job
                worker = _Worker(self.limits)
                self._busy.add(worker)
                return worker
            worker = (ready or self._idle)[0]
            self._idle.remove(worker)
            self._busy.add(worker)
            return worker

    def _give_back(self, worker: _Worker) -> None:
        with self._lock:
            self._busy.discard(worker)
            if self._started:  # not after `close`: a job that ends then ends its worker too
                self._idle.append(worker)
                return
        worker.kill()

    def _replace(self, worker: _Worker) -> None:
        worker.kill()
        with self._lock:
            self._busy.discard(worker)
            if not self._started:
                return
        self._give_back(_Worker(self.limits))

    def _run_on(self, worker: _Worker, data: bytes, filename: str, options: ImportOptions, what: str) -> ImportResult:
        lim = self.limits
        if not worker.poll_ready(START_TIMEOUT_S):
            code = worker.process.poll()
            self._replace(worker)
            raise CadPoolBusy(f"a CAD import worker did not start (exit status {code}); see REFIT_CAD_MEMORY_LIMIT_MB", START_TIMEOUT_S)
        worker.jobs += 1
        try:
            worker.conn.send((data, filename, options, lim.cpu_s))
            answered = worker.conn.poll(lim.time_s)
        except OSError:  # the worker died between jobs
            answered = True
        if not answered:
            self._replace(worker)
            raise CadError("file", f"{what} exceeded the {lim.time_s:g} s time limit; the file is refused")
        try:
            kind, *payload = worker.conn.recv()
        except (EOFError, OSError):
            try:
                code = worker.process.wait(5)
            except subprocess.TimeoutExpired:
                code = None
            self._replace(worker)
            raise CadError("file", self._death(what, code)) from None
        if kind == "memory" or worker.jobs >= MAX_JOBS_PER_WORKER:
            self._replace(worker)  # after a MemoryError the worker's heap is in no state to be trusted
        else:
            self._give_back(worker)
        if kind == "ok":
            return payload[0]
        if kind == "refused":
            raise GeometryError([FieldError(f, r) for f, r in payload[0]])
        if kind == "memory":
            raise CadError("file", f"{what} exceeded the {lim.memory_mb} MiB memory limit; the file is refused")
        log.error("%s failed in the worker:\n%s", what, payload[1])
        raise CadError("file", f"{what} failed: the reader could not handle the file ({payload[0]})")

    def _death(self, what: str, code: int | None) -> str:
        if code == -signal.SIGXCPU:
            return f"{what} exceeded the {self.limits.cpu_s:g} s CPU-time limit; the file is refused"
        if code is not None and code < 0:
            hint = f" (running out of the {self.limits.memory_mb} MiB memory limit is one cause)" if code == -signal.SIGABRT else ""
            return f"{what} crashed (signal {-code}, {_signal_name(-code)}){hint}; the file is refused"
        return f"{what} ended its worker (exit status {code}); the file is refused"

    def close(self) -> None:
        """Stop every worker, busy ones too (`refit serve` calls it when it stops: a worker spinning in
        native code would otherwise outlive it by up to its CPU-time limit); a job then in flight is
        answered as a crash. A later job starts the workers again."""
        with self._lock:
            workers, self._idle, self._busy = [*self._idle, *self._busy], [], set()
            self._started = False
        for w in workers:
            w.kill()


_pools: dict[CadLimits, CadPool] = {}
_pools_lock = threading.Lock()


def cad_pool(limits: CadLimits) -> CadPool:
    """The process's pool for these limits (one per distinct limits; normally one)."""
    with _pools_lock:
        if limits not in _pools:
            _pools[limits] = CadPool(limits)
        return _pools[limits]


@atexit.register
def close_pools() -> None:
    """Stop every pool's workers (at exit, and when `refit serve` stops)."""
    for pool in list(_pools.values()):
        pool.close()


# The worker's side ------------------------------------------------------------------------------


def _limit_self(memory_mb: int) -> None:
    import resource

    os.nice(WORKER_NICENESS)  # parsing yields the CPU to the API: /health stays fast while a worker spins
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))  # a segfault on hostile input leaves no core file
    cap = memory_mb << 20
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))


def _cpu_used() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _preload() -> None:
    """Import the readers now, so that a job's time is its own."""
    import app.cad.dxf  # noqa: F401
    import app.cad.mesh  # noqa: F401

    try:
        import cascadio  # noqa: F401
    except ImportError:  # STEP is an optional extra; import_cad says so when a STEP file comes
        pass


def _answer(data: bytes, filename: str, options: ImportOptions) -> tuple[Any, ...]:
    try:
        return ("ok", import_cad(data, filename, options))
    except GeometryError as exc:
        return ("refused", [(e.field, e.reason) for e in exc.errors])
    except MemoryError:
        return ("memory",)
    except Exception as exc:  # a reader's bug on odd input: the parent logs it and refuses the file
        return ("failed", f"{type(exc).__name__}: {str(exc)[:200]}", traceback.format_exc())


def worker_main() -> None:
    """A worker's loop: `python -c '...worker_main()' FD MEMORY_MB`; jobs and answers on socket FD."""
    import resource

    fd, memory_mb = int(sys.argv[1]), int(sys.argv[2])
    _limit_self(memory_mb)
    conn = Connection(fd)
    _preload()
    conn.send("ready")
    while True:
        try:
            data, filename, options, cpu_s = conn.recv()
        except (EOFError, OSError):  # the parent is gone or closed the pool
            return
        soft = math.ceil(_cpu_used() + cpu_s)
        resource.setrlimit(resource.RLIMIT_CPU, (soft, resource.RLIM_INFINITY))
        reply = _answer(data, filename, options)
        del data
        try:
            conn.send(reply)
        except MemoryError:  # pickling a large result can fail too
            conn.send(("memory",))
            return
        if reply[0] == "memory":
            return
