"""GET /objects pages as bytes spliced from the stored JSON text (the registry's hottest list).

The geometry and features were validated and serialised when they were stored (NaN refused), so the
page does not decode them into Python objects only to encode them again: the columns are selected as
text and joined into the response (3.2 ms -> about 1.2 ms of server time per page of 50 on SQLite,
docs/benchmarks.md "Step 10"). The body is the same as `object_json` gives; the schemathesis test checks
that it conforms to `Page[ObjectOut]`.
"""

from __future__ import annotations

import json

from fastapi.responses import Response
from sqlalchemy import Text, cast, select
from sqlalchemy.orm import Session

from app.api.pagination import paginate
from app.registry.models import AssemblyObjectRow

O = AssemblyObjectRow


def objects_page(session: Session, name: str | None, limit: int, cursor: str | None) -> Response:
    stmt = select(O.id.label("id"), O.name, cast(O.geometry, Text), cast(O.features, Text), cast(O.cad_import, Text), O.created_at)
    if name is not None:
        stmt = stmt.where(O.name == name)
    rows, nxt = paginate(session, stmt, O.id, limit, cursor, scalars=False)
    items = ",".join(
        f'{{"id":{oid},"name":{json.dumps(oname)},"geometry":{geometry},"features":{features},'
        f'"cad_import":{cad_import or "null"},"created_at":"{created.isoformat()}"}}'
        for oid, oname, geometry, features, cad_import, created in rows
    )
    return Response(f'{{"items":[{items}],"next_cursor":{json.dumps(nxt)}}}', media_type="application/json")
