"""One error shape for every failure: RFC 9457 problem details (`application/problem+json`) with the
field list kept as an extension member: {"type", "title", "status", "detail", "errors": [{"field", "reason"}]}.

Request-validation errors go through `app.control.geometry.field_errors_from_pydantic`, the same
function the CLI uses, so a REST client reads the CLI's field paths and reasons.
"""

from __future__ import annotations

import json
import logging
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from sqlalchemy.exc import IntegrityError
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.control.geometry import FieldError, GeometryError, field_errors_from_pydantic

log = logging.getLogger("refit.api")


class ErrorItem(BaseModel):
    field: str = Field(description="Dotted path of the offending field, e.g. section.vertices_mm.")
    reason: str


PROBLEM_JSON = "application/problem+json"
#: Sent with every 401 (RFC 9110 section 11.6.1): the scheme is an API key in the X-API-Key header.
WWW_AUTHENTICATE = {"WWW-Authenticate": 'ApiKey realm="refit", header="X-API-Key"'}


class ErrorBody(BaseModel):
    """Every 4xx and 5xx answer (RFC 9457 problem details, media type application/problem+json)."""

    type: str = Field("about:blank", description="A URI for the problem type; about:blank: the status says it all.")
    title: str = Field("", description="The HTTP status phrase.")
    status: int = Field(0, description="The HTTP status code, repeated.")
    detail: str = Field(description="A readable message.")
    errors: list[ErrorItem] = Field(default_factory=list, description="One entry per bad field (may be empty).")

    model_config = {"json_schema_extra": {"examples": [{"type": "about:blank", "title": "Unprocessable Content", "status": 422, "detail": "section.vertices_mm: the polygon has zero area", "errors": [{"field": "section.vertices_mm", "reason": "the polygon has zero area"}]}]}}


class ApiError(Exception):
    """Raised anywhere below a route; rendered as `ErrorBody` with its status."""

    def __init__(self, status: int, detail: str, errors: list[FieldError] | None = None, headers: dict[str, str] | None = None):
        self.status = status
        self.detail = detail
        self.errors = errors or []
        self.headers = headers
        super().__init__(detail)


def field_error(status: int, field: str, reason: str) -> ApiError:
    return ApiError(status, f"{field}: {reason}", [FieldError(field, reason)])


class BodyTooLarge(StarletteHTTPException):
    """Raised while the body streams in, as soon as it passes the limit."""

    def __init__(self, limit: int):
        super().__init__(413, f"request body larger than {limit} bytes")


class BodyTimeout(StarletteHTTPException):
    """Raised while the body streams in, when its next part does not come within the timeout."""

    def __init__(self, timeout_s: float):
        super().__init__(408, f"no part of the request body came within {timeout_s:g} s")


def problem(status: int, detail: str, errors: list[FieldError] | None = None) -> dict[str, Any]:
    """The problem-details body."""
    try:
        title = HTTPStatus(status).phrase
    except ValueError:
        title = ""
    return {"type": "about:blank", "title": title, "status": status, "detail": detail,
            "errors": [{"field": e.field, "reason": e.reason} for e in errors or []]}


def error_response(status: int, detail: str, errors: list[FieldError] | None = None, headers: dict[str, str] | None = None) -> JSONResponse:
    if status == 401:
        headers = {**WWW_AUTHENTICATE, **(headers or {})}
    return JSONResponse(problem(status, detail, errors), status_code=status, headers=headers, media_type=PROBLEM_JSON)


async def send_error(send, status: int, detail: str, errors: list[FieldError] | None = None,  # noqa: ANN001
                     close: bool = False, headers: dict[str, str] | None = None) -> None:
    """The same answer from pure ASGI middleware (before the app, or instead of it); `headers` are
    added (a 405's Allow)."""
    body = json.dumps(problem(status, detail, errors)).encode()
    extra = {**(WWW_AUTHENTICATE if status == 401 else {}), **(headers or {})}
    headers_out = [(b"content-type", PROBLEM_JSON.encode()), (b"content-length", str(len(body)).encode())]
    headers_out += [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in extra.items()]
    if close:
        headers_out.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": status, "headers": headers_out})
    await send({"type": "http.response.body", "body": body})


