"""A columnar peg from a triangle mesh (trimesh): checks, insertion axis, slices, the section.

The part is accepted only if it is a closed, consistently wound, single body and columnar along
the axis within the tolerances below (docs/method.md, "Step 11"):

- every face is a wall (normal within `WALL_ANGLE_TOL_DEG` of perpendicular to the axis) or a cap
  (normal within the same angle of the axis);
- the sections cut at `SLICES` heights (evenly spread, away from the caps) each differ from the
  one at mid-height by at most `SECTION_TOL` of its area (symmetric difference).

Without a given axis, the candidates are the normals of the mesh's planar facets and largest
faces, its principal axes of inertia and x, y, z; the columnar candidate with the longest extent
wins (a box that is columnar along all three axes is read along its longest side).
"""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np
import shapely
from shapely.geometry import Polygon

from app.cad import CadError, sections
from app.cad.recognise import recentre, recognise

WALL_ANGLE_TOL_DEG = 0.5
SECTION_TOL = 5e-3
SLICES = 7
NAMED_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}
#: Faces and vertices a mesh may have, read from its header (or counted) before it is loaded.
MAX_FACES = 200_000
MAX_VERTICES = 200_000
#: Bytes of one value of each PLY property type (binary); an ASCII value takes at least 2 ("0 ").
PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
             "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def _where(p: np.ndarray) -> str:
    return f"near ({p[0]:.3g}, {p[1]:.3g}, {p[2]:.3g}) mm"


def _ply_counts(data: bytes, filename: str) -> dict[str, int]:
    """{element: count} of a PLY header, each count checked against the bytes that follow it."""
    end = data.find(b"end_header")
    if end < 0:
        return {}  # not a PLY header: trimesh refuses it
    header = data[:end].decode("ascii", "replace").split("\n")
    body = len(data) - end - len(b"end_header")
    binary = any(line.split()[1:2] in (["binary_little_endian"], ["binary_big_endian"]) for line in header if line.startswith("format"))
    counts: dict[str, int] = {}
    least: dict[str, int] = {}
    element = None
    for line in header:
        words = line.split()
        if words[:1] == ["element"] and len(words) >= 3:
            try:
                element, counts[words[1]] = words[1], int(words[2])
            except ValueError:
                raise CadError("file", f"{filename}: the PLY header's element count {words[2]!r} is not a number") from None
            least[element] = 0
        elif words[:1] == ["property"] and element is not None and len(words) >= 3:
            kind = words[2] if words[1] == "list" else words[1]  # a list: at least its count
            least[element] += PLY_SIZES.get(kind, 1) if binary else 2
    need = sum(n * least[e] for e, n in counts.items())
    if any(n < 0 for n in counts.values()) or need > body:
        raise CadError("file", f"{filename}: the PLY header announces {counts}, which needs at least {need} bytes; "
                               f"the file holds {body}")
    return counts


def check_counts(data: bytes, filename: str, fmt: str) -> None:
    """Refuse a mesh with more than `MAX_FACES` faces or `MAX_VERTICES` vertices before loading it,
    from its header (binary STL; PLY, whose counts the file's size must be able to hold) or by
    counting its records (ASCII STL, OBJ)."""
    faces = vertices = 0
    if fmt == "stl":
        if data[:5].lower() == b"solid" and b"facet" in data[:4096]:
            faces = data.count(b"facet normal")
        elif len(data) >= 84 and 84 + 50 * int.from_bytes(data[80:84], "little") == len(data):
            faces = int.from_bytes(data[80:84], "little")  # (trimesh reads a count the size does not match as ASCII)
    elif fmt == "obj":
        faces, vertices = data.count(b"\nf "), data.count(b"\nv ")
    elif fmt == "ply":
        counts = _ply_counts(data, filename)
        faces, vertices = counts.get("face", 0), counts.get("vertex", 0)
    if faces > MAX_FACES or vertices > MAX_VERTICES:
        raise CadError("file", f"{filename}: {faces} faces and {vertices} vertices, more than the {MAX_FACES} faces and "
                               f"{MAX_VERTICES} vertices a mesh may have")


