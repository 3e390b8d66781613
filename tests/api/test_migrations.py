"""Every Alembic migration up and down, on SQLite and on a real PostgreSQL, and no drift from the models."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import create_engine, inspect

from app.registry.migrate import ALEMBIC_INI, MIGRATIONS_DIR, alembic_config
from app.registry.models import Base


@pytest.fixture(params=["sqlite", "postgresql"])
def empty_db_url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'm.sqlite3'}"
    return request.getfixturevalue("postgres_server").create_database("refit_migrations")


def test_the_checkout_runs_the_top_level_migrations_folder():
    """The design card's layout: Alembic's files live in migrations/ at the top of the tree, and the editable
    install runs exactly those (the wheel ships them as app.registry.migrations: tests/deploy/test_wheel.py)."""
    repo = Path(__file__).resolve().parents[2]
    assert MIGRATIONS_DIR == repo / "migrations"
    assert ALEMBIC_INI == repo / "migrations" / "alembic.ini"
    assert {p.name for p in MIGRATIONS_DIR.iterdir()} >= {"env.py", "script.py.mako", "versions"}
    assert not (repo / "app" / "registry" / "migrations").exists()  # no second copy to drift from the first


def _tables(url: str) -> set[str]:
    engine = create_engine(url)
    try:
        return set(inspect(engine).get_table_names()) - {"alembic_version"}
    finally:
        engine.dispose()


def test_each_migration_up_and_down(empty_db_url):
    cfg = alembic_config(empty_db_url)
    revisions = list(reversed(list(ScriptDirectory.from_config(cfg).walk_revisions())))
    assert revisions, "no migrations found"
    for rev in revisions:  # one step at a time, so that each upgrade() runs on its predecessor's schema
        command.upgrade(cfg, rev.revision)
    assert _tables(empty_db_url) == set(Base.metadata.tables)
    for rev in reversed(revisions):
        command.downgrade(cfg, rev.down_revision or "base")
    assert _tables(empty_db_url) == set()
    command.upgrade(cfg, "head")  # and up again after a full downgrade
    assert _tables(empty_db_url) == set(Base.metadata.tables)


def test_models_and_migrations_do_not_drift(empty_db_url):
    command.upgrade(alembic_config(empty_db_url), "head")
    engine = create_engine(empty_db_url)
    try:
        with engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True, "compare_server_default": True})
            diff = compare_metadata(ctx, Base.metadata)
    finally:
        engine.dispose()
    assert diff == [], f"models differ from the migrations; write a migration for: {diff}"


def test_replicas_can_start_together(empty_db_url, tmp_path):
    """Four processes run the API's prestart at once on one database: on PostgreSQL the advisory lock
    lets one migrate while the others wait (SQLite has no such lock, so there they start on a migrated
    file); the bootstrap key is created once on both backends, by a lock, not a unique hash (each key's
    salt is random, app/registry/keys.py)."""
    import os
    import subprocess
    import sys

    from sqlalchemy import text

    url = empty_db_url
    if url.startswith("sqlite"):
        command.upgrade(alembic_config(url), "head")
    env = {**os.environ, "REFIT_DATABASE_URL": url, "REFIT_STORE_DIR": str(tmp_path / "store"),
           "REFIT_BOOTSTRAP_API_KEY": "replica-bootstrap-key-0123456789"}
    code = "from app.registry.migrate import prestart; from app.settings import Settings; prestart(Settings())"
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, cwd=tmp_path, stderr=subprocess.PIPE, text=True)
             for _ in range(4)]
    for proc in procs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM api_keys WHERE label = 'bootstrap'")).scalar_one() == 1
            assert conn.execute(text("SELECT count(*) FROM alembic_version")).scalar_one() == 1
    finally:
        engine.dispose()
