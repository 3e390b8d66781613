"""`refit serve`, `refit keys create`, `refit db upgrade` and `refit store verify`: the registry service."""

from __future__ import annotations

import signal
from typing import Annotated

import typer

from app.cli._common import console, fail, note, warn, where

keys_app = typer.Typer(help="API keys of the registry.", no_args_is_help=True)
db_app = typer.Typer(help="The registry's database.", no_args_is_help=True)
store_app = typer.Typer(help="The artefact store.", no_args_is_help=True)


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
    from app.api.connections import bounded_http_protocol
    from app.settings import get_settings

    try:
        settings = get_settings()
    except Exception as exc:  # pydantic ValidationError on a bad REFIT_* value
        fail(f"settings: {exc}")
    from app.registry.migrate import prestart
    from workers.tasks import CeleryDispatcher

    # The prestart (migrations, bootstrap key) runs here, before the embedded worker starts, so that a
    # worker never meets a database without its tables.
    if settings.migrate_on_start:
        try:
            prestart(settings)
        except Exception as exc:  # noqa: BLE001 - an unreachable database or a failed migration
            fail(f"prestart ({settings.sqlalchemy_url.split('@')[-1]}): {exc}")
        settings = settings.model_copy(update={"migrate_on_start": False})
    _announce(settings, host, port)
    embedded = None
    dispatcher = CeleryDispatcher()
    if worker and not settings.broker_url:
        from app.cli.worker_cmds import EmbeddedWorker

        free = _lease_freer(settings, dispatcher)
        embedded = EmbeddedWorker(on_exit=free, on_stop=lambda pid: free(pid, stopped=True)).start()
    server = _stopping_server(
        # the header timeout closes connections that never finish a request head (app/api/connections.py)
        uvicorn.Config(create_app(settings, dispatcher=dispatcher), host=host, port=port, log_level=log_level,
                    http=bounded_http_protocol(settings.header_timeout_s), timeout_keep_alive=settings.keep_alive_s),
        on_signal=embedded.stop_soon if embedded is not None else None)
    # uvicorn shuts down on SIGTERM and then raises the signal again with the handler that was there
    # before it: make that handler an exit, so that the `finally` below runs.
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        server.run()
    except KeyboardInterrupt:  # SIGINT, raised again after the shutdown (uvicorn.run swallows it too)
        pass
    finally:
        if embedded is not None:
            embedded.stop()  # (waits for the stop that the signal began)
        from app.cad.isolation import close_pools

        close_pools()  # the CAD workers, busy ones too, before the interpreter's exit
    if not server.started:
        raise SystemExit(3)  # uvicorn.run's exit status when the server did not start (a port in use)


def _stopping_server(config, on_signal):  # noqa: ANN001, ANN202 - uvicorn is imported by `serve` only
    """uvicorn's server, which also calls `on_signal` the moment SIGTERM or SIGINT arrives: the embedded
    worker then stops (and its job goes back to the queue) while uvicorn's graceful shutdown waits for
    open connections (event streams too), instead of after it."""
    import uvicorn

    class StoppingServer(uvicorn.Server):
        def handle_exit(self, sig: int, frame) -> None:  # noqa: ANN001
            if on_signal is not None:
                on_signal()
            super().handle_exit(sig, frame)

    return StoppingServer(config)


def _announce(settings, host: str, port: int) -> None:
    """Say where the dashboard is and which registry it serves; warn when no key could open it."""
    shown = "127.0.0.1" if host in ("0.0.0.0", "::", "") else host
    note(f"dashboard at http://{shown}:{port}/ ({where(settings)})")
    try:
        active = _active_keys(settings.sqlalchemy_url)
    except Exception as exc:  # noqa: BLE001 - the database is checked again by the API; only a hint here
        warn(f"could not count the API keys: {exc}")
        return
    if not active:
        warn("no API key exists, so neither the dashboard nor the API can be used: set REFIT_BOOTSTRAP_API_KEY "
             "(16+ characters) before `refit serve`, or run `refit keys create --scope admin` with the same REFIT_* settings")
    elif settings.bootstrap_api_key is not None:
        note("the key in REFIT_BOOTSTRAP_API_KEY is an admin key of this registry")


