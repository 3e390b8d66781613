"""A section from a 2-D DXF drawing (ezdxf): closed outlines in the modelspace's XY plane.

Closed LWPOLYLINE/POLYLINE (bulges are arcs), CIRCLE, closed ELLIPSE and SPLINE are outlines by
themselves; LINE, ARC and open polylines are joined end to end into closed loops by ezdxf's
edgeminer (gap tolerance `GAP_TOL_MM`). Curves are flattened (ezdxf's path flattening) to a
tolerance relative to their size (`FLATTEN_REL_TOL`, at least `FLATTEN_TOL_MM`) and circles are kept
exact. An outline inside another is a void (the contract keeps the outer surface only, as for a
union's enclosed void); several outer outlines must overlap into one piece and become a `union` of
their sections.

A drawing is untrusted input: every entity's numbers must be finite and its extent (from its
definition, after units) within the contract's size before anything is flattened, and the entities
and the points they flatten to are capped (`MAX_ENTITIES`, `MAX_POINTS`), so that a small file
cannot ask for gigabytes (a bulge arc of radius 1e6 m is refused at once).
"""

from __future__ import annotations

import io
import math
from typing import Any, Iterable, Iterator

import shapely
from ezdxf.math import BoundingBox, Vec2, Vec3
from shapely.geometry import Polygon

from app.cad import UNITS_MM, CadError
from app.cad.recognise import recentre, recognise
from app.control.geometry import MAX_SIZE_MM

#: Curves are flattened to this fraction of their outline's size, and never finer than FLATTEN_TOL_MM.
FLATTEN_REL_TOL = 1e-4
FLATTEN_TOL_MM = 1e-3
#: Lines, arcs, curves and outlines a drawing may have (modelspace entities of the types read here).
MAX_ENTITIES = 5_000
#: Points all outlines together may flatten to (the contract keeps at most 4,096 after simplifying: `MAX_VERTICES`).
MAX_POINTS = 200_000
#: How long ezdxf may search for closed loops among loose lines and arcs.
LOOP_SEARCH_S = 2.0
#: A union has at most this many parts (the contract's limit).
MAX_PARTS = 64
GAP_TOL_MM = 1e-6
#: $INSUNITS codes (DXF reference) of the units this importer knows
INSUNITS = {1: "in", 2: "ft", 4: "mm", 5: "cm", 6: "m", 13: "um"}
CLOSED_TYPES = ("LWPOLYLINE", "POLYLINE", "CIRCLE", "ELLIPSE", "SPLINE")
EDGE_TYPES = ("LINE", "ARC", "LWPOLYLINE", "POLYLINE", "ELLIPSE", "SPLINE")


def _read(data: bytes, filename: str):
    import ezdxf
    from ezdxf import recover

    try:
        doc, auditor = recover.read(io.BytesIO(data))
    except (ezdxf.DXFError, UnicodeDecodeError, ValueError) as exc:
        raise CadError("file", f"{filename} is not a readable DXF drawing ({exc})") from None
    except (IndexError, KeyError, TypeError, AttributeError, AssertionError) as exc:  # ezdxf's parser on truncated or mangled structures (fuzzed)
        raise CadError("file", f"{filename} is not a readable DXF drawing ({type(exc).__name__} in its structure)") from None
    if auditor.has_errors:
        raise CadError("file", f"{filename}: the DXF has {len(auditor.errors)} unrecoverable errors (the first: {auditor.errors[0].message})")
    return doc


def _is_closed(e) -> bool:
    t = e.dxftype()
    if t == "CIRCLE":
        return True
    if t in ("LWPOLYLINE", "POLYLINE"):
        return bool(e.is_closed)
    if t == "ELLIPSE":
        return abs(abs(e.dxf.end_param - e.dxf.start_param) - 2 * 3.141592653589793) < 1e-9
    if t == "SPLINE":
        return bool(e.closed)
    return False


def _polygon(points, what: str, filename: str) -> Polygon:
    pts = [(p.x, p.y) for p in points]
    poly = Polygon(pts)
    if len(pts) < 3 or not poly.is_valid or poly.area <= 0:
        reason = "collapses to no area" if len(pts) < 3 or poly.area <= 0 else shapely.is_valid_reason(poly)
        raise CadError("file", f"{filename}: {what} is not a simple closed outline ({reason})")
    return poly


def _numbers(e) -> Iterator[float]:
    """Every number an entity carries (attributes, vertices, bulges, spline points, knots, weights)."""
    t = e.dxftype()
    values: list[Any] = list(e.dxf.all_existing_dxf_attribs().values())
    if t == "LWPOLYLINE":
        values += list(e.get_points("xyseb"))
    elif t == "POLYLINE":
        values += [v for vertex in e.vertices for v in vertex.dxf.all_existing_dxf_attribs().values()]
    elif t == "SPLINE":
        values += [*e.control_points, *e.fit_points, *e.knots, *e.weights]
    for v in values:
        if isinstance(v, float):
            yield v
        elif isinstance(v, (tuple, list, Vec3, Vec2)):
            yield from (c for c in v if isinstance(c, float))


