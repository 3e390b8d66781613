"""Engines and sessions. One `Database` per process (the API app, a worker, a CLI command)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.orm import Session, sessionmaker


def _json_dumps(value: object) -> str:
    # NaN and Infinity are not JSON: PostgreSQL refuses them and SQLite would store them silently.
    return json.dumps(value, allow_nan=False)


@dataclass(frozen=True)
class PostgresTimeouts:
    """Server-side limits for every PostgreSQL connection: a stuck query or a transaction left open
    by a dead client is ended by the server instead of holding locks and pool slots (0: no limit)."""

    connect_s: int = 10
    statement_s: float = 60.0
    idle_in_transaction_s: float = 60.0


def make_engine(url: str, timeouts: PostgresTimeouts | None = None) -> Engine:
    """An engine with the per-backend settings the registry relies on (pool_pre_ping on PostgreSQL)."""
    if url.startswith("sqlite"):
        path = url.split("///", 1)[-1]
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30}, json_serializer=_json_dumps)

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record):  # noqa: ANN001
            # Foreign keys are off by default in SQLite; WAL lets readers run beside one writer.
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        return engine
    t = timeouts or PostgresTimeouts()
    options = f"-c statement_timeout={int(t.statement_s * 1000)} -c idle_in_transaction_session_timeout={int(t.idle_in_transaction_s * 1000)}"
    return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=10, pool_timeout=30, pool_recycle=1800,
                         json_serializer=_json_dumps,
                         connect_args={"connect_timeout": t.connect_s, "options": options})


class Database:
    """An engine and its session factory."""

    def __init__(self, url: str, timeouts: PostgresTimeouts | None = None):
        self.url = url
        self.engine = make_engine(url, timeouts)
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A session that rolls back whatever was not committed when the block ends."""
        with self.sessions() as s:
            try:
                yield s
            except BaseException:
                s.rollback()
                raise

    def ping(self) -> None:
        with self.engine.connect() as conn:
            conn.execute(text("SELECT 1"))

    def dispose(self) -> None:
        self.engine.dispose()


def database_for(settings) -> Database:  # noqa: ANN001 - app.settings.Settings
    """The database of these settings, with their PostgreSQL timeouts."""
    return Database(settings.sqlalchemy_url, PostgresTimeouts(
        connect_s=settings.db_connect_timeout_s, statement_s=settings.db_statement_timeout_s,
        idle_in_transaction_s=settings.db_idle_in_transaction_timeout_s))


def transaction_lock(session: Session, key: int) -> None:
    """Serialise this transaction against every other that takes the same lock, until it commits or rolls
    back: a transaction-level advisory lock `key` on PostgreSQL, the database's one write lock on SQLite
    (which serialises every writer, whatever the key)."""
    if session.get_bind().dialect.name == "postgresql":
        session.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": key})
    else:
        sqlite_write_lock(session)


def sqlite_write_lock(session: Session) -> None:
    """On SQLite, begin the session's transaction holding the database's one write lock (a write
    statement that changes nothing), so that what it reads next cannot be overtaken by another writer
    before it commits; a no-op elsewhere (PostgreSQL: lock the rows, `with_for_update`)."""
    if session.get_bind().dialect.name == "sqlite":
        session.execute(text("UPDATE api_keys SET label = label WHERE 0 = 1"))
