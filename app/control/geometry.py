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
"""

from __future__ import annotations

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
MAX_VERTICES = 10_000
#: Segments per quarter circle when a circle is resolved to a polygon (1,024 vertices in all).
CIRCLE_QUAD_SEGS = 256
#: Default material: the foundation modulus that puts the paper's cuboid gain K_x = 3.39e-5 m/N
#: near critical stability (method.md section 3), and a steel-on-steel-like friction coefficient.
DEFAULT_FOUNDATION_MODULUS = 1.3e8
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
        gt=0,
        le=1e14,
        allow_inf_nan=False,
        description="Winkler foundation modulus k [N/m^3]: normal pressure per metre of interference.",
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


def resolve(obj: AssemblyObject) -> ResolvedSection:
    """Resolve the section tree to one outline and check what pydantic cannot; raise `GeometryError`."""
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


def _vertex_count(section: _Section) -> int:
    if isinstance(section, PolygonSection):
        return len(section.vertices_mm)
    if isinstance(section, RegularPolygonSection):
        return section.sides
    if isinstance(section, RectangleSection):
        return 4
    if isinstance(section, UnionSection):
        return sum(_vertex_count(p) for p in section.parts)
    return 0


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
    if _vertex_count(spec.section) > MAX_VERTICES:
        raise GeometryError([FieldError("section", f"more than {MAX_VERTICES} vertices in all")])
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
