"""CAD files made in the tests: extruded outlines, cones, revolved profiles and lofts with a taper, twist or
shear (trimesh), DXF drawings (ezdxf), STEP prisms."""

from __future__ import annotations

import io
import math

import numpy as np
import trimesh
from shapely.geometry import Polygon

HEXAGON = [(8 * math.cos(a), 8 * math.sin(a)) for a in np.arange(6) * math.pi / 3]
L_SHAPE = [(0, 0), (16, 0), (16, 6), (6, 6), (6, 14), (0, 14)]


def extrude(outline, height: float) -> trimesh.Trimesh:
    return trimesh.creation.extrude_polygon(Polygon(outline), height)


def cylinder(radius=5.0, height=20.0, sections=64) -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=radius, height=height, sections=sections)


def cone(radius=6.0, height=20.0, sections=64) -> trimesh.Trimesh:
    """A cone with its base on z = 0 and its apex at z = `height`."""
    return trimesh.creation.cone(radius=radius, height=height, sections=sections)


def revolved(profile, sections=64) -> trimesh.Trimesh:
    """A solid of revolution about z from a profile of (radius, z) points [mm], axis points included."""
    return trimesh.creation.revolve(np.asarray(profile, float), sections=sections)


def loft(bottom, top, height: float) -> trimesh.Trimesh:
    """A closed solid between two outlines with the same vertex count (side quads split in two)."""
    bottom, top = np.asarray(bottom, float), np.asarray(top, float)
    n = len(bottom)
    v = np.vstack([np.column_stack([bottom, np.zeros(n)]), np.column_stack([top, np.full(n, height)])])
    faces = [f for i in range(n) for f in ([i, (i + 1) % n, n + (i + 1) % n], [i, n + (i + 1) % n, n + i])]
    faces += [[0, j + 1, j] for j in range(1, n - 1)] + [[n, n + j, n + j + 1] for j in range(1, n - 1)]
    mesh = trimesh.Trimesh(v, faces)
    mesh.fix_normals()
    return mesh


def ring(radius: float, n=48) -> np.ndarray:
    a = 2 * math.pi * np.arange(n) / n
    return radius * np.column_stack([np.cos(a), np.sin(a)])


def rotated(points, deg: float) -> np.ndarray:
    t = math.radians(deg)
    return np.asarray(points, float) @ np.array([[math.cos(t), math.sin(t)], [-math.sin(t), math.cos(t)]])


def export(mesh: trimesh.Trimesh, file_type: str) -> bytes:
    data = mesh.export(file_type=file_type)
    return data.encode() if isinstance(data, str) else data


def dxf_bytes(draw, units: int = 4) -> bytes:
    """A DXF drawing (R2010) made by `draw(modelspace)`; units: $INSUNITS (4 = mm, 1 = inch)."""
    import ezdxf

    doc = ezdxf.new("R2010", units=units)
    draw(doc.modelspace())
    s = io.StringIO()
    doc.write(s)
    return s.getvalue().encode()


