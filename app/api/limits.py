"""What is checked before a request body is read (pure ASGI middleware): route, API key, size, depth.

0. Routing first: a path no route matches is left to the app's 404 and a method the path does not
   support is answered 405 with `Allow` (every method of every route on that path), in both cases
   without reading the body.
1. Authentication: a route that needs a key (everything under /api/v1 and /ui except the
   public paths) answers 401 before a byte of the body is read, so an anonymous client cannot make
   the server buffer anything. The key found is left in the request's state; `deps.require` checks
   its scope (403) without a second lookup.
2. Size: a declared Content-Length over the limit is refused at once; a chunked body is counted as
   it streams and refused as soon as it passes the limit. The larger upload limit applies only to
   multipart bodies on the upload routes (`UPLOAD_ROUTES`); every other body has the JSON limit.
   A query parameter the operation does not declare is a 422 too (it would otherwise be ignored).
3. JSON depth: every body that is not multipart/form-data (JSON with any Content-Type or none, as
   the routes that parse by hand accept it) nested deeper than `MAX_JSON_DEPTH` is a 422 on every
   route (deep nesting breaks recursive code far from the parser: validators, serialisers, the
   database's JSON, and Python's json module itself at about 1,000 levels). So is a number of more
   than `MAX_NUMBER_DIGITS` digits (Python refuses to convert an integer past 4,300 digits with a
   ValueError, not a JSON error). The check is linear in the body's size (`json_scan`); a large body
   is checked in the thread pool.
4. Time and duplicates: a body whose next part does not come within `body_timeout_s` is a 408 (the
   connection closed); two X-API-Key headers are a 400 (which one counts would be an accident).
   The request head has its own timeout in the server (app/api/connections.py).
"""

from __future__ import annotations

import asyncio
import json
import re
from urllib.parse import parse_qsl
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
from starlette.concurrency import run_in_threadpool
from starlette.routing import Match, Mount
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.errors import BodyTimeout, BodyTooLarge, TrackedSend, send_error
from app.control.geometry import FieldError
from app.registry.keys import MISSING_KEY, KeyRefused

#: (method, path pattern) of the routes whose multipart bodies may use the upload limit.
UPLOAD_ROUTES: list[tuple[str, re.Pattern[str]]] = [("POST", re.compile(r"^/api/v1/controllers/?$"))]
#: Paths that need a key: these prefixes, except the public paths.
AUTH_PREFIXES = ("/api/v1/", "/ui/")
PUBLIC_PATHS = {"/api/v1/health", "/api/v1/metrics"}
#: Deeper JSON than this is refused (the deepest legitimate body, a union of polygons, is about 7).
MAX_JSON_DEPTH = 64
#: Longer digit runs in a JSON number are refused: Python converts integers of at most 4,300 digits
#: (beyond it json.loads raises a ValueError that no parser reports as bad JSON: it was a 500 on the
#: routes that parse by hand), and no number the API reads needs more than a double's 17 significant
#: digits (an exact decimal expansion of a double has up to 767; 1,000 leaves them all).
MAX_NUMBER_DIGITS = 1000
#: Bodies up to this size are checked on the event loop (a few milliseconds at most); larger ones in
#: the thread pool (10-100 ms per MiB), so that a large body does not hold up other requests.
INLINE_CHECK_BYTES = 64 * 1024
#: What a mounted static folder answers besides 405.
STATIC_METHODS = frozenset({"GET", "HEAD"})
STATE_KEY = "refit_principal"

_BACKSLASH, _QUOTE = 0x5C, 0x22
#: +1 for an opening bracket, -1 for a closing one, 0 for any other byte.
_STEP = np.zeros(256, np.int8)
_STEP[[0x5B, 0x7B]] = 1
_STEP[[0x5D, 0x7D]] = -1


def json_depth(raw: bytes) -> int:
    """How deep a JSON parser reading `raw` left to right would nest arrays and objects, in O(n)
    (`json_scan`'s first figure)."""
    return json_scan(raw)[0]


