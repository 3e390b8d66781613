"""`refit train`, `refit transfer`, `refit seed build|load`, `refit experiment fig6|fig7|fig8|fig8-step8|fig9`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from app.cli._common import console, fail, note, print_json, read_json_arg, where

seed_app = typer.Typer(help="The shipped seed registry of source agents (models_store/seed).", no_args_is_help=True)


def _progress(total_label: str):
    """A rich progress bar and an on_episode callback that advances it."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    progress = Progress(TextColumn(total_label), BarColumn(), TextColumn("{task.completed}/{task.total} ep"),
                        TextColumn("return {task.fields[ret]:.2f}"), TimeElapsedColumn(), TimeRemainingColumn())
    task = progress.add_task(total_label, total=None, ret=0.0)

    def on_episode(episode: int, n: int, ret: float, info: dict) -> None:
        progress.update(task, completed=episode, total=n, ret=ret)

    return progress, on_episode


def _ddpg_config(episodes: int, warmup: Optional[int], seed: int, device: str):
    from app.learning.ddpg import DDPGConfig

    cfg = DDPGConfig(episodes=episodes, seed=seed, device=device)
    if warmup is not None:
        cfg.warmup_episodes = warmup
    try:
        cfg.validate()
    except ValueError as exc:
        fail(str(exc))
    return cfg


def _load_object(path: str):
    from app.control.geometry import GeometryError, load_assembly_object

    data = read_json_arg(path, "OBJECT")
    try:
        return load_assembly_object(data)
    except GeometryError as exc:
        fail("; ".join(f"{e['field']}: {e['reason']}" for e in exc.as_dicts()))


def _gains_arg(value: Optional[str], assembly):
    """None = the env's ETCL default; 'tuned' = the step-2 tuner; else a JSON gains object."""
    from app.control.etcl import Gains

    if value is None or value == "etcl":
        return None
    if value == "tuned":
        from app.learning.envs import tuned_gains

        return tuned_gains(assembly, on_recorded=lambda g: note(
            f"--gains tuned: group {g}'s cuboid, tuned in this environment when shipped (app/presets/insertion_gains.json, "
            "`refit sim tune-references`); the tuner would find the same gains"))
    try:
        return Gains.from_dict(read_json_arg(value, "--gains"))
    except ValueError as exc:
        fail(str(exc))


def train_cmd(
    object_json: str = typer.Argument(..., metavar="OBJECT.json", help="Assembly object (path or inline JSON)."),
    out: Path = typer.Option(..., "--out", help="Agent directory to write (rerun to resume)."),
    episodes: int = typer.Option(120, help="Episodes, warm-up included."),
    warmup: Optional[int] = typer.Option(None, help="Warm-up episodes (default: DDPGConfig's)."),
    seed: int = typer.Option(0, help="Seed of the run."),
    gains: str = typer.Option("tuned", help="'tuned' (step-2 tuner), 'etcl' (env default) or a gains JSON."),
    eval_starts: int = typer.Option(100, help="Seeded starts of the final evaluation."),
    device: str = typer.Option("cpu", help="cpu, cuda or auto."),
) -> None:
    """Train a source agent with DDPG and write actor, critic and agent.json."""
    from app.learning.runs import train_source

    assembly = _load_object(object_json)
    cfg = _ddpg_config(episodes, warmup, seed, device)
    g = _gains_arg(gains, assembly)
    progress, on_episode = _progress(f"train {assembly.name}")
    try:
        with progress:
            rec = train_source(assembly, out, cfg, g, on_episode=on_episode, eval_starts=eval_starts)
    except ValueError as exc:
        fail(str(exc))
    print_json({"out": str(out), "evaluation": rec["evaluation"], "final_returns": rec["episode_returns"][-10:]})


