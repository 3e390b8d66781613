"""The content-addressed artefact store: `ArtefactStore` (interface) and `LocalArtefactStore`.

A file's name is its sha256. Writes are atomic (temporary file in the store, fsync, rename, fsync
of the folder), every read checks the digest, and a name that is not 64 lower-case hex digits is
refused before any path is built, so no name can lead outside the store's folder. An object-storage
backend only has to implement the abstract methods of `ArtefactStore`.

Nothing deletes an artefact but the garbage collection (app/registry/gc.py): a request that fails
after its `put` leaves the file, because another request may have stored the same bytes (the same
name) and be about to commit a row that references them. The collection deletes only files that no
row references and that nobody has claimed for a grace period: every `put` claims its file, by
writing it or, when the bytes are already there, by refreshing its modification time, and does so
under a shared lock that the collection's deletion holds exclusively (`claims.lock`), so a claim and
a deletion never interleave.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import re
import tempfile
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

_DIGEST = re.compile(r"^[0-9a-f]{64}$")
CHUNK = 1 << 20


class ArtefactError(Exception):
    """Base class of the store's errors."""


class InvalidDigest(ArtefactError, ValueError):
    """A name that is not a sha256 hex digest."""


class ArtefactNotFound(ArtefactError, KeyError):
    """No artefact with that digest."""


class ArtefactCorrupted(ArtefactError):
    """The stored bytes no longer hash to their name."""


@dataclass(frozen=True)
class PutResult:
    digest: str
    size_bytes: int
    created: bool  # False when an identical artefact was already stored


@dataclass(frozen=True)
class StoredFile:
    """One artefact as the garbage collection sees it."""

    digest: str
    size_bytes: int
    claimed_at: float
    """When a `put` last wrote or claimed it (seconds since the epoch: the file's modification time)."""


def check_digest(digest: str) -> str:
    if not isinstance(digest, str) or not _DIGEST.fullmatch(digest):
        raise InvalidDigest(f"not a sha256 hex digest: {digest!r}")
    return digest


class ArtefactStore(ABC):
    """Where weights and bundles live, addressed by sha256."""

    @abstractmethod
    def put(self, stream: BinaryIO, validate: Callable[[Path], None] | None = None) -> PutResult:
        """Store a stream; `validate(path)` sees the complete bytes before they become visible and may raise."""

    @abstractmethod
    def get(self, digest: str) -> bytes:
        """The artefact's bytes, after checking that they hash to `digest`."""

    @abstractmethod
    def exists(self, digest: str) -> bool: ...

    @abstractmethod
    def files(self) -> Iterator[StoredFile]:
        """Every artefact with its size and last claim (what the garbage collection scans)."""

    @abstractmethod
    def delete_unclaimed(self, digest: str, claimed_before: float) -> int | None:
        """Delete the artefact if no `put` has claimed it since `claimed_before` (epoch seconds), atomically
        with respect to `put`; the bytes freed, or None when it was kept (claimed since) or is absent.
        Only the garbage collection (app/registry/gc.py) calls this."""

    @abstractmethod
    def ping(self) -> None:
        """Raise if the store cannot be written."""

    @abstractmethod
    def verified_path(self, digest: str) -> Path:
        """A local file holding the artefact, after checking (streamed, constant memory) that it hashes
        to `digest`: what a download streams from. ArtefactNotFound / ArtefactCorrupted otherwise."""

    @abstractmethod
    def digests(self) -> list[str]:
        """Every artefact the store holds (what `refit store verify` checks)."""

    def remove_stale_temporaries(self, older_than_s: float) -> int:
        """Delete partial writes older than this (a crashed upload's); returns how many."""
        return 0


