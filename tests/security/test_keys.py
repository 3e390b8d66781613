"""API keys against a hostile reader of the database and a holder of a revoked key (issue 20).

The registry is real (SQLite files, a PostgreSQL server for the migration) and so is the server:
one `refit serve` process for the module, on loopback (`hostile_server`). Every wait is bounded.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import json
import os
import re
import secrets
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import pytest
from sqlalchemy import create_engine, event, text

from api.helpers import GAINS, cuboid
from app.registry import keys as keys_module
from app.registry.db import Database
from app.registry.keys import (
    KeyRefused, active_admins, create_key, ensure_bootstrap_key, find_key, hmac_hash, legacy_hash,
)
from app.registry.migrate import downgrade, upgrade
from app.registry.models import ApiKey
from servers import BOOTSTRAP_KEY, ApiServer, database_for, postgres_server, wait_until  # noqa: F401

pytestmark = pytest.mark.services

GENERATED = re.compile(r"rk_[a-z2-7]{8}_[A-Za-z0-9_-]{43}")
#: The demo's bootstrap key (app/demo.py): an existing registry made with it must keep working.
DEMO_KEY = "demo-admin-key-please-change-0123456789"
#: The event stream looks at its job (and key) every 0.5 s (app/api/routers/jobs.py).
POLL_S = 0.5


@pytest.fixture
def db(tmp_path) -> Iterator[Database]:
    url = f"sqlite:///{tmp_path / 'keys.sqlite3'}"
    upgrade(url)
    database = Database(url)
    yield database
    database.dispose()


def test_a_generated_key_carries_a_random_prefix_and_only_a_salted_hmac_is_stored(db):
    with db.session() as s:
        made = [create_key(s, "read") for _ in range(3)]
        s.commit()
        for row, plain in made:
            assert GENERATED.fullmatch(plain), plain
            assert row.prefix == plain[:11] == f"rk_{row.lookup_id}"
            assert row.key_hash != hashlib.sha256(plain.encode()).hexdigest()
            assert row.scheme == "hmac-sha256" and len(bytes.fromhex(row.salt)) == 16
            assert row.key_hash == hmac.new(bytes.fromhex(row.salt), plain.encode(), hashlib.sha256).hexdigest()
        assert len({r.prefix for r, _ in made}) == len({r.salt for r, _ in made}) == 3


def test_a_chosen_key_gets_a_random_prefix_not_its_first_characters(db):
    with db.session() as s:
        row = ensure_bootstrap_key(s, DEMO_KEY)
        assert re.fullmatch(r"op_[a-z2-7]{8}", row.prefix) and not DEMO_KEY.startswith(row.prefix[3:])
        assert row.lookup_id is None and row.key_hash != legacy_hash(DEMO_KEY)
        assert find_key(s, DEMO_KEY).id == row.id
        assert ensure_bootstrap_key(s, DEMO_KEY).id == row.id  # a restart finds it, makes no second one
        row.revoked = True
        s.commit()
        assert ensure_bootstrap_key(s, DEMO_KEY).revoked  # and leaves it revoked
        with pytest.raises(KeyRefused, match="unknown or revoked"):
            find_key(s, DEMO_KEY)
        assert s.query(ApiKey).count() == 1


def test_a_generated_key_is_found_by_its_prefix_and_compared_in_constant_time(db, monkeypatch):
    with db.session() as s:
        ensure_bootstrap_key(s, BOOTSTRAP_KEY)
        row, plain = create_key(s, "write")
        s.commit()
    statements: list[str] = []
    event.listen(db.engine, "before_cursor_execute", lambda *a: statements.append(a[2]))
    compared: list[tuple[str, str]] = []
    real = hmac.compare_digest
    monkeypatch.setattr(keys_module.hmac, "compare_digest", lambda a, b: compared.append((a, b)) or real(a, b))
    forged = plain[:12] + secrets.token_urlsafe(32)  # the right prefix, another secret
    with db.session() as s:
        assert find_key(s, plain).id == row.id
        with pytest.raises(KeyRefused):
            find_key(s, forged)
    wheres = [q.split("WHERE", 1)[1] for q in statements if "WHERE" in q]
    assert wheres and all("lookup_id" in w and "key_hash" not in w for w in wheres), statements
    # one comparison per lookup, against this row's hash only (the bootstrap row was never tried)
    assert compared == [(hmac_hash(row.salt, plain), row.key_hash), (hmac_hash(row.salt, forged), row.key_hash)]


def test_an_expired_key_is_refused_with_the_reason(db):
    with db.session() as s:
        soon = dt.datetime.now(dt.timezone.utc) + dt.timedelta(hours=1)
        row, plain = create_key(s, "read", expires_at=soon)
        s.commit()
        assert find_key(s, plain).id == row.id
        with pytest.raises(KeyRefused, match=f"expired at {re.escape(soon.isoformat())}"):
            find_key(s, plain, now=soon)
        with pytest.raises(ValueError, match="time zone"):
            create_key(s, "read", expires_at=dt.datetime(2100, 1, 1))


def test_only_admin_keys_that_work_now_count_as_active(db):
    with db.session() as s:
        later = dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=1)
        lasting, _ = create_key(s, "admin")
        expiring, _ = create_key(s, "admin", expires_at=later)
        create_key(s, "write")
        s.commit()
        assert {r.id for r in active_admins(s)} == {lasting.id, expiring.id}
        assert [r.id for r in active_admins(s, now=later)] == [lasting.id]


@pytest.fixture(params=["sqlite", "postgresql"])
def registry_0003(request, tmp_path) -> str:
    """A registry at migration 0003 (before salted keys), as an existing deployment has it."""
    url = database_for(request, tmp_path, "refit_legacy_keys")
    upgrade(url, "0003")
    return url


def _insert_legacy(url: str, plain: str, label: str, revoked: bool = False) -> None:
    """A key row exactly as the service wrote it before 0004: sha256 of the key, its first 8 characters."""
    engine = create_engine(url)
    try:
        with engine.begin() as conn:
            conn.execute(text("INSERT INTO api_keys (key_hash, prefix, scope, label, created_at, revoked) "
                              "VALUES (:h, :p, 'admin', :l, :c, :r)"),
                         {"h": legacy_hash(plain), "p": plain[:8], "l": label, "r": revoked,
                          "c": dt.datetime.now(dt.timezone.utc).replace(tzinfo=None)})
    finally:
        engine.dispose()


def test_keys_made_before_the_migration_keep_working_and_are_upgraded_on_first_use(registry_0003):
    old_generated = "rk_" + secrets.token_urlsafe(32)  # the shape `new_key` had before 0004
    old_revoked = "rk_" + secrets.token_urlsafe(32)
    for plain, label, revoked in ((DEMO_KEY, "bootstrap", False), (old_generated, "ci", False), (old_revoked, "gone", True)):
        _insert_legacy(registry_0003, plain, label, revoked)
    upgrade(registry_0003)
    db = Database(registry_0003)
    try:
        with db.session() as s:
            rows = {r.label: r for r in s.query(ApiKey)}
            assert {r.scheme for r in rows.values()} == {"sha256"}
            assert re.fullmatch(r"op_[a-z2-7]{8}", rows["bootstrap"].prefix)  # no longer the secret's start
            assert rows["ci"].prefix == old_generated[:8]  # a generated key's prefix was random already
        for plain, label in ((DEMO_KEY, "bootstrap"), (old_generated, "ci")):
            with db.session() as s:
                assert find_key(s, plain).label == label
            with db.session() as s:
                row = s.query(ApiKey).filter_by(label=label).one()
                assert row.scheme == "hmac-sha256" and row.key_hash not in (legacy_hash(plain), "")
                assert row.key_hash == hmac_hash(row.salt, plain)
                assert find_key(s, plain).id == row.id  # and found again under the new scheme
                with pytest.raises(KeyRefused):
                    find_key(s, plain + "x")
        with db.session() as s:
            with pytest.raises(KeyRefused, match="unknown or revoked"):
                find_key(s, old_revoked)
            assert ensure_bootstrap_key(s, DEMO_KEY).label == "bootstrap"  # the upgraded row, not a new one
            assert s.query(ApiKey).count() == 3
    finally:
        db.dispose()
    # back down: the salted rows cannot be sha256 again, so they are revoked rather than left ambiguous
    downgrade(registry_0003, "0003")
    engine = create_engine(registry_0003)
    try:
        with engine.connect() as conn:
            rows = conn.execute(text("SELECT label, revoked FROM api_keys ORDER BY id")).all()
    finally:
        engine.dispose()
    assert [(label, bool(revoked)) for label, revoked in rows] == [("bootstrap", True), ("ci", True), ("gone", True)]


# --- against a real server --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def server(hostile_server) -> ApiServer:
    """The module's `refit serve` (tests/security/conftest.py, which checks that it survives)."""
    return hostile_server.server


