"""The assembly-object contract: cross-sections, validation and the resolved outline.

An assembly object is plain JSON (CLI files, API bodies, presets, bundle manifests). This module
parses it in two layers:

1. structure, with pydantic (`AssemblyObject.model_validate`): kinds, types, ranges, unknown fields;
2. geometry, with shapely (`resolve`): self-intersection, zero area, a union that falls apart,
   vertex budget, a clearance that does not fit inside the part.

`parse_assembly_object` runs both and raises `GeometryError`, whose `errors` name each field by
its dotted path (``section.parts.1.vertices_mm``) with a reason. The API (step 4) uses the same
two layers, so a CLI user and a REST client read the same message.

Coordinates may be given in any frame: the peg axis is the line of area centroids, so the resolved
outline is recentred on the centroid. Circles are resolved to 1,024-gons (relative error of the
shape scale s_x about 1.6e-6, see docs/method.md).

Resolution is bounded before it starts (`section_cost`): every section costs the vertices its outline
can have (a circle its 1,024-gon's), a union its parts' cost plus the crossings their outlines can
have, and an object that costs more than `MAX_VERTICES` in all is refused naming `section`, so that
no request can buy seconds of shapely time with a few kilobytes of JSON (issue 31).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Annotated, Any, Literal, Union

import numpy as np
import shapely
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

MIN_SIZE_MM = 0.1
MAX_SIZE_MM = 1000.0
#: The most one object's geometry may cost, in vertices (`section_cost`); also the most a polygon or a
#: regular polygon may have. Resolving an object within it takes at most about 15 ms of CPU (a
#: 4,096-vertex star polygon, the slowest shape found; docs/results/step19_geometry-cost.json). The
#: presets cost at most 2,068 (B1: two circles and a bar), the CAD tests' unions as much.
MAX_VERTICES = 4_096
#: Sections (parts and unions together) one object may hold: a union's pairwise crossing count is
#: quadratic in its parts, so their number is bounded before anything is counted.
MAX_SECTIONS = 256
#: Segments per quarter circle when a circle is resolved to a polygon (1,024 vertices in all).
CIRCLE_QUAD_SEGS = 256
CIRCLE_VERTICES = 4 * CIRCLE_QUAD_SEGS
#: Default material: the foundation modulus that puts the paper's cuboid gain K_x = 3.39e-5 m/N
#: near critical stability (method.md section 3), and a steel-on-steel-like friction coefficient.
DEFAULT_FOUNDATION_MODULUS = 1.3e8
#: The foundation modulus k an object may have [N/m^3]: from a very soft foam (1e3, five decades below
#: the default 1.3e8) to well past steel's contact stiffness (E / 1 mm ~ 2e14 would be a rigid wall;
#: 1e14 is the old upper bound). Within it and the size bounds every plant gain k R L s lies between
#: about 1e-20 and 1e15, so ETCL's products and ratios with gains of 1e-12 to 1e12 stay far inside
#: float64 (1e-300 was stored, and its ETCL divided by an underflowed zero: issue 31).
MIN_FOUNDATION_MODULUS, MAX_FOUNDATION_MODULUS = 1e3, 1e14
DEFAULT_FRICTION = 0.3

SizeMM = Annotated[
    float,
    Field(ge=MIN_SIZE_MM, le=MAX_SIZE_MM, allow_inf_nan=False, description="A size in mm, 0.1 to 1000."),
]
CoordMM = Annotated[float, Field(ge=-1e4, le=1e4, allow_inf_nan=False)]
PointMM = tuple[CoordMM, CoordMM]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")
    offset_mm: PointMM = Field((0.0, 0.0), description="Translation [x, y] of this section in mm.")


class CircleSection(_Section):
    kind: Literal["circle"]
    radius_mm: SizeMM


class RectangleSection(_Section):
    kind: Literal["rectangle"]
    width_mm: SizeMM = Field(description="Extent along x in mm.")
    height_mm: SizeMM = Field(description="Extent along y in mm.")


class RegularPolygonSection(_Section):
    kind: Literal["regular_polygon"]
    sides: int = Field(ge=3, le=MAX_VERTICES)
    circumradius_mm: SizeMM
    rotation_deg: float = Field(0.0, allow_inf_nan=False, description="0 puts a vertex on +x.")


class PolygonSection(_Section):
    kind: Literal["polygon"]
    vertices_mm: list[PointMM] = Field(
        min_length=3, max_length=MAX_VERTICES, description="Outline vertices [[x, y], ...], either orientation."
    )


class UnionSection(_Section):
    kind: Literal["union"]
    parts: list["Section"] = Field(min_length=1, max_length=64)


Section = Annotated[
    Union[CircleSection, RectangleSection, RegularPolygonSection, PolygonSection, UnionSection],
    Field(discriminator="kind"),
]
UnionSection.model_rebuild()
SECTION_KINDS = ("circle", "rectangle", "regular_polygon", "polygon", "union")


class Material(BaseModel):
    model_config = ConfigDict(extra="forbid")
    foundation_modulus_n_per_m3: float = Field(
        DEFAULT_FOUNDATION_MODULUS,
        ge=MIN_FOUNDATION_MODULUS,
        le=MAX_FOUNDATION_MODULUS,
        allow_inf_nan=False,
        description="Winkler foundation modulus k [N/m^3]: normal pressure per metre of interference, 1e3 to 1e14.",
    )
    friction: float = Field(DEFAULT_FRICTION, ge=0, le=2, allow_inf_nan=False, description="Coulomb coefficient mu.")


class AssemblyObject(BaseModel):
    """A peg of constant cross-section and its hole (the geometry contract)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "name": "pentagon-A5",
                    "section": {"kind": "regular_polygon", "sides": 5, "circumradius_mm": 7.14, "rotation_deg": 0},
                    "depth_mm": 20.0,
                    "clearance_mm": 0.1,
                    "material": {"foundation_modulus_n_per_m3": 1.3e8, "friction": 0.3},
                }
            ]
        },
    )
    name: str = Field(min_length=1, max_length=200, pattern=r"^[^\x00-\x1f]+$")
    section: Section
    depth_mm: SizeMM = Field(description="Hole depth L (= inserted peg length at the end) in mm.")
    clearance_mm: float = Field(
        0.1, gt=0, le=100, allow_inf_nan=False, description="Radial clearance c between peg and hole in mm."
    )
    material: Material = Field(default_factory=Material)


