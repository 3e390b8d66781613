"""The cost bound of the geometry contract (`section_cost`, `check_cost`) and ETCL's refusals of numbers
that would make it divide by zero or overflow (issue 31)."""

from __future__ import annotations

import json
import math
from importlib.resources import files

import pytest

from app.control.etcl import Gains, Reference, reconfigure
from app.control.geometry import (CIRCLE_VERTICES, MAX_SECTIONS, MAX_VERTICES, AssemblyObject, GeometryError,
                                  parse_assembly_object, section_cost)

CIRCLE = {"kind": "circle", "radius_mm": 5.0}
GAINS = Gains(x=3.39e-5, y=3.39e-5, z=5.0e-5, alpha=1.2e-2, beta=1.2e-2, gamma=8.0e-3)


def cost(section: dict) -> int:
    return section_cost(AssemblyObject.model_validate({"name": "t", "section": section, "depth_mm": 20.0}).section)


def union(*parts: dict) -> dict:
    return {"kind": "union", "parts": list(parts)}


def square(x: float, y: float = 0.0, side: float = 2.0) -> dict:
    """A square as a (non-convex for the cost: any) polygon."""
    h = side / 2
    return {"kind": "polygon", "vertices_mm": [[x - h, y - h], [x + h, y - h], [x + h, y + h], [x - h, y + h]]}


def test_a_circle_costs_its_polygon_and_resolves_to_it():
    assert cost(CIRCLE) == CIRCLE_VERTICES == 1024
    assert len(parse_assembly_object({"name": "c", "section": CIRCLE, "depth_mm": 20.0}).section.vertices_mm) == CIRCLE_VERTICES


def test_leaves_cost_their_vertices():
    assert cost({"kind": "rectangle", "width_mm": 2, "height_mm": 3}) == 4
    assert cost({"kind": "regular_polygon", "sides": 7, "circumradius_mm": 3}) == 7
    assert cost(square(0)) == 4


def test_a_union_costs_its_parts_and_the_crossings_they_can_have():
    assert cost(union(CIRCLE, CIRCLE)) == 2 * 1024 + 2  # homothetic circles cross at most twice
    assert cost(union(CIRCLE, {**CIRCLE, "offset_mm": [20, 0]})) == 2 * 1024  # boxes apart: no crossing
    rect = {"kind": "rectangle", "width_mm": 4, "height_mm": 4}
    assert cost(union(CIRCLE, rect)) == 1028 + 2 * 4  # two convex outlines: 2 min(n, m)
    assert cost(union(square(0), square(1))) == 4 + 4 + 4 * 4  # two polygons: every pair of edges
    assert cost(union(rect, square(1))) == 4 + 4 + 2 * 4  # a convex outline and a polygon: 2 n
    # a nested union is one (non-convex) outline of its parts' vertices and crossings
    inner = union(square(0), square(1))
    assert cost(union(inner, square(0.5))) == 24 + 4 + (8 + 16) * 4


def test_offsets_move_a_part_s_box():
    apart = union(square(0), {**union(square(0)), "offset_mm": [10, 0]})
    assert cost(apart) == 8


def test_many_identical_circles_are_refused_naming_the_bound():
    with pytest.raises(GeometryError) as exc:
        parse_assembly_object({"name": "c", "section": union(*[CIRCLE] * 33), "depth_mm": 20.0})
    (err,) = exc.value.errors
    assert err.field == "section"
    assert err.reason.startswith(f"costs {33 * 1024 + 528 * 2:,} vertices, more than the bound of {MAX_VERTICES:,}")


def test_too_many_sections_are_refused_before_their_cost_is_counted():
    tree = union(*[union(*[{"kind": "rectangle", "width_mm": 1, "height_mm": 1}] * 64)] * 4)  # 261 sections, 1,024 vertices
    with pytest.raises(GeometryError, match=f"more than the bound of {MAX_SECTIONS}"):
        parse_assembly_object({"name": "c", "section": tree, "depth_mm": 20.0})


def test_every_preset_costs_well_under_the_bound():
    presets = json.loads(files("app.presets").joinpath("paper_objects.json").read_text())
    costs = [cost(o["object"]["section"]) for g in presets["groups"].values() for o in g["objects"]]
    assert len(costs) == 10 and max(costs) == 2068 < MAX_VERTICES  # B1, the dual cylinder: two circles and a bar


def _assembly(**material: float):
    return parse_assembly_object({"name": "o", "section": CIRCLE, "depth_mm": 20.0, "material": material})


def test_modulus_bounds_are_where_the_object_enters():
    for k in (1e-300, 999.0, 1.1e14, 1e308):
        with pytest.raises(GeometryError) as exc:
            _assembly(foundation_modulus_n_per_m3=k)
        assert [e.field for e in exc.value.errors] == ["material.foundation_modulus_n_per_m3"]


def test_etcl_with_the_extreme_numbers_inside_the_bounds_stays_finite():
    """The smallest and largest plant gains the bounds allow, with gains at the upload bounds (1e-12, 1e12)."""
    small = parse_assembly_object({"name": "s", "section": {"kind": "rectangle", "width_mm": 1000, "height_mm": 0.1},
                                   "depth_mm": 0.1, "clearance_mm": 0.01, "material": {"foundation_modulus_n_per_m3": 1e3, "friction": 1e-9}})
    big = parse_assembly_object({"name": "b", "section": {"kind": "circle", "radius_mm": 1000}, "depth_mm": 1000,
                                 "material": {"foundation_modulus_n_per_m3": 1e14, "friction": 2}})
    for target, ref, g in ((small, big, 1e12), (big, small, 1e-12)):
        for law in ("theorem", "paper"):
            res = reconfigure(target, [Reference(ref, Gains(*[g] * 6))], law)
            values = [*res.gains.as_dict().values(), *res.spread.values()]
            assert all(math.isfinite(v) and v > 0 for v in res.gains.as_dict().values()) and all(map(math.isfinite, values))


def test_a_frictionless_target_names_friction_for_the_theorem_law():
    mu0 = _assembly(friction=0.0)
    with pytest.raises(GeometryError) as exc:
        reconfigure(mu0, [Reference(_assembly(), GAINS)], "theorem")
    assert [e.field for e in exc.value.errors] == ["material.friction"]
    with pytest.raises(GeometryError) as exc:
        reconfigure(_assembly(), [Reference(mu0, GAINS)], "theorem")
    assert [e.field for e in exc.value.errors] == ["references.0.material.friction"]
    assert reconfigure(mu0, [Reference(_assembly(), GAINS)], "paper").gains.z > 0  # the paper law has no mu


def test_gains_that_overflow_name_the_reference():
    with pytest.raises(GeometryError) as exc:
        reconfigure(_assembly(), [Reference(_assembly(), GAINS), Reference(_assembly(), GAINS.scaled(1e308 / 3.39e-5))], "theorem",
                    reference_field="reference")
    assert [e.field for e in exc.value.errors] == ["reference.1"]
