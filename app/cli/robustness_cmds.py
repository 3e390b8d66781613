"""`refit experiment robustness`: a controller against the constants on a grid of cell scenarios (step 17).

    refit experiment robustness A5 bundle.zip --out docs/results/step17_A5
    refit experiment robustness A5 DIR/search.json --scenario nominal --scenario contact_stiffness=3

The controller is a bundle (its manifest gives the object, the base gains, the environment, the shipped
policy and the best constant's scale) or a schedule JSON (`refit schedule search`'s schedule.json or
search.json; the best constant's scale from search.json's scan, `--best-scale`, or a constant scan run here).
Candidates: the ETCL constant, the best constant and the controller. Writes OUT.json, OUT.png (the heatmap)
and OUT.records.jsonl (the finished cells: rerun the same command after a kill to resume).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from app.cli._common import console, fail


def _object(value: str) -> dict:
    """A preset by name (`A5`, `A5-pentagon`) or an object JSON file."""
    from app.control.geometry import GeometryError, load_assembly_object
    from app.presets import all_presets, by_name

    for p in all_presets():
        if value in (p.name, f"{p.group}{p.label}"):
            return by_name(p.name).assembly.to_dict()
    try:
        return load_assembly_object(value).to_dict()
    except GeometryError as exc:
        fail(f"object: {value!r} is no preset name (A1-A5, B1-B5) and no object file: "
             + "; ".join(str(e) for e in exc.errors))


def _controller(path: Path, best_scale: Optional[float]) -> dict:
    """{"schedule" or "scale", "gains", "environment", "best_scale", "object", "source"} from a bundle or a
    schedule file."""
    from app.control.schedule import GainSchedule, ScheduleError

    if path.suffix == ".zip":
        from app.artefact.runtime import BundleError, read_verified

        try:
            manifest, _ = read_verified(path)
        except BundleError as exc:
            fail(str(exc))
        policy = manifest["policy"]
        if policy["kind"] == "schedule":
            shipped = {"schedule": GainSchedule.from_dict(policy["schedule"])}
        elif policy["kind"] == "constant":
            shipped = {"scale": float(policy["constant"]["gain_scale"])}
        else:
            fail(f"{path}: a learned policy's bundle (this command runs schedules and constants)")
        base = ((manifest.get("evaluation") or {}).get("baselines") or {}).get("best_constant") or {}
        return {**shipped, "gains": manifest["gains"], "environment": manifest["environment"],
                "best_scale": best_scale if best_scale is not None else base.get("gain_scale"),
                "object": manifest["object"], "source": f"bundle {path.name}"}
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        fail(f"{path}: {exc}")
    scan_best = None
    gains = None
    if isinstance(data, dict) and "schedule" in data and "parameters" not in data:
        scan_best = (data.get("scan") or {}).get("best_scale")
        gains = data.get("base_gains")
        data = data["schedule"]
    try:
        schedule = GainSchedule.from_dict(data)
    except ScheduleError as exc:
        fail(f"{path}: {exc.field}: {exc.reason}")
    return {"schedule": schedule, "gains": gains, "environment": None,
            "best_scale": best_scale if best_scale is not None else scan_best, "object": None,
            "source": f"schedule {path.name}"}


def robustness_cmd(
    obj: Annotated[str, typer.Argument(help="The object: a preset name (A5, A5-pentagon) or an object JSON file.")],
    controller: Annotated[Path, typer.Argument(help="A bundle (.zip) or a schedule JSON (schedule.json, search.json).")],
    scenario: Annotated[Optional[list[str]], typer.Option(
        help="A scenario: nominal or NAME=VALUE (contact_stiffness=3, force_noise_n=0.25, force_bias_z=0.3, latency=1, "
             "...); repeat. Default: the whole grid of --ranges.")] = None,
    ranges: Annotated[Optional[str], typer.Option(help="JSON text or file of the cell ranges (CellRanges; default: the "
                                                       "documented ones).")] = None,
    joint_draws: Annotated[int, typer.Option(min=0, max=100, help="Joint draws of the grid.")] = 4,
    seed: Annotated[int, typer.Option(min=0, help="Seeds the grid's joint draws.")] = 0,
    starts: Annotated[int, typer.Option(min=2, max=1000, help="Held-out starts per scenario and candidate.")] = 24,
    first_start: Annotated[int, typer.Option(min=0, help="First start of the evaluation seed range.")] = 1000,
    best_scale: Annotated[Optional[float], typer.Option(help="The best constant's scale of the gains (default: the "
                                                             "bundle's, the search's scan, or a scan run here).")] = None,
    force_rating: Annotated[float, typer.Option(min=0.1, help="The part's force rating [N].")] = 10.0,
    processes: Annotated[int, typer.Option(min=1, max=64, help="Spawned processes for the episodes.")] = 2,
    out: Annotated[Path, typer.Option(help="Output prefix: PREFIX.json, PREFIX.png, PREFIX.records.jsonl.")] = Path("robustness"),
) -> None:
    """Robust evaluation: the ETCL constant, the best constant and the controller on every cell scenario."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
    from rich.table import Table

    from app.cli._common import read_json_arg
    from app.learning.robust_evaluation import (BEST_CONSTANT, RecordsError, RobustConfig, plot_heatmap,
                                                robust_evaluation)
    from app.sim.cell import CellRangeError, CellRanges, scenario_from_spec, scenario_grid

    assembly = _object(obj)
    ctrl = _controller(controller, best_scale)
    if ctrl["object"] is not None:
        strip = lambda d: {k: v for k, v in d.items() if k != "name"}  # noqa: E731
        if strip(ctrl["object"]) != strip(assembly):
            fail(f"object: the bundle is for {ctrl['object']['name']!r}, not {assembly['name']!r}")
    try:
        cell_ranges = CellRanges.from_dict(read_json_arg(ranges, "--ranges")) if ranges else CellRanges()
        scenarios = [scenario_from_spec(s) for s in scenario] if scenario else scenario_grid(cell_ranges, joint_draws, seed)
    except CellRangeError as exc:
        fail(f"{'--scenario' if scenario else '--ranges'}: {exc.field}: {exc.reason}")
    if ctrl["best_scale"] is None:
        from app.learning.schedule_episodes import ScheduleEpisodes
        from app.learning.schedule_search import ScanConfig, constant_scan

        with console.status("no best constant given: the constant scan (16 starts per scale)"), \
                ScheduleEpisodes(assembly, ctrl["gains"], ctrl["environment"], processes=processes) as run:
            ctrl["best_scale"] = constant_scan(run, ScanConfig()).best_scale
    candidates = {"constant_etcl": 1.0, BEST_CONSTANT: float(ctrl["best_scale"])}
    candidates["shipped" if controller.suffix == ".zip" else "schedule"] = ctrl.get("schedule") or ctrl.get("scale")
    cfg = RobustConfig(starts=starts, first_start=first_start, force_rating_n=force_rating)
    out.parent.mkdir(parents=True, exist_ok=True)
    records = Path(f"{out}.records.jsonl")
    console.print(f"{assembly['name']}: {len(scenarios)} scenarios x {len(candidates)} candidates x {starts} starts "
                  f"({ctrl['source']}, best constant x{ctrl['best_scale']:.4g}); records {records}")
    columns = (TextColumn("robust evaluation"), BarColumn(), TextColumn("{task.completed}/{task.total} cells"),
               TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True) as progress:
        task = progress.add_task("cells", total=len(scenarios) * len(candidates))
        try:
            res = robust_evaluation(assembly, candidates, scenarios, gains=ctrl["gains"], env_config=ctrl["environment"],
                                    config=cfg, processes=processes, records_path=records,
                                    on_cell=lambda done, total: progress.update(task, completed=done, total=total))
        except RecordsError as exc:
            fail(str(exc))
    res["controller"] = ctrl["source"]
    res["command"] = "refit experiment robustness " + " ".join(
        [Path(obj).name, controller.name] + [f"--scenario {s}" for s in (scenario or [])] + [f"--starts {starts}"])
    Path(f"{out}.json").write_text(json.dumps(res, indent=1) + "\n")
    plot_heatmap(res, f"{out}.png")

    others = [c for c in candidates if c != BEST_CONSTANT]
    t = Table(title=f"{assembly['name']}: gain over the best constant (x{ctrl['best_scale']:.3g}) per scenario, "
                    f"90 % paired interval; successes; mean / worst peak force")
    t.add_column("scenario")
    t.add_column("best constant")
    for c in others:
        t.add_column(c)
    for d in res["scenarios"]:
        s = d["name"]
        b = res["cells"][BEST_CONSTANT][s]
        row = [s, f"{b['mean_return']:.1f}  {b['successes']}/{b['starts']}  {b['mean_peak_force_n']:.1f}/"
                  f"{b['worst_peak_force_n']:.1f} N"]
        for c in others:
            cell = res["cells"][c][s]
            diff, ref = cell["vs_best_constant"], abs(b["mean_return"]) or 1.0
            lo, hi = (100 * v / ref for v in diff["interval_90"])
            row.append(f"{100 * (diff['relative'] or 0):+.0f} % [{lo:+.0f}, {hi:+.0f}]  {cell['successes']}/{cell['starts']}  "
                       f"{cell['mean_peak_force_n']:.1f}/{cell['worst_peak_force_n']:.1f} N"
                       + (f"  {cell['above_force_rating']} > {force_rating:g} N" if cell["above_force_rating"] else ""))
        t.add_row(*row)
    console.print(t)
    for c in others:
        r = res["robust"][c]
        console.print(f"{c}: robust score {100 * r['score']:+.1f} %, worst {r['worst_scenario']} "
                      f"{100 * r['worst_gain']:+.0f} %; " + ("eligible" if r["eligible"] else
                      f"vetoed on {len(r['vetoes'])}: " + "; ".join(f"{v['scenario']} ({v['reason']})" for v in r["vetoes"][:4])))
    console.print(f"robust champion: {res['robust_champion']}; {res['episodes_run']} episodes in {res['wall_s']:.0f} s "
                  f"({res['cells_resumed']} cells resumed) -> {out}.json, {out}.png")


def register(app: typer.Typer) -> None:
    """Add `robustness` to the `refit experiment` group."""
    from app.cli.sim_cmds import experiment_app

    experiment_app.command("robustness")(robustness_cmd)
