"""/api/v1/reconfigurations: reconfiguration jobs. The API only creates them; workers run them."""

from __future__ import annotations

import logging
import math
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.api.deps import DispatcherDep, IdempotencyDep, PageDep, PathId, QueryId, ReadKey, SessionDep, SettingsDep
from app.api.errors import ApiError, field_error
from app.api.idempotency import body_hash
from app.api.job_admission import admit_job
from app.api.pagination import paginate
from app.api.routers import API_PREFIX, responses
from app.api.schemas import MAX_GAIN, MAX_SOURCES, MIN_GAIN, JobOut, Page, ReconfigurationCreate
from app.control.etcl import Gains
from app.control.fpm import COMPONENTS
from app.registry.models import AssemblyObjectRow, Controller, Job

router = APIRouter(prefix=f"{API_PREFIX}/reconfigurations", tags=["reconfigurations"])
log = logging.getLogger("refit.api")


def job_out(job: Job) -> JobOut:
    return JobOut.model_validate(job, from_attributes=True)


def etcl_distance(source_features: dict[str, Any], gains: dict[str, Any], target_features: dict[str, Any]) -> float | None:
    """How far ETCL extrapolates from this source to the target: the sum over x, y, z, alpha, beta of
    |log(plant gain of the source's object / the target's)|, from the objects' stored features (no
    geometry is resolved). None when the source cannot serve as a reference for this target: its stored
    gains are outside what POST /controllers admits ([MIN_GAIN, MAX_GAIN]: a row stored before that
    bound), or its ETCL constant K * g_source or prediction K * g_source / g_target is not a positive
    finite number (a gain of 1e308 overflows them, and one such source failed every job that took it)."""
    try:
        k = Gains.from_dict(gains).as_dict()
        if not all(MIN_GAIN <= v <= MAX_GAIN for v in k.values()):
            return None
        g_src, g_tgt = source_features["plant_gain"], target_features["plant_gain"]
        distance = 0.0
        for c in COMPONENTS:
            ratio = float(g_src[c]) / float(g_tgt[c])
            constant, prediction = k[c] * float(g_src[c]), k[c] * ratio
            if not all(math.isfinite(v) and v > 0 for v in (ratio, constant, prediction)):
                return None
            distance += abs(math.log(ratio))
    except (KeyError, TypeError, ValueError, ZeroDivisionError, OverflowError):
        return None
    return distance


def _source_rows(session: Session, *conditions: Any) -> list[tuple[int, str, dict, dict]]:
    """(id, kind, gains, object features) of the controllers that meet `conditions`; no metrics read."""
    return list(session.execute(
        select(Controller.id, Controller.kind, Controller.gains, AssemblyObjectRow.features)
        .join(AssemblyObjectRow, AssemblyObjectRow.id == Controller.object_id).where(*conditions)).all())


def default_sources(session: Session, target_features: dict[str, Any]) -> list[int]:
    """The registry's source controllers nearest the target by `etcl_distance`, at most MAX_SOURCES, in id
    order; those that cannot serve as a reference for it are left out."""
    near = []
    for cid, _, gains, features in _source_rows(session, Controller.kind == "source"):
        distance = etcl_distance(features, gains, target_features)
        if distance is not None:
            near.append((distance, cid))
    if not near:
        raise field_error(409, "source_controller_ids", "no source controller registered can serve as a reference "
                          f"for this target (none, or none with gains within [{MIN_GAIN:g}, {MAX_GAIN:g}] that give a "
                          "finite ETCL prediction)")
    return sorted(cid for _, cid in sorted(near)[:MAX_SOURCES])