def step_prism(outline, height: float, name: str = "prism") -> bytes:
    """A STEP (ISO 10303-21, AP214) B-rep of a straight prism over a CCW outline [mm], planar faces.

    Neither trimesh nor ezdxf writes STEP, so the tests write the few entities a prism needs.
    """
    pts = np.asarray(outline, float)
    n = len(pts)
    lines: list[str] = []

    def add(text: str) -> str:
        lines.append(f"#{len(lines) + 1}={text};")
        return f"#{len(lines)}"

    def r(x: float) -> str:
        return f"{x:.9f}"

    def point(p) -> str:
        return add(f"CARTESIAN_POINT('',({','.join(r(c) for c in p)}))")

    def direction(d) -> str:
        d = np.asarray(d, float) / np.linalg.norm(d)
        return add(f"DIRECTION('',({','.join(r(c) for c in d)}))")

    def placement(origin, axis, ref) -> str:
        return add(f"AXIS2_PLACEMENT_3D('',{point(origin)},{direction(axis)},{direction(ref)})")

    corners = [np.array([*p, 0.0]) for p in pts] + [np.array([*p, height]) for p in pts]
    verts = [add(f"VERTEX_POINT('',{point(c)})") for c in corners]

    def edge(i: int, j: int) -> str:
        d = corners[j] - corners[i]
        line = add(f"LINE('',{point(corners[i])},{add(f'VECTOR({chr(39)}{chr(39)},{direction(d)},{r(np.linalg.norm(d))})')})")
        return add(f"EDGE_CURVE('',{verts[i]},{verts[j]},{line},.T.)")

    bottom = [edge(i, (i + 1) % n) for i in range(n)]
    top = [edge(n + i, n + (i + 1) % n) for i in range(n)]
    side = [edge(i, n + i) for i in range(n)]

    def face(edges: list[tuple[str, bool]], plane: str) -> str:
        oriented = ",".join(add(f"ORIENTED_EDGE('',*,*,{e},{'.T.' if fwd else '.F.'})") for e, fwd in edges)
        bound = add(f"FACE_OUTER_BOUND('',{add(f'EDGE_LOOP({chr(39)}{chr(39)},({oriented}))')},.T.)")
        return add(f"ADVANCED_FACE('',({bound}),{add(f'PLANE({chr(39)}{chr(39)},{plane})')},.T.)")

    faces = [face([(bottom[i], False) for i in reversed(range(n))], placement((0, 0, 0), (0, 0, -1), (1, 0, 0))),
             face([(top[i], True) for i in range(n)], placement((0, 0, height), (0, 0, 1), (1, 0, 0)))]
    for i in range(n):
        j = (i + 1) % n
        t = corners[j] - corners[i]
        outward = (t[1], -t[0], 0.0)
        faces.append(face([(bottom[i], True), (side[j], True), (top[i], False), (side[i], False)], placement(corners[i], outward, t)))
    brep = add(f"MANIFOLD_SOLID_BREP('{name}',{add(f'CLOSED_SHELL({chr(39)}{chr(39)},({chr(44).join(faces)}))')})")
    mm = add("( LENGTH_UNIT() NAMED_UNIT(*) SI_UNIT(.MILLI.,.METRE.) )")
    rad = add("( NAMED_UNIT(*) PLANE_ANGLE_UNIT() SI_UNIT($,.RADIAN.) )")
    sr = add("( NAMED_UNIT(*) SI_UNIT($,.STERADIAN.) SOLID_ANGLE_UNIT() )")
    unc = add(f"UNCERTAINTY_MEASURE_WITH_UNIT(LENGTH_MEASURE(1.E-07),{mm},'distance_accuracy_value','')")
    ctx = add(f"( GEOMETRIC_REPRESENTATION_CONTEXT(3) GLOBAL_UNCERTAINTY_ASSIGNED_CONTEXT(({unc})) "
              f"GLOBAL_UNIT_ASSIGNED_CONTEXT(({mm},{rad},{sr})) REPRESENTATION_CONTEXT('','') )")
    rep = add(f"ADVANCED_BREP_SHAPE_REPRESENTATION('',({brep},{placement((0, 0, 0), (0, 0, 1), (1, 0, 0))}),{ctx})")
    app = add("APPLICATION_CONTEXT('automotive_design')")
    add(f"APPLICATION_PROTOCOL_DEFINITION('international standard','automotive_design',2000,{app})")
    prod = add(f"PRODUCT('{name}','{name}','',({add(f'PRODUCT_CONTEXT({chr(39)}{chr(39)},{app},{chr(39)}mechanical{chr(39)})')}))")
    pdf = add(f"PRODUCT_DEFINITION_FORMATION('','',{prod})")
    pdc = add(f"PRODUCT_DEFINITION_CONTEXT('part definition',{app},'design')")
    pd = add(f"PRODUCT_DEFINITION('design','',{pdf},{pdc})")
    add(f"SHAPE_DEFINITION_REPRESENTATION({add(f'PRODUCT_DEFINITION_SHAPE({chr(39)}{chr(39)},{chr(39)}{chr(39)},{pd})')},{rep})")
    head = ("ISO-10303-21;\nHEADER;\nFILE_DESCRIPTION(('a prism'),'2;1');\n"
            f"FILE_NAME('{name}.step','2026-01-01T00:00:00',(''),(''),'refit tests','refit tests','');\n"
            "FILE_SCHEMA(('AUTOMOTIVE_DESIGN { 1 0 10303 214 1 1 1 1 }'));\nENDSEC;\nDATA;\n")
    return (head + "\n".join(lines) + "\nENDSEC;\nEND-ISO-10303-21;\n").encode()
