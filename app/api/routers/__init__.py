"""One router per resource. `responses(...)` documents the error answers a route can give."""

from __future__ import annotations

from typing import Any

from app.api.errors import PROBLEM_JSON, ErrorBody

#: Every resource lives under this prefix (the dashboard of step 7 takes `/`).
API_PREFIX = "/api/v1"

_REASONS = {
    400: "The body could not be decoded at all (e.g. not UTF-8).",
    401: "No API key, or an unknown or revoked one.",
    403: "The key's scope is too small.",
    404: "No such resource.",
    409: "Conflicts with the registry's state (or an Idempotency-Key reused with another body).",
    413: "The request body is over the size limit.",
    415: "The body is neither JSON nor multipart/form-data.",
    422: "A field is invalid; `errors` names each one with the reason.",
    429: "This API key is at its quota (of jobs, or of open event streams); the Retry-After header says when to try again.",
    500: "An internal error; nothing was stored.",
    503: "The service is full for now (the job queue, the event streams or the CAD workers); the Retry-After header says when to try again.",
}


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI entries for the given error statuses, plus the ones every authenticated route can give."""
    out: dict[int | str, dict[str, Any]] = {}
    for code in sorted({400, 401, 403, 422, 413, *codes}):
        out[code] = {"model": ErrorBody, "description": _REASONS[code],
                     "content": {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}}
        if code == 401:
            out[code]["headers"] = {"WWW-Authenticate": {"schema": {"type": "string"},
                                                         "description": 'ApiKey realm="refit", header="X-API-Key"'}}
        if code in (429, 503):
            out[code]["headers"] = {"Retry-After": {"schema": {"type": "integer", "minimum": 1},
                                                    "description": "Seconds to wait before trying again."}}
    return out