def _extent(e) -> tuple[float, float]:
    """(width, height) of a box that holds the entity's curve, in drawing units, from its definition
    (no flattening): a bulge arc stays within its chord's box widened by its sagitta, a spline within
    its control points' box, an ellipse within its major axis around the centre."""
    t = e.dxftype()
    if t in ("CIRCLE", "ARC"):
        return 2 * e.dxf.radius, 2 * e.dxf.radius
    if t == "ELLIPSE":
        m = abs(Vec3(e.dxf.major_axis).magnitude)
        return 2 * m, 2 * m
    if t == "SPLINE":
        pts = [*e.control_points, *e.fit_points]
        pad = 0.0
    elif t == "LINE":
        pts, pad = [e.dxf.start, e.dxf.end], 0.0
    else:  # LWPOLYLINE, POLYLINE: vertices and bulges
        if t == "LWPOLYLINE":
            verts = [(x, y, b) for x, y, b in e.get_points("xyb")]
        else:
            verts = [(v.dxf.location.x, v.dxf.location.y, v.dxf.get("bulge", 0.0)) for v in e.vertices]
        pts = [(x, y) for x, y, _ in verts]
        pad = 0.0
        for (x0, y0, b), (x1, y1, _) in zip(verts, verts[1:] + verts[:1]):
            pad = max(pad, abs(float(b)) * math.hypot(x1 - x0, y1 - y0) / 2)  # the arc's sagitta (>= its overshoot)
    if not pts:
        return 0.0, 0.0
    xs, ys = [p[0] for p in pts], [p[1] for p in pts]
    return max(xs) - min(xs) + 2 * pad, max(ys) - min(ys) + 2 * pad


def _tolerance(size_mm: float) -> float:
    """Flattening tolerance of an outline `size_mm` across: relative, so that the points an arc
    becomes do not grow with its radius (about 160 for a full circle), and never below `FLATTEN_TOL_MM`."""
    return max(FLATTEN_TOL_MM, FLATTEN_REL_TOL * size_mm)


class _Budget:
    """Counts the points the outlines become and refuses the drawing past `MAX_POINTS`."""

    def __init__(self, filename: str):
        self.filename = filename
        self.points = 0

    def add(self, n: int, what: str) -> None:
        self.points += n
        if self.points > MAX_POINTS:
            raise CadError("file", f"{self.filename}: the outlines flatten to more than {MAX_POINTS} points (at {what}), "
                                   "the limit of points in a drawing")

    def take(self, points: Iterable, what: str) -> list:
        out = []
        for p in points:  # ezdxf flattens lazily: stop at the cap, not after building everything
            out.append(p)
            self.add(1, what)
        return out


def _checked(e, filename: str, scale: float, units_note: str) -> tuple[str, float]:
    """(where, size in mm) of an entity whose numbers are finite and whose extent fits the contract."""
    where = f"{e.dxftype()} #{e.dxf.handle}"
    if any(not math.isfinite(v) for v in _numbers(e)):
        raise CadError("file", f"{filename}: {where} has a coordinate, bulge or parameter that is not a finite number")
    w, h = _extent(e)
    size = max(w, h) * scale
    if size > MAX_SIZE_MM:
        raise CadError("file", f"{filename}: {where} spans {w * scale:.4g} x {h * scale:.4g} mm{units_note}, more than the "
                               f"{MAX_SIZE_MM:g} mm a section may span; set units if that is wrong")
    return where, size


