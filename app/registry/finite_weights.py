"""Whether an uploaded safetensors file's tensors are whole and finite, checked before it is stored (issue 31).

An agent whose weights are NaN or infinite was stored (201) and only failed in the jobs that used
it. The API now reads every tensor of the actor and critic before anything is stored and refuses
one with a NaN or an infinity (422 naming the part and the tensor). It also checks first that the
header's data offsets tile the file's data exactly, as the safetensors library does: since a request
never deletes a stored file (app/registry/gc.py), a critic cut short must be refused before the
actor is stored, or the actor's file would wait for the garbage collection.

The check reads the tensors' bytes straight from the upload, a chunk at a time (at most CHUNK bytes
in memory, whatever the file's size), and tests the IEEE 754 exponent bits: a value is not finite
exactly when all of its exponent bits are set (NaN or +-inf), for F16, BF16, F32 and F64 alike. The
bit test is used instead of safetensors' numpy framework because that has no BF16, one of the dtypes
an agent may have (app/registry/agent_layout.py FLOAT_DTYPES). The safetensors library still checks
every file when it is stored (app/api/routers/controllers.py); this is the part of its check that
needs no file path.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import BinaryIO

import numpy as np

from app.registry.agent_layout import MAX_HEADER_BYTES

#: Bytes of tensor data in memory at once; a multiple of every dtype's size.
CHUNK = 1 << 20

#: Bytes per element of every dtype safetensors knows.
ITEM_BYTES = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "U64": 8, "I32": 4, "U32": 4, "I16": 2, "U16": 2,
              "I8": 1, "U8": 1, "BOOL": 1, "F8_E4M3": 1, "F8_E5M2": 1}

#: dtype -> (unsigned integer of its width, little-endian; the mask of its exponent bits)
EXPONENT_BITS: dict[str, tuple[np.dtype, int]] = {
    "F16": (np.dtype("<u2"), 0x7C00),
    "BF16": (np.dtype("<u2"), 0x7F80),
    "F32": (np.dtype("<u4"), 0x7F80_0000),
    "F64": (np.dtype("<u8"), 0x7FF0_0000_0000_0000),
}


@dataclass(frozen=True)
class TensorScan:
    """What `scan_tensors` found."""

    problem: str | None
    """Why the tensors' offsets do not tile the file's data (None: they do)."""
    nonfinite: list[str]
    """The float tensors that hold a NaN or an infinity (only looked for when `problem` is None)."""


def scan_tensors(stream: BinaryIO) -> TensorScan:
    """Check the safetensors file in `stream` from its start (and leave it there again). A header that
    cannot be read at all is no problem here: the layout check (agent_layout.read_header) refuses it."""
    stream.seek(0)
    try:
        spans = _float_spans(stream)
        if isinstance(spans, str):
            return TensorScan(spans, [])
        return TensorScan(None, [name for name, (dtype, start, end) in spans.items() if not _finite(stream, dtype, start, end)])
    finally:
        stream.seek(0)


def _float_spans(stream: BinaryIO) -> dict[str, tuple[str, int, int]] | str:
    """Tensor name -> (dtype, first byte, end byte) in the file for the float tensors of the header, or
    why the header's data offsets do not tile the file's data (each tensor's span its shape's bytes,
    back to back from the first data byte to the file's last)."""
    n = int.from_bytes(stream.read(8), "little")
    if not 0 < n <= MAX_HEADER_BYTES:
        return {}
    try:
        header = json.loads(stream.read(n))
    except (ValueError, RecursionError):
        return {}
    if not isinstance(header, dict):
        return {}
    data_bytes = stream.seek(0, 2) - 8 - n
    spans, tiles = {}, []
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        offsets, shape, dtype = (entry.get(k) for k in ("data_offsets", "shape", "dtype")) if isinstance(entry, dict) else (None,) * 3
        if dtype not in ITEM_BYTES or not isinstance(shape, list) or not all(isinstance(d, int) and d >= 0 for d in shape):
            return {}  # the layout check names what is wrong with it
        if not (isinstance(offsets, list) and len(offsets) == 2 and all(isinstance(o, int) for o in offsets)
                and 0 <= offsets[0] <= offsets[1] and offsets[1] - offsets[0] == math.prod(shape) * ITEM_BYTES[dtype]):
            return f"tensor {name}'s data_offsets do not hold its {dtype} shape {shape}"
        tiles.append(offsets)
        if dtype in EXPONENT_BITS:
            spans[name] = (dtype, 8 + n + offsets[0], 8 + n + offsets[1])
    ends = 0
    for start, end in sorted(tiles):
        if start != ends:
            return "the tensors' data_offsets leave a gap or overlap"
        ends = end
    if ends != data_bytes:
        return f"the tensors hold {ends} bytes of data, the file {data_bytes} (cut short or with bytes after them)"
    return spans


def _finite(stream: BinaryIO, dtype: str, start: int, end: int) -> bool:
    uint, mask = EXPONENT_BITS[dtype]
    stream.seek(start)
    left = end - start
    while left > 0:
        chunk = stream.read(min(CHUNK, left))
        if not chunk:  # the file ends early: the safetensors check refuses it
            return True
        left -= len(chunk)
        bits = np.frombuffer(chunk, uint, count=len(chunk) // uint.itemsize)
        if np.any((bits & uint.type(mask)) == mask):
            return False
    return True
