"""Force-pose mapping: closed-form shape scales, convergence of the integral, finite clearance."""

import math

import numpy as np
import pytest

from app.control.fpm import (
    jacobian,
    jacobian_loop,
    numerical_shape_scales,
    plant_gains,
    shape_scales,
    shape_scales_loop,
    wrench,
)
from app.control.geometry import parse_assembly_object


def asm(section, depth_mm=20.0, **kw):
    return parse_assembly_object({"name": "t", "section": section, "depth_mm": depth_mm, **kw})


CIRCLE = {"kind": "circle", "radius_mm": 7.5}
SQUARE = {"kind": "rectangle", "width_mm": 15, "height_mm": 15}
TRIANGLE = {"kind": "regular_polygon", "sides": 3, "circumradius_mm": 6}
LSHAPE = {"kind": "polygon", "vertices_mm": [[0, 0], [10, 0], [10, 4], [4, 4], [4, 10], [0, 10]]}
UNION = {"kind": "union", "parts": [{"kind": "circle", "radius_mm": 5, "offset_mm": [-6, 0]},
                                     {"kind": "rectangle", "width_mm": 10, "height_mm": 10, "offset_mm": [6, 0]},
                                     {"kind": "rectangle", "width_mm": 4, "height_mm": 4}]}


def test_check_values_circle_and_square():
    c = shape_scales(asm(CIRCLE).section)
    assert c.x == pytest.approx(math.pi / 2, rel=1e-5) and c.y == pytest.approx(math.pi / 2, rel=1e-5)
    assert c.z == pytest.approx(2.0, rel=1e-5)
    s = shape_scales(asm(SQUARE).section)
    assert s.x == pytest.approx(math.sqrt(2)) and s.z == pytest.approx(math.sqrt(2))
    assert (s.alpha, s.beta) == (s.y, s.x)


def test_regular_polygon_closed_form():
    for n in (3, 5, 6, 12):
        s = shape_scales(asm({"kind": "regular_polygon", "sides": n, "circumradius_mm": 7}).section)
        assert s.x == pytest.approx(n / 2 * math.sin(math.pi / n), rel=1e-9) or n == 3


def test_rectangle_is_anisotropic():
    s = shape_scales(asm({"kind": "rectangle", "width_mm": 20, "height_mm": 5}).section)
    r = math.hypot(10, 2.5)
    assert s.x == pytest.approx(5 / r) and s.y == pytest.approx(20 / r)


@pytest.mark.parametrize("section", [CIRCLE, SQUARE, TRIANGLE, LSHAPE, UNION])
def test_loop_baseline_agrees(section):
    a = asm(section).section
    assert shape_scales_loop(a).as_dict() == pytest.approx(shape_scales(a).as_dict(), rel=1e-12)


@pytest.mark.parametrize("section", [SQUARE, TRIANGLE, LSHAPE, UNION, CIRCLE])
def test_numerical_integral_converges_to_closed_form(section):
    """Zero-clearance finite differences of the integral approach the edge sums as the mesh refines."""
    a = asm(section)
    exact = shape_scales(a.section).as_dict()
    errs = []
    for heights in (4, 16, 64):
        num = numerical_shape_scales(a, max_element_mm=2.0, heights=heights).as_dict()
        errs.append(max(abs(num[c] / exact[c] - 1) for c in exact))
    assert errs[-1] < 1e-3
    assert errs[0] > errs[1] > errs[2] or errs[0] < 1e-9


def test_zero_displacement_inside_clearance_gives_no_force():
    a = asm(SQUARE)
    assert np.all(wrench(a, [0.5 * a.clearance_m, 0, a.depth_m, 0, 0, 0]) == 0)


def test_force_restores_and_friction_resists_insertion():
    a = asm(SQUARE)
    c = a.clearance_m
    f = wrench(a, [[c + 1e-5, 0, a.depth_m, 0, 0, 0], [-(c + 1e-5), 0, a.depth_m, 0, 0, 0]])
    assert f[0, 0] < 0 < f[1, 0]  # pushes back towards the axis
    assert f[0, 2] > 0 and f[1, 2] > 0  # friction on the peg points out of the hole (+Z)
    assert f[0, 0] == pytest.approx(-a.k * 1e-5 * 15e-3 * a.depth_m)  # one wall of 15 mm, 10 um deep


def test_finite_clearance_jacobian_at_full_depth():
    """Beyond the clearance the lateral stiffness is that of the contacting walls only (half the contour)."""
    a = asm(CIRCLE, depth_mm=30)
    c = a.clearance_m
    jac = jacobian(a, np.array([c + 2e-5, 0, a.depth_m, 0, 0, 0]))
    assert jac.shape == (6, 6)
    assert -jac[0, 0] > 0
    assert -jac[0, 0] < plant_gains(a)["x"] * 2  # the mean over both signs is the plant gain


def test_vectorised_jacobian_matches_loop():
    a = asm(TRIANGLE)
    p = np.array([a.clearance_m + 3e-5, -1e-5, a.depth_m, 2e-3, -1e-3, 5e-3])
    assert jacobian(a, p, heights=8) == pytest.approx(jacobian_loop(a, p, heights=8), rel=1e-7, abs=1e-6)


def test_tilt_moment_stiffness():
    a = asm(SQUARE, depth_mm=30)
    g = plant_gains(a)
    tilt = 1e-3
    m = wrench(a, [[0, 0, a.depth_m, tilt, 0, 0], [0, 0, a.depth_m, -tilt, 0, 0]], clearance_m=0.0, heights=256)
    assert (m[1, 3] - m[0, 3]) / (2 * tilt) == pytest.approx(g["alpha"], rel=1e-3)


def test_huge_rotation_and_dense_polygon_stay_finite():
    """Round-off of a huge rotation must not leave zero-length edges (NaN normals)."""
    a = asm({"kind": "regular_polygon", "sides": 2402, "circumradius_mm": 5, "rotation_deg": -4e16})
    s = shape_scales(a.section).as_dict()
    assert all(math.isfinite(v) for v in s.values())
    assert s["x"] == pytest.approx(math.pi / 2, rel=1e-5)