class LocalArtefactStore(ArtefactStore):
    """Files under `root/objects/ab/abcdef...`; partial writes live in `root/tmp` until renamed."""

    def __init__(self, root: Path | str):
        self.root = Path(root).resolve()
        self.objects = self.root / "objects"
        self.tmp = self.root / "tmp"
        self.objects.mkdir(parents=True, exist_ok=True)
        self.tmp.mkdir(parents=True, exist_ok=True)
        #: flock files: `claims.lock` (see `_claims`) and `gc.lock` (one garbage collection at a time on
        #: SQLite, app/registry/gc.py); made here, so that the store's files do not change with its first use
        self.claims_lock, self.gc_lock = self.root / "claims.lock", self.root / "gc.lock"
        for lock in (self.claims_lock, self.gc_lock):
            lock.touch(exist_ok=True)

    def path(self, digest: str) -> Path:
        check_digest(digest)
        p = (self.objects / digest[:2] / digest).resolve()
        if not p.is_relative_to(self.objects):  # unreachable with a hex name; kept as a second lock
            raise InvalidDigest(f"{digest!r} leads outside the store")
        return p

    def put(self, stream: BinaryIO, validate: Callable[[Path], None] | None = None) -> PutResult:
        h = hashlib.sha256()
        size = 0
        fd, tmp_name = tempfile.mkstemp(dir=self.tmp, prefix="put-")
        tmp = Path(tmp_name)
        try:
            with os.fdopen(fd, "wb") as out:
                while chunk := stream.read(CHUNK):
                    h.update(chunk)
                    size += len(chunk)
                    out.write(chunk)
                out.flush()
                os.fsync(out.fileno())
            if validate is not None:
                validate(tmp)
            digest = h.hexdigest()
            final = self.path(digest)
            with self._claims(fcntl.LOCK_SH):
                try:
                    # the same bytes are there (maybe an orphan the collection is about to take): claim them
                    os.utime(final)
                except PermissionError:  # another user's file: the same bytes under a new inode claim it as well
                    os.replace(tmp, final)
                    _fsync_dir(final.parent)
                    return PutResult(digest, size, created=False)
                except FileNotFoundError:
                    final.parent.mkdir(exist_ok=True)
                    os.replace(tmp, final)
                    os.utime(final)  # the claim is the rename, not the end of the write (validation came between)
                    _fsync_dir(final.parent)
                    return PutResult(digest, size, created=True)
            tmp.unlink()
            return PutResult(digest, size, created=False)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    def get(self, digest: str) -> bytes:
        p = self.path(digest)
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            raise ArtefactNotFound(digest) from None
        _check(digest, hashlib.sha256(data).hexdigest())
        return data

    def verified_path(self, digest: str) -> Path:
        p = self.path(digest)
        h = hashlib.sha256()
        try:
            with p.open("rb") as f:
                while chunk := f.read(CHUNK):
                    h.update(chunk)
        except FileNotFoundError:
            raise ArtefactNotFound(digest) from None
        _check(digest, h.hexdigest())
        return p

    def digests(self) -> list[str]:
        return sorted(f.name for f in self.objects.glob("??/*") if _DIGEST.fullmatch(f.name))

    def remove_stale_temporaries(self, older_than_s: float) -> int:
        cutoff = time.time() - older_than_s
        removed = 0
        for f in self.tmp.glob("put-*"):
            try:
                if f.stat().st_mtime < cutoff:
                    f.unlink()
                    removed += 1
            except FileNotFoundError:  # another process's round took it
                pass
        return removed

    def exists(self, digest: str) -> bool:
        return self.path(digest).is_file()

    def files(self) -> Iterator[StoredFile]:
        for f in self.objects.glob("??/*"):
            if _DIGEST.fullmatch(f.name):
                try:
                    st = f.stat()
                except FileNotFoundError:  # collected by another process meanwhile
                    continue
                yield StoredFile(f.name, st.st_size, st.st_mtime)

    def delete_unclaimed(self, digest: str, claimed_before: float) -> int | None:
        p = self.path(digest)
        with self._claims(fcntl.LOCK_EX):
            try:
                st = p.stat()
                if st.st_mtime >= claimed_before:
                    return None
                p.unlink()
            except FileNotFoundError:
                return None
        return st.st_size

    @contextmanager
    def _claims(self, mode: int) -> Iterator[None]:
        """The store's claim lock (flock on `root/claims.lock`): `put` holds it shared while it claims a
        name, the collection exclusively while it checks and deletes one. A new descriptor each time,
        because flock locks belong to the open file: two threads sharing one would not exclude each other."""
        fd = os.open(self.claims_lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, mode)
            yield
        finally:
            os.close(fd)  # closing releases the lock

    def ping(self) -> None:
        if not (os.access(self.objects, os.W_OK) and os.access(self.tmp, os.W_OK)):
            raise ArtefactError(f"store {self.root} is not writable")


def _check(digest: str, actual: str) -> None:
    if actual != digest:
        raise ArtefactCorrupted(f"artefact {digest} is corrupted on disk (its bytes hash to {actual})")


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
