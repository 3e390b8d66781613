"""The artefact store's garbage collection: the only code that deletes an artefact.

Why nothing else may (issue 31): two requests that upload the same new agent write the same file
(its name is its sha256), and a request cannot tell whether the file it wrote is about to be
referenced by the other one, which may be anywhere between its store write and its commit. A request
that failed and deleted "its" file took the other's agent with it (30 racing rounds: 12 to 17 of
60 committed agent files lost). So a failed request leaves its files, and like git's and restic's,
this collection reclaims them later: a file is deleted only when

1. no database row references its digest (the `artefacts` table, and the controllers' actor, critic
   and bundle digests, which are foreign keys into it; job results name bundles by their controller's
   `bundle_digest`; the schedule chunks' `digest` hashes a JSON spec, not a file), and
2. no `put` has claimed it for `grace_s` seconds (a `put` claims a file by writing it, or, when the
   bytes are already there, by refreshing its modification time), checked again under the store's
   claim lock at the moment of deletion, so a claim cannot slip between the check and the unlink.

The grace period is what makes 1 safe against a writer that has not committed yet: no lock the
collection could take serialises against an upload's commit, because the upload takes none before
it commits and its row is invisible until then. The order does it instead: the cutoff (now - grace)
is fixed first, the references are read after it (read committed), and a writer commits within
seconds of its claim (its statements are bounded by REFIT_DB_STATEMENT_TIMEOUT_S and the busy
timeout; a job's packaging stores and commits in one short transaction). So a writer whose claim is
older than the cutoff has committed before the references are read, unless it took longer than the
grace period between its claim and its commit; the default hour is two orders of magnitude above that.

One collection at a time: on PostgreSQL a session-level advisory lock (every worker of the cluster
and the CLI see the same one), on SQLite an flock on `gc.lock` in the store (SQLite means one
machine). A collection that finds the lock held does nothing and says so (`ran: false`).
"""

from __future__ import annotations

import fcntl
import logging
import os
import time
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

from sqlalchemy import select, text, union

from app.registry.db import Database
from app.registry.models import Artefact, Controller
from app.registry.store import ArtefactStore, LocalArtefactStore

log = logging.getLogger(__name__)

#: The PostgreSQL advisory lock key of the collection (a fixed 32-bit number derived from its name).
ADVISORY_LOCK_KEY = zlib.crc32(b"refit.store_gc")


@dataclass(frozen=True)
class GcReport:
    """What one collection found and did."""

    ran: bool
    """False: another collection held the lock, so this one scanned and deleted nothing."""
    dry_run: bool
    grace_s: float
    scanned: int
    """Artefact files in the store."""
    kept_referenced: int
    """Files a database row references."""
    kept_young: int
    """Unreferenced files claimed within the grace period (an upload may be about to commit them)."""
    deleted: int
    """Unreferenced files older than the grace period: deleted, or with `dry_run` those that would be."""
    bytes_freed: int

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def referenced_digests(db: Database) -> set[str]:
    """Every digest a database row references (read committed, at the time of the call)."""
    columns = (Artefact.digest, Controller.actor_digest, Controller.critic_digest, Controller.bundle_digest)
    with db.session() as s:
        return {d for d in s.scalars(union(*(select(c).where(c.is_not(None)) for c in columns))) if d}


def collect_garbage(db: Database, store: ArtefactStore, grace_s: float, *, dry_run: bool = False) -> GcReport:
    """Delete the store's files that no row references and nobody claimed within `grace_s` seconds
    (with `dry_run`, only count them). See the module's docstring for why this is safe beside uploads."""
    with collection_lock(db, store) as held:
        if not held:
            return GcReport(ran=False, dry_run=dry_run, grace_s=grace_s, scanned=0, kept_referenced=0, kept_young=0,
                            deleted=0, bytes_freed=0)
        cutoff = time.time() - grace_s  # fixed before the references are read: the order is the guarantee
        files = list(store.files())
        referenced = referenced_digests(db)
        unreferenced = [f for f in files if f.digest not in referenced]
        old = [f for f in unreferenced if f.claimed_at < cutoff]
        if dry_run:
            freed = [f.size_bytes for f in old]
        else:  # None: claimed again since the scan (or gone), so kept
            freed = [n for f in old if (n := store.delete_unclaimed(f.digest, cutoff)) is not None]
    report = GcReport(ran=True, dry_run=dry_run, grace_s=grace_s, scanned=len(files),
                      kept_referenced=len(files) - len(unreferenced), kept_young=len(unreferenced) - len(freed),
                      deleted=len(freed), bytes_freed=sum(freed))
    if report.deleted and not dry_run:
        log.info("store garbage collection deleted %d unreferenced files (%d bytes)", report.deleted, report.bytes_freed)
    return report


@contextmanager
def collection_lock(db: Database, store: ArtefactStore) -> Iterator[bool]:
    """Hold the collection's lock for the block, without waiting: yields False when another holds it."""
    if db.engine.dialect.name == "postgresql":
        with _advisory_lock(db) as held:
            yield held
    elif isinstance(store, LocalArtefactStore):
        with _file_lock(store.gc_lock) as held:
            yield held
    else:  # pragma: no cover - an object-storage backend with SQLite: nothing to share a lock through
        raise NotImplementedError("the store garbage collection needs PostgreSQL or a local store")


@contextmanager
def _advisory_lock(db: Database) -> Iterator[bool]:
    # Autocommit: a session-level advisory lock outlives transactions, and a connection left "idle in
    # transaction" during a long scan would be ended by idle_in_transaction_session_timeout.
    with db.engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
        held = bool(conn.execute(text("SELECT pg_try_advisory_lock(:k)"), {"k": ADVISORY_LOCK_KEY}).scalar())
        try:
            yield held
        finally:
            if held:
                try:
                    conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": ADVISORY_LOCK_KEY})
                except Exception:  # a pooled connection must not keep the lock: drop it instead
                    conn.invalidate()
                    raise


@contextmanager
def _file_lock(path: Path) -> Iterator[bool]:
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        yield True
    finally:
        os.close(fd)  # closing releases the lock
