"""Fig. 8 on this task (issue 22 item 4): a smoke run on a fake-small transfer measure, the refusal, the CLI."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import pytest

from app.control.schedule import ScheduleBounds

REPO = Path(__file__).resolve().parents[2]
RESULTS = REPO / "docs" / "results"


def _small_budget(tmp: Path) -> Path:
    """A transfer_budget.json for A5 with seed 0 only, from tiny real runs (a 1-start scan of three scales,
    a 4-episode cold search, the W and equal mixtures and the ETCL-units one on 1 held-out start)."""
    from app.learning.envs import peg_in_hole
    from app.learning.evaluation import evaluate_policy
    from app.learning.fig8_schedules import registry_sources
    from app.learning.schedule_episodes import ScheduleEpisodes
    from app.learning.schedule_search import ScanConfig, ScheduleSearchConfig, constant_scan, search_schedule
    from app.learning import schedule_transfer as tr
    from app.presets import preset

    fig7 = json.loads((RESULTS / "fig7_A.json").read_text())
    sim = fig7["per_seed"][0]
    target = preset("A", 5).assembly.to_dict()
    sources = registry_sources("A", sim["sources"])
    env_fn = peg_in_hole(target, None)
    ev = lambda s: float(evaluate_policy(env_fn, s.action, 1)["mean_return"])  # noqa: E731
    with ScheduleEpisodes(target) as run:
        scan = constant_scan(run, ScanConfig(starts=1, scales=(0.25, 0.5, 1.0), extend_below=0))
        cold = search_schedule(run, ScheduleSearchConfig(episodes=4, population=2, starts_per_candidate=2), scan=scan)
    bounds, limit = scan.bounds(), scan.stable_limit
    n = len(sources)
    w_start = tr.mixture(sources, tr.parameter_weights(sim["weights"]), bounds, limit)
    eq_start = tr.mixture(sources, tr.parameter_weights(tr.equal_weights(n)), bounds, limit)
    etcl = tr.mixture(sources, tr.parameter_weights(sim["weights"]), ScheduleBounds(0.05, 1.0), unit="etcl")
    row = {"target": target["name"], "seed": 0, "cold_budget": 4, "cold_return": ev(cold.schedule),
           "cold_from": "run here", "cold_points": [], "warm_budget": 0,
           "warm_points": [{"episodes": 0, "mean_return": ev(w_start)}], "equal_warm_budget": 0,
           "equal_warm_points": [{"episodes": 0, "mean_return": ev(eq_start)}],
           "zero_shot_etcl_units_return": ev(etcl), "weights": sim["weights"]}
    row["zero_shot_return"] = row["warm_points"][0]["mean_return"]
    record = {"target": target["name"], "sources": sim["sources"], "scan": scan.to_dict(), "runs": [row]}
    path = tmp / "transfer_budget.json"
    path.write_text(json.dumps({"targets": {"A5": record}}))
    shutil.copy(RESULTS / "fig7_A.json", tmp / "fig7_A.json")
    return path


@pytest.fixture(scope="module")
def small_budget(tmp_path_factory) -> Path:
    return _small_budget(tmp_path_factory.mktemp("budget"))


@pytest.mark.slow
def test_fig8_smoke_writes_json_and_png_and_reuses_its_runs(small_budget: Path, tmp_path: Path, capsys):
    from app.learning.ddpg import DDPGConfig
    from app.learning.fig8_schedules import METHODS, Fig8Config, fig8

    cfg = Fig8Config(group="A", seeds=1, ddpg=DDPGConfig(episodes=2, warmup_episodes=1, batch_size=16),
                     eval_starts=1, workers=1, budget_file=str(small_budget), results_dir=str(tmp_path / "results"),
                     runs_dir=str(tmp_path / "runs"))
    data = fig8(cfg)
    path = tmp_path / "results" / "fig8_A.json"
    written = json.loads(path.read_text())
    assert (tmp_path / "results" / "fig8_A.png").stat().st_size > 10_000
    assert str(REPO) not in path.read_text() and str(tmp_path) not in path.read_text()
    assert set(written["summary"]) == {*METHODS, "cold", "warm_w", "warm_equal", "zero_shot_w", "zero_shot_w_etcl",
                                       "best_constant", "target_wdpd", "target_equal"}
    assert written["weights_equal_transfer_budget"] is True and written["complete"] is True
    assert set(written["ddpg_vs_best_constant"]) == set(METHODS)
    assert written["summary"]["wdpd"]["target_episodes"] == [written["scan"]["episodes"] + 2]
    assert written["summary"]["direct"]["target_episodes"] == [2]
    p = written["paired_w_minus_equal"]
    assert p["wdpd_minus_equal"][0] == pytest.approx(written["ddpg"]["wdpd"][0]["evaluation"]["mean_return"]
                                                     - written["ddpg"]["equal"][0]["evaluation"]["mean_return"])
    assert p["target_minus_equal_target"][0] == pytest.approx(written["distillation_targets"]["wdpd"][0]["mean_return"]
                                                              - written["distillation_targets"]["equal"]["mean_return"])
    assert data["cached_runs"] == 0
    assert fig8(cfg)["cached_runs"] == len(METHODS) + 3  # a rerun only assembles (+ best constant, 2 targets)
    more = fig8(replace(cfg, seeds=2, partial=True))  # seed 1's searches are not measured: assembled without them
    assert more["complete"] is False and more["search_seeds_missing"] == [1]
    assert more["summary"]["cold"]["seeds"] == [0] and more["summary"]["wdpd"]["seeds"] == [0, 1]
    assert len(more["paired_w_minus_equal"]["wdpd_minus_equal"]) == 2
    tables = _tables_script()
    tables.RESULTS = tmp_path / "results"
    tables.main()
    printed = capsys.readouterr().out
    assert "| cold search | " in printed and " | - | " in printed and "lacks [1]" in printed


def _tables_script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("fig8_tables", REPO / "scripts" / "fig8_tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_fig8_refuses_a_measure_without_the_seeds_unless_partial(small_budget: Path, tmp_path: Path):
    from app.learning.fig8_schedules import search_methods

    record = json.loads(small_budget.read_text())["targets"]["A5"]
    with pytest.raises(ValueError, match="lacks seeds 1, 2"):
        search_methods(record, 3, small_budget.parent)
    methods, seeds = search_methods(record, 3, small_budget.parent, partial=True)
    assert seeds == [0] and all(len(v) == 1 for v in methods.values())
    with pytest.raises(ValueError, match="lacks seeds 0"):
        search_methods({**record, "runs": []}, 1, small_budget.parent, partial=True)


def test_cli_fig8_runs_the_new_figure_and_fig8_step8_the_old(monkeypatch, tmp_path: Path):
    from typer.testing import CliRunner

    import app.learning.experiments as experiments
    import app.learning.fig8_schedules as fig8_schedules
    from app.cli import app

    seen = {}

    def fake_new(cfg):
        seen["new"] = cfg
        raise ValueError("transfer_budget.json: target B5 lacks seeds 1")

    monkeypatch.setattr(fig8_schedules, "fig8", fake_new)
    monkeypatch.setitem(experiments.EXPERIMENTS, "fig8-step8", lambda cfg: seen.setdefault("old", cfg) and {})
    runner = CliRunner()
    res = runner.invoke(app, ["experiment", "fig8", "--group", "B", "--seeds", "2", "--episodes", "12",
                              "--budget", str(tmp_path / "b.json"), "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "lacks seeds 1" in res.output
    cfg = seen["new"]
    assert (cfg.group, cfg.seeds, cfg.ddpg.episodes, cfg.budget_file) == ("B", 2, 12, str(tmp_path / "b.json"))
    assert not cfg.partial and runner.invoke(app, ["experiment", "fig8", "--partial"]).exit_code == 2
    assert seen["new"].partial
    assert runner.invoke(app, ["experiment", "fig8", "--workers", "3"]).exit_code != 0  # at most 2 processes
    res = runner.invoke(app, ["experiment", "fig8-step8", "--seeds", "1", "--out", str(tmp_path / "old")])
    assert res.exit_code == 0, res.output
    assert seen["old"].seeds == 1
