"""`refit geometry show`, `refit etcl` and `refit presets`: step 1's commands."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from app.cli._common import console, fail, note, print_json, read_json_arg
from app.control.etcl import LAWS, Gains, Reference, features, reconfigure
from app.control.fpm import COMPONENTS, DIMENSIONS
from app.control.geometry import GeometryError, load_assembly_object

geometry_app = typer.Typer(help="Inspect assembly objects.", no_args_is_help=True)
presets_app = typer.Typer(help="The paper's objects (Table 1).", no_args_is_help=True)


def _load(path: Path, what: str):
    try:
        return load_assembly_object(str(path))
    except GeometryError as exc:
        fail("\n".join(f"{what}: {e}" for e in exc.errors))


def _features_table(feat: dict) -> Table:
    t = Table(title=f"{feat['name']}: R_hat {feat['R_hat_mm']:.3f} mm, area {feat['area_mm2']:.2f} mm², L {feat['depth_mm']} mm")
    t.add_column("component")
    t.add_column("shape scale s", justify="right")
    t.add_column("plant gain", justify="right")
    for c in COMPONENTS:
        unit = "N/m" if c in ("x", "y", "z") else "N m/rad"
        t.add_row(c, f"{feat['shape_scale'][c]:.4f}", f"{feat['plant_gain'][c]:.4g} {unit}")
    return t


@geometry_app.command("show")
def geometry_show(
    object_path: Annotated[Path, typer.Argument(metavar="OBJECT.json")],
    svg: Annotated[Optional[Path], typer.Option(help="Write the section with its centroid and R_hat as SVG.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the features as JSON.")] = False,
) -> None:
    """Print an object's features (R_hat, area, shape scales, plant gains)."""
    from app.control.drawing import section_svg

    asm = _load(object_path, "object")
    feat = features(asm)
    if svg:
        svg.write_text(section_svg(asm.section, title=asm.name))
    if as_json:
        print_json(feat)
    else:
        console.print(_features_table(feat))
        if svg:
            console.print(f"section drawn to {svg}")


@geometry_app.command("import")
def geometry_import(
    part: Annotated[Path, typer.Argument(metavar="PART", help="STL, OBJ, PLY (meshes), DXF (2-D outline) or STEP (with the [step] extra).")],
    out: Annotated[Optional[Path], typer.Option(help="Write the assembly object here (default: print it).")] = None,
    name: Annotated[Optional[str], typer.Option(help="Object name (default: the file's stem).")] = None,
    units: Annotated[Optional[str], typer.Option(help="Length unit of the file: mm (default), cm, m, um, in, ft; DXF: default from $INSUNITS.")] = None,
    axis: Annotated[Optional[str], typer.Option(help="Insertion axis of a mesh: x, y, z or 'ax,ay,az' (default: found).")] = None,
    depth_mm: Annotated[Optional[float], typer.Option("--depth-mm", help="Hole depth L in mm: required for DXF; for a mesh it overrides its length.")] = None,
    clearance_mm: Annotated[Optional[float], typer.Option("--clearance-mm", help="Radial clearance in mm (default 0.1).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the object and the import report as one JSON object.")] = False,
) -> None:
    """Read a CAD file into an assembly object: columnar checks, insertion axis, the section named."""
    from app.cad import ImportOptions
    from app.cad.isolation import CadLimits, CadPool, CadPoolBusy
    from app.settings import get_settings

    try:
        data = part.read_bytes()
    except OSError as exc:
        fail(f"file: cannot read {part} ({exc.strerror})")
    # parsed in a worker process under the REFIT_CAD_* limits: a reader's crash or hang is an error here.
    # One file, one worker: the pool's others (REFIT_CAD_WORKERS is the API's) would only take the cores
    # from this one while they load OpenCASCADE, and be killed unused.
    pool = CadPool(dataclasses.replace(CadLimits.from_settings(get_settings()), workers=1))
    try:
        result = pool.run(data, part.name, ImportOptions(name=name, units=units, axis=axis, depth_mm=depth_mm, clearance_mm=clearance_mm))
    except GeometryError as exc:
        fail("\n".join(str(e) for e in exc.errors))
    except CadPoolBusy as exc:
        fail(f"file: {exc.detail}")
    finally:
        pool.close()
    text = json.dumps(result.object, indent=2)
    if out:
        out.write_text(text + "\n")
    if as_json:
        print_json({"object": result.object, "report": result.report})
        return
    if not out:
        typer.echo(text)
        return
    rep = result.report
    axis_txt = f", axis ({', '.join(f'{x:.4g}' for x in rep['axis'])}), columnar within {rep['max_section_deviation']:.2e}" if "axis" in rep else ""
    console.print(f"{part.name} ({rep['format']}): {rep['kind']} section, depth {result.object['depth_mm']} mm{axis_txt}; written to {out}")


