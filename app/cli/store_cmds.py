"""`refit store gc`: the artefact store's garbage collection (issue 31), beside `refit store verify`.

    refit store gc --dry-run      # what would be deleted
    refit store gc                # delete unreferenced files older than REFIT_STORE_GC_GRACE_S

Every worker also runs it every REFIT_STORE_GC_INTERVAL_S; a lock keeps it to one at a time.
"""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from app.cli._common import fail, note, print_json, where
from app.cli.service_cmds import store_app


def store_gc(
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Count what would be deleted; delete nothing.")] = False,
    grace_s: Annotated[Optional[float], typer.Option(
        min=0, help="Spare files written or uploaded again within this many seconds (default REFIT_STORE_GC_GRACE_S). "
        "Below the time an upload takes from its store write to its commit, a running service can lose a file.")] = None,
) -> None:
    """Delete the store's files that no database row references, once they are older than the grace period.

    Prints the report as JSON: {"ran", "dry_run", "grace_s", "scanned", "kept_referenced", "kept_young",
    "deleted", "bytes_freed"}; `ran` is false (exit 1) when another collection held the lock.
    """
    from app.registry.db import database_for
    from app.registry.gc import collect_garbage
    from app.registry.store import LocalArtefactStore
    from app.settings import get_settings

    try:
        settings = get_settings()
    except Exception as exc:  # pydantic ValidationError on a bad REFIT_* value
        fail(f"settings: {exc}")
    note(f"store garbage collection{' (dry run)' if dry_run else ''}: {where(settings)}")
    db = database_for(settings)
    try:
        report = collect_garbage(db, LocalArtefactStore(settings.store_dir),
                                 settings.store_gc_grace_s if grace_s is None else grace_s, dry_run=dry_run)
    finally:
        db.dispose()
    print_json(report.as_dict())
    if not report.ran:
        note("another garbage collection holds the lock; nothing was done")
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the `refit store` group (service_cmds registers the group)."""
    store_app.command("gc")(store_gc)
