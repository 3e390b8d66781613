"""The geometry contract: every section kind resolves, and bad geometry names its field."""

import math

import pytest

from app.control.geometry import MAX_VERTICES, GeometryError, load_assembly_object, parse_assembly_object


def obj(section, **kw):
    return {"name": "t", "section": section, "depth_mm": 20.0, **kw}


def errors_of(data):
    with pytest.raises(GeometryError) as exc:
        parse_assembly_object(data)
    return {e.field: e.reason for e in exc.value.errors}


def test_issue_example_pentagon():
    a = parse_assembly_object(
        {
            "name": "pentagon-A5",
            "section": {"kind": "regular_polygon", "sides": 5, "circumradius_mm": 7.14, "rotation_deg": 0},
            "depth_mm": 20.0,
            "clearance_mm": 0.1,
            "material": {"foundation_modulus_n_per_m3": 1.3e8, "friction": 0.3},
        }
    )
    assert a.section.R_hat_mm == pytest.approx(7.14)
    assert a.section.area_mm2 == pytest.approx(2.5 * 7.14**2 * math.sin(2 * math.pi / 5))
    # rotation 0 puts a vertex on +x
    assert max(a.section.vertices_mm[:, 0]) == pytest.approx(7.14)


def test_material_defaults_are_documented_values():
    a = parse_assembly_object(obj({"kind": "circle", "radius_mm": 5}))
    assert a.k == 1.3e8 and a.mu == 0.3 and a.spec.clearance_mm == 0.1


def test_recentred_on_centroid_in_any_frame():
    square = [[100, 100], [110, 100], [110, 110], [100, 110]]
    a = parse_assembly_object(obj({"kind": "polygon", "vertices_mm": square}))
    assert a.section.centroid_mm == pytest.approx((105, 105))
    assert a.section.vertices_mm.mean(axis=0) == pytest.approx([0, 0], abs=1e-9)
    b = parse_assembly_object(obj({"kind": "rectangle", "width_mm": 10, "height_mm": 10, "offset_mm": [105, 105]}))
    assert b.section.R_hat_mm == pytest.approx(a.section.R_hat_mm)


def test_either_orientation_gives_the_same_outline():
    ccw = [[0, 0], [10, 0], [10, 4], [4, 4], [4, 10], [0, 10]]
    a = parse_assembly_object(obj({"kind": "polygon", "vertices_mm": ccw}))
    b = parse_assembly_object(obj({"kind": "polygon", "vertices_mm": ccw[::-1]}))
    assert a.section.area_mm2 == pytest.approx(b.section.area_mm2) == pytest.approx(64)
    _, na, _ = a.section.edges()
    # outward normals: the edge along y = 0 has normal -y
    assert any(abs(n[1] + 1) < 1e-12 for n in na)


def test_union_of_touching_parts_is_one_piece():
    u = {"kind": "union", "parts": [
        {"kind": "rectangle", "width_mm": 15, "height_mm": 5},
        {"kind": "rectangle", "width_mm": 5, "height_mm": 15},
    ]}
    a = parse_assembly_object(obj(u))
    assert a.section.area_mm2 == pytest.approx(2 * 75 - 25)


@pytest.mark.parametrize(
    "data, field, fragment",
    [
        (obj({"kind": "polygon", "vertices_mm": [[0, 0], [1, 0]]}), "section.vertices_mm", "at least 3"),
        (obj({"kind": "polygon", "vertices_mm": [[0, 0], [10, 10], [10, 0], [0, 10]]}), "section.vertices_mm", "not simple"),
        (obj({"kind": "polygon", "vertices_mm": [[0, 0], [5, 5], [10, 10]]}), "section.vertices_mm", "zero area"),
        (obj({"kind": "union", "parts": [{"kind": "circle", "radius_mm": 2}, {"kind": "circle", "radius_mm": 2, "offset_mm": [10, 0]}]}),
         "section.parts", "one connected piece"),
        (obj({"kind": "circle", "radius_mm": float("nan")}), "section.radius_mm", "finite"),
        (obj({"kind": "circle", "radius_mm": -3}), "section.radius_mm", "greater than or equal to 0.1"),
        (obj({"kind": "circle", "radius_mm": 0.01}), "section.radius_mm", "0.1"),
        (obj({"kind": "rectangle", "width_mm": 2000, "height_mm": 5}), "section.width_mm", "1000"),
        (obj({"kind": "circle", "radius_mm": 5}, clearance_mm=5), "clearance_mm", "not smaller than the part"),
        (obj({"kind": "circle", "radius_mm": 5}, clearance_mm=0), "clearance_mm", "greater than 0"),
        (obj({"kind": "hexagon", "radius_mm": 5}), "section", "unknown kind 'hexagon'"),
        (obj({"kind": "circle", "radius_mm": 5, "colour": "red"}), "section.colour", "unknown field"),
        ({**obj({"kind": "circle", "radius_mm": 5}), "weight": 3}, "weight", "unknown field"),
        ({"section": {"kind": "circle", "radius_mm": 5}, "depth_mm": 20}, "name", "required"),
        (obj({"kind": "regular_polygon", "sides": 2, "circumradius_mm": 5}), "section.sides", "greater than or equal to 3"),
        (obj({"kind": "polygon", "vertices_mm": [[math.cos(t / 1000), math.sin(t / 1000)] for t in range(MAX_VERTICES + 1)]}),
         "section.vertices_mm", f"at most {MAX_VERTICES}"),
        (obj({"kind": "union", "parts": [{"kind": "circle", "radius_mm": 5},
              {"kind": "polygon", "vertices_mm": [[0, 0], [10, 10], [10, 0], [0, 10]]}]}), "section.parts.1.vertices_mm", "not simple"),
        (obj({"kind": "circle", "radius_mm": 5}, depth_mm=float("inf")), "depth_mm", "finite"),
    ],
)
def test_bad_geometry_names_field_and_reason(data, field, fragment):
    errs = errors_of(data)
    assert field in errs, errs
    assert fragment in errs[field], errs[field]


def test_too_many_vertices_in_a_union_in_all():
    ring = [[math.cos(2 * math.pi * t / 3000), math.sin(2 * math.pi * t / 3000)] for t in range(3000)]
    shifted = [[x + 0.5, y] for x, y in ring]
    errs = errors_of(obj({"kind": "union", "parts": [{"kind": "polygon", "vertices_mm": ring}, {"kind": "polygon", "vertices_mm": shifted}]}))
    assert f"more than the bound of {MAX_VERTICES:,}" in errs["section"]


def test_load_from_file_errors(tmp_path):
    with pytest.raises(GeometryError, match="does not exist"):
        load_assembly_object(str(tmp_path / "missing.json"))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(GeometryError, match="not valid JSON"):
        load_assembly_object(str(bad))