def transfer_cmd(
    object_json: str = typer.Argument(..., metavar="TARGET.json", help="Target assembly object."),
    source: list[Path] = typer.Option([], "--source", help="Source agent directory (repeatable)."),
    method: str = typer.Option("wdpd", help="wdpd, equal, most, least or direct."),
    out: Path = typer.Option(..., "--out", help="Agent directory to write (rerun to resume)."),
    episodes: int = typer.Option(120, help="Episodes, warm-up included."),
    warmup: Optional[int] = typer.Option(None, help="Warm-up episodes."),
    seed: int = typer.Option(0, help="Seed of the run."),
    gains: str = typer.Option("etcl", help="'etcl' (env default), 'tuned' or a gains JSON."),
    samples: int = typer.Option(16, help="Algorithm 1's sampled start states (states in contact)."),
    weight_norm: str = typer.Option("per_dimension", help="per_dimension or per_source (eq. 20 as printed)."),
    graph_norm: str = typer.Option("row", help="row or column (eq. 19 as printed)."),
    graph_domain: str = typer.Option("source", help="source (each source's graph in its own domain) or target "
                                     "(every graph in the target env: Algorithm 1's loop)."),
    shapley: str = typer.Option("signed", help="signed or abs (Shapley values averaged with or without their sign)."),
    upsilon: str = typer.Option("auto", help="auto (the paper's magnitude rule), spread, or a number (the paper: 100)."),
    eval_starts: int = typer.Option(100, help="Seeded starts of the final evaluation."),
    device: str = typer.Option("cpu", help="cpu, cuda or auto."),
) -> None:
    """Transfer source agents to a target object (WDPD or a baseline)."""
    from app.learning.runs import transfer_to
    from app.learning.similarity import SimilarityConfig
    from app.learning.wdpd import METHODS, TransferConfig

    if method not in METHODS:
        fail(f"--method: must be one of {', '.join(METHODS)}, got {method!r}")
    if method != "direct" and not source:
        fail(f"--source: method {method} needs at least one source agent directory")
    assembly = _load_object(object_json)
    cfg = _ddpg_config(episodes, warmup, seed, device)
    try:
        ups: float | str = float(upsilon)
    except ValueError:
        ups = upsilon
    tcfg = TransferConfig(method=method, similarity=SimilarityConfig(
        samples=samples, weight_norm=weight_norm, graph_norm=graph_norm, graph_domain=graph_domain, shapley=shapley,
        upsilon=ups))
    try:
        tcfg.validate()
    except ValueError as exc:
        fail(str(exc))
    g = _gains_arg(gains, assembly)
    progress, on_episode = _progress(f"{method} -> {assembly.name}")
    try:
        with progress:
            rec = transfer_to(assembly, source, out, cfg, tcfg, g, on_episode=on_episode, eval_starts=eval_starts)
    except ValueError as exc:
        fail(str(exc))
    print_json({"out": str(out), "method": method, "weights": rec["weights"], "evaluation": rec["evaluation"]})


@seed_app.command("build")
def seed_build(
    out: Path = typer.Option(None, help="Registry directory (default models_store/seed)."),
    episodes: int = typer.Option(120, help="Episodes per source agent."),
    eval_starts: int = typer.Option(100, help="Seeded starts of each evaluation."),
    workers: int = typer.Option(2, help="Parallel training processes."),
    groups: str = typer.Option("A,B", help="Comma-separated preset groups."),
) -> None:
    """Train a source agent for every preset (ETCL gains) and write the manifest."""
    from app.learning.ddpg import DDPGConfig
    from app.learning.seed_registry import DEFAULT_ROOT, build_seed

    cfg = DDPGConfig(episodes=episodes)
    with console.status("training seed agents") as status:
        manifest = build_seed(out or DEFAULT_ROOT, cfg, tuple(g.strip() for g in groups.split(",")), eval_starts,
                              workers, on_done=lambda k, n, d: status.update(f"{k}/{n} agents done"))
    print_json({"agents": len(manifest["agents"]), "wall_s": manifest["build"]["wall_s"]})


