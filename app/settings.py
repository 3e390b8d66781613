"""Service settings: one pydantic-settings class read from REFIT_* environment variables.

The embedded default (SQLite under ./data, the store in ./models_store, no broker) and the
production topology (PostgreSQL, Redis, a shared store volume) differ only in these values.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal
from urllib.parse import urlsplit

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Everything the API, the CLI and (from step 5) the workers read from the environment."""

    model_config = SettingsConfigDict(env_prefix="REFIT_", env_file=".env", extra="ignore")

    env: Literal["development", "production"] = Field(
        "development",
        description="REFIT_ENV. `production` refuses SQLite, an empty broker, and short or well-known keys and passwords.",
    )
    data_dir: Path = Field(Path("data"), description="Folder for the default SQLite database (REFIT_DATA_DIR).")
    database_url: str = Field(
        "",
        description="SQLAlchemy URL (REFIT_DATABASE_URL). Empty: sqlite:///<data_dir>/refit.sqlite3. "
        "postgresql:// URLs are run with psycopg 3.",
    )
    store_dir: Path = Field(Path("models_store"), description="Root of the content-addressed artefact store.")
    broker_url: str = Field("", description="Celery broker URL; empty means the embedded broker of step 5.")
    bootstrap_api_key: SecretStr | None = Field(
        None, description="If set, an admin API key with this value exists after start (at least 16 characters)."
    )
    max_json_body_bytes: int = Field(1 << 20, ge=1024, description="Largest JSON request body in bytes (413 above).")
    max_upload_bytes: int = Field(64 << 20, ge=1024, description="Largest multipart (agent upload) body in bytes.")
    header_timeout_s: float = Field(
        10.0, gt=0, le=600, description="A connection that has not sent a whole request head (line and headers) this "
        "long after it opened or after its last answer is closed (an idle or slow client holds no connection).")
    body_timeout_s: float = Field(
        30.0, gt=0, le=600, description="A request whose body sends nothing for this long is answered 408 and closed.")
    keep_alive_s: int = Field(5, ge=1, le=600, description="An idle keep-alive connection is closed after this long (uvicorn).")
    key_cache_s: float = Field(
        1.0, ge=0, le=60, description="A verified API key is remembered this long (never past its expiry; 0: not at all): "
        "a revocation through another replica, or in the database, takes effect here within it (app/api/key_cache.py).")
    migrate_on_start: bool = Field(True, description="Run `alembic upgrade head` and the bootstrap key at start.")
    cors_origins: list[str] = Field(default_factory=list, description="Origins allowed by CORS (none by default).")
    job_lease_s: float = Field(
        120.0, ge=5, description="A worker renews its claim on a job at least this often; the reaper re-queues it after."
    )
    reaper_interval_s: float = Field(5.0, ge=0.5, description="How often each worker looks for stale jobs and dead workers.")
    queued_redispatch_s: float = Field(
        300.0, ge=5, description="A job still queued this long after its last update has its message sent again."
    )
    presence_interval_s: float = Field(2.0, ge=0.2, description="How often each worker writes its presence row.")
    worker_stale_s: float = Field(
        10.0, ge=1,
        description="A worker not seen for this long is dead: its leases are freed and its jobs sent again.",
    )
    max_attempts: int = Field(
        5, ge=1, description="A job started this many times without finishing (its worker died each time) fails."
    )
    idempotency_ttl_s: float = Field(
        7 * 86400.0, ge=60, description="Idempotency records older than this are deleted (a replay after that is new)."
    )
    scratch_ttl_s: float = Field(
        86400.0, ge=60, description="Scratch folders of finished jobs and stale temporary store files live this long."
    )
    # An upload or a job stores its files and then commits the row that references them; until the commit
    # nothing in the database says the files are wanted. The collection therefore spares every file claimed
    # (written, or re-uploaded) within this grace period. A writer commits within seconds of its claim (its
    # statements are bounded by db_statement_timeout_s and SQLite's 30 s busy timeout), so an hour leaves two
    # orders of magnitude for a stalled disk or a paused machine (app/registry/gc.py says why no lock can).
    store_gc_grace_s: float = Field(
        3600.0, ge=0, description="The store's garbage collection deletes only unreferenced files older than this "
        "(seconds since they were written or last uploaded again); 0 is safe only while nothing writes."
    )
    store_gc_interval_s: float = Field(
        3600.0, ge=10, description="How often each worker runs the store's garbage collection (one at a time: a lock)."
    )
    cad_workers: int = Field(
        2, ge=1, le=32, description="CAD import worker processes (STEP, DXF, meshes are parsed in them, never in the API)."
    )
    cad_prestart: bool = Field(
        True, description="Start the CAD import workers with the API, so that the first upload does not wait for "
        "their libraries (about 2.5 s of CPU each); false: they start on the first upload.",
    )
    cad_time_limit_s: float = Field(
        4.0, gt=0, le=600, description="Wall-clock limit of one CAD import; the worker is killed after it (422)."
    )
    cad_cpu_limit_s: float = Field(4.0, gt=0, le=600, description="CPU-time limit of one CAD import (RLIMIT_CPU; 422).")
    cad_memory_limit_mb: int = Field(
        1024, ge=700, le=65536,
        description="Address-space limit of a CAD import worker in MiB (RLIMIT_AS; its libraries take about 500 of it).",
    )
    cad_queue_wait_s: float = Field(
        2.0, ge=0, le=60, description="How long a CAD import waits for a free worker before 503 with Retry-After."
    )
    cad_queue_max: int = Field(8, ge=0, le=1000, description="CAD imports that may wait for a worker; more get 503 at once.")
    search_processes: int = Field(
        0, ge=0, le=64, description="Processes a worker runs the gain-schedule search's episodes on (0: the cores, "
        "at most 4); each job starts its own pool.")
    job_quota_per_key: int = Field(
        8, ge=1, le=10_000, description="Queued and running jobs one API key may have at once; more get 429 with "
        "Retry-After. 8: the paper's Fig. 8 comparison (five methods) and a schedule-only job at once, with room.")
    job_queue_max: int = Field(
        256, ge=1, le=1_000_000, description="Queued jobs in all (every key together); more get 503 with Retry-After. "
        "At the caps one job runs for hours, so a longer queue is work no worker reaches within days.")
    job_retry_after_s: int = Field(
        60, ge=1, le=3600, description="Retry-After of a job refused by the quota or the queue's bound (seconds).")
    event_streams_per_key: int = Field(
        16, ge=1, le=10_000, description="Open job event streams one API key may hold; more get 429 with Retry-After.")
    event_streams_max: int = Field(
        256, ge=1, le=100_000, description="Open job event streams in one API process; more get 503 with Retry-After "
        "(the dashboard then polls the job instead).")
    event_poll_s: float = Field(
        0.5, ge=0.05, le=10, description="How often the API's one event poller looks at the watched jobs and keys "
        "(one query for all open streams, not one per stream).")
    db_connect_timeout_s: int = Field(10, ge=1, description="PostgreSQL connect timeout.")
    db_statement_timeout_s: float = Field(60.0, ge=0, description="PostgreSQL statement_timeout (0: none).")
    db_idle_in_transaction_timeout_s: float = Field(
        60.0, ge=0, description="PostgreSQL idle_in_transaction_session_timeout (0: none)."
    )

    @field_validator("bootstrap_api_key")
    @classmethod
    def _long_enough(cls, v: SecretStr | None) -> SecretStr | None:
        if v is not None and v.get_secret_value() == "":
            return None
        if v is not None and len(v.get_secret_value()) < 16:
            raise ValueError("REFIT_BOOTSTRAP_API_KEY must be at least 16 characters")
        return v

    @model_validator(mode="after")
    def _production(self) -> "Settings":
        if self.env != "production":
            return self
        problems = []
        if self.sqlalchemy_url.startswith("sqlite"):
            problems.append("REFIT_DATABASE_URL must name a PostgreSQL server, not SQLite")
        else:
            password = urlsplit(self.sqlalchemy_url).password or ""
            if weak_secret(password, 16):
                problems.append("the database password in REFIT_DATABASE_URL is missing, shorter than 16 characters "
                                "or a well-known default")
        if not self.broker_url:
            problems.append("REFIT_BROKER_URL must name a broker (the embedded one is for one machine)")
        if self.bootstrap_api_key is not None and weak_secret(self.bootstrap_api_key.get_secret_value(), 32):
            problems.append("REFIT_BOOTSTRAP_API_KEY is shorter than 32 characters or a well-known default")
        if problems:
            raise ValueError("REFIT_ENV=production: " + "; ".join(problems))
        return self

    @property
    def sqlalchemy_url(self) -> str:
        """The URL with the driver made explicit (psycopg 3 for PostgreSQL)."""
        url = self.database_url or f"sqlite:///{self.data_dir / 'refit.sqlite3'}"
        if url.startswith("postgres://"):
            url = "postgresql://" + url[len("postgres://"):]
        if url.startswith("postgresql://"):
            url = "postgresql+psycopg://" + url[len("postgresql://"):]
        return url


#: Values seen in examples and defaults; production refuses them whatever their length.
WELL_KNOWN = ("change-me", "changeme", "password", "secret", "refit", "postgres", "admin", "example", "default", "test")


def weak_secret(value: str, min_length: int) -> bool:
    """Shorter than `min_length`, one repeated character, or containing a well-known word."""
    low = value.lower()
    return len(value) < min_length or len(set(value)) < 4 or any(w in low for w in WELL_KNOWN)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings (read once; tests build their own `Settings`)."""
    return Settings()
