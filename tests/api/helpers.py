"""Sample bodies for the API tests."""

from __future__ import annotations

import uuid

import numpy as np
from safetensors.numpy import save

GAINS = {"x": 3.39e-5, "y": 3.39e-5, "z": 5.0e-5, "alpha": 1.2e-2, "beta": 1.2e-2, "gamma": 8.0e-3}


def unique(prefix: str) -> str:
    return f"{prefix}-{uuid.uuid4().hex[:10]}"


def cuboid(name: str | None = None, side: float = 10.0) -> dict:
    return {"name": name or unique("cuboid"), "section": {"kind": "rectangle", "width_mm": side, "height_mm": side}, "depth_mm": 20.0, "clearance_mm": 0.1}


def pentagon(name: str | None = None) -> dict:
    return {"name": name or unique("pentagon"), "section": {"kind": "regular_polygon", "sides": 5, "circumradius_mm": 7.14}, "depth_mm": 20.0}


def weights(seed: int, part: str = "actor", hidden: tuple[int, ...] = (16,)) -> bytes:
    """A small, distinct agent part per seed: an actor (obs 12 -> hidden -> 6) or a critic (18 -> hidden
    -> 1) with the tensor names of app/learning/networks.py, the layout the API reads from the headers."""
    rng = np.random.default_rng(seed)
    sizes, prefix = ([12, *hidden, 6], "") if part == "actor" else ([18, *hidden, 1], "net.")
    tensors = {}
    for k in range(len(sizes) - 1):
        tensors[f"{prefix}{2 * k}.weight"] = rng.standard_normal((sizes[k + 1], sizes[k])).astype(np.float32)
        tensors[f"{prefix}{2 * k}.bias"] = np.zeros(sizes[k + 1], np.float32)
    return save(tensors)


def store_files(store_dir) -> list[str]:
    """Every file in the store (objects and temporary files), as relative paths."""
    from pathlib import Path

    root = Path(store_dir)
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
