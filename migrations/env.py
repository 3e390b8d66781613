"""Alembic environment: the registry's models are the target; the URL comes from the config or Settings."""

from __future__ import annotations

from logging.config import fileConfig

from alembic import context
from sqlalchemy import text

from app.registry.db import PostgresTimeouts, make_engine
from app.registry.models import Base, UTCDateTime

config = context.config
if config.config_file_name and config.attributes.get("configure_logging", True):
    fileConfig(config.config_file_name)

target_metadata = Base.metadata


def _render_item(type_: str, obj, autogen_context):  # noqa: ANN001
    """Write UTCDateTime as plain sa.DateTime(timezone=True) so scripts do not import the models."""
    if type_ == "type" and isinstance(obj, UTCDateTime):
        return "sa.DateTime(timezone=True)"
    return False


def _url() -> str:
    url = config.get_main_option("sqlalchemy.url")
    if url:
        return url
    from app.settings import Settings

    return Settings().sqlalchemy_url


def run_migrations_offline() -> None:
    context.configure(url=_url(), target_metadata=target_metadata, literal_binds=True, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    # no statement timeout: a replica waits on the advisory lock for as long as another one migrates
    engine = make_engine(_url(), PostgresTimeouts(statement_s=0, idle_in_transaction_s=0))
    try:
        with engine.connect() as conn:
            if conn.dialect.name == "postgresql":
                # Several API processes may start at once: one migrates, the others wait.
                conn.execute(text("SELECT pg_advisory_lock(7305118)"))
                conn.commit()
            # render_as_batch: SQLite cannot ALTER most columns; batch mode copies the table instead.
            context.configure(
                connection=conn, target_metadata=target_metadata, render_as_batch=True, compare_type=True,
                render_item=_render_item,
            )
            with context.begin_transaction():
                context.run_migrations()
            if conn.dialect.name == "postgresql":
                conn.execute(text("SELECT pg_advisory_unlock(7305118)"))
                conn.commit()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