def _active_keys(url: str) -> int:
    from sqlalchemy import func, select

    from app.registry.db import Database
    from app.registry.models import ApiKey

    db = Database(url)
    try:
        with db.session() as s:
            return s.scalar(select(func.count()).select_from(ApiKey).where(ApiKey.revoked.is_(False))) or 0
    finally:
        db.dispose()


def _lease_freer(settings, dispatcher):  # noqa: ANN001, ANN202
    """What the embedded supervisor calls when its worker exits: that worker's jobs go back to the
    queue at once (not when the lease expires) and their messages are sent again (to the embedded
    broker's folder, where the next start finds them when serve is stopping). `stopped`: serve stopped
    the worker itself, so the start is not counted against the job's attempts."""
    import socket

    from app.pipeline.jobs import free_process_leases, hand_back_process_jobs
    from app.registry.db import database_for

    db = database_for(settings)
    host = socket.gethostname()

    def free(pid: int, stopped: bool = False) -> None:
        freed = hand_back_process_jobs(db, host, pid) if stopped else free_process_leases(db, host, pid)
        said = f"serve stopped its worker (pid {pid})" if stopped else f"its worker (pid {pid}) exited"
        for job_id in freed:
            typer.echo(f"job {job_id}: re-queued, {said}", err=True)
            try:
                dispatcher.dispatch(job_id)
            except Exception:  # noqa: BLE001 - the dispatcher retries it
                pass

    return free


def _exit_on_sigterm(signum: int, _frame: object) -> None:
    raise SystemExit(0)


@keys_app.command("create")
def keys_create(
    scope: Annotated[str, typer.Option(help="read, write or admin.")],
    label: Annotated[str, typer.Option(help="A note to tell keys apart.")] = "",
    expires_in_days: Annotated[
        float | None, typer.Option(max=36_500.0, help="The key stops working (401) this many days from now; default: never.")
    ] = None,
) -> None:
    """Create an API key and print it (it is shown only this once)."""
    import datetime as dt

    from app.registry.db import Database
    from app.registry.keys import create_key
    from app.registry.migrate import upgrade
    from app.registry.models import SCOPES
    from app.settings import get_settings

    if scope not in SCOPES:
        fail(f"--scope: must be one of {', '.join(SCOPES)}, got {scope!r}")
    if expires_in_days is not None and not expires_in_days > 0:
        fail("--expires-in-days: must be more than 0 (leave it out for a key that never expires)")
    settings = get_settings()
    upgrade(settings.sqlalchemy_url)
    expires_at = None if expires_in_days is None else dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=expires_in_days)
    until = "" if expires_at is None else f", valid until {expires_at.isoformat(timespec='seconds')}"
    note(f"creating a {scope} key in {where(settings)}{until}")
    db = Database(settings.sqlalchemy_url)
    try:
        with db.session() as s:
            _, plain = create_key(s, scope, label, expires_at=expires_at)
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


@store_app.command("verify")
def store_verify() -> None:
    """Re-hash every artefact in REFIT_STORE_DIR and check every one the registry lists is there.

    Prints {"checked", "corrupted": [...], "missing": [...]} and exits 1 when either list is not empty.
    """
    import json

    from sqlalchemy import select

    from app.registry.db import database_for
    from app.registry.models import Artefact
    from app.registry.store import ArtefactCorrupted, ArtefactNotFound, LocalArtefactStore
    from app.settings import get_settings

    settings = get_settings()
    store = LocalArtefactStore(settings.store_dir)
    corrupted, missing = [], []
    held = store.digests()
    for digest in held:
        try:
            store.verified_path(digest)
        except ArtefactCorrupted:
            corrupted.append(digest)
        except ArtefactNotFound:  # removed while we looked
            pass
    db = database_for(settings)
    try:
        with db.session() as s:
            listed = set(s.scalars(select(Artefact.digest)))  # bundles, actors and critics alike
    finally:
        db.dispose()
    missing = sorted(listed - set(held))
    typer.echo(json.dumps({"checked": len(held), "corrupted": corrupted, "missing": missing}))
    if corrupted or missing:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the `refit` app."""
    app.command("serve")(serve)
    app.add_typer(keys_app, name="keys")
    app.add_typer(db_app, name="db")
    app.add_typer(store_app, name="store")
