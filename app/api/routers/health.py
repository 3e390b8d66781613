"""/api/v1/health (no auth) and /api/v1/metrics (Prometheus text format, no auth, as scrapers expect)."""

from __future__ import annotations

import logging

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.concurrency import run_in_threadpool

from app.api.routers import API_PREFIX
from app.api.schemas import Health
from app.registry.keys import KeyRefused

router = APIRouter(prefix=API_PREFIX, tags=["service"])
log = logging.getLogger("refit.api")


@router.get("/health", response_model=Health, response_model_exclude_none=True,
            responses={503: {"model": Health, "description": "Database or store unreachable."}})
def health(request: Request) -> JSONResponse:
    """200 when the database answers and the artefact store is writable, 503 otherwise.

    Anyone sees ok/fail per component; a valid key (any scope) also sees why a component failed.
    Paths and exception text are never shown without one.
    """
    state = request.app.state
    key = request.headers.get("x-api-key")  # optional (not declared as security: no key is needed)
    out: dict = {"status": "ok", "database": "ok", "store": "ok"}
    details: dict[str, str] = {}
    for part, check in (("database", state.db.ping), ("store", state.store.ping)):
        try:
            check()
        except Exception as exc:  # any driver or file-system error means unavailable
            log.warning("health: %s failed: %s", part, exc)
            out[part] = "fail"
            details[part] = f"{type(exc).__name__}: {exc}"
    ok = not details
    out["status"] = "ok" if ok else "unavailable"
    if details and key and out["database"] == "ok" and _admits(state, key):
        out["details"] = details
    return JSONResponse(out, status_code=200 if ok else 503)


def _admits(state, key: str) -> bool:  # noqa: ANN001 - the app's state
    try:
        state.authenticate(key)
    except KeyRefused:
        return False
    return True


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"description": "Prometheus text exposition format.", "content": {"text/plain": {"schema": {"type": "string"}}}}},
)
async def metrics(request: Request) -> Response:
    body = await run_in_threadpool(generate_latest, request.app.state.metrics.registry)
    return Response(body, media_type=CONTENT_TYPE_LATEST)
