"""Job control that the pipeline (step 5) and the bundle (step 6) add to the registry:

- `GET  /api/v1/reconfigurations/{id}/events`: server-sent events, one `job` event (the job as JSON,
  the same shape as `GET /reconfigurations/{id}`) whenever it changes, ending when it is finished
  (or with an `end` event when the key is revoked or expires, or `max_seconds` is reached);
- `POST /api/v1/reconfigurations/{id}/cancel`: ask the job to stop (a running stage stops within about a
  second: at its next episode, generation or evaluation batch);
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

from app.api.deps import DispatcherDep, IdempotencyDep, PathId, ReadKey, SessionDep, SettingsDep, StoreDep, WriteKey
from app.api.errors import ApiError
from app.api.idempotency import body_hash
from app.api.job_admission import admit_job
from app.api.job_events import Subscription, hub_for
from app.api.routers import API_PREFIX, responses
from app.api.routers.controllers import _DOWNLOAD, artefact_response
from app.api.routers.reconfigurations import dispatch_new_job, job_out
from app.api.schemas import JobOut
from app.pipeline.jobs import TERMINAL_STATES, request_cancel
from app.registry.models import Controller, Job

router = APIRouter(prefix=API_PREFIX, tags=["jobs"])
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
    """Ask the job to stop: a queued job stops at once, a running one within about a second (its stage
    looks at the request after every episode, generation and evaluation batch)."""
    if not request_cancel(session, job_id):
        job = _job(session, job_id)
        raise ApiError(409, f"job {job_id} is already {job.state}")
    return job_out(session.get(Job, job_id, populate_existing=True))


def _snapshot(request: Request, job_id: int) -> dict:
    """The job as JSON, read in a session of its own that is closed again at once."""
    with request.app.state.db.session() as s:
        return job_out(_job(s, job_id)).model_dump(mode="json")


async def _stream_slot(job_id: PathId, request: Request, principal: ReadKey) -> AsyncIterator[tuple[Subscription, dict]]:
    """A slot among the process's streams (429/503 when the key's or the process's are taken), then the
    job's first snapshot (404 before the stream starts); the slot is given back when the stream ends."""
    hub = hub_for(request.app, request.app.state.settings)
    sub = hub.subscribe(job_id, principal.key_id)
    try:
        yield sub, await run_in_threadpool(_snapshot, request, job_id)
    finally:
        hub.unsubscribe(sub)


def _end(reason: str) -> ServerSentEvent:
    return ServerSentEvent(event="end", raw_data=json.dumps({"reason": reason}))


@router.get("/reconfigurations/{job_id}/events", responses=responses(404, 429, 503), response_class=EventSourceResponse)
async def job_events(
    job_id: PathId,
    stream: Annotated[tuple[Subscription, dict], Depends(_stream_slot)],
    max_seconds: Annotated[float, Query(
        gt=0, le=MAX_STREAM_S, description=f"Close the stream after this long (at most {MAX_STREAM_S} s: reconnect to go on)."
    )] = 600.0,
) -> AsyncIterator[ServerSentEvent]:
    """Server-sent events: a `job` event with the whole job whenever it changes, until it is finished.

    The API's one event poller (app/api/job_events.py) looks at every open stream's job and key together,
    every `REFIT_EVENT_POLL_S` (0.5 s): an open stream holds no database session and costs no query of
    its own. Once its key is revoked or expired, an `end` event says so and the stream closes (so does
    reaching `max_seconds`, with its own `end` event). FastAPI sends a keep-alive comment while nothing
    changes. Each key may hold `REFIT_EVENT_STREAMS_PER_KEY` open streams (429 with Retry-After above),
    the process `REFIT_EVENT_STREAMS_MAX` (503 with Retry-After above): the dashboard then polls the job.
    """
    sub, data = stream
    loop = asyncio.get_running_loop()
    deadline = loop.time() + max_seconds
    last = None
    while True:
        text = json.dumps(data, sort_keys=True)
        if text != last:
            last = text
            yield ServerSentEvent(event="job", id=data["updated_at"], raw_data=text, retry=2000)
        if data["state"] in TERMINAL_STATES:
            return
        remaining = deadline - loop.time()
        if remaining <= 0:
            yield _end(f"max_seconds ({max_seconds:g} s) reached; reconnect to follow the job further")
            return
        try:
            await asyncio.wait_for(sub.changed.wait(), remaining)
        except TimeoutError:
            continue
        sub.changed.clear()
        if sub.ended is not None:
            yield _end(sub.ended)
            return
        data = sub.snapshot or data


@router.post("/controllers/{controller_id}/train", response_model=JobOut, status_code=202,
             responses=responses(404, 409, 422, 429, 503))
def train_controller(
    controller_id: PathId, spec: TrainRequest, session: SessionDep, idem: IdempotencyDep, dispatcher: DispatcherDep,
    settings: SettingsDep,
) -> JSONResponse:
    """Train (or retrain) a source controller's agent with DDPG as a job; 202 with the job. The job counts
    against the key's quota and the queue's bound, as a reconfiguration does (429 / 503 with Retry-After)."""
    c = session.get(Controller, controller_id)
    if c is None:
        raise ApiError(404, f"no controller with id {controller_id}")
    if c.kind != "source":
        raise ApiError(409, f"controller {controller_id} is {c.kind}; only source controllers are trained")
    payload = {"controller_id": controller_id, **spec.model_dump(mode="json")}
    h = body_hash(payload)
    if (replayed := idem.replay(session, h)) is not None:
        return replayed
    admit_job(session, settings, idem.api_key_id)
    job = Job(kind="train", state="queued", progress=0.0, target_object_id=c.object_id, params=payload,
              idempotency_key=idem.key, api_key_id=idem.api_key_id)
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