def _outlines(doc, filename: str, scale: float, units_note: str = "") -> list[tuple[Polygon, dict[str, Any] | None]]:
    """(polygon in mm, exact section or None) of every closed outline of the modelspace.

    Every entity is checked (finite numbers, extent within the contract's size, counted against
    `MAX_ENTITIES`) before any curve is flattened; the points flattened count against `MAX_POINTS`."""
    from ezdxf import edgeminer, edgesmith, path

    out: list[tuple[Polygon, dict[str, Any] | None]] = []
    budget = _Budget(filename)
    entities = [e for e in doc.modelspace() if e.dxftype() in CLOSED_TYPES or e.dxftype() in EDGE_TYPES]
    if len(entities) > MAX_ENTITIES:
        raise CadError("file", f"{filename}: {len(entities)} lines, arcs, curves and outlines, more than the {MAX_ENTITIES} "
                               "a drawing may have")
    loose = []
    for e in entities:
        t = e.dxftype()
        where, size = _checked(e, filename, scale, units_note)
        if t in CLOSED_TYPES and _is_closed(e):
            if t == "CIRCLE":
                c, r = e.dxf.center, e.dxf.radius * scale
                if r <= 0:
                    raise CadError("file", f"{filename}: {where} has radius 0")
                circle = {"kind": "circle", "radius_mm": round(r, 6), "offset_mm": [round(c.x * scale, 6), round(c.y * scale, 6)]}
                step = math.acos(max(-1.0, 1 - _tolerance(size) / r))  # half the angle one chord spans
                quad_segs = min(256, max(8, math.ceil(math.pi / (4 * step))))
                budget.add(4 * quad_segs + 1, where)  # before the polygon is built: a refused drawing builds no more
                disc = shapely.Point(c.x * scale, c.y * scale).buffer(r, quad_segs=quad_segs)
                out.append((disc, circle))
                continue
            p = path.make_path(e).transform(_scale_matrix(scale))
            out.append((_polygon(budget.take(p.flattening(_tolerance(size)), where), where, filename), None))
        elif t in EDGE_TYPES:
            loose.append(e)
    if loose:
        edges = list(edgesmith.edges_from_entities_2d(loose, gap_tol=GAP_TOL_MM))
        deposit = edgeminer.Deposit(edges, gap_tol=GAP_TOL_MM)
        while deposit.edges:
            try:
                loop = edgeminer.find_loop(deposit, timeout=LOOP_SEARCH_S)
            except TimeoutError:
                raise CadError("file", f"{filename}: {len(deposit.edges)} lines/arcs could not be joined into closed loops "
                                       f"within {LOOP_SEARCH_S:g} s; draw the outline as one closed polyline") from None
            if not loop:
                ends = deposit.edges[0]
                raise CadError(
                    "file",
                    f"{filename}: {len(deposit.edges)} lines/arcs do not close into a loop (one runs from "
                    f"({ends.start.x:.4g}, {ends.start.y:.4g}) to ({ends.end.x:.4g}, {ends.end.y:.4g})); close the outline",
                )
            p = edgesmith.path2d_from_chain(loop).transform(_scale_matrix(scale))
            box = BoundingBox(p.control_vertices())
            what = f"a loop of {len(loop)} lines/arcs"
            size = max(box.size.x, box.size.y) if box.has_data else 0.0
            out.append((_polygon(budget.take(p.flattening(_tolerance(size)), what), what, filename), None))
            rest = edgeminer.subtract_edges(deposit.edges, loop)
            if not rest:
                break
            deposit = edgeminer.Deposit(rest, gap_tol=GAP_TOL_MM)
    return out


def _outer(outlines: list[tuple[Polygon, dict[str, Any] | None]]) -> list[tuple[Polygon, dict[str, Any] | None]]:
    """The outlines inside no other one (those inside are voids), found with a spatial index."""
    polys = [p for p, _ in outlines]
    inside, container = shapely.STRtree(polys).query(polys, predicate="within")
    void = {int(i) for i, j in zip(inside, container) if i != j}
    return [o for k, o in enumerate(outlines) if k not in void]


def _scale_matrix(scale: float):
    from ezdxf.math import Matrix44

    return Matrix44.scale(scale, scale, scale)


def drawing_units(doc) -> str | None:
    return INSUNITS.get(int(doc.header.get("$INSUNITS", 0)))


def outline_from_dxf(data: bytes, filename: str, scale: float | None) -> tuple[dict[str, Any], dict[str, Any]]:
    """(section dict, report) of a DXF drawing's outline(s), or CadError."""
    doc = _read(data, filename)
    units = None
    if scale is None:
        units = drawing_units(doc)
        scale = UNITS_MM[units] if units else 1.0
    units_note = f" (read in {units} per its $INSUNITS)" if units else ""
    outlines = _outlines(doc, filename, scale, units_note)
    if not outlines:
        raise CadError("file", f"{filename}: no closed outline in the modelspace (closed polylines, circles, or loops of lines and arcs)")
    outer = _outer(outlines)
    if not outer:
        raise CadError("file", f"{filename}: its {len(outlines)} outlines lie on top of each other; draw each once")
    if len(outer) > MAX_PARTS:
        raise CadError("file", f"{filename}: {len(outer)} outlines inside no other one; a peg is one piece, a union of at most {MAX_PARTS}")
    merged = shapely.unary_union([p for p, _ in outer])
    if merged.geom_type != "Polygon":
        raise CadError("file", f"{filename}: the {len(outer)} outlines form {len(merged.geoms)} separate pieces; a peg is one")
    parts = [ex if ex is not None else recognise(p) for p, ex in outer]
    section = parts[0] if len(parts) == 1 else {"kind": "union", "parts": parts}
    section = recentre(section, merged.centroid.coords[0])
    report = {"outlines": len(outlines), "voids_ignored": len(outlines) - len(outer), "units_from_drawing": units}
    return section, report
