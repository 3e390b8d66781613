"""/api/v1/keys: API keys (admin scope). A new key is shown once, in the creation response."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from sqlalchemy import select

from app.api.deps import AdminKey, PageDep, PathId, SessionDep
from app.api.errors import ApiError
from app.api.pagination import paginate
from app.api.routers import API_PREFIX, responses
from app.api.schemas import KeyCreate, KeyCreated, KeyOut, Page
from app.registry.keys import active_admins, create_key
from app.registry.models import ApiKey

router = APIRouter(prefix=f"{API_PREFIX}/keys", tags=["keys"])


@router.post("", status_code=201, response_model=KeyCreated, responses=responses())
def create_api_key(spec: KeyCreate, session: SessionDep, _: AdminKey) -> JSONResponse:
    row, plain = create_key(session, spec.scope, spec.label, expires_at=spec.expires_at)
    session.commit()
    body = KeyCreated.model_validate({**KeyOut.model_validate(row, from_attributes=True).model_dump(), "key": plain})
    return JSONResponse(body.model_dump(mode="json"), status_code=201, headers={"Location": f"{router.prefix}/{row.id}"})


@router.get("", response_model=Page[KeyOut], responses=responses())
def list_api_keys(session: SessionDep, _: AdminKey, page: PageDep) -> Page[KeyOut]:
    rows, nxt = paginate(session, select(ApiKey), ApiKey.id, page.limit, page.cursor)
    return Page[KeyOut](items=[KeyOut.model_validate(r, from_attributes=True) for r in rows], next_cursor=nxt)


def _key(session: SessionDep, key_id: int) -> ApiKey:
    row = session.get(ApiKey, key_id)
    if row is None:
        raise ApiError(404, f"no API key with id {key_id}")
    return row


@router.get("/{key_id}", response_model=KeyOut, responses=responses(404))
def get_api_key(key_id: PathId, session: SessionDep, _: AdminKey) -> KeyOut:
    return KeyOut.model_validate(_key(session, key_id), from_attributes=True)


@router.delete("/{key_id}", status_code=204, responses=responses(404, 409))
def revoke_api_key(key_id: PathId, session: SessionDep, _: AdminKey, request: Request) -> Response:
    """Revoke a key for good (the bootstrap key too: a restart does not bring it back).

    The last admin key that still works is not revoked (409): without one, no key could be made or
    revoked through the API again. Create its successor first.
    """
    admins = active_admins(session, lock=True)  # held until commit: two racing revokes cannot both pass
    row = _key(session, key_id)
    if any(a.id == row.id for a in admins) and len(admins) == 1:
        raise ApiError(409, f"key {key_id} is the last active admin key; create another admin key "
                            "(POST /api/v1/keys with scope admin) before revoking this one")
    row.revoked = True
    session.commit()
    request.app.state.authenticate.forget(key_id)  # this process stops admitting it now (app/api/key_cache.py)
    return Response(status_code=204)
