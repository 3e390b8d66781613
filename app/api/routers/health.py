"""/api/v1/health (no auth) and /api/v1/metrics (Prometheus text format, no auth, as scrapers expect)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.concurrency import run_in_threadpool

from app.api.routers import API_PREFIX
from app.api.schemas import Health

router = APIRouter(prefix=API_PREFIX, tags=["service"])


@router.get("/health", response_model=Health, responses={503: {"model": Health, "description": "Database or store unreachable."}})
def health(request: Request) -> JSONResponse:
    """200 when the database answers and the artefact store is writable, 503 otherwise."""
    state = request.app.state
    out = {"status": "ok", "database": "ok", "store": "ok"}
    try:
        state.db.ping()
    except Exception as exc:  # any driver error means unreachable
        out["database"] = f"unreachable: {type(exc).__name__}"
    try:
        state.store.ping()
    except Exception as exc:
        out["store"] = f"unavailable: {exc}"
    ok = out["database"] == "ok" and out["store"] == "ok"
    out["status"] = "ok" if ok else "unavailable"
    return JSONResponse(out, status_code=200 if ok else 503)


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"description": "Prometheus text exposition format.", "content": {"text/plain": {"schema": {"type": "string"}}}}},
)
async def metrics(request: Request) -> Response:
    body = await run_in_threadpool(generate_latest, request.app.state.metrics.registry)
    return Response(body, media_type=CONTENT_TYPE_LATEST)
