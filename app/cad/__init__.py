"""Assembly objects from CAD files (docs/method.md, "Step 11").

`import_cad(data, filename, options)` turns the bytes of a CAD file into an assembly object (the
JSON contract of app/control/geometry.py) plus a report of what was found:

- meshes (STL binary and ASCII, OBJ, PLY; STEP with the optional `cascadio` package) go through
  `app.cad.mesh`: closed-mesh checks, the insertion axis, slices at several heights, the columnar
  test (same section at every height, walls parallel to the axis);
- 2-D outlines (DXF) go through `app.cad.dxf`: closed LWPOLYLINE/POLYLINE, CIRCLE, ELLIPSE,
  SPLINE and loops of LINE/ARC edges; the depth is given (`depth_mm`);
- `app.cad.recognise` names the section: a circle, a rectangle or a regular polygon where the
  outline is one (so ETCL uses the exact section), otherwise a polygon (or, for several DXF
  outlines that overlap, a union), simplified to `SIMPLIFY_TOL_MM`.

Every refusal is a `CadError` (a `GeometryError`), whose field is the option or `file` it is about
and whose reason says what is wrong and where; the CLI exits 2 with it, the API answers 422.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import PurePath
from typing import Any, Literal

from app.control.geometry import FieldError, GeometryError, parse_assembly_object

#: Length units accepted by `--units` / `units`, in millimetres.
UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "um": 1e-3, "in": 25.4, "ft": 304.8}
MESH_FORMATS = {".stl": "stl", ".obj": "obj", ".ply": "ply", ".step": "step", ".stp": "step"}
OUTLINE_FORMATS = {".dxf": "dxf"}
FORMATS = {**MESH_FORMATS, **OUTLINE_FORMATS}


class CadError(GeometryError):
    """A CAD file that cannot become an assembly object, with the field (option or `file`) and why."""

    def __init__(self, field_name: str, reason: str):
        super().__init__([FieldError(field_name, reason)])


@dataclass(frozen=True)
class ImportOptions:
    """What the caller may set; everything else comes from the file."""

    name: str | None = None
    units: str | None = None  # None: millimetres (DXF: the drawing's $INSUNITS when it sets one)
    axis: str | None = None  # None or "auto": found; "x", "y", "z" or "ax,ay,az": given
    depth_mm: float | None = None  # required for outlines; for meshes it overrides the extent
    clearance_mm: float | None = None
    #: who asked, so that a refusal names the option as that front end spells it (`option_name`)
    front_end: Literal["cli", "api"] = "cli"


def option_name(option: str, front_end: Literal["cli", "api"]) -> str:
    """How a refusal names an import option: the CLI's flag (--axis) or the API's form field (`axis`)."""
    return f"--{option.replace('_', '-')}" if front_end == "cli" else f"`{option}`"


@dataclass
class ImportResult:
    object: dict[str, Any]  # the assembly object (validated)
    report: dict[str, Any] = field(default_factory=dict)


def file_format(filename: str) -> str:
    suffix = PurePath(filename).suffix.lower()
    if suffix not in FORMATS:
        raise CadError("file", f"{filename}: unknown file type {suffix or '(none)'!r}; expected one of {', '.join(sorted(FORMATS))}")
    return FORMATS[suffix]


def unit_scale(units: str | None) -> float | None:
    """Millimetres per unit of `units` (None when not given)."""
    if units is None or units == "":
        return None
    if units not in UNITS_MM:
        raise CadError("units", f"unknown unit {units!r}; expected one of {', '.join(UNITS_MM)}")
    return UNITS_MM[units]


def check_options(fmt: str, options: ImportOptions) -> float | None:
    """The options' own errors, which need no parsing (so `CadPool` refuses them before it uses a
    worker); returns the unit's millimetres (`unit_scale`)."""
    scale = unit_scale(options.units)
    if fmt == "dxf":
        if options.depth_mm is None:
            raise CadError("depth_mm", "required for a 2-D outline (DXF): the hole depth L in mm")
        if options.axis not in (None, "", "auto"):
            raise CadError("axis", "a DXF outline is drawn in its XY plane; the axis is Z and cannot be set")
    return scale


def import_cad(data: bytes, filename: str, options: ImportOptions = ImportOptions()) -> ImportResult:
    """Read a CAD file's bytes and return the assembly object it describes, or raise `CadError`."""
    fmt = file_format(filename)
    if not data:
        raise CadError("file", f"{filename} is empty")
    scale = check_options(fmt, options)
    if fmt == "dxf":
        from app.cad.dxf import outline_from_dxf

        section, report = outline_from_dxf(data, filename, scale)
        depth = float(options.depth_mm)
    else:
        from app.cad.mesh import section_from_mesh

        section, report = section_from_mesh(data, filename, fmt, scale, options.axis, option_name("axis", options.front_end))
        depth = float(options.depth_mm) if options.depth_mm is not None else report["extent_along_axis_mm"]
    obj: dict[str, Any] = {"name": options.name or PurePath(filename).stem or "part", "section": section, "depth_mm": round(depth, 6)}
    if options.clearance_mm is not None:
        obj["clearance_mm"] = options.clearance_mm
    try:
        asm = parse_assembly_object(obj)  # the contract's own checks (sizes, simple, clearance fits)
    except GeometryError as exc:
        units = report.get("units_from_drawing") or options.units or "mm"
        note = f" (read from {PurePath(filename).name} in {units}{' per its $INSUNITS' if report.get('units_from_drawing') else ''}; set units if that is wrong)"
        raise GeometryError([FieldError(e.field, e.reason + note) for e in exc.errors]) from None
    report = {"format": fmt, "file": PurePath(filename).name, **report, "kind": section["kind"]}
    return ImportResult(object=asm.to_dict(), report=report)
