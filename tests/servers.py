"""Real servers for integration tests: PostgreSQL (initdb + pg_ctl) and the API under uvicorn.

tests/ is on sys.path (rootdir-relative imports, as the other test packages use): import the fixtures
into a conftest with `from servers import postgres_server, api_server, start_api`. Step 5 adds
Redis and Celery workers beside these.

PostgreSQL is started by hand rather than with pytest-postgresql's `postgresql_proc` because that
fixture calls pg_ctl as the current user, and PostgreSQL refuses to run as root (the CI and this
machine run tests as root); here the server runs as the `postgres` user when the tests are root.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

BOOTSTRAP_KEY = "test-bootstrap-admin-key-0123456789"


def free_port() -> int:
    """A loopback port free now, picked below the kernel's ephemeral range: outgoing connections draw
    from that range, so a port picked there could be taken before the server binds it."""
    try:
        low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        low = 32768
    pick = random.SystemRandom()
    for _ in range(200):
        port = pick.randrange(max(1024, low // 2), low)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free loopback port below the ephemeral range")


def _pg_bin(name: str) -> str:
    found = shutil.which(name)
    if found:
        return found
    for p in sorted(Path("/usr/lib/postgresql").glob(f"*/bin/{name}"), reverse=True):
        return str(p)
    pytest.skip(f"{name} not found; install PostgreSQL (scripts/test-deps.sh)")


@dataclass
class PostgresServer:
    """A throw-away PostgreSQL cluster on a loopback port, trust authentication."""

    port: int
    datadir: Path
    _as_user: list[str] = field(default_factory=list)

    @classmethod
    def start(cls, durable: bool = False) -> "PostgresServer":
        """`durable=False` (tests) turns fsync off; benchmarks keep PostgreSQL's durable defaults."""
        root = Path(tempfile.mkdtemp(prefix="refit-pg-"))
        as_user: list[str] = []
        if os.geteuid() == 0:
            as_user = ["runuser", "-u", "postgres", "--"]
            shutil.chown(root, "postgres")
        datadir = root / "data"
        port = free_port()
        env = {**os.environ, "LC_ALL": "C"}
        subprocess.run([*as_user, _pg_bin("initdb"), "-D", str(datadir), "-U", "postgres", "-A", "trust", "-E", "UTF8"],
                       check=True, capture_output=True, env=env)
        opts = f"-p {port} -k {root} -c listen_addresses=127.0.0.1"
        if not durable:
            opts += " -c fsync=off -c synchronous_commit=off -c full_page_writes=off"
        subprocess.run([*as_user, _pg_bin("pg_ctl"), "-D", str(datadir), "-o", opts, "-l", str(root / "log"), "-w", "start"],
                       check=True, capture_output=True, env=env)
        return cls(port=port, datadir=datadir, _as_user=as_user)

    def url(self, dbname: str) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{dbname}"

    def create_database(self, dbname: str) -> str:
        import psycopg

        with psycopg.connect(f"postgresql://postgres@127.0.0.1:{self.port}/postgres", autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{dbname}"')
            conn.execute(f'CREATE DATABASE "{dbname}"')
        return self.url(dbname)

    def stop(self) -> None:
        subprocess.run([*self._as_user, _pg_bin("pg_ctl"), "-D", str(self.datadir), "-m", "fast", "stop"], capture_output=True)
        shutil.rmtree(self.datadir.parent, ignore_errors=True)


@dataclass
class ApiServer:
    """`refit serve` in its own process on a free loopback port."""

    base_url: str
    database_url: str
    store_dir: Path
    process: subprocess.Popen
    log_path: Path
    admin_key: str = BOOTSTRAP_KEY

    def client(self, key: str | None = None, **kw) -> httpx.Client:
        headers = {"X-API-Key": key} if key else {}
        return httpx.Client(base_url=self.base_url, headers=headers, timeout=30, **kw)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def diagnostics(self) -> str:
        """The end of the server's log, after asking its worker processes for their stacks (SIGUSR1)."""
        for pid in child_pids(self.process.pid):
            os.kill(pid, signal.SIGUSR1)
        time.sleep(1.0)
        return self.log()[-8000:]

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


def wait_until(condition, timeout: float = 90.0, interval: float = 0.2):
    """Poll `condition()` until it returns something truthy; return its last value (falsy on timeout).
    The default is generous: a loaded 2-core machine starts a Python process slowly."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(interval)
    return condition()


def _state_and_parent(stat: Path) -> tuple[str, int] | None:
    """(state letter, parent pid) from a /proc/<pid>/stat file; None when the process is gone."""
    try:
        state, ppid = stat.read_text().rsplit(")", 1)[1].split()[:2]  # the name in () may hold spaces
    except (OSError, IndexError, ValueError):
        return None
    return state, int(ppid)


def child_pids(pid: int) -> list[int]:
    """The live (not zombie) child processes of `pid` but its CAD import workers, read from /proc (the API
    starts those itself, app/cad/isolation.py; these tests count the job workers that `refit serve` runs)."""
    return [int(stat.parent.name) for stat in Path("/proc").glob("[0-9]*/stat")
            if (info := _state_and_parent(stat)) is not None and info[1] == pid and info[0] != "Z"
            and not _is_cad_worker(stat.parent)]


def _is_cad_worker(proc: Path) -> bool:
    try:
        return b"app.cad.isolation" in (proc / "cmdline").read_bytes()
    except OSError:
        return False


def pid_alive(pid: int) -> bool:
    info = _state_and_parent(Path(f"/proc/{pid}/stat"))
    return info is not None and info[0] != "Z"


def start_api(database_url: str, workdir: Path, *, worker: bool = False, refit: list[str] | None = None,
              cwd: Path | None = None, cad_prestart: bool = False, **env_extra: str) -> ApiServer:
    """Start `refit serve` against `database_url` with a fresh store under `workdir`; wait for /health.

    `worker=True` lets `refit serve` start its embedded worker (only when REFIT_BROKER_URL is empty).
    `refit` is the command that runs the CLI (default: this interpreter on the checkout), `cwd` its folder.
    `cad_prestart` (REFIT_CAD_PRESTART): the servers of tests that upload CAD files start their CAD
    workers with the API, as the default does; the others start them on a first upload that never
    comes (2 workers x 2.5 s of CPU saved per server; tests/cad/test_isolation.py checks both).
    """
    port = free_port()
    store = workdir / "store"
    log_path = workdir / "server.log"
    env = {
        **os.environ,
        "REFIT_DATABASE_URL": database_url,
        "REFIT_STORE_DIR": str(store),
        "REFIT_DATA_DIR": str(workdir / "data"),
        "REFIT_BOOTSTRAP_API_KEY": BOOTSTRAP_KEY,
        "REFIT_CAD_PRESTART": "1" if cad_prestart else "0",
        **env_extra,
    }
    cmd = [*(refit or [sys.executable, "-c", "from app.cli import main; main()"]), "serve", "--port", str(port),
           "--log-level", "warning", "--worker" if worker else "--no-worker"]
    logf = open(log_path, "wb")
    proc = subprocess.Popen(cmd, env=env, stdout=logf, stderr=subprocess.STDOUT, cwd=cwd or Path(__file__).resolve().parents[1])
    server = ApiServer(f"http://127.0.0.1:{port}", database_url, store, proc, log_path)
    deadline = time.monotonic() + 120  # a readiness wait, not a timing: a loaded 2-core machine starts it slowly
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"API server exited with {proc.returncode}:\n{server.log()}")
        try:
            if httpx.get(f"{server.base_url}/api/v1/health", timeout=2).status_code == 200:
                return server
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    server.stop()
    raise RuntimeError(f"API server did not become healthy:\n{server.log()}")


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    """One PostgreSQL server for the session; make a database per use with `create_database`."""
    server = PostgresServer.start()
    yield server
    server.stop()


#: Small limits so that the 413 tests need little data.
TEST_LIMITS = {"REFIT_MAX_JSON_BODY_BYTES": str(256 * 1024), "REFIT_MAX_UPLOAD_BYTES": str(2 * 1024 * 1024)}


def database_for(request: pytest.FixtureRequest, workdir: Path, name: str) -> str:
    """A fresh database for a fixture parametrized with "sqlite" / "postgresql"."""
    if request.param == "sqlite":
        return f"sqlite:///{workdir / (name + '.sqlite3')}"
    return request.getfixturevalue("postgres_server").create_database(name)


@pytest.fixture(scope="session", params=["sqlite", "postgresql"])
def api_server(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ApiServer]:
    """The API under uvicorn on SQLite and on PostgreSQL (each test using it runs on both)."""
    workdir = tmp_path_factory.mktemp(f"api-{request.param}")
    server = start_api(database_for(request, workdir, "refit_api"), workdir, cad_prestart=True, **TEST_LIMITS)
    yield server
    server.stop()
