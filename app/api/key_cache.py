"""Recently verified API keys, remembered for a second: the request gate's lookup without the database.

Every request with a key cost a database session, a query and the key's HMAC before its route ran,
about as much as the route's own work on GET /objects (Step 19, `benchmarks api_latency`). A key that
was found valid is remembered for `ttl_s` (REFIT_KEY_CACHE_S, 1 s by default, 0: off), never past its
own expiry; a refused key is never remembered, so an unknown or revoked key costs its lookup every
time, as before. A revocation through this process's API (DELETE /api/v1/keys/{id}) forgets the key
at once; one made on another replica, or in the database by hand, takes effect here within `ttl_s`.
Entries are keyed by the key's sha256, so the process holds no key in the clear.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import threading
import time
from collections.abc import Callable
from typing import Any

#: Keys remembered at most; the oldest entry goes first (many keys in one second are rare).
MAX_ENTRIES = 4096


class KeyCache:
    """`authenticate(key)` (a principal with `key_id`, `scope` and `expires_at`, or an exception),
    remembered for `ttl_s` per key. Safe to call from the thread pool's threads at once."""

    def __init__(self, authenticate: Callable[[str], Any], ttl_s: float, clock: Callable[[], float] = time.monotonic):
        self._authenticate = authenticate
        self.ttl_s = ttl_s
        self._clock = clock
        self._entries: dict[bytes, tuple[float, Any]] = {}
        #: key id -> when it was forgotten: a lookup that began before is not remembered (it may have
        #: read the row before the revocation committed)
        self._forgotten: dict[int, float] = {}
        self._lock = threading.Lock()

    def remembered(self, key: str) -> Any | None:
        """The principal remembered for this key, or None: no I/O, so the event loop may ask first."""
        hit = self._entries.get(hashlib.sha256(key.encode()).digest()) if self.ttl_s > 0 else None
        return hit[1] if hit is not None and hit[0] > self._clock() else None

    def __call__(self, key: str) -> Any:
        if self.ttl_s <= 0:
            return self._authenticate(key)
        if (principal := self.remembered(key)) is not None:
            return principal
        digest = hashlib.sha256(key.encode()).digest()
        now = self._clock()
        principal = self._authenticate(key)  # KeyRefused propagates and nothing is remembered
        if self._forgotten.get(getattr(principal, "key_id", None), -1.0) >= now:  # type: ignore[arg-type]
            return principal
        lifetime = self.ttl_s
        expires_at: dt.datetime | None = getattr(principal, "expires_at", None)
        if expires_at is not None:
            if expires_at.tzinfo is None:  # SQLite gives naive UTC
                expires_at = expires_at.replace(tzinfo=dt.timezone.utc)
            lifetime = min(lifetime, (expires_at - dt.datetime.now(dt.timezone.utc)).total_seconds())
        if lifetime > 0:
            with self._lock:
                if len(self._entries) >= MAX_ENTRIES:
                    self._entries.pop(next(iter(self._entries)))
                self._entries[digest] = (now + lifetime, principal)
        return principal

    def forget(self, key_id: int) -> None:
        """Drop every entry of the key with this id (it was revoked here)."""
        with self._lock:
            now = self._clock()
            self._forgotten = {k: t for k, t in self._forgotten.items() if t > now - self.ttl_s - 60}
            self._forgotten[key_id] = now
            for digest in [d for d, (_, p) in self._entries.items() if getattr(p, "key_id", None) == key_id]:
                del self._entries[digest]
