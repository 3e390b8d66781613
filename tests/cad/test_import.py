"""CAD import (step 11): columnar meshes and DXF outlines give the closed-form shape scales within 2 %;
tapered, stepped, chamfered, twisted, sheared, open and non-mesh files are refused with the file and a
reason that names what is wrong (a taper, a step, a twist, a shear) and where."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from app.cad import CadError, ImportOptions, import_cad
from app.control.fpm import shape_scales
from app.control.geometry import GeometryError, parse_assembly_object

from .parts import HEXAGON, L_SHAPE, cone, cylinder, dxf_bytes, export, extrude, loft, revolved, ring, rotated, step_prism

SCALES = ("x", "y", "z", "alpha", "beta")


def scales_of(section: dict) -> np.ndarray:
    asm = parse_assembly_object({"name": "ref", "section": section, "depth_mm": 20})
    s = shape_scales(asm.section)
    return np.array([getattr(s, c) for c in SCALES])


def imported(data: bytes, filename: str, **options):
    r = import_cad(data, filename, ImportOptions(**options))
    return r, scales_of(r.object["section"])


CLOSED_FORM = {  # name: (mesh, exact section, expected kind)
    "circle": (cylinder(5.0, 20.0, 64), {"kind": "circle", "radius_mm": 5.0}, "circle"),
    "hexagon": (extrude(HEXAGON, 25.0), {"kind": "regular_polygon", "sides": 6, "circumradius_mm": 8.0}, "regular_polygon"),
    "rectangle": (extrude([(0, 0), (12, 0), (12, 8), (0, 8)], 30.0), {"kind": "rectangle", "width_mm": 12, "height_mm": 8}, "rectangle"),
    "l-shape": (extrude(L_SHAPE, 20.0), {"kind": "polygon", "vertices_mm": L_SHAPE}, "polygon"),
}


@pytest.mark.parametrize("file_type", ["stl", "stl_ascii", "obj", "ply"])
@pytest.mark.parametrize("shape", sorted(CLOSED_FORM))
def test_columnar_meshes_give_the_closed_form_shape_scales(shape, file_type):
    mesh, exact, kind = CLOSED_FORM[shape]
    suffix = "stl" if file_type.startswith("stl") else file_type
    r, s = imported(export(mesh, file_type), f"part.{suffix}")
    assert r.object["section"]["kind"] == kind
    np.testing.assert_allclose(s, scales_of(exact), rtol=0.02)
    assert r.object["depth_mm"] == pytest.approx(mesh.extents[2])
    assert r.report["axis"] == [0.0, 0.0, 1.0]


def test_a_circle_is_stored_exactly_and_a_hexagon_keeps_its_rotation():
    r, _ = imported(export(cylinder(5.0, 20.0, 32), "stl"), "c.stl")
    assert r.object["section"] == {"kind": "circle", "radius_mm": 5.0, "offset_mm": [0.0, 0.0]}
    r, _ = imported(export(extrude(rotated(HEXAGON, 20.0), 10.0), "stl"), "h.stl")
    assert r.object["section"]["sides"] == 6 and r.object["section"]["rotation_deg"] == pytest.approx(20.0, abs=1e-4)


def test_a_coarse_polygon_is_not_taken_for_a_circle():
    r, _ = imported(export(cylinder(5.0, 20.0, 12), "stl"), "dodecagon.stl")
    assert r.object["section"]["kind"] == "regular_polygon" and r.object["section"]["sides"] == 12


def test_the_axis_is_found_in_any_direction_and_can_be_given():
    mesh = cylinder(5.0, 40.0, 64)
    tilt = np.array([1.0, 2.0, 2.0]) / 3.0
    mesh.apply_transform(trimesh_align([0, 0, 1], tilt))
    mesh.apply_translation([100.0, -50.0, 30.0])
    r, s = imported(export(mesh, "stl"), "tilted.stl")
    assert abs(np.dot(r.report["axis"], tilt)) == pytest.approx(1.0, abs=1e-6)
    assert r.object["section"]["kind"] == "circle" and r.object["depth_mm"] == pytest.approx(40.0, rel=1e-5)
    # the box 12 x 8 x 30 is columnar along all three axes: the longest is taken unless --axis says
    box = export(extrude([(0, 0), (12, 0), (12, 8), (0, 8)], 30.0), "stl")
    r, _ = imported(box, "box.stl", axis="x")
    assert r.object["depth_mm"] == pytest.approx(12.0) and r.report["axis_given"]
    assert sorted([r.object["section"]["width_mm"], r.object["section"]["height_mm"]]) == [8.0, 30.0]


def trimesh_align(a, b):
    import trimesh

    return trimesh.geometry.align_vectors(np.asarray(a, float), np.asarray(b, float))


def test_units_scale_the_part():
    r, _ = imported(export(cylinder(0.5, 2.0, 64), "stl"), "cm.stl", units="cm")
    assert r.object["section"]["radius_mm"] == pytest.approx(5.0) and r.object["depth_mm"] == pytest.approx(20.0)
    r, _ = imported(export(cylinder(0.25, 1.0, 64), "stl"), "inch.stl", units="in", depth_mm=15)
    assert r.object["section"]["radius_mm"] == pytest.approx(6.35) and r.object["depth_mm"] == 15


def refusal(data: bytes, filename: str, **options) -> tuple[str, str]:
    with pytest.raises(GeometryError) as info:
        import_cad(data, filename, ImportOptions(**options))
    (err,) = info.value.errors
    return err.field, err.reason


def _number(pattern: str, reason: str) -> float:
    m = re.search(pattern, reason)
    assert m, (pattern, reason)
    return float(m.group(1))


def test_a_tapered_part_is_refused_with_where():
    field, reason = refusal(export(loft(ring(5.0), ring(4.8), 20.0), "stl"), "taper.stl")
    assert field == "file" and "not columnar" in reason and "taper.stl" in reason and "near (" in reason
    # named, and measured between the sections cut 1/14 of the length from each end
    assert "a taper; a peg must have the same section at every height" in reason and "twist" not in reason, reason
    assert "from 1.43 to 18.6 mm along the axis" in reason, reason
    r_low, r_high = 5.0 - 0.2 / 14, 5.0 - 0.2 * 13 / 14  # the frustum's radius there
    assert _number(r"area shrinks by ([0-9.]+) %", reason) == pytest.approx(100 * (1 - (r_high / r_low) ** 2), abs=0.01)
    # the axis option as the asking front end spells it: the CLI's flag, the API's form field
    assert "set --axis if" in reason
    assert "set `axis` if" in refusal(export(loft(ring(5.0), ring(4.8), 20.0), "stl"), "taper.stl", front_end="api")[1]


def test_a_cone_is_a_taper_and_a_twisted_prism_a_twist():
    # the two got the same generic reason before ("a tapered, twisted or stepped part, ...")
    _, taper = refusal(export(cone(6.0, 20.0), "stl"), "cone.stl")
    assert "a taper" in taper and "twist" not in taper, taper
    assert _number(r"area shrinks by ([0-9.]+) %", taper) == pytest.approx(100 * (1 - (1 / 13) ** 2), abs=0.1)  # r(z) = 6 (1 - z/20)
    hexagon = np.asarray(HEXAGON)
    _, twist = refusal(export(loft(hexagon, rotated(hexagon, 10.0), 20.0), "stl"), "twist.stl")
    assert "not columnar" in twist and "(0, 0, 1)" in twist
    assert "a twist" in twist and "taper" not in twist and "shear" not in twist, twist
    assert 0 < _number(r"turns by ([0-9.]+) degrees", twist) <= 10.0  # the loft turns 10 degrees end to end


def test_a_sheared_prism_is_a_shear():
    hexagon = np.asarray(HEXAGON)
    _, reason = refusal(export(loft(hexagon, hexagon + [2.0, 0.0], 20.0), "stl"), "oblique.stl")
    assert "a shear" in reason and "twist" not in reason and "taper" not in reason, reason
    # 2 mm over 20 mm: 0.1 mm per mm, measured over the 17.1 mm between the two sections
    assert _number(r"moves sideways by ([0-9.]+) mm", reason) == pytest.approx(0.1 * 20 * 12 / 14, rel=1e-2)
    assert _number(r"\(([0-9.]+) degrees off the axis\)", reason) == pytest.approx(math.degrees(math.atan(0.1)), rel=1e-2)


def test_a_stepped_part_and_a_chamfered_end_are_named_with_where():
    _, step = refusal(export(revolved([(0, 0), (5, 0), (5, 10), (4, 10), (4, 20), (0, 20)]), "stl"), "stepped.stl")
    assert "a step (a shoulder at 10 mm along the axis)" in step and "taper" not in step, step
    _, chamfer = refusal(export(revolved([(0, 0), (4, 0), (5, 1), (5, 20), (0, 20)]), "stl"), "chamfer.stl")
    assert "a chamfered, rounded or slanted end (at the bottom end)" in chamfer and "area grows" in chamfer, chamfer
    _, both = refusal(export(revolved([(0, 0), (4, 0), (5, 1), (5, 19), (4, 20), (0, 20)]), "stl"), "chamfers.stl")
    assert "(at both ends)" in both, both


def test_a_finely_tapered_part_is_refused_by_its_sections_as_a_taper():
    # 5 mm to 4.95 mm over 20 mm: 0.14 degrees, within the wall tolerance; the sections are not
    field, reason = refusal(export(loft(ring(5.0), ring(4.95), 20.0), "stl"), "fine-taper.stl")
    assert "not columnar" not in reason and "differs from the one at mid-height" in reason and "a taper" in reason, reason


def test_a_finely_twisted_part_is_refused_as_a_twist():
    # 40 layers turning 0.5 degrees each
    hexagon = np.asarray(HEXAGON)
    import trimesh

    layers = [loft(rotated(hexagon, 0.5 * k), rotated(hexagon, 0.5 * (k + 1)), 0.5) for k in range(40)]
    for k, m in enumerate(layers):
        m.apply_translation([0, 0, 0.5 * k])
    mesh = trimesh.util.concatenate(layers)
    mesh.merge_vertices()
    mesh.update_faces(mesh.unique_faces())
    internal = np.abs(mesh.face_normals[:, 2]) > 0.999
    z = mesh.triangles_center[:, 2]
    mesh.update_faces(~internal | (z < 1e-9) | (z > 20 - 1e-9))
    mesh.remove_unreferenced_vertices()
    assert mesh.is_watertight
    field, reason = refusal(export(mesh, "stl"), "fine-twist.stl")
    # (the layers' split quads tilt their triangles up to 4 degrees: the face test refuses it first)
    assert field == "file" and "a twist" in reason and "taper" not in reason, reason
    # the part turns 1 degree per mm: the turn named is the distance between the two sections named
    lower, upper = map(float, re.search(r"from ([0-9.]+) to ([0-9.]+) mm along the axis", reason).groups())
    assert _number(r"turns by ([0-9.]+) degrees", reason) == pytest.approx(upper - lower, abs=0.3)


def test_an_open_mesh_is_refused():
    mesh = cylinder()
    mesh.update_faces(np.arange(len(mesh.faces)) > 0)
    field, reason = refusal(export(mesh, "stl"), "open.stl")
    assert field == "file" and "not closed" in reason and "boundary edges" in reason


def test_two_bodies_are_refused():
    import trimesh

    a, b = cylinder(), cylinder()
    b.apply_translation([20, 0, 0])
    field, reason = refusal(export(trimesh.util.concatenate([a, b]), "stl"), "two.stl")
    assert "2 separate bodies" in reason


@pytest.mark.parametrize(("data", "filename", "words"), [
    (b"solid nothing\nthis is prose, not facets\n" * 5, "prose.stl", "no triangle mesh"),
    (b"\x00\x01garbage" * 50, "garbage.ply", "not a readable PLY"),
    (b"%PDF-1.4 not an obj\n", "doc.obj", "no triangle mesh"),
    (b"hello", "notes.txt", "unknown file type"),
    (b"", "empty.stl", "empty"),
    (b"just some words\nno drawing here\n", "words.dxf", "not a readable DXF"),
])
def test_non_mesh_files_are_refused(data, filename, words):
    field, reason = refusal(data, filename, depth_mm=20)
    assert field == "file" and words in reason and filename in reason


def test_bad_options_name_their_field():
    stl = export(cylinder(), "stl")
    assert refusal(stl, "c.stl", units="furlong")[0] == "units"
    assert refusal(stl, "c.stl", axis="diagonal")[0] == "axis"
    assert refusal(stl, "c.stl", depth_mm=5000)[0] == "depth_mm"
    assert refusal(stl, "c.stl", clearance_mm=6.0)[0] == "clearance_mm"


# DXF ---------------------------------------------------------------------------------------------


def test_dxf_circle_polyline_and_line_arc_loop():
    r, s = imported(dxf_bytes(lambda m: m.add_circle((100, 50), 5)), "c.dxf", depth_mm=20)
    assert r.object["section"] == {"kind": "circle", "radius_mm": 5.0, "offset_mm": [0.0, 0.0]}
    r, s = imported(dxf_bytes(lambda m: m.add_lwpolyline(HEXAGON, close=True)), "h.dxf", depth_mm=20)
    assert r.object["section"]["kind"] == "regular_polygon"
    np.testing.assert_allclose(s, scales_of({"kind": "regular_polygon", "sides": 6, "circumradius_mm": 8}), rtol=0.02)

    def slot(m):  # a 10 mm slot with round ends of radius 3 mm: two lines and two arcs
        m.add_line((0, 0), (10, 0))
        m.add_arc((10, 3), 3, -90, 90)
        m.add_line((10, 6), (0, 6))
        m.add_arc((0, 3), 3, 90, 270)

    exact = {"kind": "union", "parts": [{"kind": "rectangle", "width_mm": 10, "height_mm": 6},
                                        {"kind": "circle", "radius_mm": 3, "offset_mm": [-5, 0]},
                                        {"kind": "circle", "radius_mm": 3, "offset_mm": [5, 0]}]}
    r, s = imported(dxf_bytes(slot), "slot.dxf", depth_mm=20)
    assert r.object["section"]["kind"] == "polygon"
    np.testing.assert_allclose(s, scales_of(exact), rtol=0.02)


def test_dxf_bulged_polyline_is_an_arc():
    # a closed LWPOLYLINE of two half-circle bulges is a circle of radius 4
    r, _ = imported(dxf_bytes(lambda m: m.add_lwpolyline([(-4, 0, 1.0), (4, 0, 1.0)], format="xyb", close=True)), "b.dxf", depth_mm=10)
    assert r.object["section"]["kind"] == "circle" and r.object["section"]["radius_mm"] == pytest.approx(4.0, rel=1e-3)


def test_dxf_overlapping_circles_are_a_union_and_a_void_is_dropped():
    def fig8(m):
        m.add_circle((-4, 0), 5)
        m.add_circle((4, 0), 5)
        m.add_circle((-4, 0), 1)  # a bore: inside the outline

    r, s = imported(dxf_bytes(fig8), "fig8.dxf", depth_mm=20)
    sec = r.object["section"]
    assert sec["kind"] == "union" and [p["kind"] for p in sec["parts"]] == ["circle", "circle"]
    assert r.report["voids_ignored"] == 1
    exact = {"kind": "union", "parts": [{"kind": "circle", "radius_mm": 5, "offset_mm": [-4, 0]}, {"kind": "circle", "radius_mm": 5, "offset_mm": [4, 0]}]}
    np.testing.assert_allclose(s, scales_of(exact), rtol=1e-9)


def test_dxf_units_from_the_drawing_or_the_option():
    r, _ = imported(dxf_bytes(lambda m: m.add_circle((0, 0), 0.25), units=1), "inch.dxf", depth_mm=20)
    assert r.object["section"]["radius_mm"] == pytest.approx(6.35)
    r, _ = imported(dxf_bytes(lambda m: m.add_circle((0, 0), 0.5), units=1), "inch.dxf", depth_mm=20, units="cm")
    assert r.object["section"]["radius_mm"] == pytest.approx(5.0)
    field, reason = refusal(dxf_bytes(lambda m: m.add_circle((0, 0), 5), units=6), "metres.dxf", depth_mm=20)
    # a 10 m disc: refused by its extent before anything is built, naming the units it was read in
    assert field == "file" and "CIRCLE #" in reason and "$INSUNITS" in reason and "in m" in reason


def test_dxf_refusals():
    assert refusal(dxf_bytes(lambda m: m.add_circle((0, 0), 5)), "c.dxf")[0] == "depth_mm"
    _, reason = refusal(dxf_bytes(lambda m: (m.add_circle((0, 0), 5), m.add_circle((20, 0), 5))), "two.dxf", depth_mm=20)
    assert "2 separate pieces" in reason
    _, reason = refusal(dxf_bytes(lambda m: (m.add_line((0, 0), (10, 0)), m.add_line((10, 0), (10, 10)))), "open.dxf", depth_mm=20)
    assert "do not close" in reason
    _, reason = refusal(dxf_bytes(lambda m: m.add_text("hello")), "text.dxf", depth_mm=20)
    assert "no closed outline" in reason
    assert refusal(dxf_bytes(lambda m: m.add_circle((0, 0), 5)), "c.dxf", depth_mm=20, axis="x")[0] == "axis"


def test_closed_form_circle_scale_values():
    # the reference values themselves, as docs/method.md states them
    assert scales_of({"kind": "circle", "radius_mm": 5})[0] == pytest.approx(math.pi / 2, rel=1e-5)
    assert scales_of({"kind": "regular_polygon", "sides": 6, "circumradius_mm": 8})[0] == pytest.approx(3 * math.sin(math.pi / 6))


# STEP (the [step] extra: cascadio, which the dev install includes) --------------------------------


def test_step_prisms_give_their_sections():
    r, s = imported(step_prism(HEXAGON, 25.0), "hex.step")
    assert r.object["section"] == {"kind": "regular_polygon", "sides": 6, "circumradius_mm": 8.0, "rotation_deg": 0.0, "offset_mm": [0.0, 0.0]}
    assert r.object["depth_mm"] == 25.0 and r.report["format"] == "step"
    r, s = imported(step_prism(L_SHAPE, 20.0), "l-shape.stp")
    np.testing.assert_allclose(s, scales_of({"kind": "polygon", "vertices_mm": L_SHAPE}), rtol=1e-6)
    # a STEP file carries its unit: --units is refused, not applied twice
    assert refusal(step_prism(HEXAGON, 25.0), "hex.step", units="cm")[0] == "units"


def test_a_tapered_step_part_and_a_broken_step_file_are_refused():
    field, reason = refusal(step_prism(HEXAGON, 25.0).replace(b"25.000000000", b"26.000000000", 1), "skew.step")
    assert field == "file" and "not columnar" in reason, reason  # one top corner 1 mm higher: slanted faces
    field, reason = refusal(b"ISO-10303-21;\nHEADER;\nENDSEC;\nDATA;\nENDSEC;\nEND-ISO-10303-21;\n", "empty.step")
    assert field == "file" and "empty.step is not a readable STEP file" in reason


def test_a_meshed_figure_eight_is_a_polygon_near_the_exact_union():
    import shapely

    # two r = 5 mm circles 8 mm apart, tessellated with 64 segments each, as a CAD export would
    outline = shapely.unary_union([shapely.Point(-4, 0).buffer(5, quad_segs=16), shapely.Point(4, 0).buffer(5, quad_segs=16)])
    r, s = imported(export(extrude(list(outline.exterior.coords)[:-1], 20.0), "stl"), "fig8.stl")
    assert r.object["section"]["kind"] == "polygon"
    exact = {"kind": "union", "parts": [{"kind": "circle", "radius_mm": 5, "offset_mm": [-4, 0]}, {"kind": "circle", "radius_mm": 5, "offset_mm": [4, 0]}]}
    np.testing.assert_allclose(s, scales_of(exact), rtol=0.02)  # measured: within 0.14 %


def test_a_non_manifold_mesh_is_refused_with_where():
    import trimesh

    # two cubes that share one edge only: that edge belongs to four faces
    a = trimesh.creation.box(extents=[10, 10, 10])
    b = trimesh.creation.box(extents=[10, 10, 10])
    b.apply_translation([10, 10, 0])
    field, reason = refusal(export(trimesh.util.concatenate([a, b]), "stl"), "bowtie.stl")
    assert field == "file" and "not manifold" in reason and "near (5, 5, " in reason, reason
