"""/api/v1/objects: assembly objects (the geometry contract) and their ETCL gains."""

from __future__ import annotations

import hashlib
import json
import math
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from sqlalchemy import exists, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.api.deps import IdempotencyDep, PageDep, PathId, ReadKey, SessionDep, WriteKey
from app.api.errors import ApiError, field_error
from app.api.forms import CadImportForm, form_body, form_schema
from app.api.heavy import run_heavy, stored_assembly, stored_conflict
from app.api.idempotency import Idempotency, body_hash
from app.api.object_pages import objects_page
from app.api.routers import API_PREFIX, responses
from app.api.schemas import DbId, EtclOut, ObjectOut, Page
from app.control.etcl import Gains, Reference, features, reconfigure
from app.control.geometry import (AssemblyObject, FieldError, GeometryError, UnionSection, field_errors_from_pydantic,
                                  parse_assembly_object, section_cost)
from app.registry.db import sqlite_write_lock
from app.registry.models import AssemblyObjectRow, Controller, Job

router = APIRouter(prefix=f"{API_PREFIX}/objects", tags=["objects"])


def _non_finite(value: Any, path: str = "") -> str | None:
    """The dotted path of the first NaN or infinite number in a features dict, or None."""
    if isinstance(value, dict):
        return next((b for k, v in value.items() if (b := _non_finite(v, f"{path}.{k}" if path else k))), None)
    if isinstance(value, (list, tuple)):
        return next((b for i, v in enumerate(value) if (b := _non_finite(v, f"{path}.{i}"))), None)
    if isinstance(value, float) and not math.isfinite(value):
        return f"{path} = {value}"
    return None


def object_json(row: AssemblyObjectRow) -> dict[str, Any]:
    """An object as JSON, straight from its stored columns.

    The geometry and features were validated when they were stored, so lists do not validate them
    again through pydantic (see the page-serialisation figure in docs/benchmarks.md); the
    schemathesis test checks that these bodies still conform to `ObjectOut`.
    """
    return {"id": row.id, "name": row.name, "geometry": row.geometry, "features": row.features, "cad_import": row.cad_import,
            "created_at": row.created_at.isoformat()}


def get_object_row(session: SessionDep, object_id: int) -> AssemblyObjectRow:
    row = session.get(AssemblyObjectRow, object_id)
    if row is None:
        raise ApiError(404, f"no object with id {object_id}")
    return row


#: The multipart form of POST /objects and /objects/preview: a CAD file and the import options.
CAD_FIELDS = tuple(CadImportForm.model_fields)
_CAD_SCHEMA = form_schema(CadImportForm, {
    "file": "STL, OBJ, PLY or DXF (STEP with the [step] extra); the name's suffix says which."}, required_files=("file",))


def _create_body(json_ref: str) -> dict[str, Any]:
    return form_body(json_ref, _CAD_SCHEMA, {"file": {"contentType": "application/octet-stream"}})


async def _cad_import(request: Request) -> tuple[dict[str, Any], dict[str, Any], str]:
    """(geometry, import report, sha256 of the file) of a multipart CAD upload; 422 naming the field.

    The file is parsed in a CAD worker process (app/cad/isolation.py), never in this one; a crash or
    an overrun there is a 422 naming the limit, all workers busy a 503 with Retry-After."""
    from app.cad import ImportOptions
    from app.cad.isolation import CadLimits, CadPoolBusy, cad_pool

    try:
        form = await request.form(max_files=1, max_fields=len(CAD_FIELDS))
    except StarletteHTTPException as exc:  # a malformed multipart body, or too many parts
        if exc.status_code != 400:
            raise
        raise field_error(422, "(body)", str(exc.detail)) from None
    errors: list[FieldError] = []
    upload: UploadFile | None = None
    texts: dict[str, str] = {}
    for key, value in form.multi_items():
        if key == "file":
            if isinstance(value, UploadFile):
                upload = value
            else:
                errors.append(FieldError("file", "must be a file (multipart part with a filename)"))
        elif key in CAD_FIELDS:
            if not isinstance(value, str):
                errors.append(FieldError(key, "must be text, not a file"))
            else:
                texts[key] = value
        else:
            errors.append(FieldError(key, "unknown field"))
    opts: dict[str, Any] = {}
    try:  # the rules the OpenAPI form states (an empty name is refused, as in JSON)
        opts = CadImportForm.model_validate(texts).model_dump(exclude_none=True)
    except ValidationError as exc:
        errors.extend(field_errors_from_pydantic(exc))
    if upload is None and not any(e.field == "file" for e in errors):
        errors.append(FieldError("file", "required: the CAD file"))
    if errors:
        raise GeometryError(errors)
    assert upload is not None
    try:
        data = await upload.read()
    finally:
        await upload.close()
    pool = cad_pool(CadLimits.from_settings(request.app.state.settings))
    try:  # the thread only waits on the worker's socket: the event loop stays free
        result = await run_in_threadpool(pool.run, data, upload.filename or "", ImportOptions(**opts, front_end="api"))
    except CadPoolBusy as exc:
        raise ApiError(503, exc.detail, headers={"Retry-After": str(math.ceil(exc.retry_after_s))}) from None
    return result.object, result.report, hashlib.sha256(data).hexdigest()