def etcl(
    target: Annotated[Path, typer.Argument(metavar="TARGET.json")],
    reference: Annotated[list[Path], typer.Option(help="A reference object (repeat with --reference-gains).")] = [],
    reference_gains: Annotated[
        list[str], typer.Option(help='Its tuned gains, JSON text or file: {"x": m/N, ..., "gamma": rad/(N m)}.')
    ] = [],
    law: Annotated[str, typer.Option(help="theorem (eq. 13, default) or paper (eq. 14, Table 1).")] = "theorem",
    base_gains: Annotated[str, typer.Option("--base-gains", help="Without --reference: the group cuboid's gains, "
                                            "insertion (tuned in simulation, step 8) or table1.")] = "insertion",
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """A target's features and its ETCL gains: from the given tuned references, or else from its preset
    group's cuboid (group A for other objects) with the base gains."""
    from app.presets import BASE_GAINS, base_reference
    from app.sim.env import preset_group

    if base_gains not in BASE_GAINS:
        fail(f"--base-gains: must be one of {', '.join(BASE_GAINS)}, got {base_gains!r}")
    if law not in LAWS:
        fail(f"--law: must be one of {', '.join(LAWS)}, got {law!r}")
    if len(reference) != len(reference_gains):
        fail(f"--reference-gains: {len(reference)} references but {len(reference_gains)} gain sets; give one per reference")
    asm = _load(target, "target")
    out = features(asm)
    refs = []
    for i, (rp, rg) in enumerate(zip(reference, reference_gains)):
        try:
            gains = Gains.from_dict(read_json_arg(rg, f"--reference-gains[{i}]"))
        except ValueError as exc:
            fail(f"--reference-gains[{i}]: {exc}")
        refs.append(Reference(assembly=_load(rp, f"reference[{i}]"), gains=gains))
    if not refs:
        refs.append(base_reference(preset_group(asm) or "A", base_gains))
    out.update(reconfigure(asm, refs, law).as_dict())  # type: ignore[arg-type]
    if as_json:
        print_json(out)
        return
    console.print(_features_table(out))
    if refs:
        t = Table(title=f"ETCL gains ({law} law, {'given references' if reference else base_gains + ' base gains'})")
        t.add_column("component")
        t.add_column("gain", justify="right")
        for r in out["per_reference"]:
            t.add_column(f"from {r['reference']}", justify="right")
        t.add_column("spread", justify="right")
        for d in DIMENSIONS:
            t.add_row(d, f"{out['gains'][d]:.4g}", *[f"{r['gains'][d]:.4g}" for r in out["per_reference"]], f"{out['spread'][d]:.1%}")
        console.print(t)


@presets_app.command("table")
def presets_table(
    law: Annotated[str, typer.Option(help="theorem or paper")] = "paper",
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """ETCL gains of every preset from its group's tuned cuboid, next to the paper's Table 1."""
    from app.presets import GROUPS, load_group, tuned_reference

    if law not in LAWS:
        fail(f"--law: must be one of {', '.join(LAWS)}, got {law!r}")
    rows = []
    for g in GROUPS:
        ref = tuned_reference(g)
        for p in load_group(g):
            res = reconfigure(p.assembly, [ref], law)  # type: ignore[arg-type]
            paper = dict(zip(COMPONENTS, p.table1["K"]))
            rows.append(
                {
                    "group": g,
                    "label": p.label,
                    "name": p.name,
                    "shape": p.shape_status,
                    "R_hat_mm": p.assembly.section.R_hat_mm,
                    "gains": res.gains.as_dict(),
                    "table1": paper,
                    "error": {c: res.gains.as_dict()[c] / paper[c] - 1 for c in COMPONENTS},
                }
            )
    if as_json:
        print_json({"law": law, "rows": rows})
        return
    t = Table(title=f"ETCL gains from each group's tuned cuboid ({law} law) against the paper's Table 1")
    for col in ("obj", "shape", "R_hat mm", "K_x e-5 m/N", "Table 1", "K_z e-7 m/N", "Table 1", "K_α e-2 rad/Nm", "Table 1"):
        t.add_column(col, justify="right" if col[0] in "KRT" else "left")
    for r in rows:
        t.add_row(
            f"{r['group']}{r['label']} {r['name'].split('-', 1)[1]}",
            r["shape"],
            f"{r['R_hat_mm']:.2f}",
            f"{r['gains']['x'] * 1e5:.2f} ({r['error']['x']:+.0%})",
            f"{r['table1']['x'] * 1e5:.2f}",
            f"{r['gains']['z'] * 1e7:.2f} ({r['error']['z']:+.0%})",
            f"{r['table1']['z'] * 1e7:.2f}",
            f"{r['gains']['alpha'] * 1e2:.2f} ({r['error']['alpha']:+.0%})",
            f"{r['table1']['alpha'] * 1e2:.2f}",
        )
    console.print(t)


def _preset(ref: str):
    """A preset by its id ("A5": group and label) or its name ("A5-pentagon")."""
    from app.presets import by_name, preset

    try:
        if len(ref) >= 2 and ref[0].upper() in "AB" and ref[1:].isdigit():
            return preset(ref[0].upper(), int(ref[1:]))
        return by_name(ref)
    except KeyError as exc:
        fail(f"PRESET: {exc.args[0]}; see `refit presets list`")


@presets_app.command("list")
def presets_list() -> None:
    """The shipped objects: id (group and label), name, section kind, whether its shape is known or guessed."""
    from app.presets import all_presets, target_label, tuned_label

    t = Table(title="The paper's objects (export one with `refit presets export ID`)")
    for col in ("id", "name", "section", "shape", "role"):
        t.add_column(col)
    for p in all_presets():
        role = "tuned reference (has gains)" if p.label == tuned_label(p.group) else "target" if p.label == target_label(p.group) else "source"
        t.add_row(f"{p.group}{p.label}", p.name, p.assembly.spec.section.kind, p.shape_status, role)
    console.print(t)


@presets_app.command("export")
def presets_export(
    ref: Annotated[str, typer.Argument(metavar="PRESET", help='An id such as A5 (group and label) or a name such as "A5-pentagon".')],
    out: Annotated[Optional[Path], typer.Option(help="Write to this file instead of stdout.")] = None,
    gains: Annotated[bool, typer.Option("--gains", help="Export the tuned gains (Table 1) instead of the object; only the tuned cuboids have them.")] = False,
) -> None:
    """Write a shipped object as assembly-object JSON (the input of every command), or its tuned gains."""
    import json

    p = _preset(ref)
    if gains:
        if p.tuned_gains is None:
            fail(f"--gains: {p.name} has no tuned gains; only each group's tuned cuboid has (A3, B4)")
        data = p.tuned_gains.as_dict()
    else:
        data = p.assembly.spec.model_dump(mode="json", exclude_none=True)
    text = json.dumps(data, indent=2) + "\n"
    if out is None:
        typer.echo(text, nl=False)
    else:
        out.write_text(text)
        note(f"{'tuned gains of ' if gains else ''}{p.name} written to {out}")


def register(app: typer.Typer) -> None:
    app.add_typer(geometry_app, name="geometry")
    app.add_typer(presets_app, name="presets")
    app.command("etcl")(etcl)