@dataclass(frozen=True)
class FieldError:
    field: str
    reason: str

    def __str__(self) -> str:
        return f"{self.field}: {self.reason}"


class GeometryError(ValueError):
    """Bad geometry, with one `FieldError` per problem."""

    def __init__(self, errors: list[FieldError]):
        self.errors = errors
        super().__init__("; ".join(str(e) for e in errors))

    def as_dicts(self) -> list[dict[str, str]]:
        return [{"field": e.field, "reason": e.reason} for e in self.errors]


def _dotted(loc: tuple[Any, ...]) -> str:
    """Join a pydantic location, dropping the discriminator tags it inserts after unions."""
    parts: list[str] = []
    for i, item in enumerate(loc):
        prev = loc[i - 1] if i else None
        if item in SECTION_KINDS and (prev == "section" or isinstance(prev, int)):
            continue
        parts.append(str(item))
    return ".".join(parts) or "(body)"


def field_errors_from_pydantic(exc: ValidationError, prefix: tuple[Any, ...] = ()) -> list[FieldError]:
    out = []
    for err in exc.errors(include_url=False):
        loc = tuple(err["loc"])[len(prefix):] if tuple(err["loc"])[: len(prefix)] == prefix else tuple(err["loc"])
        reason = err["msg"]
        if err["type"] == "extra_forbidden":
            reason = "unknown field"
        elif err["type"] == "union_tag_invalid":
            reason = f"unknown kind {err['input'].get('kind')!r}; expected one of {', '.join(SECTION_KINDS)}" if isinstance(err.get("input"), dict) else reason
        out.append(FieldError(_dotted(loc), reason))
    return out


# ---------------------------------------------------------------------------------------------
# Resolution: section tree -> one shapely polygon, with field-named geometric checks.