class JsonShape(NamedTuple):
    depth: int
    longest_number: int  # the longest run of digits outside strings
    commas: int  # outside strings: a lower bound of the values a text holds, whatever its whitespace


def json_scan(raw: bytes) -> JsonShape:
    """The `JsonShape` of a JSON text, in O(n).

    The depth is how deep a JSON parser reading `raw` left to right would nest arrays and objects.

    Exact for valid JSON. For any other text it is the depth reached before the first closing
    bracket without an opening one (where every parser stops): brackets inside strings do not
    count, a backslash escapes the next byte (inside strings that is JSON's rule; outside them the
    parser stops at the backslash, so what follows it cannot matter), and brackets after an
    unterminated opening quote do not count either (the parser stops in that string). Vectorised
    with numpy instead of a byte loop or a regular expression: a few numpy passes, 10-100 ms per MiB
    whatever the content (the regex-based check it replaces was quadratic on unterminated escaped
    strings: 40 kB took 10 s).
    """
    data = np.frombuffer(raw, np.uint8)
    if not data.size:
        return JsonShape(0, 0, 0)
    index = np.arange(data.size, dtype=np.int32)
    # A byte is escaped when the run of backslashes just before it has odd length.
    last_other = np.maximum.accumulate(np.where(data != _BACKSLASH, index, -1))
    run_before = np.empty_like(index)
    run_before[0] = 0
    run_before[1:] = index[:-1] - last_other[:-1]
    quotes = (data == _QUOTE) & (run_before % 2 == 0)
    in_string = np.cumsum(quotes, dtype=np.int32) % 2 == 1  # a quote itself counts as inside
    outside = ~in_string & (run_before % 2 == 0)
    steps = np.where(outside, _STEP[data], 0)
    depth = np.cumsum(steps, dtype=np.int32)
    stray = np.flatnonzero(depth < 0)
    if stray.size:
        depth = depth[: stray[0]]
    # A digit run outside strings is (part of) a number literal: its length is its index minus that of
    # the last byte before it that is not a digit.
    digit = outside & (data >= 0x30) & (data <= 0x39)
    last_other_than_digit = np.maximum.accumulate(np.where(digit, -1, index))
    digits = int((index - last_other_than_digit).max(where=digit, initial=0))
    return JsonShape(int(depth.max(initial=0)), digits, int(np.count_nonzero(outside & (data == 0x2C))))


def json_depth_exceeds(raw: bytes, limit: int = MAX_JSON_DEPTH) -> bool:
    """Whether the JSON text nests arrays/objects deeper than `limit` (see `json_depth`)."""
    return json_depth(raw) > limit


def json_body_problem(raw: bytes) -> str | None:
    """Why the gate refuses this JSON body before any parser sees it (too deep, a number too long), or None."""
    depth, digits, _ = json_scan(raw)
    if depth > MAX_JSON_DEPTH:
        return f"nested deeper than {MAX_JSON_DEPTH} levels"
    if digits > MAX_NUMBER_DIGITS:
        return f"holds a number of {digits:,} digits, more than {MAX_NUMBER_DIGITS:,}"
    return None


def loads_bounded(text: str | bytes, limit: int = MAX_JSON_DEPTH) -> Any:
    """json.loads for JSON inside a form field: ValueError when it is not JSON or nests too deep."""
    raw = text.encode() if isinstance(text, str) else text
    if json_depth_exceeds(raw, limit):
        raise ValueError(f"nested deeper than {limit} levels")
    return json.loads(raw)


def _methods(route: Any) -> frozenset[str] | None:
    """The methods a route answers (None: any), as its 405 would say."""
    if isinstance(route, Mount) and isinstance(route.app, StaticFiles):
        return STATIC_METHODS
    methods = getattr(route, "methods", None)
    return frozenset(methods) if methods else None


