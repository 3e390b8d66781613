"""/api/v1/controllers: source controllers (gains, optionally a safetensors agent) and downloads."""

from __future__ import annotations

import base64
import json
from functools import partial
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Header, Query, Request, Response
from fastapi.responses import FileResponse, JSONResponse
from pydantic import ValidationError
from safetensors import SafetensorError, safe_open
from sqlalchemy import select
from sqlalchemy.orm import Session, defer
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.api.deps import IdempotencyDep, PageDep, PathId, QueryId, ReadKey, SessionDep, StoreDep
from app.api.errors import ApiError, field_error
from app.api.forms import form_body, form_schema
from app.api.idempotency import Idempotency, body_hash
from app.api.json_bounds import too_many_elements
from app.api.limits import INLINE_CHECK_BYTES, loads_bounded
from app.api.pagination import paginate
from app.api.routers import API_PREFIX, responses
from app.api.schemas import ControllerCreate, ControllerListItem, ControllerOut, Page
from app.control.geometry import FieldError, field_errors_from_pydantic
from app.registry.agent_layout import LayoutError, declared_errors, derive, read_header, reconcile
from app.registry.finite_weights import scan_tensors
from app.registry.models import Artefact, AssemblyObjectRow, Controller
from app.registry.store import ArtefactCorrupted, ArtefactNotFound, ArtefactStore

router = APIRouter(prefix=f"{API_PREFIX}/controllers", tags=["controllers"])
SAFETENSORS = "application/vnd.safetensors"
#: Elements of a controller's JSON body besides its metrics: object_id, name, gains and its six numbers.
CONTROLLER_FIELDS_ROOM = 16
AGENT_PARTS = ("actor", "critic")

#: The multipart form: ControllerCreate's fields (gains and metrics as JSON parts) and the agent's files, both
#: or neither; each file's media type is safetensors, which is all the API stores.
_MULTIPART_SCHEMA = {**form_schema(ControllerCreate, {"actor": "Actor weights, safetensors.", "critic": "Critic weights, safetensors."}),
                     "dependentRequired": {"actor": ["critic"], "critic": ["actor"]}}
_CREATE_BODY = form_body("#/components/schemas/ControllerCreate", _MULTIPART_SCHEMA,
                         {part: {"contentType": SAFETENSORS} for part in AGENT_PARTS})


def controller_out(row: Controller, artefacts: dict[str, int], item: type[ControllerOut] = ControllerOut,
                   metrics: bool = True) -> ControllerOut:
    """The controller as `item`; `metrics=False` leaves its metrics out (a list's `ControllerListItem`)."""
    agent = None
    if row.actor_digest and row.critic_digest:
        agent = {
            "actor": {"digest": row.actor_digest, "size_bytes": artefacts.get(row.actor_digest, 0)},
            "critic": {"digest": row.critic_digest, "size_bytes": artefacts.get(row.critic_digest, 0)},
        }
    return item.model_validate(
        {
            "id": row.id, "object_id": row.object_id, "kind": row.kind, "name": row.name, "gains": row.gains,
            "metrics": row.metrics if metrics else None, "agent": agent, "bundle_digest": row.bundle_digest,
            "parent_job_id": row.parent_job_id, "source_controller_ids": row.source_controller_ids,
            "created_at": row.created_at,
        }
    )


def _sizes(session: Session, rows: list[Controller]) -> dict[str, int]:
    digests = {d for r in rows for d in (r.actor_digest, r.critic_digest) if d}
    if not digests:
        return {}
    return {d: n for d, n in session.execute(select(Artefact.digest, Artefact.size_bytes).where(Artefact.digest.in_(digests)))}


def _check_safetensors(part: str) -> Any:
    def check(path: Path) -> None:
        # The safetensors library parses the header and checks that the offsets cover the file;
        # nothing is unpickled, whatever the bytes are.
        try:
            with safe_open(str(path), framework="numpy") as f:
                if not list(f.keys()):
                    raise field_error(422, part, "the safetensors file holds no tensors")
        except SafetensorError as exc:
            raise field_error(422, part, f"not a safetensors file ({exc})") from None

    return check