def _section_polygon(section: _Section, path: str, errors: list[FieldError]) -> Polygon | None:
    ox, oy = section.offset_mm
    poly: Polygon | None
    if isinstance(section, CircleSection):
        poly = shapely.Point(0.0, 0.0).buffer(section.radius_mm, quad_segs=CIRCLE_QUAD_SEGS)
    elif isinstance(section, RectangleSection):
        w, h = section.width_mm / 2, section.height_mm / 2
        poly = Polygon([(-w, -h), (w, -h), (w, h), (-w, h)])
    elif isinstance(section, RegularPolygonSection):
        phi = math.radians(section.rotation_deg % 360.0) + 2 * math.pi * np.arange(section.sides) / section.sides
        poly = Polygon(np.column_stack([np.cos(phi), np.sin(phi)]) * section.circumradius_mm)
    elif isinstance(section, PolygonSection):
        pts = np.asarray(section.vertices_mm, dtype=float)
        if len(pts) > 3 and np.allclose(pts[0], pts[-1]):
            pts = pts[:-1]  # a closed ring repeats its first vertex: accept it
        if len(pts) < 3:
            errors.append(FieldError(f"{path}.vertices_mm", "a polygon needs at least 3 distinct vertices"))
            return None
        poly = Polygon(pts)
        if poly.area <= 1e-9 and shapely.Polygon(pts).convex_hull.area <= 1e-9:
            errors.append(FieldError(f"{path}.vertices_mm", "the polygon has zero area"))
            return None
        if not poly.is_valid:
            errors.append(
                FieldError(f"{path}.vertices_mm", f"the polygon is not simple ({shapely.is_valid_reason(poly)})")
            )
            return None
        minx, miny, maxx, maxy = poly.bounds
        extent = max(maxx - minx, maxy - miny)
        if not MIN_SIZE_MM <= extent <= MAX_SIZE_MM:
            errors.append(
                FieldError(f"{path}.vertices_mm", f"extent {extent:.4g} mm is outside {MIN_SIZE_MM}-{MAX_SIZE_MM} mm")
            )
            return None
    elif isinstance(section, UnionSection):
        pieces = [_section_polygon(p, f"{path}.parts.{i}", errors) for i, p in enumerate(section.parts)]
        if any(p is None for p in pieces):
            return None
        merged = shapely.unary_union(pieces)
        if merged.geom_type != "Polygon":
            n = len(getattr(merged, "geoms", [merged]))
            errors.append(FieldError(f"{path}.parts", f"the parts do not form one connected piece ({n} pieces)"))
            return None
        poly = merged
    else:  # pragma: no cover - pydantic refuses unknown kinds first
        errors.append(FieldError(path, "unknown section kind"))
        return None
    return shapely.affinity.translate(poly, ox, oy)


