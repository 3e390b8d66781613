"""`refit serve`, `refit keys create` and `refit db upgrade`: the registry service (step 4)."""

from __future__ import annotations

from typing import Annotated

import typer

from app.cli._common import console, fail

keys_app = typer.Typer(help="API keys of the registry.", no_args_is_help=True)
db_app = typer.Typer(help="The registry's database.", no_args_is_help=True)


def serve(
    host: Annotated[str, typer.Option(help="Interface to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port.")] = 8000,
    log_level: Annotated[str, typer.Option(help="uvicorn log level.")] = "info",
    worker: Annotated[
        bool, typer.Option(help="With the embedded broker (REFIT_BROKER_URL empty), also start one worker process.")
    ] = True,
) -> None:
    """Start the REST API (migrations run first; REFIT_* variables configure it).

    Jobs go to the Celery workers of REFIT_BROKER_URL; with it empty, to the embedded filesystem broker
    and the one worker process this command starts beside the API.
    """
    import uvicorn

    from app.api import create_app
    from app.settings import get_settings

    try:
        settings = get_settings()
    except Exception as exc:  # pydantic ValidationError on a bad REFIT_* value
        fail(f"settings: {exc}")
    from workers.tasks import CeleryDispatcher

    child = None
    if worker and not settings.broker_url:
        from app.cli.worker_cmds import spawn_worker

        child = spawn_worker()
    try:
        uvicorn.run(create_app(settings, dispatcher=CeleryDispatcher()), host=host, port=port, log_level=log_level)
    finally:
        if child is not None:
            child.terminate()
            try:
                child.wait(15)
            except Exception:  # noqa: BLE001
                child.kill()


@keys_app.command("create")
def keys_create(
    scope: Annotated[str, typer.Option(help="read, write or admin.")],
    label: Annotated[str, typer.Option(help="A note to tell keys apart.")] = "",
) -> None:
    """Create an API key and print it (it is shown only this once)."""
    from app.registry.db import Database
    from app.registry.keys import create_key
    from app.registry.migrate import upgrade
    from app.registry.models import SCOPES
    from app.settings import get_settings

    if scope not in SCOPES:
        fail(f"--scope: must be one of {', '.join(SCOPES)}, got {scope!r}")
    settings = get_settings()
    upgrade(settings.sqlalchemy_url)
    db = Database(settings.sqlalchemy_url)
    try:
        with db.session() as s:
            _, plain = create_key(s, scope, label)
            s.commit()
    finally:
        db.dispose()
    typer.echo(plain)


@db_app.command("upgrade")
def db_upgrade(revision: Annotated[str, typer.Option(help="Target revision.")] = "head") -> None:
    """Run the Alembic migrations up to `revision` on REFIT_DATABASE_URL."""
    from app.registry.migrate import upgrade
    from app.settings import get_settings

    url = get_settings().sqlalchemy_url
    upgrade(url, revision)
    console.print(f"database at {revision}")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the `refit` app."""
    app.command("serve")(serve)
    app.add_typer(keys_app, name="keys")
    app.add_typer(db_app, name="db")