async def _parse_create(request: Request) -> tuple[AssemblyObject, dict[str, Any]]:
    """The object of a JSON body or of a CAD file (multipart), and what identifies the request."""
    ctype = request.headers.get("content-type", "").lower()
    if ctype.startswith("multipart/form-data"):
        data, report, digest = await _cad_import(request)
        identity: dict[str, Any] = {"cad_file": digest, "report": report}
    elif not ctype or ctype.split(";")[0].strip().endswith("json"):  # as FastAPI reads a JSON body
        body = await request.body()
        if len(body) <= INLINE_BODY_BYTES:  # microseconds: a thread hop would cost more than the work
            return assembly_spec_from_json(body), {}
        return await run_heavy(assembly_spec_from_json, body), {}
    else:
        raise ApiError(415, "send application/json (an assembly object) or multipart/form-data (a CAD file)")
    return assembly_spec(data), identity


def assembly_spec(data: Any) -> AssemblyObject:
    """The assembly object's structure checked (pydantic); `GeometryError` naming each bad field."""
    try:
        return AssemblyObject.model_validate(data)
    except ValidationError as exc:
        raise GeometryError(field_errors_from_pydantic(exc)) from None


def assembly_spec_from_json(raw: bytes) -> AssemblyObject:
    """`assembly_spec` of a JSON body: up to 1 MiB of it, so callers run it with `run_heavy`, off the loop."""
    try:
        data = json.loads(raw)
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, and an integer past Python's digit limit
        raise field_error(422, "(body)", f"not valid JSON ({exc})") from None
    return assembly_spec(data)


#: What the event loop does itself, because a thread hop costs more than the work (issue 31, item 9: a
#: POST /objects made three hops): a JSON body up to this size is parsed inline (tens of microseconds),
#: and a section up to this cost (`section_cost`, in vertices) is resolved inline (a rectangle or a small
#: polygon: 0.2-0.5 ms). Anything heavier goes to the heavy pool (app/api/heavy.py).
INLINE_BODY_BYTES = 16 * 1024
INLINE_SECTION_COST = 64


async def _features_soon(spec: AssemblyObject) -> dict[str, Any]:
    """`_features_of` on the event loop for a light section, on the heavy pool for anything else."""
    # a union goes to the pool whatever it holds: its cost is counted there, with the tree's size bound first
    if not isinstance(spec.section, UnionSection) and section_cost(spec.section) <= INLINE_SECTION_COST:
        return _features_of(spec)
    return await run_heavy(_features_of, spec)


def _features_of(spec: AssemblyObject) -> dict[str, Any]:
    """The features of the object resolved; CPU-bound (up to `MAX_VERTICES`): run with `run_heavy`."""
    feats = features(parse_assembly_object(spec))  # geometric checks; GeometryError -> 422
    if bad := _non_finite(feats):
        raise field_error(422, "section", f"the outline gives non-finite features ({bad}); it is outside the model's numeric range")
    return feats


@router.post("/preview", responses=responses(415), openapi_extra=_create_body("#/components/schemas/AssemblyObject-Input"))
async def preview_object(request: Request, _: ReadKey) -> JSONResponse:
    """What `POST /objects` would store, without storing it: the object, its features, and for a CAD
    file the import report (format, axis, extent, kind). The dashboard's form previews with it."""
    spec, identity = await _parse_create(request)
    feats = await _features_soon(spec)
    return JSONResponse({"object": spec.model_dump(mode="json"), "features": feats, "import": identity.get("report")})


@router.post("", status_code=201, response_model=ObjectOut, responses=responses(409, 415), openapi_extra=_create_body("#/components/schemas/AssemblyObject-Input"))
async def create_object(request: Request, session: SessionDep, idem: IdempotencyDep) -> JSONResponse:
    """Store an assembly object; the answer holds its features (R_hat, area, shape scales, plant gains)
    and, for a CAD file, the import report (`cad_import`).

    JSON (the assembly object) or multipart/form-data with a CAD `file` (STL, OBJ, PLY, DXF) and
    optional `name`, `clearance_mm`, `depth_mm`, `axis`, `units`, read as `refit geometry import`
    reads it. Bad geometry or a refused file gets 422 with the field path and the reason.
    """
    spec, identity = await _parse_create(request)
    feats = await _features_soon(spec)
    return await run_in_threadpool(_store, session, idem, spec, identity, feats)


def _store(session: Session, idem: Idempotency, spec: AssemblyObject, identity: dict[str, Any], feats: dict[str, Any]) -> JSONResponse:
    geometry = spec.model_dump(mode="json")
    h = body_hash({**geometry, **identity} if identity else geometry)
    if (replayed := idem.replay(session, h)) is not None:
        return replayed
    row = AssemblyObjectRow(name=spec.name, geometry=geometry, features=feats, cad_import=identity.get("report"))
    session.add(row)
    session.flush()
    body = object_json(row)
    idem.record(session, h, 201, body)
    if (replayed := idem.commit(session, h)) is not None:  # a concurrent request with the same key won
        return replayed
    return JSONResponse(body, status_code=201, headers=idem.headers(body))