class RequestGate:
    """Route, then auth, then size limit, then JSON depth, before the app reads the body.

    `authenticate(key)` returns what `deps.require` needs (the key's id and scope) or raises
    `KeyRefused`; it runs in the thread pool because it queries the database.
    """

    def __init__(self, app: ASGIApp, authenticate: Callable[[str], Any], json_limit: int, upload_limit: int,
                 routes: list[Any] | None = None, body_timeout_s: float | None = None):
        self.app = app
        self.body_timeout_s = body_timeout_s
        self.authenticate = authenticate
        self.json_limit = json_limit
        self.upload_limit = upload_limit
        self.routes: list[Any] = routes if routes is not None else []
        self._declared: dict[tuple[str, str], set[str]] | None = None

    def _route(self, scope: Scope) -> tuple[Any, frozenset[str]]:
        """(the route that will answer, or None; the methods of every route on the path).

        The route is set in the scope, so that the metrics count the gate's answers under its
        template like any other (a 405 under the first route on the path)."""
        found, allowed = None, frozenset[str]()
        for route in self.routes:
            match = route.matches(scope)[0]
            if match is Match.NONE:
                continue
            methods = _methods(route)
            allowed |= methods or frozenset()
            if found is None and (methods is None or scope["method"] in methods):
                found = route
            scope.setdefault("route", route)
        if found is not None:
            scope["route"] = found
        return found, allowed

    def _unknown_query(self, scope: Scope) -> str | None:
        """The first query parameter the matched operation does not declare (in the OpenAPI document),
        or None. A misspelt filter is refused instead of silently listing everything."""
        if not scope.get("query_string"):
            return None
        if self._declared is None:
            self._declared = {}
            for path, ops in scope["app"].openapi().get("paths", {}).items():
                for method, op in ops.items():
                    self._declared[(method.upper(), path)] = {
                        p["name"] for p in op.get("parameters", []) if p.get("in") == "query"}
        route = scope.get("route")
        allowed = self._declared.get((scope["method"], getattr(route, "path_format", None)))
        if allowed is None:
            return None
        names = {k for k, _ in parse_qsl(scope["query_string"].decode("latin-1"), keep_blank_values=True)}
        return next(iter(sorted(names - allowed)), None)

    def _needs_key(self, path: str) -> bool:
        return path.startswith(AUTH_PREFIXES) and path.rstrip("/") not in PUBLIC_PATHS

    def _limit(self, method: str, path: str, ctype: str) -> int:
        if ctype.startswith("multipart/") and any(m == method and p.match(path) for m, p in UPLOAD_ROUTES):
            return self.upload_limit
        return self.json_limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path, method = scope["path"], scope["method"]
        route, allowed = self._route(scope)
        if route is None:
            if allowed:
                await send_error(send, 405, f"{method} is not allowed on {path}",
                                 headers={"Allow": ", ".join(sorted(allowed))})
            else:  # the app's 404 (or its redirect to the path with/without a slash): no body read
                await self.app(scope, receive, send)
            return
        if sum(name == b"x-api-key" for name, _ in scope["headers"]) > 1:
            # which one would count is the server's accident (dict() below keeps the last, Starlette the first)
            await send_error(send, 400, "more than one X-API-Key header", [FieldError("X-API-Key", "sent more than once")],
                             close=True)
            return
        headers = dict(scope["headers"])
        if self._needs_key(path) and method != "OPTIONS":
            key = headers.get(b"x-api-key", b"").decode("latin-1")
            if not key:
                await send_error(send, 401, MISSING_KEY)
                return
            remembered = getattr(self.authenticate, "remembered", None)  # app/api/key_cache.py: no thread hop
            try:
                principal = (remembered(key) if remembered else None) or await run_in_threadpool(self.authenticate, key)
            except KeyRefused as exc:
                await send_error(send, 401, str(exc))
                return
            scope.setdefault("state", {})[STATE_KEY] = principal
            if (unknown := self._unknown_query(scope)) is not None:
                field = unknown or "(empty name)"
                await send_error(send, 422, f"{field}: unknown query parameter",
                                 [FieldError(field, "unknown query parameter")])
                return
        if sum(name == b"content-type" for name, _ in scope["headers"]) > 1:
            # The gate and the app must read the same type: two would let one see multipart, the other JSON.
            await send_error(send, 400, "more than one Content-Type header", close=True)
            return
        ctype = headers.get(b"content-type", b"").decode("latin-1").lower()
        limit = self._limit(method, path, ctype)
        declared = headers.get(b"content-length")
        if declared is not None:
            try:
                size = int(declared)
            except ValueError:
                await send_error(send, 400, "Content-Length is not a number", close=True)
                return
            if size > limit:
                await send_error(send, 413, f"request body of {size} bytes is larger than the limit of {limit} bytes",
                                 close=True)
                return
        tracked = TrackedSend(send)
        try:
            if _may_be_json(ctype):
                body = await _read_all(receive, limit, self.body_timeout_s)
                reason = (await run_in_threadpool(json_body_problem, body) if len(body) > INLINE_CHECK_BYTES
                          else json_body_problem(body))
                if reason is not None:
                    await send_error(send, 422, f"(body): {reason}", [FieldError("(body)", reason)])
                    return
                await self.app(scope, _replay(body, receive), tracked)
            else:
                await self.app(scope, _counted(receive, limit, self.body_timeout_s), tracked)
        except (BodyTooLarge, BodyTimeout) as exc:
            if tracked.started:
                raise
            await send_error(send, exc.status_code, str(exc.detail), close=True)