@seed_app.command("schedules")
def seed_schedules(
    root: Path = typer.Option(None, help="Registry directory (default models_store/seed)."),
    episodes: int = typer.Option(960, min=0, help="Search episodes per source (the job's default)."),
    eval_starts: int = typer.Option(100, min=1, help="Held-out starts of the schedule-against-constant check."),
    workers: int = typer.Option(2, min=1, help="Parallel search processes."),
    scan_starts: int = typer.Option(16, min=1, help="Seeded starts per scale of the constant scan."),
) -> None:
    """Search every source's gain schedule for its own object (step 14's search), check it against the
    object's best constant on held-out starts, and rewrite the manifest: the sources a new object's
    search starts from (step 15)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from app.learning.seed_registry import DEFAULT_ROOT, build_schedules

    with Progress(TextColumn("source schedules"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console) as progress:
        task = progress.add_task("schedules", total=None)
        try:
            manifest = build_schedules(root or DEFAULT_ROOT, episodes, eval_starts, workers, scan_starts,
                                       on_done=lambda k, n, d: progress.update(task, completed=k, total=n))
        except ValueError as exc:
            fail(str(exc))
    build = manifest["build"]["schedules"]
    print_json({"sources": len(build["per_source"]), "wall_s": build["wall_s"],
                "per_source": build["per_source"]})


@seed_app.command("load")
def seed_load(
    root: Path = typer.Option(None, help="Registry directory (default $REFIT_SEED_DIR, else the copy installed with "
                              "the package, else models_store/seed of the checkout)."),
    verify_only: bool = typer.Option(False, "--verify-only", help="Check the manifest and hashes; register nothing."),
) -> None:
    """Verify the seed registry and register its objects and source controllers in the configured
    registry (REFIT_DATABASE_URL, REFIT_STORE_DIR). Running it twice changes nothing."""
    from app.learning.seed_registry import load_seed
    from app.registry.seed import default_seed_root

    root = root or default_seed_root()
    try:
        if verify_only:
            manifest = load_seed(root)
            print_json([{k: e[k] for k in ("group", "label", "name", "dir", "metrics")} for e in manifest["agents"]])
            return
        from app.registry.db import Database
        from app.registry.migrate import upgrade
        from app.registry.seed import register_seed
        from app.registry.store import LocalArtefactStore
        from app.settings import get_settings

        settings = get_settings()
        # Written locally, not through the API: say where, so that a run from another folder (other
        # REFIT_* settings, another .env) does not silently fill another registry than the server's.
        note(f"loading the seed registry into {where(settings)}")
        upgrade(settings.sqlalchemy_url)
        db = Database(settings.sqlalchemy_url)
        try:
            counts = register_seed(db, LocalArtefactStore(settings.store_dir), root)
        finally:
            db.dispose()
    except ValueError as exc:
        fail(str(exc))
    print_json(counts)


def _experiment(name: str):
    def command(
        group: str = typer.Option("A", help="Preset group A or B."),
        seeds: int = typer.Option(3, help="Seeds per method."),
        episodes: int = typer.Option(120, help="Episodes per run."),
        eval_starts: int = typer.Option(100, help="Seeded starts of each evaluation."),
        workers: int = typer.Option(2, help="Parallel processes."),
        similarity_samples: int = typer.Option(16, min=1, max=256, help="fig7/fig8-step8: Algorithm 1's start states in contact."),
        similarity_episodes: int = typer.Option(4, min=1, help="fig7/fig8-step8: zero-action insertions the starts are spread over."),
        methods: str = typer.Option("wdpd,equal,most,least,direct", help="fig8-step8/fig9: comma-separated methods (direct always runs)."),
        out: Optional[Path] = typer.Option(None, help="Folder for the JSON, PNG and summary (default docs/results)."),
        runs: Optional[Path] = typer.Option(None, help="Folder for the experiment's agents (default data/experiments)."),
    ) -> None:
        from app.learning.ddpg import DDPGConfig
        from app.learning.experiments import EXPERIMENTS, ExperimentConfig
        from app.learning.similarity import SimilarityConfig
        from app.learning.wdpd import METHODS

        if group not in ("A", "B"):
            fail(f"--group: must be A or B, got {group!r}")
        where_to = {k: str(v) for k, v in (("results_dir", out), ("runs_dir", runs)) if v is not None}
        for v in (out, runs):
            if v is not None:
                v.mkdir(parents=True, exist_ok=True)
        chosen = tuple(m.strip() for m in methods.split(",") if m.strip())
        unknown = sorted(set(chosen) - set(METHODS))
        if unknown:
            fail(f"--methods: unknown {', '.join(unknown)} (choose from {', '.join(METHODS)})")
        cfg = ExperimentConfig(group=group, seeds=seeds, ddpg=DDPGConfig(episodes=episodes),
                               similarity=SimilarityConfig(samples=similarity_samples, episodes=similarity_episodes),
                               eval_starts=eval_starts, workers=workers, methods=chosen, **where_to)
        try:
            data = EXPERIMENTS[name](cfg)
        except ValueError as exc:
            fail(str(exc))
        print_json({k: data[k] for k in ("headline", "summary") if k in data} or {"written": cfg.results_dir})

    command.__doc__ = f"Reproduce the paper's {name} (JSON + PNG under docs/results/)."
    if name == "fig8-step8":
        command.__doc__ = "Step 8's Fig. 8: WDPD distilling the seed registry's DDPG agents (fig8_step8_<group>.json)."
    return command


def fig8_cmd(
    group: str = typer.Option("A", help="Preset group A (target A5) or B (target B5)."),
    seeds: int = typer.Option(5, min=1, help="Seeds 0 .. seeds-1 of every method."),
    episodes: int = typer.Option(120, min=2, help="Episodes of every DDPG run (warm-up included)."),
    warmup: Optional[int] = typer.Option(None, help="Warm-up episodes (default DDPG's 10)."),
    eval_starts: int = typer.Option(100, min=1, help="Held-out starts of every evaluation."),
    workers: int = typer.Option(2, min=1, max=2, help="Parallel processes (at most 2)."),
    budget: Optional[Path] = typer.Option(None, help="The transfer measure's JSON (default docs/results/transfer_budget.json)."),
    out: Optional[Path] = typer.Option(None, help="Folder for the JSON and PNG (default docs/results)."),
    runs: Optional[Path] = typer.Option(None, help="Folder the DDPG runs are kept in (default data/experiments)."),
    partial: bool = typer.Option(False, help="Assemble with the searches of the seeds the transfer measure holds so far."),
) -> None:
    """Fig. 8 on this task: cold and warm searches, zero-shot, WDPD with the sources' schedules as
    teachers (W and equal), direct DDPG and the best constant, on the same held-out starts."""
    from app.learning.fig8_schedules import Fig8Config, fig8

    if group not in ("A", "B"):
        fail(f"--group: must be A or B, got {group!r}")
    where_to = {k: str(v) for k, v in (("results_dir", out), ("runs_dir", runs), ("budget_file", budget)) if v is not None}
    for v in (out, runs):
        if v is not None:
            v.mkdir(parents=True, exist_ok=True)
    cfg = Fig8Config(group=group, seeds=seeds, ddpg=_ddpg_config(episodes, warmup, 0, "cpu"), eval_starts=eval_starts,
                     workers=workers, partial=partial, **where_to)
    try:
        data = fig8(cfg)
    except ValueError as exc:
        fail(str(exc))
    print_json({"complete": data["complete"], "search_seeds_missing": data["search_seeds_missing"],
                "summary": {m: {k: s[k] for k in ("final_return_mean", "above_best_constant", "of")}
                            for m, s in data["summary"].items()},
                "best_constant_return": data["best_constant_return"], "paired_w_minus_equal": {
                    k: v for k, v in data["paired_w_minus_equal"].items() if k != "wdpd_minus_equal_per_seed"}})


def register(app: typer.Typer) -> None:
    """Add this module's commands to the `refit` app."""
    app.command("train")(train_cmd)
    app.command("transfer")(transfer_cmd)
    app.add_typer(seed_app, name="seed")
    try:
        from app.cli.sim_cmds import experiment_app  # step 2's group
    except ImportError:
        experiment_app = typer.Typer(help="The paper's experiments.", no_args_is_help=True)
        app.add_typer(experiment_app, name="experiment")
    for name in ("fig6", "fig7", "fig8-step8", "fig9"):
        experiment_app.command(name)(_experiment(name))
    experiment_app.command("fig8")(fig8_cmd)