@dataclass(frozen=True)
class ResolvedSection:
    """The peg's outline in the centroid frame {A} (x, y in mm), counter-clockwise, not closed."""

    vertices_mm: np.ndarray
    area_mm2: float
    centroid_mm: tuple[float, float]  # centroid in the frame the object was given in
    holes_ignored: int = 0

    @cached_property
    def polygon(self) -> Polygon:
        return Polygon(self.vertices_mm)

    @cached_property
    def R_hat_mm(self) -> float:
        """Largest distance from the boundary to the area centroid (the paper's R-hat)."""
        return float(np.max(np.hypot(self.vertices_mm[:, 0], self.vertices_mm[:, 1])))

    @cached_property
    def inscribed_radius_mm(self) -> float:
        circle = shapely.maximum_inscribed_circle(self.polygon, tolerance=self.R_hat_mm * 1e-3)
        return float(circle.length)

    def edges(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Edge midpoints (N, 2) in mm, outward unit normals (N, 2), lengths (N,) in mm."""
        a = self.vertices_mm
        b = np.roll(a, -1, axis=0)
        d = b - a
        length = np.hypot(d[:, 0], d[:, 1])
        normal = np.column_stack([d[:, 1], -d[:, 0]]) / length[:, None]  # CCW outline: right-hand normal points out
        return (a + b) / 2, normal, length


# ---------------------------------------------------------------------------------------------
# Cost: what resolving a section tree can take, counted from the spec before shapely sees it.


@dataclass(frozen=True)
class _Cost:
    """What a section can cost: the vertices its outline can have, the work of resolving it (its
    vertices plus the crossings of every union in it), its bounding box in its parent's frame
    (x0, y0, x1, y1), and whether its outline is convex (or a circle: one 1,024-gon scaled)."""

    vertices: int
    work: int
    box: tuple[float, float, float, float]
    convex: bool
    circle: bool = False


def _crossings(a: _Cost, b: _Cost) -> int:
    """The most points at which the outlines of two parts of a union can cross (each a new vertex,
    and between non-convex parts each enclosed cell a hole that the overlay builds).

    Disjoint boxes: none. Two circles are homothets of one 1,024-gon (the same vertex angles), and
    homothetic convex outlines cross at most twice. A segment crosses a convex outline at most
    twice: a convex part and an n-vertex one 2 n, two convex ones 2 min(n, m). Two non-convex
    outlines: every pair of edges (two interleaved combs of 1,000 vertices cross in 250,000 points
    and take shapely 2 s, the cost that counting vertices alone would miss).
    """
    if a.box[0] > b.box[2] or b.box[0] > a.box[2] or a.box[1] > b.box[3] or b.box[1] > a.box[3]:
        return 0
    if a.circle and b.circle:
        return 2
    if a.convex and b.convex:
        return 2 * min(a.vertices, b.vertices)
    if a.convex or b.convex:
        return 2 * (b.vertices if a.convex else a.vertices)
    return a.vertices * b.vertices


def _cost(section: _Section) -> _Cost:
    ox, oy = section.offset_mm
    if isinstance(section, CircleSection):
        r = section.radius_mm
        cost = _Cost(CIRCLE_VERTICES, CIRCLE_VERTICES, (-r, -r, r, r), convex=True, circle=True)
    elif isinstance(section, RectangleSection):
        w, h = section.width_mm / 2, section.height_mm / 2
        cost = _Cost(4, 4, (-w, -h, w, h), convex=True)
    elif isinstance(section, RegularPolygonSection):
        r = section.circumradius_mm
        cost = _Cost(section.sides, section.sides, (-r, -r, r, r), convex=True)
    elif isinstance(section, PolygonSection):
        xs, ys = [x for x, _ in section.vertices_mm], [y for _, y in section.vertices_mm]
        n = len(section.vertices_mm)
        cost = _Cost(n, n, (min(xs), min(ys), max(xs), max(ys)), convex=False)
    elif isinstance(section, UnionSection):
        parts = [_cost(p) for p in section.parts]
        crossings = sum(_crossings(a, b) for a, b in itertools.combinations(parts, 2))
        box = (min(p.box[0] for p in parts), min(p.box[1] for p in parts),
               max(p.box[2] for p in parts), max(p.box[3] for p in parts))
        cost = _Cost(sum(p.vertices for p in parts) + crossings, sum(p.work for p in parts) + crossings, box, convex=False)
    else:  # pragma: no cover - pydantic refuses unknown kinds first
        raise GeometryError([FieldError("section", "unknown section kind")])
    x0, y0, x1, y1 = cost.box
    return dataclasses.replace(cost, box=(x0 + ox, y0 + oy, x1 + ox, y1 + oy))


def _section_count(section: _Section, limit: int) -> int:
    """How many sections the tree holds, counting no further than `limit + 1`."""
    todo, count = [section], 0
    while todo and count <= limit:
        s = todo.pop()
        count += 1
        if isinstance(s, UnionSection):
            todo.extend(s.parts)
    return count


def section_cost(section: _Section) -> int:
    """The work of resolving `section`, in vertices: every outline's vertices (a circle's 1,024-gon),
    plus for every union the crossings its parts' outlines can have (`_crossings`)."""
    return _cost(section).work


