"""API keys: generation, hashing, lookup, expiry, scope order and the bootstrap admin key.

A key the service makes is `rk_<id>_<secret>`: `<id>` is 8 random base32 characters, stored in the
clear as the row's `lookup_id` and shown as its `prefix`; `<secret>` is 256 random bits. The row
keeps only HMAC-SHA256(salt, key) with a random 128-bit salt of its own, so a copy of the table
gives neither the keys nor a way to test one guess against every row at once. A presented key is
found by its id (an index lookup on a value that is not secret), and the hash is compared with
`hmac.compare_digest`; no query ever filters on a hash.

Keys that carry no id (the operator's REFIT_BOOTSTRAP_API_KEY, and keys made before migration
0004, stored as a plain sha256) are few; they are found by trying each such row. A legacy row
is rewritten to the salted scheme on its first successful use.
"""

from __future__ import annotations

import base64
import datetime as dt
import hashlib
import hmac
import re
import secrets

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.registry.db import transaction_lock
from app.registry.models import SCOPES, ApiKey, utcnow

KEY_PREFIX = "rk_"
#: Each scope includes the ones before it: admin > write > read.
SCOPE_RANK = {s: i for i, s in enumerate(SCOPES)}
#: How the stored hash was made: the salted HMAC, or the unsalted sha256 of rows made before 0004.
SCHEME_HMAC = "hmac-sha256"
SCHEME_LEGACY = "sha256"
#: A key made by `new_key`: the id after "rk_" (base32, lower case), then the 43-character secret.
_GENERATED = re.compile(r"rk_([a-z2-7]{8})_[A-Za-z0-9_-]{43}")
#: Shown as the prefix of a key whose value an operator chose: random, never taken from the value.
CHOSEN_PREFIX = "op_"
#: pg_advisory_xact_lock key: replicas starting together create the bootstrap key once.
_BOOTSTRAP_LOCK = 7305119
UNKNOWN = "unknown or revoked API key"
MISSING_KEY = "missing API key: send it in the X-API-Key header"


class KeyRefused(Exception):
    """A presented key that does not admit its bearer; the message says why (sent with the 401)."""


def _random_id() -> str:
    """8 base32 characters (40 random bits), lower case."""
    return base64.b32encode(secrets.token_bytes(5)).decode().lower()


def new_key(lookup_id: str) -> str:
    """A fresh key: 'rk_', its random id, '_', and 256 random bits, URL-safe."""
    return f"{KEY_PREFIX}{lookup_id}_{secrets.token_urlsafe(32)}"


def hmac_hash(salt: str, key: str) -> str:
    """HMAC-SHA256 of the key under the row's salt (hex)."""
    return hmac.new(bytes.fromhex(salt), key.encode(), hashlib.sha256).hexdigest()


def legacy_hash(key: str) -> str:
    """The unsalted sha256 that rows made before migration 0004 store."""
    return hashlib.sha256(key.encode()).hexdigest()


def matches(row: ApiKey, key: str) -> bool:
    """Whether `key` is this row's key, in time independent of where the hashes differ."""
    computed = legacy_hash(key) if row.scheme == SCHEME_LEGACY else hmac_hash(row.salt or "", key)
    return hmac.compare_digest(computed, row.key_hash)


def scope_allows(have: str, need: str) -> bool:
    return SCOPE_RANK.get(have, -1) >= SCOPE_RANK[need]


def is_expired(row: ApiKey, now: dt.datetime | None = None) -> bool:
    return row.expires_at is not None and row.expires_at <= (now or utcnow())


def _salted(plain: str) -> dict[str, str]:
    salt = secrets.token_hex(16)
    return {"salt": salt, "key_hash": hmac_hash(salt, plain), "scheme": SCHEME_HMAC}


