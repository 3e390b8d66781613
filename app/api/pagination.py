"""Cursor pagination in ascending id order: stable while rows are added, O(limit) per page.

A cursor is the id of the last item of the previous page, in decimal (`CURSOR_PATTERN`): every
string the OpenAPI schema admits is one, so a client that makes one up gets a page, not a 422
(one past the largest id gets an empty page). Clients should still treat it as opaque.
"""

from __future__ import annotations

import re
from typing import Any

from sqlalchemy import Select
from sqlalchemy.orm import Session

from app.api.errors import field_error
from app.api.schemas import MAX_ID

DEFAULT_LIMIT = 50
MAX_LIMIT = 200
#: What a cursor may be: up to 10 decimal digits (an id is at most 2^31 - 1).
CURSOR_PATTERN = r"^[0-9]{1,10}$"
_CURSOR = re.compile(CURSOR_PATTERN)


def encode_cursor(last_id: int) -> str:
    return str(last_id)


def decode_cursor(cursor: str) -> int:
    """The id after which the page starts; a cursor past every id is clamped (an empty page)."""
    if not _CURSOR.match(cursor):  # the query's pattern has refused it already; this is for other callers
        raise field_error(422, "cursor", "not a cursor returned by this API")
    return min(int(cursor), MAX_ID)


def paginate(session: Session, stmt: Select[Any], id_column: Any, limit: int, cursor: str | None,
             scalars: bool = True) -> tuple[list[Any], str | None]:
    """Rows of `stmt` after the cursor, at most `limit`, and the cursor of the next page (or None).
    `scalars=False`: `stmt` selects columns (one of them labelled `id`); the rows are tuples."""
    if cursor:
        stmt = stmt.where(id_column > decode_cursor(cursor))
    stmt = stmt.order_by(id_column).limit(limit + 1)
    rows = list(session.scalars(stmt) if scalars else session.execute(stmt))
    if len(rows) > limit:
        return rows[:limit], encode_cursor(rows[limit - 1].id)
    return rows, None
