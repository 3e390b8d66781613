"""Job control that the pipeline (step 5) and the bundle (step 6) add to the registry:

- `GET  /api/v1/reconfigurations/{id}/events`: server-sent events, one `job` event (the job as JSON,
  the same shape as `GET /reconfigurations/{id}`) whenever it changes, ending when it is finished
  (or with an `end` event when the key is revoked or expires, or `max_seconds` is reached);
- `POST /api/v1/reconfigurations/{id}/cancel`: ask the job to stop at its next episode;
- `POST /api/v1/controllers/{id}/train`: train a source controller's agent as a job;
- `GET  /api/v1/controllers/{id}/artefact`: a reconfigured controller's deployable bundle;
- `GET  /api/v1/jobs/{id}`: any job (reconfiguration or training).
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi.responses import JSONResponse, Response
from fastapi.sse import EventSourceResponse, ServerSentEvent
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from app.api.deps import DispatcherDep, IdempotencyDep, PathId, ReadKey, SessionDep, StoreDep, WriteKey
from app.api.errors import ApiError
from app.api.idempotency import body_hash
from app.api.routers import API_PREFIX, responses
from app.api.routers.controllers import _DOWNLOAD, artefact_response
from app.api.routers.reconfigurations import dispatch_new_job, job_out
from app.api.schemas import JobOut
from app.pipeline.jobs import TERMINAL_STATES, request_cancel
from app.registry.keys import check_key_id
from app.registry.models import Controller, Job

router = APIRouter(prefix=API_PREFIX, tags=["jobs"])
#: how often the event stream looks at the job row (and at its key)
POLL_S = 0.5
#: the longest an event stream stays open; a client that follows a longer job reconnects
MAX_STREAM_S = 3600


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
    if not request_cancel(session, job_id):
        job = _job(session, job_id)
        raise ApiError(409, f"job {job_id} is already {job.state}")
    return job_out(session.get(Job, job_id, populate_existing=True))


def _snapshot(request: Request, job_id: int) -> dict:
    """The job as JSON, read in a session of its own that is closed again at once."""
    with request.app.state.db.session() as s:
        return job_out(_job(s, job_id)).model_dump(mode="json")


def _poll(request: Request, job_id: int, key_id: int) -> tuple[dict, str | None]:
    """The job as JSON, and why the stream's key no longer admits it (None while it does): one session."""
    with request.app.state.db.session() as s:
        return job_out(_job(s, job_id)).model_dump(mode="json"), check_key_id(s, key_id)


async def _first_snapshot(job_id: PathId, request: Request) -> dict:
    return await run_in_threadpool(_snapshot, request, job_id)  # the 404 comes before the stream starts


def _end(reason: str) -> ServerSentEvent:
    return ServerSentEvent(event="end", raw_data=json.dumps({"reason": reason}))


@router.get("/reconfigurations/{job_id}/events", responses=responses(404), response_class=EventSourceResponse)
async def job_events(
    job_id: PathId,
    request: Request,
    principal: ReadKey,
    first: Annotated[dict, Depends(_first_snapshot)],
    max_seconds: Annotated[float, Query(
        gt=0, le=MAX_STREAM_S, description=f"Close the stream after this long (at most {MAX_STREAM_S} s: reconnect to go on)."
    )] = 600.0,
) -> AsyncIterator[ServerSentEvent]:
    """Server-sent events: a `job` event with the whole job whenever it changes, until it is finished.

    No database session is held while the stream is open: each look at the job (every 0.5 s) takes a
    connection for one query and gives it back, so open dashboards do not exhaust the pool. Each look
    also checks the key again: once it is revoked or expired, an `end` event says so and the stream
    closes (so does reaching `max_seconds`, with its own `end` event). FastAPI sends a keep-alive
    comment while nothing changes.
    """
    loop = asyncio.get_running_loop()
    deadline = loop.time() + max_seconds
    last, data = None, first
    while True:
        text = json.dumps(data, sort_keys=True)
        if text != last:
            last = text
            yield ServerSentEvent(event="job", id=data["updated_at"], raw_data=text, retry=2000)
        if data["state"] in TERMINAL_STATES or await request.is_disconnected():
            return
        if loop.time() >= deadline:
            yield _end(f"max_seconds ({max_seconds:g} s) reached; reconnect to follow the job further")
            return
        await asyncio.sleep(POLL_S)
        data, refused = await run_in_threadpool(_poll, request, job_id, principal.key_id)
        if refused is not None:
            yield _end(refused)
            return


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
    if (replayed := idem.commit(session, h)) is not None:  # 16 racing requests with one key: one job
        return replayed
    dispatch_new_job(dispatcher, job.id)
    return JSONResponse(body, status_code=202, headers=idem.headers(body))


@router.get("/controllers/{controller_id}/artefact", responses={**responses(404), **_DOWNLOAD}, response_class=Response)
def download_artefact(
    controller_id: PathId, session: SessionDep, store: StoreDep, _: ReadKey,
    if_none_match: Annotated[str | None, Header(alias="If-None-Match", max_length=200)] = None,
) -> Response:
    """The deployable bundle (zip) of a reconfigured controller, streamed; sha256 in the ETag and the
    Digest header; Range requests are answered (206)."""
    c = session.get(Controller, controller_id)
    if c is None:
        raise ApiError(404, f"no controller with id {controller_id}")
    if c.bundle_digest is None:
        raise ApiError(404, f"controller {controller_id} has no bundle (only reconfigured controllers do)")
    return artefact_response(store, c.bundle_digest, "application/zip", f"controller-{controller_id}.zip", if_none_match,
                             {"X-Content-SHA256": c.bundle_digest})
