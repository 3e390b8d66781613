"""The registry's tables (SQLAlchemy 2, typed declarative mapping).

Every table is created by an Alembic migration in migrations/versions; the test suite fails when
these models and the migrations drift apart. Columns that step 5 fills (job checkpoints,
heartbeats, lineage) exist from the first migration so that the pipeline needs no schema change.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import JSON, Boolean, DateTime, Float, ForeignKey, Integer, String, Text, TypeDecorator, UniqueConstraint
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled")
JOB_KINDS = ("reconfigure", "train")
CONTROLLER_KINDS = ("source", "reconfigured")
SCOPES = ("read", "write", "admin")


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """A timezone-aware UTC timestamp on every backend (SQLite stores naive values)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is not None and value.tzinfo is not None:
            value = value.astimezone(dt.timezone.utc)
        return value

    def process_result_value(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=dt.timezone.utc)
        return value


class Base(DeclarativeBase):
    type_annotation_map = {dt.datetime: UTCDateTime(), dict[str, Any]: JSON(), list[Any]: JSON()}


class ApiKey(Base):
    """An API key; only a salted HMAC of the key is stored (how keys are made and found: app/registry/keys.py)."""

    __tablename__ = "api_keys"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    key_hash: Mapped[str] = mapped_column(String(64), unique=True, doc="HMAC-SHA256(salt, key), hex; sha256 for `scheme` sha256.")
    salt: Mapped[str | None] = mapped_column(String(32), nullable=True, doc="128 random bits, hex; none for the legacy scheme.")
    scheme: Mapped[str] = mapped_column(
        String(16), server_default="sha256", doc="hmac-sha256; sha256 (the default) for a key stored before migration 0004."
    )
    lookup_id: Mapped[str | None] = mapped_column(
        String(16), nullable=True, unique=True, index=True, doc="The random id a generated key carries; none for chosen and legacy keys."
    )
    prefix: Mapped[str] = mapped_column(String(12), doc="Random, not secret: tells keys apart (rk_<lookup_id> for a generated key).")
    scope: Mapped[str] = mapped_column(String(16))
    label: Mapped[str] = mapped_column(String(200), default="")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[dt.datetime | None] = mapped_column(nullable=True, doc="After this the key answers 401; none: never.")
    revoked: Mapped[bool] = mapped_column(Boolean, default=False)


class AssemblyObjectRow(Base):
    """An assembly object: the geometry contract as given, and its features."""

    __tablename__ = "objects"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), index=True)
    geometry: Mapped[dict[str, Any]]
    features: Mapped[dict[str, Any]]
    cad_import: Mapped[dict[str, Any] | None] = mapped_column(
        nullable=True, doc="The import report of the CAD file it was read from (format, file, axis, ...); none for JSON geometry."
    )
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Artefact(Base):
    """A file in the content-addressed store; a row exists only once its file is in place."""

    __tablename__ = "artefacts"
    digest: Mapped[str] = mapped_column(String(64), primary_key=True, doc="sha256, lower-case hex")
    size_bytes: Mapped[int] = mapped_column(Integer)
    media_type: Mapped[str] = mapped_column(String(100))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Job(Base):
    """A reconfiguration or training job; the database is the source of truth for its state."""

    __tablename__ = "jobs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    state: Mapped[str] = mapped_column(String(16), default="queued", index=True)
    stage: Mapped[str | None] = mapped_column(String(64), nullable=True)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    message: Mapped[str | None] = mapped_column(Text, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    target_object_id: Mapped[int | None] = mapped_column(
        ForeignKey("objects.id", ondelete="SET NULL"), nullable=True, index=True
    )
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    checkpoint: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    lease_owner: Mapped[str | None] = mapped_column(
        String(120), nullable=True, doc="Worker (host:pid:nonce) that holds the job, or 'parts' while per-source tasks run."
    )
    lease_expires_at: Mapped[dt.datetime | None] = mapped_column(
        nullable=True, doc="The reaper re-queues a running job whose lease expired (its worker died)."
    )
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    api_key_id: Mapped[int | None] = mapped_column(
        ForeignKey("api_keys.id", ondelete="SET NULL", name="fk_jobs_api_key_id"), nullable=True, index=True,
        doc="The key that created it: its queued and running jobs count against that key's quota.",
    )
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)