def _key(server: ApiServer, scope: str, **extra) -> dict:
    with server.client(server.admin_key) as admin:
        r = admin.post("/api/v1/keys", json={"scope": scope, "label": f"security {scope}", **extra})
        assert r.status_code == 201, r.text
        return r.json()


def test_the_api_shows_a_random_prefix_and_the_expiry(server):
    made = _key(server, "read", expires_at="2999-01-01T00:00:00Z")
    assert GENERATED.fullmatch(made["key"]) and made["prefix"] == made["key"][:11]
    assert made["expires_at"].startswith("2999-01-01T00:00:00")
    with server.client(server.admin_key) as admin:
        listed = {k["id"]: k for k in admin.get("/api/v1/keys", params={"limit": 200}).json()["items"]}
        boot = next(k for k in listed.values() if k["label"] == "bootstrap")
        assert boot["prefix"].startswith("op_") and not BOOTSTRAP_KEY.startswith(boot["prefix"])
        assert listed[made["id"]]["expires_at"] == made["expires_at"]
        for bad in ("2000-01-01T00:00:00Z", "2999-01-01T00:00:00", "tomorrow"):  # past, no time zone, not a date
            r = admin.post("/api/v1/keys", json={"scope": "read", "expires_at": bad})
            assert r.status_code == 422 and r.json()["errors"][0]["field"] == "expires_at", r.text