def create_key(session: Session, scope: str, label: str = "", key: str | None = None,
               expires_at: dt.datetime | None = None) -> tuple[ApiKey, str]:
    """Store a key and return the row and the plain key, shown once.

    Without `key`, a new random key that carries its lookup id; with `key` (an operator's chosen
    value), that value, shown under a random prefix and found by trying each such row.
    """
    if scope not in SCOPES:
        raise ValueError(f"scope: must be one of {', '.join(SCOPES)}, got {scope!r}")
    if expires_at is not None and expires_at.tzinfo is None:
        raise ValueError("expires_at: must carry a time zone")
    if key is None:
        lookup_id = _random_id()
        plain, prefix = new_key(lookup_id), KEY_PREFIX + lookup_id
    else:
        lookup_id, plain, prefix = None, key, CHOSEN_PREFIX + _random_id()
    row = ApiKey(prefix=prefix, lookup_id=lookup_id, scope=scope, label=label, expires_at=expires_at, **_salted(plain))
    session.add(row)
    session.flush()
    return row, plain


def _candidates(session: Session, plain: str, include_revoked: bool) -> list[ApiKey]:
    """The rows `plain` may belong to: the one with its id, else those whose keys carry no id."""
    query = select(ApiKey)
    if not include_revoked:
        query = query.where(ApiKey.revoked.is_(False))
    if (m := _GENERATED.fullmatch(plain)) is not None:
        rows = list(session.scalars(query.where(ApiKey.lookup_id == m.group(1))))
        if rows:
            return rows
    # an operator may choose a value that looks generated, so no id found means: try the others
    return list(session.scalars(query.where(ApiKey.lookup_id.is_(None)).order_by(ApiKey.id)))


def _match(session: Session, plain: str, include_revoked: bool = False) -> ApiKey | None:
    return next((row for row in _candidates(session, plain, include_revoked) if matches(row, plain)), None)


def _upgrade_legacy(session: Session, row: ApiKey, plain: str) -> None:
    """Replace a verified legacy sha256 by the salted hash (once: a racing request finds it done)."""
    values = _salted(plain)
    session.execute(update(ApiKey).where(ApiKey.id == row.id, ApiKey.scheme == SCHEME_LEGACY).values(**values))
    session.commit()


def find_key(session: Session, plain: str, now: dt.datetime | None = None) -> ApiKey:
    """The active key with this value; `KeyRefused` (saying why) for an unknown, revoked or expired one."""
    row = _match(session, plain)
    if row is None:
        raise KeyRefused(UNKNOWN)
    if is_expired(row, now):
        raise KeyRefused(f"API key {row.prefix} expired at {row.expires_at.isoformat()}; ask an admin for a new key")
    if row.scheme == SCHEME_LEGACY:
        _upgrade_legacy(session, row, plain)
    return row


def check_key_id(session: Session, key_id: int, now: dt.datetime | None = None) -> str | None:
    """Why the key with this id no longer admits its bearer (revoked, expired, gone), or None."""
    row = session.get(ApiKey, key_id)
    if row is None or row.revoked:
        return "the API key was revoked"
    if is_expired(row, now):
        return f"the API key expired at {row.expires_at.isoformat()}"
    return None


def active_admins(session: Session, now: dt.datetime | None = None, lock: bool = False) -> list[ApiKey]:
    """The admin keys that admit their bearer now; `lock` holds them (PostgreSQL) until commit."""
    query = select(ApiKey).where(ApiKey.scope == "admin", ApiKey.revoked.is_(False))
    rows = session.scalars(query.with_for_update() if lock else query)
    return [r for r in rows if not is_expired(r, now)]


def _lock_for_bootstrap(session: Session) -> None:
    """Serialise bootstrap-key creation across processes: the salted hash is not unique per value,
    so the table's constraint can no longer tell two replicas that they made the same key."""
    transaction_lock(session, _BOOTSTRAP_LOCK)


def ensure_bootstrap_key(session: Session, plain: str) -> ApiKey:
    """Create the bootstrap admin key once: a key with this value that exists already, revoked or
    not, is left exactly as it is, so revoking it lasts across restarts (rotation: docs/api.md)."""
    _lock_for_bootstrap(session)
    row = _match(session, plain, include_revoked=True)
    if row is None:
        row, _ = create_key(session, "admin", label="bootstrap", key=plain)
    session.commit()
    return row