class Controller(Base):
    """A controller for one object: compliance gains and, optionally, a trained agent."""

    __tablename__ = "controllers"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    object_id: Mapped[int] = mapped_column(ForeignKey("objects.id", ondelete="RESTRICT"), index=True)
    kind: Mapped[str] = mapped_column(String(16), index=True)
    name: Mapped[str] = mapped_column(String(200), default="")
    gains: Mapped[dict[str, Any]]
    actor_digest: Mapped[str | None] = mapped_column(ForeignKey("artefacts.digest"), nullable=True)
    critic_digest: Mapped[str | None] = mapped_column(ForeignKey("artefacts.digest"), nullable=True)
    bundle_digest: Mapped[str | None] = mapped_column(ForeignKey("artefacts.digest"), nullable=True)
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    parent_job_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="SET NULL"), nullable=True, unique=True, doc="The job that made it: at most one controller per job."
    )
    source_controller_ids: Mapped[list[Any]] = mapped_column(default=list, doc="Lineage: the sources it came from.")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class IdempotencyRecord(Base):
    """The first response to a POST with an Idempotency-Key, replayed for the same key and body."""

    __tablename__ = "idempotency_records"
    __table_args__ = (UniqueConstraint("api_key_id", "route", "key", name="uq_idempotency_key_route"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    api_key_id: Mapped[int] = mapped_column(ForeignKey("api_keys.id", ondelete="CASCADE"))
    route: Mapped[str] = mapped_column(String(200))
    key: Mapped[str] = mapped_column(String(200))
    body_hash: Mapped[str] = mapped_column(String(64))
    status_code: Mapped[int] = mapped_column(Integer)
    response_body: Mapped[dict[str, Any]]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class WorkerPresence(Base):
    """A worker process that is, or was lately, alive: it writes this row every reaper round.

    The dashboard and `GET /api/v1/workers` read it, so that a queued job with no worker to run it is
    seen as such. A worker deletes its row when it shuts down; a killed one just stops refreshing it.
    """

    __tablename__ = "workers"
    identity: Mapped[str] = mapped_column(String(120), primary_key=True, doc="host:pid:nonce, as in jobs.lease_owner.")
    name: Mapped[str] = mapped_column(String(200), doc="Celery node name, e.g. embedded@host.")
    hostname: Mapped[str] = mapped_column(String(200))
    pid: Mapped[int] = mapped_column(Integer)
    job_id: Mapped[int | None] = mapped_column(Integer, nullable=True, doc="The job its task works on now, if any.")
    started_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    last_seen_at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)


class ScheduleChunk(Base):
    """A slice of one batch of the schedule search's episodes, for the cluster's workers to share.

    The worker that runs the job's schedule stage writes one row per chunk of a batch (the constant
    scan's, a CMA-ES generation's); any worker claims an open row with a conditional UPDATE, renews
    `renewed_at` after every episode and writes the episodes' records. `digest` is the sha256 of
    `spec`, so a restarted stage finds the chunks that were already run. The rows go when the job ends.
    """

    __tablename__ = "schedule_chunks"
    __table_args__ = (UniqueConstraint("job_id", "digest", name="uq_schedule_chunks_job_digest"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    digest: Mapped[str] = mapped_column(String(64), doc="sha256 of the canonical JSON of `spec`.")
    spec: Mapped[dict[str, Any]] = mapped_column(doc="The env (object, gains) and the (schedule, seed) pairs.")
    claimed_by: Mapped[str | None] = mapped_column(
        String(120), nullable=True, doc="Worker identity (as in workers.identity) running it, or that ran it."
    )
    renewed_at: Mapped[dt.datetime | None] = mapped_column(nullable=True, doc="Claim time, renewed every episode.")
    records: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True, doc="One record per episode, once run.")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    finished_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
