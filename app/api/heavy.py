"""CPU-heavy work of the API: off the event loop, on a small thread pool of its own, cached where it repeats.

Resolving a geometry (shapely), drawing it and validating a large JSON body take milliseconds to tens
of milliseconds of CPU each (bounded by `app.control.geometry.MAX_VERTICES`). On the event loop they
would stall every other request; on starlette's default thread pool (anyio's 40 tokens) they would
compete with every sync route, /health included (it is a sync route: it needs a free token to answer),
so that 48 parallel drawings of heavy objects left /health waiting for seconds (issue 31). Here they
run on `HEAVY_THREADS` threads of their own (`run_heavy`): a burst queues on this limiter while the
default pool stays free. Two threads, because the work holds the GIL most of the time: more threads
would not finish the queue sooner, only take more of the interpreter from the event loop.

Stored objects do not change (there is no update route), so what is computed from one is cached by
its id and creation time (an id that SQLite hands out again after a delete comes with a new
`created_at`): the resolved outline (`stored_assembly`, which ETCL and the drawing share) and the
drawing itself (`stored_drawing`), each in a bounded LRU.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from functools import partial
from typing import Any, Generic, TypeVar

import anyio
import anyio.to_thread

from app.control.drawing import section_svg
from app.api.errors import ApiError
from app.control.geometry import Assembly, FieldError, GeometryError, parse_assembly_object
from app.registry.models import AssemblyObjectRow

T = TypeVar("T")
V = TypeVar("V")

#: Threads that CPU-heavy work may use at once (see the module's docstring).
HEAVY_THREADS = 2
#: Resolved outlines kept: at most 4,096 vertices each (about 100 kB with the polygon), so 10-20 MB.
ASSEMBLY_CACHE_ENTRIES = 128
#: Drawings kept, and their total size: a drawing has at most 2,000 points (about 40 kB).
DRAWING_CACHE_ENTRIES = 512
DRAWING_CACHE_BYTES = 16 * 2**20

_limiter: anyio.CapacityLimiter | None = None


def heavy_limiter() -> anyio.CapacityLimiter:
    """The limiter of CPU-heavy work (one per process; anyio binds it to the running loop on first use)."""
    global _limiter
    if _limiter is None:
        _limiter = anyio.CapacityLimiter(HEAVY_THREADS)
    return _limiter


async def run_heavy(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """`fn(*args, **kwargs)` on a thread of the heavy-work limiter; exceptions propagate as raised."""
    return await anyio.to_thread.run_sync(partial(fn, *args, **kwargs), limiter=heavy_limiter())


class Lru(Generic[V]):
    """A thread-safe LRU bounded in entries and in total size (`size_of` of each value)."""

    def __init__(self, max_entries: int, max_size: int | None = None, size_of: Callable[[V], int] = lambda _: 0):
        self.max_entries, self.max_size, self.size_of = max_entries, max_size, size_of
        self._items: OrderedDict[Any, V] = OrderedDict()
        self._size = 0
        self._lock = threading.Lock()

    def get(self, key: Any) -> V | None:
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
            return value

    def put(self, key: Any, value: V) -> None:
        size = self.size_of(value)
        if self.max_size is not None and size > self.max_size:
            return
        with self._lock:
            if (old := self._items.pop(key, None)) is not None:
                self._size -= self.size_of(old)
            self._items[key] = value
            self._size += size
            while len(self._items) > self.max_entries or (self.max_size is not None and self._size > self.max_size):
                _, dropped = self._items.popitem(last=False)
                self._size -= self.size_of(dropped)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._size = 0

    def __len__(self) -> int:
        return len(self._items)


assemblies: Lru[Assembly] = Lru(ASSEMBLY_CACHE_ENTRIES)
drawings: Lru[str] = Lru(DRAWING_CACHE_ENTRIES, DRAWING_CACHE_BYTES, size_of=len)


def _row_key(row: AssemblyObjectRow) -> tuple[int, str]:
    return row.id, row.created_at.isoformat()


def stored_assembly(row: AssemblyObjectRow, field: str = "") -> Assembly:
    """The stored object resolved (cached: never resolved again once it succeeded).

    An object stored before one of today's bounds (a modulus of 1e-300, 30,000 circles) is a 409 naming
    `field` + the field it breaks: the request is valid, what is stored conflicts with the contract."""
    key = _row_key(row)
    if (cached := assemblies.get(key)) is not None:
        return cached
    try:
        assembly = parse_assembly_object(row.geometry)
    except GeometryError as exc:
        raise stored_conflict(exc, field, f"stored object {row.id} is outside the contract (stored before this bound; "
                                          "store it again within it)") from None
    assemblies.put(key, assembly)
    return assembly


def stored_conflict(exc: GeometryError, field: str, context: str) -> ApiError:
    """A 409 naming each field of `exc` below `field`: stored state that the request cannot be answered from."""
    errors = [FieldError(f"{field}{e.field}", f"{context}: {e.reason}") for e in exc.errors]
    return ApiError(409, "; ".join(str(e) for e in errors), errors)


def _draw(row: AssemblyObjectRow, size_px: int) -> str:
    key = (*_row_key(row), size_px)
    if (cached := drawings.get(key)) is not None:  # drawn by a request queued before this one
        return cached
    svg = section_svg(stored_assembly(row).section, size_px=size_px, title=row.name)
    drawings.put(key, svg)
    return svg


async def stored_drawing(row: AssemblyObjectRow, size_px: int) -> str:
    """The section drawing of a stored object: from the cache on the event loop, else drawn on the heavy pool."""
    if (cached := drawings.get((*_row_key(row), size_px))) is not None:
        return cached
    return await run_heavy(_draw, row, size_px)