def load_mesh(data: bytes, filename: str, fmt: str, scale: float | None):
    """The file as one trimesh.Trimesh in mm, or CadError("file", ...) naming what is wrong.

    `scale`: millimetres per file unit (None: mm). A STEP file carries its units (OpenCASCADE
    tessellates it in metres for trimesh), so it takes no `scale`.
    """
    import trimesh

    if fmt == "step":
        if scale is not None:
            raise CadError("units", f"{filename}: a STEP file carries its own length unit; leave units out")
        try:
            import cascadio  # noqa: F401  (trimesh's STEP loader)
        except ImportError:
            raise CadError("file", f"{filename}: STEP needs the optional package cascadio (pip install 'refit-assembly[step]')") from None
    else:
        check_counts(data, filename, fmt)
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=fmt, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for unreadable bytes; all mean the same here
        why = "OpenCASCADE could not read or transfer it" if fmt == "step" else f"{type(exc).__name__}: {exc}"
        raise CadError("file", f"{filename} is not a readable {fmt.upper()} {'file' if fmt == 'step' else 'mesh'} ({why})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise CadError("file", f"{filename} holds no triangle mesh (no faces read as {fmt.upper()})")
    mesh = loaded
    if not np.all(np.isfinite(mesh.vertices)):
        raise CadError("file", f"{filename}: {int((~np.isfinite(mesh.vertices)).any(axis=1).sum())} vertices have a coordinate that is not a finite number")
    if fmt == "step":
        mesh.apply_scale(trimesh.units.unit_conversion(mesh.units or "meters", "millimeters"))
    else:
        mesh.apply_scale(scale or 1.0)
    mesh.merge_vertices()
    mesh.remove_unreferenced_vertices()
    return mesh


def check_closed(mesh, filename: str) -> None:
    """Refuse open, non-manifold, inconsistently wound or multi-body meshes, saying where."""
    import trimesh

    counts = trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)
    if len(counts):
        p = mesh.vertices[mesh.edges_sorted[counts[0]]].mean(axis=0)
        raise CadError("file", f"{filename}: the mesh is not closed ({len(counts)} boundary edges, the first {_where(p)}); export a solid")
    unique, inverse = np.unique(mesh.edges_sorted, axis=0, return_inverse=True)
    shared = np.bincount(inverse.reshape(-1))
    if shared.max() > 2:
        p = mesh.vertices[unique[int(np.argmax(shared))]].mean(axis=0)
        raise CadError("file", f"{filename}: the mesh is not manifold ({int((shared > 2).sum())} edges shared by more than two faces, the first {_where(p)})")
    if not mesh.is_winding_consistent:
        raise CadError("file", f"{filename}: the faces are not consistently wound (the normals flip); repair the mesh")
    bodies = mesh.body_count
    if bodies != 1:
        raise CadError("file", f"{filename}: the mesh has {bodies} separate bodies; a peg is one")
    if abs(mesh.volume) <= 1e-9:
        raise CadError("file", f"{filename}: the mesh encloses no volume")


def _frame(axis: np.ndarray) -> np.ndarray:
    """Rows e1, e2, a: a right-handed frame with the insertion axis a; world-aligned when a is."""
    a = axis / np.linalg.norm(axis)
    for named, e1 in (((0, 0, 1), (1, 0, 0)), ((1, 0, 0), (0, 1, 0)), ((0, 1, 0), (0, 0, 1))):
        if abs(np.dot(a, named)) > 1 - 1e-12:
            a = np.asarray(named, float)
            e1 = np.asarray(e1, float)
            return np.vstack([e1, np.cross(a, e1), a])
    ref = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(ref, a)
    e1 /= np.linalg.norm(e1)
    return np.vstack([e1, np.cross(a, e1), a])