def flat_routes(routes: list[Any]) -> list[Any]:
    """The app's routes with included routers opened up (FastAPI nests them)."""
    out = []
    for r in routes:
        inner = getattr(r, "original_router", None)
        out.extend(flat_routes(inner.routes) if inner is not None else [r])
    return out


def _may_be_json(ctype: str) -> bool:
    """Whether a body of this Content-Type may be parsed as JSON somewhere: everything but multipart
    (FastAPI reads application/json and application/*+json; the routes that parse by hand also
    read text/json and a body without a type). Multipart fields holding JSON use `loads_bounded`."""
    return not ctype.split(";", 1)[0].strip().startswith("multipart/")


async def _receive_within(receive: Receive, timeout_s: float | None) -> Message:
    """The next message of a request body; `BodyTimeout` when none came within `timeout_s` (a client
    that stops sending half-way would otherwise hold its connection and buffers for ever)."""
    if timeout_s is None:
        return await receive()
    try:
        async with asyncio.timeout(timeout_s):
            return await receive()
    except TimeoutError:
        raise BodyTimeout(timeout_s) from None


async def _read_all(receive: Receive, limit: int, timeout_s: float | None = None) -> bytes:
    chunks, size = [], 0
    while True:
        message = await _receive_within(receive, timeout_s)
        if message["type"] != "http.request":
            break  # a disconnect: the app sees an empty body and its own receive reports the disconnect
        chunk = message.get("body", b"")
        size += len(chunk)
        if size > limit:
            raise BodyTooLarge(limit)
        chunks.append(chunk)
        if not message.get("more_body", False):
            break
    return b"".join(chunks)


def _replay(body: bytes, receive: Receive) -> Receive:
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()  # after the body: wait for the disconnect, as a server's receive does

    return replay


def _counted(receive: Receive, limit: int, timeout_s: float | None = None) -> Receive:
    received, finished = 0, False

    async def counted() -> Message:
        nonlocal received, finished
        if finished:  # after the body: the app waits for the disconnect, which may take any time
            return await receive()
        message = await _receive_within(receive, timeout_s)
        finished = message["type"] != "http.request" or not message.get("more_body", False)
        if message["type"] == "http.request":
            received += len(message.get("body", b""))
            if received > limit:
                raise BodyTooLarge(limit)
        return message

    return counted

