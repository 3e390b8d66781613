"""/api/v1/workers: the worker processes that are alive (or were, within a day), read scope."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import ReadKey, SessionDep, SettingsDep
from app.api.routers import API_PREFIX, responses
from app.api.schemas import Workers
from app.pipeline.presence import workers

router = APIRouter(prefix=f"{API_PREFIX}/workers", tags=["service"])


@router.get("", response_model=Workers, responses=responses())
def list_workers(session: SessionDep, settings: SettingsDep, _: ReadKey) -> Workers:
    """Each worker writes its row every reaper round; one not seen for `stale_after_s` is listed as not alive."""
    items = workers(session, settings.worker_stale_s)
    return Workers(alive=sum(w["alive"] for w in items), stale_after_s=settings.worker_stale_s, items=items)
