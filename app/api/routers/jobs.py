"""Job control that the pipeline (step 5) and the bundle (step 6) add to the registry:

- `GET  /api/v1/reconfigurations/{id}/events`: server-sent events, one `job` event (the job as JSON,
  the same shape as `GET /reconfigurations/{id}`) whenever it changes, ending when it is finished;
- `POST /api/v1/reconfigurations/{id}/cancel`: ask the job to stop at its next episode;
- `POST /api/v1/controllers/{id}/train`: train a source controller's agent as a job;
- `GET  /api/v1/controllers/{id}/artefact`: a reconfigured controller's deployable bundle;
- `GET  /api/v1/jobs/{id}`: any job (reconfiguration or training).
"""

from __future__ import annotations

import asyncio
import base64
import json
from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import JSONResponse, Response, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from app.api.deps import DispatcherDep, IdempotencyDep, PathId, ReadKey, SessionDep, StoreDep, WriteKey
from app.api.errors import ApiError
from app.api.idempotency import body_hash
from app.api.routers import API_PREFIX, responses
from app.api.routers.reconfigurations import job_out
from app.api.schemas import JobOut
from app.pipeline.jobs import TERMINAL_STATES
from app.registry.models import Controller, Job
from app.registry.store import ArtefactCorrupted, ArtefactNotFound

router = APIRouter(prefix=API_PREFIX, tags=["jobs"])
#: how often the event stream looks at the job row
POLL_S = 0.5


class TrainRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"episodes": 120, "seed": 0}]})
    episodes: int = Field(120, ge=2, le=100_000)
    seed: int = Field(0, ge=0, le=2**31 - 1)
    eval_starts: int = Field(100, ge=1, le=1000, description="Seeded starts of the final evaluation.")


def _job(session, job_id: int) -> Job:
    job = session.get(Job, job_id)
    if job is None:
        raise ApiError(404, f"no job with id {job_id}")
    return job


@router.get("/jobs/{job_id}", response_model=JobOut, responses=responses(404))
def get_job(job_id: PathId, session: SessionDep, _: ReadKey) -> JobOut:
    """Any job, reconfiguration or training."""
    return job_out(_job(session, job_id))


@router.post("/reconfigurations/{job_id}/cancel", response_model=JobOut, status_code=202, responses=responses(404, 409))
def cancel_job(job_id: PathId, session: SessionDep, _: WriteKey) -> JobOut:
    """Ask the job to stop at its next episode (queued jobs stop at once)."""
    job = _job(session, job_id)
    if job.state in TERMINAL_STATES:
        raise ApiError(409, f"job {job_id} is already {job.state}")
    job.cancel_requested = True
    if job.state == "queued" and job.lease_owner is None:
        job.state = "cancelled"
        job.message = "cancelled by the client"
    session.commit()
    return job_out(job)


@router.get("/reconfigurations/{job_id}/events", responses=responses(404),
            response_class=StreamingResponse,
            openapi_extra={"responses": {"200": {"content": {"text/event-stream": {"schema": {"type": "string"}}}}}})
async def job_events(
    job_id: PathId,
    request: Request,
    session: SessionDep,
    _: ReadKey,
    max_seconds: Annotated[float, Query(gt=0, le=86_400, description="Close the stream after this long.")] = 3600.0,
) -> StreamingResponse:
    """Server-sent events: a `job` event with the whole job whenever it changes, until it is finished."""
    _job(session, job_id)
    db = request.app.state.db

    def snapshot() -> dict:
        with db.session() as s:
            return job_out(_job(s, job_id)).model_dump(mode="json")

    async def stream():
        last = None
        loop = asyncio.get_running_loop()
        deadline = loop.time() + max_seconds
        yield "retry: 2000\n\n"
        while loop.time() < deadline:
            if await request.is_disconnected():
                return
            data = await run_in_threadpool(snapshot)
            text = json.dumps(data, sort_keys=True)
            if text != last:
                last = text
                yield f"event: job\nid: {data['updated_at']}\ndata: {text}\n\n"
            else:
                yield ": keep-alive\n\n"
            if data["state"] in TERMINAL_STATES:
                return
            await asyncio.sleep(POLL_S)

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


@router.post("/controllers/{controller_id}/train", response_model=JobOut, status_code=202, responses=responses(404, 409, 422))
def train_controller(
    controller_id: PathId, spec: TrainRequest, session: SessionDep, idem: IdempotencyDep, dispatcher: DispatcherDep
) -> JSONResponse:
    """Train (or retrain) a source controller's agent with DDPG as a job; 202 with the job."""
    c = session.get(Controller, controller_id)
    if c is None:
        raise ApiError(404, f"no controller with id {controller_id}")
    if c.kind != "source":
        raise ApiError(409, f"controller {controller_id} is {c.kind}; only source controllers are trained")
    payload = {"controller_id": controller_id, **spec.model_dump(mode="json")}
    h = body_hash(payload)
    if (replayed := idem.replay(session, h)) is not None:
        return replayed
    job = Job(kind="train", state="queued", progress=0.0, target_object_id=c.object_id, params=payload,
              idempotency_key=idem.key)
    session.add(job)
    session.flush()
    body = job_out(job).model_dump(mode="json")
    idem.record(session, h, 202, body)
    session.commit()
    try:
        dispatcher.dispatch(job.id)
    except Exception:  # noqa: BLE001 - committed and queued: the reaper sends it again
        pass
    return JSONResponse(body, status_code=202, headers={"Location": f"{API_PREFIX}/jobs/{job.id}"})


@router.get("/controllers/{controller_id}/artefact", responses={**responses(404), 200: {"content": {"application/zip": {}}}},
            response_class=Response)
def download_artefact(controller_id: PathId, session: SessionDep, store: StoreDep, _: ReadKey) -> Response:
    """The deployable bundle (zip) of a reconfigured controller; sha256 in the ETag and the Digest header."""
    c = session.get(Controller, controller_id)
    if c is None:
        raise ApiError(404, f"no controller with id {controller_id}")
    if c.bundle_digest is None:
        raise ApiError(404, f"controller {controller_id} has no bundle (only reconfigured controllers do)")
    try:
        data = store.get(c.bundle_digest)
    except ArtefactNotFound:
        raise ApiError(500, f"bundle {c.bundle_digest} is registered but missing from the store") from None
    except ArtefactCorrupted as exc:
        raise ApiError(500, str(exc)) from None
    return Response(data, media_type="application/zip", headers={
        "ETag": f'"{c.bundle_digest}"',
        "Digest": "sha-256=" + base64.b64encode(bytes.fromhex(c.bundle_digest)).decode(),
        "X-Content-SHA256": c.bundle_digest,
        "Content-Disposition": f'attachment; filename="controller-{controller_id}.zip"',
    })