def check_cost(section: _Section) -> None:
    """Refuse, naming `section`, a tree of more than `MAX_SECTIONS` sections or one that costs more than
    `MAX_VERTICES`; linear in the tree's size, so it runs before any shapely call."""
    if _section_count(section, MAX_SECTIONS) > MAX_SECTIONS:
        raise GeometryError([FieldError("section", f"holds more than {MAX_SECTIONS} sections (parts and unions "
                                                   f"in all), more than the bound of {MAX_SECTIONS}")])
    work = section_cost(section)
    if work > MAX_VERTICES:
        raise GeometryError([FieldError("section", f"costs {work:,} vertices, more than the bound of {MAX_VERTICES:,} "
                                                   f"(a circle counts {CIRCLE_VERTICES:,}; a union its parts and the "
                                                   "crossings their outlines can have)")])


def resolve(obj: AssemblyObject) -> ResolvedSection:
    """Resolve the section tree to one outline and check what pydantic cannot; raise `GeometryError`.

    The tree's cost is checked first (`check_cost`), so that resolution is bounded in time."""
    check_cost(obj.section)
    errors: list[FieldError] = []
    poly = _section_polygon(obj.section, "section", errors)
    if poly is None:
        raise GeometryError(errors or [FieldError("section", "invalid section")])
    holes = len(poly.interiors)
    # The contact is on the outer surface; an enclosed void changes the area and centroid only.
    ring = orient(Polygon(poly.exterior), sign=1.0)
    verts = np.asarray(ring.exterior.coords)[:-1]
    # Drop repeated vertices (zero-length edges have no normal); float round-off of huge
    # rotations or dense circles can produce them.
    step = np.hypot(*(np.roll(verts, -1, axis=0) - verts).T)
    verts = verts[step > 1e-9 * max(1.0, float(np.abs(verts).max()))]
    if len(verts) < 3:
        raise GeometryError([FieldError("section", "the outline collapses to fewer than 3 distinct vertices")])
    c = poly.centroid
    resolved = ResolvedSection(
        vertices_mm=verts - np.array([c.x, c.y]), area_mm2=float(poly.area), centroid_mm=(c.x, c.y), holes_ignored=holes
    )
    inscribed = resolved.inscribed_radius_mm
    if obj.clearance_mm >= inscribed:
        raise GeometryError(
            [
                FieldError(
                    "clearance_mm",
                    f"{obj.clearance_mm} mm is not smaller than the part (largest inscribed radius {inscribed:.4g} mm)",
                )
            ]
        )
    return resolved


@dataclass
class Assembly:
    """A validated assembly object with its resolved outline; what the rest of the code passes around."""

    spec: AssemblyObject
    section: ResolvedSection = field(repr=False)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def depth_m(self) -> float:
        return self.spec.depth_mm * 1e-3

    @property
    def clearance_m(self) -> float:
        return self.spec.clearance_mm * 1e-3

    @property
    def k(self) -> float:
        return self.spec.material.foundation_modulus_n_per_m3

    @property
    def mu(self) -> float:
        return self.spec.material.friction

    def to_dict(self) -> dict[str, Any]:
        return self.spec.model_dump(mode="json")


def parse_assembly_object(data: dict[str, Any] | AssemblyObject) -> Assembly:
    """Validate the contract (structure, then geometry) and resolve the outline.

    Raises `GeometryError` naming each bad field; never lets a pydantic or shapely traceback out.
    """
    if isinstance(data, AssemblyObject):
        spec = data
    else:
        if not isinstance(data, dict):
            raise GeometryError([FieldError("(body)", "an assembly object must be a JSON object")])
        try:
            spec = AssemblyObject.model_validate(data)
        except ValidationError as exc:
            raise GeometryError(field_errors_from_pydantic(exc)) from None
    return Assembly(spec=spec, section=resolve(spec))


def load_assembly_object(path_or_data: str | dict[str, Any] | AssemblyObject | Assembly) -> Assembly:
    """Accept a path to a JSON file, a dict, a spec or an `Assembly` (as CLI and env arguments do)."""
    import json
    from pathlib import Path

    if isinstance(path_or_data, Assembly):
        return path_or_data
    if isinstance(path_or_data, (str, Path)):
        p = Path(path_or_data)
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError:
            raise GeometryError([FieldError("(file)", f"{p} does not exist")]) from None
        except json.JSONDecodeError as exc:
            raise GeometryError([FieldError("(file)", f"{p} is not valid JSON: {exc}")]) from None
        return parse_assembly_object(data)
    return parse_assembly_object(path_or_data)
