"""Revoked keys stay revoked across restarts; /health shows no paths or exception text without a key;
REFIT_ENV=production refuses what only suits one machine. Dedicated servers: these tests restart
them or break their store."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from servers import BOOTSTRAP_KEY, database_for, start_api

pytestmark = pytest.mark.services


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path):
    return database_for(request, tmp_path, "refit_security")


def test_a_revoked_bootstrap_key_stays_revoked_after_a_restart(db_url, tmp_path):
    api = start_api(db_url, tmp_path)
    try:
        with api.client(BOOTSTRAP_KEY) as boot:
            mine = next(k for k in boot.get("/api/v1/keys").json()["items"] if k["label"] == "bootstrap")
            alone = boot.delete(f"/api/v1/keys/{mine['id']}")  # the last admin key: refused
            assert alone.status_code == 409 and "last active admin key" in alone.json()["detail"], alone.text
            successor = boot.post("/api/v1/keys", json={"scope": "admin", "label": "successor"}).json()
            assert boot.delete(f"/api/v1/keys/{mine['id']}").status_code == 204
            assert boot.get("/api/v1/objects").status_code == 401
    finally:
        api.stop()
    api = start_api(db_url, tmp_path)  # the same REFIT_BOOTSTRAP_API_KEY in the environment
    try:
        with api.client(BOOTSTRAP_KEY) as boot:
            assert boot.get("/api/v1/objects").status_code == 401
        with api.client(successor["key"]) as admin:
            keys = admin.get("/api/v1/keys").json()["items"]
            assert [k["revoked"] for k in keys if k["label"] == "bootstrap"] == [True]
            assert admin.delete(f"/api/v1/keys/{successor['id']}").status_code == 409  # now the last one
    finally:
        api.stop()


def test_health_says_ok_or_fail_and_details_only_with_a_key(tmp_path):
    api = start_api(f"sqlite:///{tmp_path / 'h.sqlite3'}", tmp_path)
    try:
        shutil.rmtree(api.store_dir / "objects")  # the store is no longer writable
        with api.client() as anon:
            r = anon.get("/api/v1/health")
            assert r.status_code == 503 and r.json() == {"status": "unavailable", "database": "ok", "store": "fail"}
            assert str(tmp_path) not in r.text
        with api.client(BOOTSTRAP_KEY) as admin:
            r = admin.get("/api/v1/health")
            assert r.status_code == 503 and str(api.store_dir) in r.json()["details"]["store"]
    finally:
        api.stop()


def _serve(env_extra: dict[str, str], tmp_path) -> subprocess.CompletedProcess:
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("REFIT_")}, "REFIT_DATA_DIR": str(tmp_path),
           "REFIT_ENV": "production", **env_extra}
    return subprocess.run([sys.executable, "-m", "app.cli", "serve", "--port", "1", "--no-worker"], env=env,
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)


GOOD_KEY = "3f9a0c7e1b5d2f8a6c4e0b9d7f1a3c5e"


@pytest.mark.parametrize("env, says", [
    ({}, "not SQLite"),
    ({"REFIT_DATABASE_URL": "postgresql://refit:3f9a0c7e1b5d2f8a6c@db/refit"}, "REFIT_BROKER_URL must name a broker"),
    ({"REFIT_DATABASE_URL": "postgresql://refit:refit@db/refit", "REFIT_BROKER_URL": "redis://r"}, "database password"),
    ({"REFIT_DATABASE_URL": "postgresql://refit:3f9a0c7e1b5d2f8a6c@db/refit", "REFIT_BROKER_URL": "redis://r",
      "REFIT_BOOTSTRAP_API_KEY": "change-me-to-a-long-random-key-000"}, "REFIT_BOOTSTRAP_API_KEY"),
    ({"REFIT_DATABASE_URL": "postgresql://refit:3f9a0c7e1b5d2f8a6c@db/refit", "REFIT_BROKER_URL": "redis://r",
      "REFIT_BOOTSTRAP_API_KEY": GOOD_KEY[:20]}, "shorter than 32"),
], ids=["sqlite", "no-broker", "default-password", "example-key", "short-key"])
def test_production_refuses_to_start(env, says, tmp_path):
    done = _serve(env, tmp_path)
    assert done.returncode != 0 and says in done.stdout + done.stderr, done.stdout + done.stderr
