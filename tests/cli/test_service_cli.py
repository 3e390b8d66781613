"""Step 12's newcomer path on the command line: `refit serve` says where its dashboard is and warns
when no key could open it; `refit seed load` and `refit keys create` say which registry they write to;
`make demo-serve` (`python -m app.demo serve`) reopens the dashboard on the demo's data with its key."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from servers import free_port, start_api, wait_until

REPO = Path(__file__).resolve().parents[2]


def _env(workdir: Path, **extra: str) -> dict[str, str]:
    return {**os.environ, "REFIT_DATABASE_URL": f"sqlite:///{workdir / 'refit.sqlite3'}", "REFIT_STORE_DIR": str(workdir / "store"),
            "REFIT_DATA_DIR": str(workdir / "data"), "REFIT_BROKER_URL": "", **extra}


def refit(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "app.cli", *args], env=env, cwd=REPO, capture_output=True, text=True, timeout=300)


def test_serve_logs_the_dashboard_url_and_warns_when_no_key_exists(tmp_path: Path):
    server = start_api(f"sqlite:///{tmp_path / 'refit.sqlite3'}", tmp_path, REFIT_BOOTSTRAP_API_KEY="")
    try:
        port = server.base_url.rsplit(":", 1)[1]
        log = server.log()
        assert f"dashboard at http://127.0.0.1:{port}/" in log
        assert f"sqlite:///{tmp_path / 'refit.sqlite3'}" in log
        assert "no API key exists" in log and "REFIT_BOOTSTRAP_API_KEY" in log and "refit keys create" in log
    finally:
        server.stop()
    # once a key exists, `refit serve` no longer warns
    key = refit("keys", "create", "--scope", "read", env=_env(tmp_path, REFIT_DATABASE_URL=server.database_url))
    assert key.returncode == 0, key.stderr
    assert key.stdout.strip().startswith("rk_")
    assert f"creating a read key in database sqlite:///{tmp_path / 'refit.sqlite3'}" in key.stderr
    again = start_api(server.database_url, tmp_path, REFIT_BOOTSTRAP_API_KEY="")
    try:
        assert "dashboard at" in again.log() and "no API key exists" not in again.log()
        r = httpx.get(f"{again.base_url}/api/v1/objects", headers={"X-API-Key": key.stdout.strip()})
        assert r.status_code == 200
    finally:
        again.stop()


def test_seed_load_says_which_database_and_store_it_writes_to(tmp_path: Path):
    env = _env(tmp_path)
    out = refit("seed", "load", env=env)
    assert out.returncode == 0, out.stderr
    said = out.stderr
    assert f"database sqlite:///{tmp_path / 'refit.sqlite3'}" in said and f"store {tmp_path / 'store'}" in said
    assert '"controllers"' in out.stdout  # stdout stays the JSON counts


@pytest.fixture
def demo_registry(tmp_path: Path) -> Path:
    """A registry where `make demo` leaves it (the seed loaded into REFIT_DEMO_DIR), without the job."""
    demo = tmp_path / "demo"
    env = _env(demo, REFIT_DATA_DIR=str(demo))
    load = refit("seed", "load", env=env)
    assert load.returncode == 0, load.stderr
    return demo


def test_demo_serve_reopens_the_dashboard_on_the_demo_data_with_the_demo_key(demo_registry: Path):
    from app.demo import API_KEY

    port = free_port()
    env = {**os.environ, "REFIT_DEMO_DIR": str(demo_registry), "REFIT_DEMO_PORT": str(port)}
    proc = subprocess.Popen([sys.executable, "-m", "app.demo", "serve"], env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        def healthy() -> bool:
            try:
                return httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=2).status_code == 200
            except httpx.TransportError:
                return proc.poll() is not None  # stop waiting if it died
        assert wait_until(healthy) and proc.poll() is None
        objects = httpx.get(f"http://127.0.0.1:{port}/api/v1/objects", headers={"X-API-Key": API_KEY}).json()["items"]
        assert {o["name"] for o in objects} >= {"A1-cylinder", "A5-pentagon"}  # the demo's registry, not another
        assert httpx.get(f"http://127.0.0.1:{port}/").status_code == 200
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=30)
    assert f"dashboard: http://127.0.0.1:{port}/" in out and API_KEY in out


def test_demo_serve_without_a_demo_says_to_run_make_demo_first(tmp_path: Path):
    env = {**os.environ, "REFIT_DEMO_DIR": str(tmp_path / "none")}
    out = subprocess.run([sys.executable, "-m", "app.demo", "serve"], env=env, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "run `make demo` first" in out.stderr


def test_demo_in_a_terminal_keeps_its_dashboard_up_until_ctrl_c(tmp_path: Path):
    """`make demo` in a terminal (a pseudo-terminal here): after the job it keeps serving the
    dashboard it prints, with the key, until Ctrl-C; then it says how to reopen it and exits."""
    import pty
    import re
    import select
    import shutil

    from app.demo import API_KEY

    demo_dir = REPO / "data" / f"test-demo-tty-{os.getpid()}"  # the demo names its files relative to the repository
    env = {**os.environ, "REFIT_DEMO_DIR": str(demo_dir), "REFIT_DEMO_EPISODES": "2", "REFIT_DEMO_EVAL_STARTS": "2",
           "REFIT_DEMO_SCHEDULE_EPISODES": "0", "REFIT_DEMO_SCAN_STARTS": "1", "REFIT_DEMO_SIMILARITY_SAMPLES": "2",
           "COLUMNS": "200"}
    pid, fd = pty.fork()
    if pid == 0:  # the child: the demo, its stdin and stdout the terminal
        os.chdir(REPO)
        os.execve(sys.executable, [sys.executable, "-m", "app.demo"], env)
    seen = b""

    def read_until(pattern: bytes) -> re.Match | None:
        nonlocal seen
        while (m := re.search(pattern, re.sub(rb"\x1b\[[0-9;]*[A-Za-z]", b"", seen))) is None:  # without colours
            ready, _, _ = select.select([fd], [], [], 600)
            try:
                chunk = os.read(fd, 65536) if ready else b""
            except OSError:  # the terminal closed: the demo exited
                chunk = b""
            if not chunk:
                return None
            seen += chunk
        return m

    try:
        m = read_until(rb"dashboard:\S*\s+(http://127\.0\.0\.1:\d+)/#/jobs/(\d+)")
        assert m, seen.decode(errors="replace")[-3000:]
        base, job_id = m.group(1).decode(), m.group(2).decode()
        assert read_until(rb"press Ctrl-C"), seen.decode(errors="replace")[-2000:]
        assert API_KEY.encode() in re.sub(rb"\x1b\[[0-9;]*[A-Za-z]", b"", seen)
        # still serving after the job: the dashboard and the job through the printed key
        assert httpx.get(f"{base}/").status_code == 200
        assert httpx.get(f"{base}/api/v1/reconfigurations/{job_id}", headers={"X-API-Key": API_KEY}).json()["state"] == "succeeded"
        os.write(fd, b"\x03")  # Ctrl-C, as typed
        assert read_until(rb"make demo-serve"), seen.decode(errors="replace")[-2000:]
        _, status = os.waitpid(pid, 0)
        assert os.WIFEXITED(status), status
    finally:
        try:
            os.kill(pid, 9)
            os.waitpid(pid, 0)
        except (ProcessLookupError, ChildProcessError):
            pass
        os.close(fd)
        shutil.rmtree(demo_dir, ignore_errors=True)
