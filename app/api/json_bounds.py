"""Bounds of free-form JSON fields (a controller's `metrics`): size, element count and depth.

The request gate bounds a whole body (1 MiB, 64 levels), but a free-form field is stored as it came
and sent back on every read: 1 MiB of empty arrays (349,000 of them) cost about 35 MB of Python
objects per controller and 700 MB for a list of 20. Each free-form field therefore has bounds of its
own, far below the body's: `MAX_FREE_JSON_BYTES` serialised (compact JSON), `MAX_FREE_JSON_ELEMENTS`
values (every object, array, string, number, boolean and null counts one; keys do not) and
`MAX_FREE_JSON_DEPTH` levels. The seed registry's source controllers carry about 1.2 kB and 55 elements
of metrics each (evaluation, network, schedule), so the bounds leave 50 times that.

`free_json_problem` walks the value once, without recursion, and stops at the first bound passed.
`too_many_elements` reads the text before it is decoded: decoding and validating 349,000 empty
arrays holds the interpreter for 0.7 s in two C calls, which the event loop cannot interleave with.
"""

from __future__ import annotations

import json
import math
from typing import Any

MAX_FREE_JSON_BYTES = 64 * 1024
MAX_FREE_JSON_ELEMENTS = 4096
MAX_FREE_JSON_DEPTH = 32


def too_many_elements(text: str | bytes, room: int = 0) -> str | None:
    """Why a JSON text holds more elements than a free-form field may (plus `room` for the other fields
    of the same text), from its commas outside strings (one per element but the first of each array or
    object, whatever the whitespace), or None. Run before the text is decoded."""
    from app.api.limits import json_scan

    commas = json_scan(text.encode() if isinstance(text, str) else text).commas
    if commas > MAX_FREE_JSON_ELEMENTS + room:
        return f"holds at least {commas + 1:,} elements, more than {MAX_FREE_JSON_ELEMENTS:,}"
    return None


def free_json_problem(value: Any, max_bytes: int = MAX_FREE_JSON_BYTES, max_elements: int = MAX_FREE_JSON_ELEMENTS,
                      max_depth: int = MAX_FREE_JSON_DEPTH) -> str | None:
    """Why `value` (decoded JSON) passes a bound, as a reason for a 422, or None when it is within them.

    Also refuses NaN and infinite numbers (not JSON: the database's JSON types and browsers refuse them).
    The element count is exact up to the bound and reported in full past it (one pass over the value,
    which the body limit bounds), so the client reads how far over it is."""
    todo: list[tuple[Any, int]] = [(value, 1)]
    elements = 0
    while todo:
        x, depth = todo.pop()
        elements += 1
        if depth > max_depth:
            return f"nested deeper than {max_depth} levels"
        if isinstance(x, dict):
            todo.extend((y, depth + 1) for y in x.values())
        elif isinstance(x, list):
            todo.extend((y, depth + 1) for y in x)
        elif isinstance(x, float) and not math.isfinite(x):
            return "NaN and infinite numbers are not JSON"
    if elements > max_elements:
        return f"holds {elements:,} elements, more than {max_elements:,}"
    size = len(json.dumps(value, separators=(",", ":"), ensure_ascii=False).encode())
    if size > max_bytes:
        return f"is {size:,} bytes as JSON, more than {max_bytes:,}"
    return None
