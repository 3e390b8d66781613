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
from app.api.idempotency import Idempotency, body_hash
from app.api.object_pages import objects_page
from app.api.routers import API_PREFIX, responses
from app.api.schemas import DbId, EtclOut, ObjectOut, Page
from app.control.etcl import Gains, Reference, features, reconfigure
from app.control.geometry import AssemblyObject, FieldError, GeometryError, field_errors_from_pydantic, parse_assembly_object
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
CAD_FIELDS = ("name", "clearance_mm", "depth_mm", "axis", "units")
_CAD_SCHEMA = {
    "type": "object",
    "additionalProperties": False,
    "required": ["file"],
    "properties": {
        "file": {"type": "string", "format": "binary", "description": "STL, OBJ, PLY or DXF (STEP with the [step] extra); the name's suffix says which."},
        "name": {"type": "string", "maxLength": 200, "description": "Default: the file's stem."},
        "clearance_mm": {"type": "number", "description": "Radial clearance in mm (default 0.1)."},
        "depth_mm": {"type": "number", "description": "Hole depth L in mm: required for DXF; overrides a mesh's length."},
        "axis": {"type": "string", "description": "Insertion axis of a mesh: x, y, z, auto or 'ax,ay,az' (default: found)."},
        "units": {"type": "string", "description": "mm (default), cm, m, um, in, ft; DXF: default from $INSUNITS."},
    },
}


def _create_body(json_ref: str) -> dict[str, Any]:
    return {
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": {"$ref": json_ref}},
                "multipart/form-data": {"schema": _CAD_SCHEMA, "encoding": {"file": {"contentType": "application/octet-stream"}}},
            },
        }
    }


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
    opts: dict[str, Any] = {}
    for key, value in form.multi_items():
        if key == "file":
            if isinstance(value, UploadFile):
                upload = value
            else:
                errors.append(FieldError("file", "must be a file (multipart part with a filename)"))
        elif key in ("clearance_mm", "depth_mm"):
            try:
                number = float(value) if isinstance(value, str) else math.nan
            except ValueError:
                number = math.nan
            if not math.isfinite(number):
                errors.append(FieldError(key, f"not a finite number: {value!r}"))
            opts[key] = number
        elif key in CAD_FIELDS:
            if not isinstance(value, str):
                errors.append(FieldError(key, "must be text, not a file"))
            else:
                opts[key] = value or None
        else:
            errors.append(FieldError(key, "unknown field"))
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
        try:
            data = await request.json()
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise field_error(422, "(body)", f"not valid JSON ({exc})") from None
        identity = {}
    else:
        raise ApiError(415, "send application/json (an assembly object) or multipart/form-data (a CAD file)")
    try:
        spec = AssemblyObject.model_validate(data)
    except ValidationError as exc:
        raise GeometryError(field_errors_from_pydantic(exc)) from None
    return spec, identity


@router.post("/preview", responses=responses(415), openapi_extra=_create_body("#/components/schemas/AssemblyObject-Input"))
async def preview_object(request: Request, _: ReadKey) -> JSONResponse:
    """What `POST /objects` would store, without storing it: the object, its features, and for a CAD
    file the import report (format, axis, extent, kind). The dashboard's form previews with it."""
    spec, identity = await _parse_create(request)
    assembly = parse_assembly_object(spec)
    return JSONResponse({"object": spec.model_dump(mode="json"), "features": features(assembly), "import": identity.get("report")})


@router.post("", status_code=201, response_model=ObjectOut, responses=responses(409, 415), openapi_extra=_create_body("#/components/schemas/AssemblyObject-Input"))
async def create_object(request: Request, session: SessionDep, idem: IdempotencyDep) -> JSONResponse:
    """Store an assembly object; the answer holds its features (R_hat, area, shape scales, plant gains)
    and, for a CAD file, the import report (`cad_import`).

    JSON (the assembly object) or multipart/form-data with a CAD `file` (STL, OBJ, PLY, DXF) and
    optional `name`, `clearance_mm`, `depth_mm`, `axis`, `units`, read as `refit geometry import`
    reads it. Bad geometry or a refused file gets 422 with the field path and the reason.
    """
    spec, identity = await _parse_create(request)
    return await run_in_threadpool(_store, session, idem, spec, identity)


def _store(session: Session, idem: Idempotency, spec: AssemblyObject, identity: dict[str, Any]) -> JSONResponse:
    geometry = spec.model_dump(mode="json")
    h = body_hash({**geometry, **identity} if identity else geometry)
    if (replayed := idem.replay(session, h)) is not None:
        return replayed
    assembly = parse_assembly_object(spec)  # geometric checks; GeometryError -> 422
    feats = features(assembly)
    if bad := _non_finite(feats):
        raise field_error(422, "section", f"the outline gives non-finite features ({bad}); it is outside the model's numeric range")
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
    row = get_object_row(session, object_id)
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


@router.get("/{object_id}/etcl", response_model=EtclOut, responses=responses(404))
def etcl_gains(
    object_id: PathId,
    session: SessionDep,
    _: ReadKey,
    reference: Annotated[list[DbId], Query(min_length=1, max_length=16, description=(
        "Reference controller id (repeatable). The schema cannot say which ids exist: an id with no "
        "controller is a 422 naming `reference`."))],
    law: Annotated[Literal["theorem", "paper"], Query(description="theorem (eq. 13) or paper (eq. 14).")] = "theorem",
) -> EtclOut:
    """ETCL gains for this object, predicted from each reference controller's object and gains."""
    target = parse_assembly_object(get_object_row(session, object_id).geometry)
    refs, ids = [], []
    for cid in reference:
        ctrl = session.get(Controller, cid)
        if ctrl is None:
            raise field_error(422, "reference", f"no controller with id {cid}")
        obj = session.get(AssemblyObjectRow, ctrl.object_id)
        assert obj is not None  # the foreign key keeps it
        refs.append(Reference(assembly=parse_assembly_object(obj.geometry), gains=Gains.from_dict(ctrl.gains)))
        ids.append((ctrl.id, obj.id))
    result = reconfigure(target, refs, law).as_dict()
    per_ref = [{"controller_id": c, "object_id": o, **p} for (c, o), p in zip(ids, result["per_reference"])]
    return EtclOut(object_id=object_id, law=law, gains=result["gains"], per_reference=per_ref, spread=result["spread"])