def parse_axis(axis: str | None) -> np.ndarray | None:
    if axis is None or axis in ("", "auto"):
        return None
    if axis.lower() in NAMED_AXES:
        return np.array(NAMED_AXES[axis.lower()])
    try:
        v = np.array([float(x) for x in axis.split(",")])
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1e-9:
        raise CadError("axis", f"{axis!r} is not x, y, z, auto or three numbers 'ax,ay,az' of a non-zero direction")
    return v / np.linalg.norm(v)


def _face_classes(mesh, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cos_n = mesh.face_normals @ a
    tol = math.sin(math.radians(WALL_ANGLE_TOL_DEG))
    wall = np.abs(cos_n) <= tol
    cap = np.abs(cos_n) >= math.cos(math.radians(WALL_ANGLE_TOL_DEG))
    return wall, cap


def _candidates(mesh) -> list[np.ndarray]:
    cands = [np.array(v) for v in NAMED_AXES.values()][::-1]  # z first
    cands += list(mesh.facets_normal[np.argsort(mesh.facets_area)[::-1][:12]]) if len(mesh.facets) else []
    cands += list(mesh.face_normals[np.argsort(mesh.area_faces)[::-1][:12]])
    cands += list(mesh.principal_inertia_vectors)
    out: list[np.ndarray] = []
    for c in cands:
        c = c / np.linalg.norm(c)
        if not any(abs(np.dot(c, o)) > 1 - 1e-9 for o in out):
            out.append(c)
    return out


def find_axis(mesh) -> np.ndarray:
    """The columnar candidate with the longest extent; else the one with most cap area."""
    best, best_score = None, (-1.0, -1.0)
    for a in _candidates(mesh):
        wall, cap = _face_classes(mesh, a)
        good = float(mesh.area_faces[wall | cap].sum() / mesh.area)
        proj = mesh.vertices @ a
        extent = float(proj.max() - proj.min())
        # columnar: longest wins; otherwise the direction with most cap area is the one meant
        columnar = good > 1 - 1e-9 and cap.any()
        score = (2.0, extent) if columnar else (float(mesh.area_faces[cap].sum() / mesh.area), good)
        if score > best_score:
            best, best_score = a, score
    assert best is not None
    return best


def _slice(mesh_local, heights: np.ndarray, filename: str) -> list[Polygon]:
    paths = mesh_local.section_multiplane(plane_origin=[0.0, 0.0, 0.0], plane_normal=[0.0, 0.0, 1.0], heights=list(heights))
    out = []
    for h, path in zip(heights, paths):
        polys = [] if path is None else list(path.polygons_full)
        if len(polys) != 1:
            raise CadError("file", f"{filename}: the section at {h:.3g} mm along the axis has {len(polys)} separate outlines; a peg has one")
        out.append(polys[0])
    return out


def _shoulders(local, cap: np.ndarray, lo: float, hi: float) -> list[float]:
    """Heights [mm from the bottom] of the cap faces that lie between the part's ends: shoulders, where a
    change of area is a step rather than a taper."""
    z = local.triangles_center[cap, 2]
    eps = 1e-6 * (hi - lo)
    return sorted({round(float(h - lo), 3) for h in z[(z > lo + eps) & (z < hi - eps)]})


def _off_axis_change(local, bad: np.ndarray, lo: float, hi: float, shoulders: list[float], filename: str) -> str:
    """What the faces off the axis do to the section (a taper, a twist, a shear, a chamfered end), from two
    sections cut near the ends of the band of heights those faces occupy (`sections.describe`)."""
    z = local.triangles[bad][:, :, 2]
    quarter = (hi - lo) / 4
    low, high = z.max(axis=1) <= lo + quarter, z.min(axis=1) >= hi - quarter
    end = None if not np.all(low | high) else "both" if low.any() and high.any() else "bottom" if low.any() else "top"
    band = z[low] if end in ("bottom", "both") else z[high] if end == "top" else z
    b0, b1 = float(band.min()), float(band.max())
    heights = np.array([b0 + (b1 - b0) / (2 * SLICES), b1 - (b1 - b0) / (2 * SLICES)])
    try:
        lower, upper = _slice(local, heights, filename)
        return sections.describe(sections.compare(lower, upper, heights[0] - lo, heights[1] - lo), shoulders=shoulders,
                                 end=end)
    except CadError as exc:  # a section there has no outline or several: say so rather than guess
        return exc.errors[0].reason.removeprefix(f"{filename}: ")
    except Exception:  # noqa: BLE001 - a degenerate (e.g. corrupted) mesh whose sections trimesh cannot build:
        # the refusal stands, only its description is the generic one
        return "a tapered, twisted or stepped part, or one with chamfered, rounded or slanted ends, has no constant section"


def section_from_mesh(data: bytes, filename: str, fmt: str, scale: float | None, axis_opt: str | None,
                      axis_name: str = "--axis") -> tuple[dict[str, Any], dict[str, Any]]:
    """(section dict, report) of a columnar mesh part, or CadError; `axis_name` is how a refusal names
    the axis option (the CLI's flag by default)."""
    import trimesh

    given = parse_axis(axis_opt)
    mesh = load_mesh(data, filename, fmt, scale)
    check_closed(mesh, filename)
    a = given if given is not None else find_axis(mesh)
    frame = _frame(a)
    local = trimesh.Trimesh(vertices=mesh.vertices @ frame.T, faces=mesh.faces, process=False)
    w = local.vertices[:, 2]
    lo, hi = float(w.min()), float(w.max())
    extent = hi - lo
    wall, cap = _face_classes(local, np.array([0.0, 0.0, 1.0]))
    bad = ~(wall | cap)
    axis_txt = ", ".join(f"{x:.4g}" for x in frame[2])
    # what is wrong first (a taper, a twist, ...), then the measurement that found it and what to do
    must = "a peg must have the same section at every height"
    fix = f"export the plain prism; set {axis_name} if the insertion axis is another direction"
    shoulders = _shoulders(local, cap, lo, hi)
    if bad.any():
        tilt = np.degrees(np.arcsin(np.clip(np.abs(local.face_normals[bad, 2]), 0, 1)))
        k = int(np.argmax(np.minimum(tilt, 90 - tilt)))
        dev = float(min(tilt[k], 90 - tilt[k]))
        p = mesh.triangles_center[np.flatnonzero(bad)[k]]
        raise CadError(
            "file",
            f"{filename}: {_off_axis_change(local, bad, lo, hi, shoulders, filename)}; {must} (not columnar along the axis "
            f"({axis_txt}): {int(bad.sum())} faces are neither walls nor caps, up to {dev:.3g} degrees off (tolerance "
            f"{WALL_ANGLE_TOL_DEG} degrees), the worst {_where(p)}; {fix})",
        )
    heights = lo + extent * (np.arange(SLICES) + 0.5) / SLICES
    slices = _slice(local, heights, filename)
    mid = slices[SLICES // 2]
    deviations = []
    for h, s in zip(heights, slices):
        dev = float(shapely.symmetric_difference(s, mid).area / mid.area)
        deviations.append(dev)
        if dev > SECTION_TOL:
            pair = sorted([(h - lo, s), (heights[SLICES // 2] - lo, mid)], key=lambda x: x[0])
            change = sections.compare(pair[0][1], pair[1][1], pair[0][0], pair[1][0])
            raise CadError(
                "file",
                f"{filename}: {sections.describe(change, shoulders=shoulders)}; {must} (the section at {h - lo:.3g} mm along "
                f"the axis differs from the one at mid-height by {dev:.2%} of its area, tolerance {SECTION_TOL:.1%}; {fix})",
            )
    holes = len(mid.interiors)
    outer = Polygon(mid.exterior)
    section = recentre(recognise(outer), outer.centroid.coords[0])
    report = {
        "axis": [round(float(x), 9) for x in frame[2]],
        "axis_given": given is not None,
        "extent_along_axis_mm": round(extent, 6),
        "faces": int(len(mesh.faces)),
        "slices": SLICES,
        "max_section_deviation": max(deviations),
        "holes_ignored": holes,
    }
    return section, report