def _network(spec: ControllerCreate, files: dict[str, UploadFile]) -> dict[str, Any] | None:
    """The agent's layout, read from the uploaded files' safetensors headers (bounded; no tensor is read)
    and reconciled with a declared `metrics.network`; 422 naming each field that is off. Runs before
    anything is stored, so a refused request writes no file."""
    declared = spec.metrics.get("network")
    if not files:
        if declared is None:
            return None
        raise field_error(422, "metrics.network", "only an agent has a network, and its layout is read from the "
                                                  "weights: upload actor and critic (multipart) or leave it out")
    errors = declared_errors(declared) if declared is not None else []
    headers = {}
    for part in AGENT_PARTS:
        stream = files[part].file
        stream.seek(0)
        try:
            headers[part] = read_header(stream)
        except ValueError as exc:
            errors.append(FieldError(part, str(exc)))
        finally:
            stream.seek(0)
    try:
        if len(headers) == len(AGENT_PARTS):
            derived = derive(headers["actor"], headers["critic"])
            if not errors:
                return reconcile(declared, derived).as_dict()
    except LayoutError as exc:
        errors.extend(exc.errors)
    raise ApiError(422, "; ".join(str(e) for e in errors), errors)


def _whole_finite_weights(files: dict[str, UploadFile]) -> None:
    """422 naming each part whose tensors do not tile its file or hold a NaN or an infinity, before anything
    is stored (read a chunk at a time: bounded memory; `_register` runs in the thread pool)."""
    errors = []
    for part in AGENT_PARTS:
        scan = scan_tensors(files[part].file) if part in files else None
        if scan is not None and scan.problem:
            errors.append(FieldError(part, f"not a safetensors file ({scan.problem})"))
        elif scan is not None and scan.nonfinite:
            errors.append(FieldError(part, f"tensor {_short_names(scan.nonfinite)} holds NaN or infinite values; "
                                           "weights must be finite"))
    if errors:
        raise ApiError(422, "; ".join(str(e) for e in errors), errors)


def _short_names(names: list[str]) -> str:
    return ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")


async def _parse(request: Request) -> tuple[ControllerCreate, dict[str, UploadFile]]:
    ctype = request.headers.get("content-type", "").lower()
    errors: list[FieldError] = []
    files: dict[str, UploadFile] = {}
    data: dict[str, Any] = {}
    json_fields: dict[str, str] = {}
    body: bytes | None = None
    if ctype.startswith("multipart/form-data"):
        try:
            form = await request.form(max_files=2, max_fields=8)
        except StarletteHTTPException as exc:  # a malformed or oversized multipart body
            if exc.status_code != 400:
                raise
            raise field_error(422, "(body)", str(exc.detail)) from None
        for key, value in form.multi_items():
            if key in AGENT_PARTS:
                if not isinstance(value, UploadFile):
                    errors.append(FieldError(key, "must be a file"))
                else:
                    files[key] = value
            elif key in ("gains", "metrics"):
                if isinstance(value, str):
                    json_fields[key] = value
                else:
                    data[key] = None
            elif key in ("object_id", "name"):
                data[key] = value if isinstance(value, str) else None
            else:
                errors.append(FieldError(key, "unknown field"))
    elif ctype.startswith("application/json"):
        body = await request.body()
    else:
        raise ApiError(415, "send application/json (gains only) or multipart/form-data (gains and an agent)")
    # Decoding and validating 1 MiB of JSON takes a second of CPU: a large input does it in the thread pool.
    size = len(body) if body is not None else sum(len(t) for t in json_fields.values())
    decode = partial(_decoded_spec, data, json_fields, body)
    spec, more = await run_in_threadpool(decode) if size > INLINE_CHECK_BYTES else decode()
    errors.extend(more)
    if len(files) == 1:
        missing = next(p for p in AGENT_PARTS if p not in files)
        errors.append(FieldError(missing, f"an agent needs both actor and critic; {missing} is missing"))
    if errors or spec is None:
        raise ApiError(422, "; ".join(str(e) for e in errors), errors)
    return spec, files


