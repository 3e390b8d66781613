"""Every FastAPI dependency in one place: settings, database session, store, auth, idempotency, paging."""

from __future__ import annotations

import datetime as dt
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Annotated

import anyio
from fastapi import Depends, Header, Path, Query, Request, Security
from fastapi.security import APIKeyHeader
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app.api.dispatch import JobDispatcher
from app.api.errors import ApiError
from app.api.idempotency import Idempotency
from app.api.limits import STATE_KEY
from app.api.pagination import CURSOR_PATTERN, DEFAULT_LIMIT, MAX_LIMIT
from app.api.schemas import MAX_ID
from app.registry.keys import MISSING_KEY, KeyRefused, find_key, scope_allows
from app.registry.store import ArtefactStore
from app.settings import Settings

api_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="An API key (scopes read < write < admin).")


# The dependencies are `async def` where they do no I/O: FastAPI runs a plain `def` dependency in the
# thread pool, and GET /objects made four such thread hops besides its route's own (Step 19).
async def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


async def get_session(request: Request) -> AsyncIterator[Session]:
    """The request's session. Opening one does no I/O (it connects at its first query, in the route's
    thread); closing it hands the connection back with a rollback, in the thread pool, shielded from a
    cancelled request so that the connection always goes back."""
    session = request.app.state.db.sessions()
    try:
        yield session
    finally:
        with anyio.CancelScope(shield=True):
            await run_in_threadpool(session.close)


async def get_store(request: Request) -> ArtefactStore:
    return request.app.state.store


async def get_dispatcher(request: Request) -> JobDispatcher:
    return request.app.state.dispatcher


SessionDep = Annotated[Session, Depends(get_session)]
SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
StoreDep = Annotated[ArtefactStore, Depends(get_store)]
DispatcherDep = Annotated[JobDispatcher, Depends(get_dispatcher)]


@dataclass(frozen=True)
class Principal:
    """The caller, as identified by its API key."""

    key_id: int
    scope: str
    expires_at: dt.datetime | None = None


def authenticate(session: Session, key: str) -> Principal:
    """The active key with this value as a `Principal`; `KeyRefused` (unknown, revoked, expired) otherwise."""
    row = find_key(session, key)
    return Principal(key_id=row.id, scope=row.scope, expires_at=row.expires_at)


def require(scope: str) -> Callable[..., Principal]:
    """A dependency that admits keys of at least `scope`: 401 without a valid key, 403 if short.

    The request gate (app/api/limits.py) has already looked the key up, before the body was read;
    the lookup here covers routes outside the gate's prefixes.
    """

    async def dependency(request: Request, key: Annotated[str | None, Security(api_key_header)] = None) -> Principal:
        # no SessionDep here: a streaming route would hold that session for the stream's whole life
        principal = request.scope.get("state", {}).get(STATE_KEY)
        if principal is None:
            if not key:
                raise ApiError(401, MISSING_KEY)
            try:
                principal = await run_in_threadpool(request.app.state.authenticate, key)
            except KeyRefused as exc:
                raise ApiError(401, str(exc)) from None
        if not scope_allows(principal.scope, scope):
            raise ApiError(403, f"this key has scope {principal.scope!r}; this operation needs {scope!r}")
        return principal

    dependency.__name__ = f"require_{scope}"
    return dependency


ReadKey = Annotated[Principal, Depends(require("read"))]
WriteKey = Annotated[Principal, Depends(require("write"))]
AdminKey = Annotated[Principal, Depends(require("admin"))]


async def get_idempotency(
    request: Request,
    principal: WriteKey,
    idempotency_key: Annotated[
        str | None,
        Header(
            alias="Idempotency-Key", min_length=1, max_length=200, pattern=r"^[\x21-\x7e]+$",
            description="Optional: repeat a POST safely; the same key and body return the first response.",
        ),
    ] = None,
) -> Idempotency:
    route = request.scope.get("route")
    path = getattr(route, "path", request.url.path)
    return Idempotency(key=idempotency_key, route=f"{request.method} {path}", api_key_id=principal.key_id)


IdempotencyDep = Annotated[Idempotency, Depends(get_idempotency)]


@dataclass(frozen=True)
class PageParams:
    limit: int
    cursor: str | None


async def page_params(
    limit: Annotated[int, Query(ge=1, le=MAX_LIMIT, description=f"Items per page (1-{MAX_LIMIT}).")] = DEFAULT_LIMIT,
    cursor: Annotated[str | None, Query(pattern=CURSOR_PATTERN, max_length=10,
                                        description="`next_cursor` of the previous page.")] = None,
) -> PageParams:
    return PageParams(limit=limit, cursor=cursor)


PageDep = Annotated[PageParams, Depends(page_params)]


#: An id in a path or a query: 1 to 2^31 - 1 (the database's integer range).
PathId = Annotated[int, Path(ge=1, le=MAX_ID)]
QueryId = Annotated[int | None, Query(ge=1, le=MAX_ID)]