@router.get("", response_model=Page[ObjectOut], responses=responses())
def list_objects(
    session: SessionDep,
    _: ReadKey,
    page: PageDep,
    name: Annotated[str | None, Query(max_length=200, pattern=r"^[^\x00-\x1f]*$",
                                      description="Only objects with exactly this name.")] = None,
) -> JSONResponse:
    return objects_page(session, name, page.limit, page.cursor)


# `:int`: /objects/preview is not an object id, so GET /objects/preview answers 405 (Allow: POST), not 422
@router.get("/{object_id:int}", response_model=ObjectOut, responses=responses(404))
def get_object(object_id: PathId, session: SessionDep, _: ReadKey) -> JSONResponse:
    return JSONResponse(object_json(get_object_row(session, object_id)))


@router.delete("/{object_id:int}", status_code=204, responses=responses(404, 409))
def delete_object(object_id: PathId, session: SessionDep, _: WriteKey) -> Response:
    """Delete an object; 409 while a controller or an unfinished job uses it."""
    # Checked under a lock, so that no job or controller can take the object between the checks and the
    # delete: SQLite's write lock; on PostgreSQL the row's, which a new row's foreign key check waits for.
    sqlite_write_lock(session)
    row = session.get(AssemblyObjectRow, object_id, with_for_update=True)
    if row is None:
        raise ApiError(404, f"no object with id {object_id}")
    if session.scalar(select(exists().where(Controller.object_id == object_id))):
        raise ApiError(409, f"object {object_id} is used by a controller; delete is refused")
    if session.scalar(select(exists().where(Job.target_object_id == object_id, Job.state.in_(("queued", "running"))))):
        raise ApiError(409, f"object {object_id} is the target of an unfinished job; delete is refused")
    session.delete(row)
    try:
        session.commit()
    except IntegrityError:  # a controller was added meanwhile; the foreign key refuses the delete
        session.rollback()
        raise ApiError(409, f"object {object_id} is used by a controller; delete is refused") from None
    return Response(status_code=204)


@router.get("/{object_id}/etcl", response_model=EtclOut, responses=responses(404, 409))
async def etcl_gains(
    object_id: PathId,
    session: SessionDep,
    _: ReadKey,
    reference: Annotated[list[DbId], Query(min_length=1, max_length=16, description=(
        "Reference controller id (repeatable); an id with no controller is a 404 naming `reference`."))],
    law: Annotated[Literal["theorem", "paper"], Query(description="theorem (eq. 13) or paper (eq. 14).")] = "theorem",
) -> EtclOut:
    """ETCL gains for this object, predicted from each reference controller's object and gains.

    409 naming the field where the stored objects cannot give finite gains: a friction of 0 with
    law=theorem (no z plant gain to scale K_z by), or numbers stored before today's bounds."""
    target, sources = await run_in_threadpool(_etcl_rows, session, object_id, reference)
    return await run_heavy(_etcl_answer, object_id, target, sources, law)


def _etcl_rows(session: Session, object_id: int, reference: list[int]) -> tuple[AssemblyObjectRow, list[tuple[Controller, AssemblyObjectRow]]]:
    target = get_object_row(session, object_id)
    sources = []
    for cid in reference:
        ctrl = session.get(Controller, cid)
        if ctrl is None:
            raise field_error(404, "reference", f"no controller with id {cid}")
        obj = session.get(AssemblyObjectRow, ctrl.object_id)
        assert obj is not None  # the foreign key keeps it
        sources.append((ctrl, obj))
    return target, sources


def _etcl_answer(object_id: int, target_row: AssemblyObjectRow, sources: list[tuple[Controller, AssemblyObjectRow]], law: str) -> EtclOut:
    """The ETCL answer; CPU-bound (resolution, shape scales): run with `run_heavy`.

    Stored numbers that would make ETCL divide by zero or overflow (a friction of 0 for the theorem law,
    gains or moduli stored before their bounds) are a 409 naming the field, never an inf or a 500: the
    request is valid, the stored objects cannot answer it."""
    target = stored_assembly(target_row)
    refs = []
    for i, (ctrl, obj) in enumerate(sources):
        try:
            gains = Gains.from_dict(ctrl.gains)
        except ValueError as exc:
            raise field_error(409, f"reference.{i}", f"controller {ctrl.id}'s stored gains: {exc}") from None
        refs.append(Reference(assembly=stored_assembly(obj, f"reference.{i}."), gains=gains))
    try:
        result = reconfigure(target, refs, law, reference_field="reference").as_dict()  # type: ignore[arg-type]
    except GeometryError as exc:
        raise stored_conflict(exc, "", "the stored objects cannot give ETCL gains") from None
    per_ref = [{"controller_id": c.id, "object_id": o.id, **p} for (c, o), p in zip(sources, result["per_reference"])]
    return EtclOut(object_id=object_id, law=law, gains=result["gains"], per_reference=per_ref, spread=result["spread"])