def named_sources(session: Session, ids: list[int], target_features: dict[str, Any]) -> list[int]:
    """The sources the request names, each checked: it exists, is a source, and can serve as a reference."""
    sources = list(dict.fromkeys(ids))
    found = {cid: (kind, gains, features) for cid, kind, gains, features in
             _source_rows(session, Controller.id.in_(sources))}
    for cid in sources:
        field = f"source_controller_ids.{ids.index(cid)}"
        if cid not in found:
            raise field_error(404, field, f"no controller with id {cid}")
        kind, gains, features = found[cid]
        if kind != "source":
            raise field_error(409, field, f"controller {cid} is {kind}, not a source")
        if etcl_distance(features, gains, target_features) is None:
            raise field_error(409, field, f"controller {cid} cannot serve as a reference for this target: its stored "
                              f"gains are outside [{MIN_GAIN:g}, {MAX_GAIN:g}] or give no finite ETCL prediction")
    return sources


@router.post("", status_code=202, response_model=JobOut, responses=responses(404, 409, 429, 503))
def create_reconfiguration(
    spec: ReconfigurationCreate, session: SessionDep, idem: IdempotencyDep, dispatcher: DispatcherDep,
    settings: SettingsDep,
) -> JSONResponse:
    """Queue a reconfiguration of the target object from source controllers (202, state `queued`).

    Each API key may have `REFIT_JOB_QUOTA_PER_KEY` queued or running jobs (429 with Retry-After
    above), and the queue holds at most `REFIT_JOB_QUEUE_MAX` jobs (503 with Retry-After above).
    An id that names nothing (`target_object_id`, `source_controller_ids.N`) is a 404 naming the field; a
    named controller that is not a usable source, or no usable source at all, a 409 naming it."""
    h = body_hash(spec.model_dump(mode="json"))
    if (replayed := idem.replay(session, h)) is not None:
        return replayed
    target = session.get(AssemblyObjectRow, spec.target_object_id)
    if target is None:
        raise field_error(404, "target_object_id", f"no object with id {spec.target_object_id}")
    if spec.source_controller_ids is None:
        sources = default_sources(session, target.features)
    else:
        sources = named_sources(session, spec.source_controller_ids, target.features)
    params = {**spec.model_dump(mode="json"), "source_controller_ids": sources}
    admit_job(session, settings, idem.api_key_id)
    job = Job(kind="reconfigure", state="queued", stage=None, progress=0.0, target_object_id=spec.target_object_id,
              params=params, idempotency_key=idem.key, api_key_id=idem.api_key_id)
    session.add(job)
    session.flush()
    body = job_out(job).model_dump(mode="json")
    idem.record(session, h, 202, body)
    if (replayed := idem.commit(session, h)) is not None:
        return replayed
    dispatch_new_job(dispatcher, job.id)
    return JSONResponse(body, status_code=202, headers=idem.headers(body))


def dispatch_new_job(dispatcher, job_id: int) -> None:  # noqa: ANN001 - a JobDispatcher
    """Hand a committed job to the workers; a failed dispatch leaves it queued for the dispatcher's retry
    and the reaper."""
    try:
        dispatcher.dispatch(job_id)
    except Exception:  # noqa: BLE001
        log.exception("dispatch of job %s failed; it stays queued", job_id)


@router.get("", response_model=Page[JobOut], responses=responses())
def list_reconfigurations(
    session: SessionDep,
    _: ReadKey,
    page: PageDep,
    state: Annotated[Literal["queued", "running", "succeeded", "failed", "cancelled"] | None, Query()] = None,
    target_object_id: QueryId = None,
) -> Page[JobOut]:
    stmt = select(Job).where(Job.kind == "reconfigure")
    if state is not None:
        stmt = stmt.where(Job.state == state)
    if target_object_id is not None:
        stmt = stmt.where(Job.target_object_id == target_object_id)
    rows, nxt = paginate(session, stmt, Job.id, page.limit, page.cursor)
    return Page[JobOut](items=[job_out(j) for j in rows], next_cursor=nxt)


@router.get("/{job_id}", response_model=JobOut, responses=responses(404))
def get_reconfiguration(job_id: PathId, session: SessionDep, _: ReadKey) -> JobOut:
    job = session.get(Job, job_id)
    if job is None or job.kind != "reconfigure":
        raise ApiError(404, f"no reconfiguration with id {job_id}")
    return job_out(job)
