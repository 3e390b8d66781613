"""`refit artefact build|inspect|verify|run`: the deployable controller bundle (step 6)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, NoReturn, Optional

import typer
from rich.markup import escape
from rich.table import Table

from app.cli._common import console, fail, print_json

artefact_app = typer.Typer(help="Build, check and run deployable controller bundles.", no_args_is_help=True)


def _agent_dir(job_or_dir: str) -> Path:
    p = Path(job_or_dir)
    if p.is_dir():
        return p
    if job_or_dir.isdigit():
        from app.settings import get_settings

        d = Path(get_settings().store_dir).resolve() / "jobs" / f"job-{int(job_or_dir)}" / "agent"
        if d.is_dir():
            return d
        fail(f"JOB_OR_DIR: job {job_or_dir} has no trained agent under {d}")
    fail(f"JOB_OR_DIR: {job_or_dir} is neither an agent directory nor a job id")


@artefact_app.command("build")
def build(
    job_or_dir: Annotated[str, typer.Argument(metavar="JOB_OR_DIR", help="An agent directory or a job id.")],
    out: Annotated[Optional[Path], typer.Option(help="Bundle path (default: controller.zip beside the agent).")] = None,
) -> None:
    """Package a trained agent as a bundle (manifest, ONNX policy, weights, ROS 2 parameters, README)."""
    from app.artefact.bundle import build_bundle

    agent_dir = _agent_dir(job_or_dir)
    out = out or agent_dir.parent / "controller.zip"
    try:
        manifest = build_bundle(agent_dir, out)
    except ValueError as exc:
        fail(str(exc))
    console.print(f"wrote {out} ({out.stat().st_size} bytes) for {manifest['object']['name']}")


def _refuse(exc: Exception) -> NoReturn:
    """Exit 2 with the refusal; escaped, since a bundle's names and values are not rich markup."""
    fail(escape(str(exc)))


def _verified(bundle: Path) -> tuple[dict, dict[str, bytes]]:
    """The bundle's manifest and files, after every check that `verify` makes: the digests, the
    manifest's schema, and what the simulation reads (so that `inspect` and `run` find every field)."""
    from app.artefact.manifest import ManifestError
    from app.artefact.runtime import MANIFEST, BundleError, read_verified
    from app.artefact.simulate import check_simulation

    try:
        manifest, files = read_verified(bundle)
    except BundleError as exc:
        _refuse(exc)
    try:
        check_simulation(manifest)
    except ManifestError as exc:
        _refuse(f"{bundle}: {MANIFEST}: {exc}")
    return manifest, files


@artefact_app.command("verify")
def verify(bundle: Annotated[Path, typer.Argument(metavar="BUNDLE")]) -> None:
    """Check the zip's directory, every file's sha256 and the manifest's fields; exit 2 with the reason
    if anything is changed or missing."""
    manifest, files = _verified(bundle)
    console.print(f"[green]ok[/]: {bundle} (format {manifest['format']} v{manifest['format_version']}, "
                  f"{len(manifest['files'])} files verified)")


@artefact_app.command("inspect")
def inspect_cmd(
    bundle: Annotated[Path, typer.Argument(metavar="BUNDLE")],
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Print the bundle's manifest (after verifying it)."""
    manifest, _ = _verified(bundle)
    if as_json:
        print_json(manifest)
        return
    from app.control.controller import ControllerConfig

    period_s = ControllerConfig.from_dict(manifest["controller"]).control_period_s  # a field left out: its default
    t = Table(title=escape(f"{bundle.name}: {manifest['object']['name']}"))
    t.add_column("key")
    t.add_column("value")
    ev = manifest.get("evaluation") or {}
    rows = [
        ("format", f"{manifest['format']} v{manifest['format_version']}"),
        ("gains", ", ".join(f"{k} {v:.3g}" for k, v in manifest["gains"].items())),
        ("control period", f"{period_s * 1e3:.1f} ms"),
        ("lineage", json.dumps({k: v for k, v in manifest["lineage"].items() if k != "similarity_weights"})),
        *([("evaluation", f"success {ev.get('success_rate', 0):.0%} over {ev.get('starts')} starts, "
                          f"mean force {ev.get('mean_force_n', 0):.3g} N")] if ev else []),
        *manifest["files"].items(),
    ]
    for key, value in rows:  # the manifest's text is the bundle's, not rich markup
        t.add_row(escape(key), escape(value))
    console.print(t)


@artefact_app.command("run")
def run(
    bundle: Annotated[Path, typer.Argument(metavar="BUNDLE")],
    episodes: Annotated[int, typer.Option(min=1, max=10_000, help="Seeded episodes in simulation.")] = 10,
    as_json: Annotated[bool, typer.Option("--json")] = False,
    no_supervisor: Annotated[bool, typer.Option("--no-supervisor", help="Switch the bundle's safety supervisor "
                                                "off (step 17), for comparison; the tare stays.")] = False,
) -> None:
    """Drive the MuJoCo environment with the bundle's runtime and print a summary."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from app.artefact.runtime import BundleError
    from app.artefact.simulate import run_bundle

    _verified(bundle)
    with Progress(TextColumn("episodes"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeRemainingColumn(), console=console, transient=True, disable=as_json) as bar:
        task = bar.add_task("run", total=episodes)
        try:
            summary = run_bundle(bundle, episodes, on_episode=lambda k, n: bar.update(task, completed=k),
                                 supervisor=not no_supervisor)
        except BundleError as exc:  # what only loading shows: a policy.onnx that onnxruntime refuses, ...
            _refuse(exc)
    if as_json:
        print_json(summary)
    else:
        console.print(f"{summary['object']}: success {summary['success_rate']:.0%} over {episodes} episodes, "
                      f"mean force {summary['mean_force_n']:.3g} N, peak {summary['peak_force_n']:.3g} N, "
                      f"mean {summary['mean_steps']:.0f} steps")
        sup = (summary.get("safety") or {}).get("supervisor")
        if sup is not None:
            state = "on" if sup["enabled"] else "off (--no-supervisor)"
            console.print(f"supervisor {state}: lowered the gains in {sup['insertions_fired']} of {episodes} insertions")


def register(app: typer.Typer) -> None:
    app.add_typer(artefact_app, name="artefact")