def _decoded_spec(data: dict[str, Any], json_fields: dict[str, str], body: bytes | None
                  ) -> tuple[ControllerCreate | None, list[FieldError]]:
    """The request's `ControllerCreate` from a JSON body, or from form fields with JSON text in
    `json_fields`, and the errors found. A JSON text that Python cannot decode (not JSON, too deep, an
    integer of more digits than Python converts) is a 422 naming the field (or "(body)")."""
    errors: list[FieldError] = []
    if body is not None:
        # the only field of a controller that may hold many elements is metrics (the others are closed)
        if (reason := too_many_elements(body, room=CONTROLLER_FIELDS_ROOM)) is not None:
            raise field_error(422, "metrics", reason)
        try:
            data = json.loads(body)
        except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, int digit limit: all ValueErrors
            raise field_error(422, "(body)", f"not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise field_error(422, "(body)", "must be a JSON object")
    for key, text in json_fields.items():
        if (reason := too_many_elements(text)) is not None:
            errors.append(FieldError(key, reason))
            continue
        try:
            data[key] = loads_bounded(text)
        except ValueError as exc:
            errors.append(FieldError(key, f"not valid JSON ({getattr(exc, 'msg', exc)})"))
    try:
        return ControllerCreate.model_validate(data), errors
    except ValidationError as exc:
        return None, errors + field_errors_from_pydantic(exc)


def _schedule(spec: ControllerCreate) -> dict[str, Any] | None:
    """A declared `metrics.schedule` (a gain schedule searched for this object, step 14) checked against its
    bounds before anything is stored: 422 naming the parameter and the reason."""
    from app.control.schedule import GainSchedule, ScheduleError

    if "schedule" not in spec.metrics:
        return None
    try:
        return GainSchedule.from_dict(spec.metrics["schedule"]).to_dict()
    except ScheduleError as exc:
        raise field_error(422, f"metrics.schedule.{exc.field}", exc.reason) from None


def _schedule_search(spec: ControllerCreate) -> None:
    """A declared `metrics.schedule_search` (what carries the schedule to another object, step 15) needs
    the object's stable limit and whether the schedule beats its best constant: 422 naming the field."""
    meta = spec.metrics.get("schedule_search")
    if meta is None:
        return
    if not isinstance(meta, dict):
        raise field_error(422, "metrics.schedule_search", "must be an object")
    if "schedule" not in spec.metrics:
        raise field_error(422, "metrics.schedule_search", "describes a schedule: metrics.schedule is missing")
    limit = meta.get("stable_limit")
    if isinstance(limit, bool) or not isinstance(limit, (int, float)) or not 0 < limit <= 2:
        raise field_error(422, "metrics.schedule_search.stable_limit", "a number in (0, 2]: the scale of the ETCL gains "
                          "up to which the object inserts stably")
    if not isinstance(meta.get("beats_best_constant"), bool):
        raise field_error(422, "metrics.schedule_search.beats_best_constant", "true or false")


def _register(session: Session, store: ArtefactStore, idem: Idempotency, spec: ControllerCreate, files: dict[str, UploadFile]) -> JSONResponse:
    network = _network(spec, files)
    _whole_finite_weights(files)
    schedule = _schedule(spec)
    _schedule_search(spec)
    # A request that fails after this point leaves the files it stored: another request may have stored the
    # same bytes (the same name) and be about to commit a row that references them. What no row references
    # is reclaimed by the store's garbage collection after a grace period (app/registry/gc.py).
    stored: dict[str, tuple[str, int]] = {}  # part -> (digest, size)
    try:
        for part in AGENT_PARTS:
            if part in files:
                put = store.put(files[part].file, validate=_check_safetensors(part))
                stored[part] = (put.digest, put.size_bytes)
        payload = {**spec.model_dump(mode="json"), "agent": {p: d for p, (d, _) in stored.items()}}
        h = body_hash(payload)
        if (replayed := idem.replay(session, h)) is not None:
            return replayed
        if session.get(AssemblyObjectRow, spec.object_id) is None:
            raise field_error(404, "object_id", f"no object with id {spec.object_id}")
        for digest, size in stored.values():
            if session.get(Artefact, digest) is None:
                session.add(Artefact(digest=digest, size_bytes=size, media_type=SAFETENSORS))
        row = Controller(
            object_id=spec.object_id, kind="source", name=spec.name, gains=spec.gains.model_dump(),
            metrics={**spec.metrics, **({"network": network} if network is not None else {}),
                     **({"schedule": schedule} if schedule is not None else {})},
            actor_digest=stored.get("actor", (None,))[0], critic_digest=stored.get("critic", (None,))[0],
            source_controller_ids=[],
        )
        session.add(row)
        session.flush()
        body = controller_out(row, {d: s for d, s in stored.values()}).model_dump(mode="json")
        idem.record(session, h, 201, body)
        if (replayed := idem.commit(session, h)) is not None:
            return replayed
    except BaseException:
        session.rollback()
        raise
    return JSONResponse(body, status_code=201, headers=idem.headers(body))


@router.post("", status_code=201, response_model=ControllerOut, responses=responses(404, 409, 415), openapi_extra=_CREATE_BODY)
async def create_controller(request: Request, session: SessionDep, store: StoreDep, idem: IdempotencyDep) -> JSONResponse:
    """Register a source controller for a stored object.

    JSON (gains only) or multipart/form-data with `gains` as JSON text and the agent's `actor` and
    `critic` as safetensors files. Anything that is not safetensors is refused; the agent's network
    (`metrics.network`) is read from the files' headers and must be within the bounds of docs/api.md
    and agree with a declared one, and every weight must be finite. A request refused before its files are
    stored leaves nothing; one that fails later leaves no row, and its files to the store's garbage collection.
    """
    spec, files = await _parse(request)
    try:
        return await run_in_threadpool(_register, session, store, idem, spec, files)
    finally:
        for f in files.values():
            await f.close()


@router.get("", response_model=Page[ControllerListItem], responses=responses())
def list_controllers(
    session: SessionDep,
    _: ReadKey,
    page: PageDep,
    object_id: QueryId = None,
    kind: Annotated[Literal["source", "reconfigured"] | None, Query()] = None,
    include: Annotated[list[Literal["metrics"]] | None, Query(max_length=1, description=(
        "metrics: carry each controller's free-form metrics (null otherwise; the detail route always has them)."))] = None,
) -> Page[ControllerListItem]:
    include = include or []
    stmt = select(Controller)
    if "metrics" not in include:  # the metrics column is not even read: a page's memory stays small
        stmt = stmt.options(defer(Controller.metrics))
    if object_id is not None:
        stmt = stmt.where(Controller.object_id == object_id)
    if kind is not None:
        stmt = stmt.where(Controller.kind == kind)
    rows, nxt = paginate(session, stmt, Controller.id, page.limit, page.cursor)
    sizes = _sizes(session, rows)
    return Page[ControllerListItem](items=[controller_out(r, sizes, item=ControllerListItem, metrics="metrics" in include)
                                           for r in rows], next_cursor=nxt)


def _get(session: Session, controller_id: int) -> Controller:
    row = session.get(Controller, controller_id)
    if row is None:
        raise ApiError(404, f"no controller with id {controller_id}")
    return row


@router.get("/{controller_id}", response_model=ControllerOut, responses=responses(404))
def get_controller(controller_id: PathId, session: SessionDep, _: ReadKey) -> ControllerOut:
    row = _get(session, controller_id)
    return controller_out(row, _sizes(session, [row]))


_DOWNLOAD = {
    200: {
        "description": "The artefact's bytes; ETag is its sha256, Digest its base64 sha-256.",
        "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
        "headers": {
            "ETag": {"schema": {"type": "string"}, "description": "Quoted sha256 hex digest."},
            "Digest": {"schema": {"type": "string"}, "description": "sha-256=<base64 of the digest> (RFC 3230)."},
        },
    },
    304: {"description": "If-None-Match matched the ETag."},
    **responses(404, 500),
}


@router.get("/{controller_id}/agent", response_class=Response, responses=_DOWNLOAD)
def download_agent(
    controller_id: PathId,
    session: SessionDep,
    store: StoreDep,
    _: ReadKey,
    part: Annotated[Literal["actor", "critic", "bundle"], Query(description="Which artefact.")] = "actor",
    if_none_match: Annotated[str | None, Header(alias="If-None-Match", max_length=200)] = None,
) -> Response:
    """Download the agent's actor or critic (safetensors) or, from step 6, the bundle; the digest is checked first."""
    row = _get(session, controller_id)
    digest = {"actor": row.actor_digest, "critic": row.critic_digest, "bundle": row.bundle_digest}[part]
    if digest is None:
        raise ApiError(404, f"controller {controller_id} has no {part}")
    suffix = "safetensors" if part != "bundle" else "bundle"
    return artefact_response(store, digest, "application/octet-stream", f"controller-{controller_id}-{part}.{suffix}",
                             if_none_match)


def artefact_response(store: ArtefactStore, digest: str, media_type: str, filename: str, if_none_match: str | None,
                      headers: dict[str, str] | None = None) -> Response:
    """A download streamed from the store (FileResponse: constant memory, Range requests), after its
    digest was checked; ETag is the sha256, Digest its base64 (RFC 3230); If-None-Match gives 304."""
    etag = f'"{digest}"'
    if if_none_match is not None and etag in [t.strip() for t in if_none_match.split(",")]:
        return Response(status_code=304, headers={"ETag": etag})
    try:
        path = store.verified_path(digest)
    except ArtefactNotFound:
        raise ApiError(500, f"artefact {digest} is registered but missing from the store") from None
    except ArtefactCorrupted as exc:
        raise ApiError(500, str(exc)) from None
    return FileResponse(path, media_type=media_type, filename=filename, headers={
        "ETag": etag, "Digest": "sha-256=" + base64.b64encode(bytes.fromhex(digest)).decode(), **(headers or {})})
