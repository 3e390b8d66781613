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


def weights(seed: int, n: int = 64) -> bytes:
    """A small, distinct safetensors file per seed."""
    rng = np.random.default_rng(seed)
    return save({"layer.weight": rng.standard_normal((n, 8)).astype(np.float32), "layer.bias": np.zeros(n, np.float32)})


def store_files(store_dir) -> list[str]:
    """Every file in the store (objects and temporary files), as relative paths."""
    from pathlib import Path

    root = Path(store_dir)
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
