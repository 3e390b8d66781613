"""`refit schedule`: search a bounded gain schedule for an object, and evaluate one (step 14).

    refit schedule search OBJECT.json --episodes 960 --seed 0 --out DIR
    refit schedule evaluate OBJECT.json DIR/schedule.json --starts 100

`search` writes DIR/search.json (the constant scan, every generation, the schedule) and
DIR/schedule.json (the schedule alone, the file `evaluate` and bundles read), and a PNG of the
schedule's gain scales against the contact force; rerun with the same --out to resume a killed search.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Optional

import typer

from app.cli._common import console, episode_progress, fail, print_json

schedule_app = typer.Typer(help="Gain schedules found by episodic search (step 14).", no_args_is_help=True)


def _object(path: Path) -> dict:
    from app.control.geometry import GeometryError, load_assembly_object

    try:
        return load_assembly_object(str(path)).to_dict()
    except GeometryError as exc:
        fail("\n".join(f"object: {e}" for e in exc.errors))
    except (OSError, ValueError) as exc:
        fail(f"object: {exc}")


def read_schedule(path: Path):
    """A schedule file (`GainSchedule.to_dict`, or a search.json holding one); exit 2 naming the field."""
    from app.control.schedule import GainSchedule, ScheduleError

    try:
        data = json.loads(Path(path).read_text())
    except OSError as exc:
        fail(f"{path}: {exc.strerror or exc}")
    except json.JSONDecodeError as exc:
        fail(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})")
    if isinstance(data, dict) and "schedule" in data and "parameters" not in data:
        data = data["schedule"]
    try:
        return GainSchedule.from_dict(data)
    except ScheduleError as exc:
        fail(f"{path}: {exc.field}: {exc.reason}")


@schedule_app.command("search")
def search_cmd(
    obj: Annotated[Path, typer.Argument(help="Object JSON (the geometry contract).")],
    episodes: Annotated[int, typer.Option(min=0, max=20_000, help="Search budget in episodes (the scan's come on top).")] = 960,
    seed: Annotated[int, typer.Option(min=0, help="Seeds CMA-ES and the search's starts.")] = 0,
    scan_starts: Annotated[int, typer.Option(min=1, max=256, help="Starts per scale of the constant scan.")] = 16,
    processes: Annotated[int, typer.Option(min=0, max=64, help="Processes for the episodes (0: the cores, at most 4).")] = 0,
    out: Annotated[Path, typer.Option(help="Output folder (a checkpoint there is resumed).")] = Path("schedule-search"),
    gains: Annotated[Optional[str], typer.Option(help="JSON file or text of the six base gains (default: ETCL).")] = None,
) -> None:
    """Constant scan, then CMA-ES over the eight schedule parameters; prints the schedule."""
    from app.cli._common import read_json_arg
    from app.learning.schedule_episodes import ScheduleEpisodes
    from app.learning.schedule_search import ScanConfig, ScheduleSearchConfig, search_schedule

    assembly = _object(obj)
    base = read_json_arg(gains, "gains") if gains else None
    cfg = ScheduleSearchConfig(episodes=episodes, seed=seed)
    scan_cfg = ScanConfig(starts=scan_starts)
    n = processes or min(4, os.cpu_count() or 1)
    out.mkdir(parents=True, exist_ok=True)
    with episode_progress("schedule search") as tick, ScheduleEpisodes(assembly, base, processes=n) as run:
        total = cfg.generations * cfg.episodes_per_generation
        tick(0, total)
        try:
            res = search_schedule(run, cfg, scan_cfg, checkpoint_dir=out / "checkpoint",
                                  on_generation=lambda done, total, rec: tick(done, total))
        except ValueError as exc:
            fail(str(exc))
    record = {"object": assembly, "base_gains": base, **res.to_dict(), "config": cfg.to_dict(), "scan_config": scan_cfg.to_dict()}
    (out / "search.json").write_text(json.dumps(record, indent=1))
    (out / "schedule.json").write_text(json.dumps(res.schedule.to_dict(), indent=1))
    from app.sim.plots import schedule_plot

    schedule_plot(res.schedule, out / "schedule.png", title=f"{assembly['name']}: searched gain schedule")
    console.print(f"best constant x{res.scan.best_scale:.3g}, stable limit x{res.scan.stable_limit:.3g}; "
                  f"{res.episodes + res.scan.episodes} episodes in {res.wall_s:.0f} s -> {out / 'schedule.json'}")
    print_json(res.schedule.to_dict())


@schedule_app.command("evaluate")
def evaluate_cmd(
    obj: Annotated[Path, typer.Argument(help="Object JSON (the geometry contract).")],
    schedule: Annotated[Path, typer.Argument(help="schedule.json (or search.json) from `refit schedule search`.")],
    starts: Annotated[int, typer.Option(min=1, max=1000, help="Seeded evaluation starts.")] = 100,
    against: Annotated[Optional[float], typer.Option(help="Also a constant scale of the gains, paired on the same starts.")] = None,
) -> None:
    """The schedule (and optionally a constant scale) on the evaluation's seeded starts."""
    from app.learning.envs import peg_in_hole
    from app.learning.evaluation import evaluate_policy, paired_difference

    sched = read_schedule(schedule)
    assembly = _object(obj)
    env_fn = peg_in_hole(assembly, None)
    with episode_progress("evaluation") as tick:
        ev = evaluate_policy(env_fn, sched.action, starts, on_start=tick)
        out = {"schedule": {k: v for k, v in ev.items() if k != "per_start"}}
        if against is not None:
            from app.control.schedule import GainSchedule

            const = GainSchedule.constant(against)
            cv = evaluate_policy(env_fn, const.action, starts, on_start=tick)
            out[f"constant x{against:g}"] = {k: v for k, v in cv.items() if k != "per_start"}
            out["schedule - constant"] = paired_difference(ev, cv)
    print_json(out)


def register(app: typer.Typer) -> None:
    app.add_typer(schedule_app, name="schedule")
