"""Step 1: shape scales of a 1,000-vertex polygon and the finite-clearance Jacobian dF/dp at l = L,
numpy-vectorised against a pure-Python loop in the same run. Goals: < 5 ms and < 50 ms."""

from __future__ import annotations

import math
import statistics
import time

import numpy as np

from app.control.fpm import jacobian, jacobian_loop, shape_scales, shape_scales_loop
from app.control.geometry import parse_assembly_object


def _time(fn, repeat: int) -> float:
    samples = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples)


def star(n: int) -> dict:
    """A non-convex 1,000-vertex star-like outline (radius wobbling between 8 and 10 mm)."""
    t = np.linspace(0, 2 * math.pi, n, endpoint=False)
    r = 9 + np.sin(7 * t)
    return {"kind": "polygon", "vertices_mm": np.column_stack([r * np.cos(t), r * np.sin(t)]).tolist()}


def main() -> None:
    asm = parse_assembly_object({"name": "star-1000", "section": star(1000), "depth_mm": 20.0})
    sec = asm.section
    p = np.array([asm.clearance_m + 2e-5, 1e-5, asm.depth_m, 1e-3, -1e-3, 2e-3])
    t_vec = _time(lambda: shape_scales(sec), 200)
    t_loop = _time(lambda: shape_scales_loop(sec), 20)
    print(f"shape scales, {len(sec.vertices_mm)} vertices: numpy {t_vec * 1e3:.3f} ms, "
          f"python loop {t_loop * 1e3:.3f} ms (x{t_loop / t_vec:.1f}); goal < 5 ms")
    heights = 32
    t_jac = _time(lambda: jacobian(asm, p, heights=heights), 10)
    t_jac_loop = _time(lambda: jacobian_loop(asm, p, heights=heights), 1)
    print(f"Jacobian dF/dp at l = L ({len(sec.vertices_mm)} edges x {heights} heights x 12 states): "
          f"numpy {t_jac * 1e3:.1f} ms, python loop {t_jac_loop * 1e3:.0f} ms (x{t_jac_loop / t_jac:.0f}); goal < 50 ms")


if __name__ == "__main__":
    main()