def test_a_key_stops_working_when_it_expires_from_the_api_and_from_the_cli(server):
    from_api = _key(server, "read", expires_at=(dt.datetime.now(dt.timezone.utc) + dt.timedelta(seconds=2)).isoformat())
    with server.client(from_api["key"]) as c:
        assert c.get("/api/v1/objects").status_code == 200
    env = {**os.environ, "REFIT_DATABASE_URL": server.database_url}
    refit = [sys.executable, "-c", "from app.cli import main; main()", "keys", "create", "--scope", "read"]
    before = dt.datetime.now(dt.timezone.utc)
    cli = subprocess.run([*refit, "--label", "cli expiring", "--expires-in-days", str(2 / 86400)],
                         env=env, capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0 and "valid until" in cli.stderr, cli.stderr
    bad = subprocess.run([*refit, "--expires-in-days", "0"], env=env, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--expires-in-days" in bad.stderr
    with server.client(server.admin_key) as admin:
        listed = admin.get("/api/v1/keys", params={"limit": 200}).json()["items"]
    expires = dt.datetime.fromisoformat(next(k for k in listed if k["label"] == "cli expiring")["expires_at"])
    assert before + dt.timedelta(seconds=2) <= expires <= dt.datetime.now(dt.timezone.utc) + dt.timedelta(seconds=2)
    for plain in (from_api["key"], cli.stdout.strip()):
        with server.client(plain) as c:
            assert wait_until(lambda: c.get("/api/v1/objects").status_code == 401, timeout=15, interval=0.2)
            r = c.get("/api/v1/objects")
            assert "expired at" in r.json()["detail"] and r.headers.get("WWW-Authenticate"), r.text


def test_the_last_admin_key_cannot_be_revoked(server):
    with server.client(server.admin_key) as boot:
        admins = [k for k in boot.get("/api/v1/keys", params={"limit": 200}).json()["items"]
                  if k["scope"] == "admin" and not k["revoked"]]
        assert [k["label"] for k in admins] == ["bootstrap"]
        r = boot.delete(f"/api/v1/keys/{admins[0]['id']}")
        assert r.status_code == 409 and "last active admin key" in r.json()["detail"], r.text
        expiring = _key(server, "admin", expires_at=(dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=1)).isoformat())
        assert boot.delete(f"/api/v1/keys/{expiring['id']}").status_code == 204  # the bootstrap key remains
        assert boot.get("/api/v1/objects").status_code == 200


def _job(server: ApiServer) -> int:
    """A training job that stays queued (this server runs no worker), so its event stream stays open."""
    with server.client(server.admin_key) as admin:
        obj = admin.post("/api/v1/objects", json=cuboid()).json()
        ctrl = admin.post("/api/v1/controllers", json={"object_id": obj["id"], "gains": GAINS}).json()
        r = admin.post(f"/api/v1/controllers/{ctrl['id']}/train", json={"episodes": 3})
        assert r.status_code == 202, r.text
        return r.json()["id"]


def _follow(server: ApiServer, key: str, job_id: int, opened: threading.Event, **params) -> tuple[list[tuple[str, str]], float]:
    """Read the job's event stream to its end: the events (name, data) and when it closed."""
    events: list[tuple[str, str]] = []
    name = ""
    with server.client(key) as c, c.stream("GET", f"/api/v1/reconfigurations/{job_id}/events",
                                           params={"max_seconds": 30, **params}, timeout=15) as r:
        assert r.status_code == 200, r.read()
        for line in r.iter_lines():
            if line.startswith("event:"):
                name = line.split(":", 1)[1].strip()
            elif line.startswith("data:"):
                events.append((name, line.split(":", 1)[1].strip()))
                opened.set()
    return events, time.monotonic()


@pytest.mark.parametrize("how", ["revoked", "expired"])
def test_an_open_event_stream_ends_within_two_polls_of_its_key_stopping(server, how):
    job_id = _job(server)
    expiry = dt.datetime.now(dt.timezone.utc) + dt.timedelta(seconds=3)
    made = _key(server, "read", **({"expires_at": expiry.isoformat()} if how == "expired" else {}))
    opened = threading.Event()
    with ThreadPoolExecutor(1) as pool:
        stream = pool.submit(_follow, server, made["key"], job_id, opened)
        assert opened.wait(15), "the stream sent no job event"
        if how == "revoked":
            with server.client(server.admin_key) as admin:
                assert admin.delete(f"/api/v1/keys/{made['id']}").status_code == 204
            stopped = time.monotonic()
        else:
            stopped = time.monotonic() + (expiry - dt.datetime.now(dt.timezone.utc)).total_seconds()
        events, closed = stream.result(timeout=30)
    assert events[0][0] == "job" and events[-1][0] == "end", events
    assert how in json.loads(events[-1][1])["reason"]
    # at most two polls of 0.5 s after the key stopped, plus slack for a loaded machine
    assert closed - stopped < 2 * POLL_S + 1.0, closed - stopped


def test_an_event_stream_is_capped_and_says_why_it_ends(server):
    job_id = _job(server)
    with server.client(server.admin_key) as admin:
        r = admin.get(f"/api/v1/reconfigurations/{job_id}/events", params={"max_seconds": 86_400})
        assert r.status_code == 422 and r.json()["errors"][0]["field"] == "max_seconds", r.text
    events, _ = _follow(server, server.admin_key, job_id, threading.Event(), max_seconds=1)
    assert [n for n, _ in events] == ["job", "end"] and "max_seconds" in json.loads(events[-1][1])["reason"]
