"""The production install: build the wheel, install it into a fresh venv outside the checkout, and run
`refit serve` + `refit seed load` + one short job from it (what the Dockerfile does).

The fresh venv gets its dependencies by a .pth line to this test venv's site-packages (nothing is
downloaded); this project itself comes only from the wheel (the editable install's hook is not read
from a path added by a .pth line), which the test checks before it starts anything.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from pipeline.cluster import REPO, wait_for
from servers import start_api

pytestmark = pytest.mark.slow

#: Not part of a source tree: build outputs, local state, caches.
SKIP_TOP = {".git", ".venv", "build", "dist", "data", "test-artifacts", ".pytest_cache", ".hypothesis"}
SKIP_ANY = {"__pycache__", ".egg-info"}


def _copy_source(dst: Path) -> None:
    """The checkout without its local state (a stale build/ must not leak into the wheel)."""

    def ignore(folder: str, names: list[str]) -> set[str]:
        top = Path(folder).resolve() == REPO
        skip = {n for n in names if (top and n in SKIP_TOP) or n in SKIP_ANY or n.endswith(".egg-info")}
        if Path(folder).resolve() == REPO / "models_store":
            skip |= {n for n in names if n != "seed"}  # the local store's objects and jobs
        return skip

    shutil.copytree(REPO, dst, ignore=ignore)


def _run(cmd: list, **kw) -> subprocess.CompletedProcess:
    done = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=600, **kw)
    assert done.returncode == 0, f"{cmd} exited {done.returncode}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A venv outside the checkout with only the wheel of this project installed; returns its folder."""
    root = tmp_path_factory.mktemp("wheel")
    _copy_source(root / "src")
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", root / "dist", root / "src"])
    (wheel,) = (root / "dist").glob("refit_assembly-*.whl")
    venv = root / "venv"
    # no pip inside it (ensurepip takes seconds and is not what is tested): this interpreter's pip installs the wheel
    _run([sys.executable, "-m", "venv", "--without-pip", venv])
    site = Path(_run([venv / "bin" / "python", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip())
    _run([sys.executable, "-m", "pip", "--python", venv / "bin" / "python", "install", "-q", "--no-deps", "--no-index", wheel])
    # after the install, so that pip never sees (nor touches) this venv's editable install
    (site / "refit-test-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return venv


def _files(root: Path) -> list[str]:
    """The files below `root`, relative to it, without compiled bytecode."""
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts)


def _env(workdir: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH" and not k.startswith("REFIT_")}
    return {**env, "REFIT_DATABASE_URL": f"sqlite:///{workdir / 'refit.sqlite3'}", "REFIT_STORE_DIR": str(workdir / "store"),
            "REFIT_DATA_DIR": str(workdir / "data")}


def test_the_wheel_serves_loads_the_seed_and_runs_a_job(installed, tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    env = _env(run_dir)
    where = _run([installed / "bin" / "python", "-c", "import app, app.registry.migrate as m; print(app.__file__); "
                  "print(m.MIGRATIONS_DIR)"], cwd=run_dir, env=env).stdout.split()
    assert all(Path(p).is_relative_to(installed) for p in where), where  # the wheel's copy, not the checkout's
    assert _files(Path(where[1])) == _files(REPO / "migrations")  # the wheel ships every file of migrations/

    refit = [str(installed / "bin" / "refit")]
    api = start_api(env["REFIT_DATABASE_URL"], run_dir, worker=True, refit=refit, cwd=run_dir, REFIT_BROKER_URL="")
    try:
        loaded = _run([*refit, "seed", "load"], cwd=run_dir, env=env)
        assert json.loads(loaded.stdout) == {"objects": 10, "controllers": 8, "reused": 0}
        with api.client(api.admin_key) as client:
            src = next(c for c in client.get("/api/v1/controllers", params={"kind": "source"}).json()["items"]
                       if c["name"].startswith("A1"))
            job = client.post(f"/api/v1/controllers/{src['id']}/train", json={"episodes": 2, "seed": 1, "eval_starts": 1})
            assert job.status_code == 202, job.text
            done = wait_for(client, job.json()["id"], timeout=600, logs=api.diagnostics)
            assert done["state"] == "succeeded", done
            actor = client.get(f"/api/v1/controllers/{src['id']}/agent", params={"part": "actor"})
            assert actor.status_code == 200 and actor.headers["ETag"].strip('"') != src["agent"]["actor"]["digest"]
    finally:
        api.stop()