class _ErrorList:
    """Lets `field_errors_from_pydantic` read FastAPI's error list like a pydantic ValidationError."""

    def __init__(self, errors: list[dict[str, Any]]):
        self._errors = errors

    def errors(self, include_url: bool = False) -> list[dict[str, Any]]:
        return self._errors


def request_field_errors(errors: list[dict[str, Any]]) -> list[FieldError]:
    out: list[FieldError] = []
    for err in errors:
        loc = tuple(err.get("loc", ()))
        if err.get("type") == "json_invalid":
            out.append(FieldError("(body)", f"not valid JSON ({err.get('ctx', {}).get('error', err['msg'])})"))
            continue
        # Drop the location kind (body, query, path, header): the field's own path is what users know.
        prefix = loc[:1] if loc and loc[0] in ("body", "query", "path", "header", "cookie") else ()
        fe = field_errors_from_pydantic(_ErrorList([err]), prefix=prefix)  # type: ignore[arg-type]
        out.extend(fe)
    return out


#: What a foreign key or unique constraint that refused a write is called: PostgreSQL's SQLSTATE
#: (foreign_key_violation, unique_violation) and SQLite's extended result codes.
CONFLICT_SQLSTATES = frozenset({"23503", "23505"})
CONFLICT_SQLITE_CODES = frozenset({"SQLITE_CONSTRAINT_FOREIGNKEY", "SQLITE_CONSTRAINT_UNIQUE", "SQLITE_CONSTRAINT_PRIMARYKEY"})


def is_conflict(exc: IntegrityError) -> bool:
    """Whether the database refused a write because of another request: a row this one refers to was
    deleted, or the same unique value was written first, between this request's checks and its commit
    (its transaction is rolled back, so it changed nothing, and it may be retried: a 409)."""
    orig = exc.orig
    return (getattr(orig, "sqlstate", None) in CONFLICT_SQLSTATES
            or getattr(orig, "sqlite_errorname", None) in CONFLICT_SQLITE_CODES)


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc.status, exc.detail, exc.errors, exc.headers)

    @app.exception_handler(GeometryError)
    async def _geometry_error(_: Request, exc: GeometryError) -> JSONResponse:
        return error_response(422, str(exc), exc.errors)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = request_field_errors(list(exc.errors()))
        return error_response(422, "; ".join(str(e) for e in errors) or "invalid request", errors)

    @app.exception_handler(IntegrityError)
    async def _integrity_error(request: Request, exc: IntegrityError) -> JSONResponse:
        if not is_conflict(exc):  # NOT NULL, CHECK, a trigger: a fault of the server, not of the request
            return await _unexpected(request, exc)
        log.info("conflict on %s %s: %s", request.method, request.url.path, exc.orig)
        return error_response(409, "conflict: a concurrent request deleted a row this request refers to, or wrote "
                                   "the same unique value first; nothing was changed")

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        return error_response(exc.status_code, str(exc.detail), headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_response(500, f"internal error ({type(exc).__name__}); the request changed nothing")

    app.add_middleware(UnexpectedErrors)


class TrackedSend:
    """An ASGI `send` that remembers whether the response has started: until then a middleware may
    still answer with an error of its own, after that only re-raising is left."""

    def __init__(self, send) -> None:  # noqa: ANN001
        self._send = send
        self.started = False

    async def __call__(self, message) -> None:  # noqa: ANN001
        if message["type"] == "http.response.start":
            self.started = True
        await self._send(message)


class UnexpectedErrors:
    """Answer an unexpected exception with the JSON 500 *inside* the app.

    Starlette's outermost error middleware would send the same answer but then re-raise, and the
    server closes the keep-alive connection under the client's next request (a reset the client
    cannot tell from a network fault). Exceptions after the response started still propagate.
    """

    def __init__(self, app) -> None:  # noqa: ANN001
        self.app = app

    async def __call__(self, scope, receive, send) -> None:  # noqa: ANN001
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        tracked = TrackedSend(send)
        try:
            await self.app(scope, receive, tracked)
        except Exception as exc:
            if tracked.started:
                raise
            log.exception("unhandled error on %s %s", scope.get("method"), scope.get("path"))
            response = error_response(500, f"internal error ({type(exc).__name__}); the request changed nothing")
            await response(scope, receive, send)
