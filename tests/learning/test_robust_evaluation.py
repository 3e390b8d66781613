"""Robust evaluation (step 17, app/learning/robust_evaluation.py): Wilson intervals, the score's vetoes,
records that resume after a kill, and one tiny run on the simulation."""

import json
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import binomtest

from app.control.schedule import GainSchedule, ScheduleBounds
from app.learning.robust_evaluation import (BEST_CONSTANT, RecordsError, RobustConfig, cell_summary, gain_table,
                                            plot_heatmap, robust_evaluation, robust_score, wilson_interval)
from app.presets import preset
from app.sim.cell import CellScenario, scenario_from_spec
from app.sim.env import EnvConfig

TARGET = preset("A", 5).assembly


def test_wilson_known_values():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-5)
    assert wilson_interval(10, 10) == pytest.approx((0.72247, 1.0), abs=1e-5)
    assert wilson_interval(5, 10) == pytest.approx((0.23659, 0.76341), abs=1e-5)
    assert wilson_interval(23, 24) == pytest.approx((0.79758, 0.99261), abs=1e-5)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 500).flatmap(lambda n: st.tuples(st.integers(0, n), st.just(n))))
def test_wilson_matches_scipy(kn):
    k, n = kn
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert wilson_interval(k, n) == pytest.approx((ci.low, ci.high), abs=1e-9)


def _episodes(returns, peaks=None, success=None):
    n = len(returns)
    return [{"seed": i, "return": r, "peak_force_n": (peaks or [2.0] * n)[i], "success": (success or [True] * n)[i],
             "steps": 100, "failure": ""} for i, r in enumerate(returns)]


def test_vetoes():
    cfg = RobustConfig(starts=8)
    best = _episodes([-10.0] * 8)
    b = {"s": cell_summary(best, best, cfg)}
    better = {"s": cell_summary(_episodes([-8.0, -8.5] * 4), best, cfg)}
    r = robust_score(better, b)
    assert r["eligible"] and r["score"] == pytest.approx(0.175)
    worse = {"s": cell_summary(_episodes([-12.0] * 8), best, cfg)}
    assert [v["reason"][:5] for v in robust_score(worse, b)["vetoes"]] == ["worse"]
    forceful = {"s": cell_summary(_episodes([-8.0] * 8, peaks=[2.0] * 7 + [11.0]), best, cfg)}
    assert "force rating" in robust_score(forceful, b)["vetoes"][0]["reason"]
    failing = {"s": cell_summary(_episodes([-8.0] * 8, success=[False] * 6 + [True] * 2), best, cfg)}
    assert "succeeds less" in robust_score(failing, b)["vetoes"][0]["reason"]
    assert robust_score(b, b)["eligible"]  # the best constant never vetoes itself


SCENARIOS = [CellScenario("nominal"), scenario_from_spec("contact_stiffness=3"), scenario_from_spec("force_bias_z=0.3")]
CANDIDATES = {BEST_CONSTANT: 0.7, "constant_etcl": 1.0, "other": 0.5}


def _fake_runner(calls):
    """Instant episodes whose numbers depend on the scenario, candidate and seed only."""

    def run(task):
        calls.append((task["scenario"], [c for c, _ in task["candidates"]]))
        k = float(task["env_spec"]["assembly"]["material"]["foundation_modulus_n_per_m3"]) / 1e8
        return {c: [{"seed": s, "return": -(abs(enc - 0.6) + 1) * k - (s % 7) * 0.1, "success": True, "steps": 50,
                     "peak_force_n": 3 * k * enc, "failure": "", "end_force_rms_n": 0.1} for s in task["seeds"]]
                for c, enc in task["candidates"]}

    return run


def test_records_resume_after_a_kill(tmp_path):
    cfg = RobustConfig(starts=4)
    whole = robust_evaluation(TARGET, CANDIDATES, SCENARIOS, config=cfg, records_path=tmp_path / "whole.jsonl",
                              run_cells=_fake_runner([]))
    path = tmp_path / "killed.jsonl"

    class Killed(Exception):
        pass

    def kill_after_one(done, total):
        if done >= len(CANDIDATES):  # the first scenario's cells are written, then the run dies
            raise Killed

    with pytest.raises(Killed):
        robust_evaluation(TARGET, CANDIDATES, SCENARIOS, config=cfg, records_path=path, on_cell=kill_after_one,
                          run_cells=_fake_runner([]))
    with open(path, "a") as f:
        f.write('{"candidate": "other", "scen')  # a kill mid-write leaves half a line
    calls = []
    resumed = robust_evaluation(TARGET, CANDIDATES, SCENARIOS, config=cfg, records_path=path,
                                run_cells=_fake_runner(calls))
    assert [c[0] for c in calls] == ["contact_stiffness_x3", "force_bias_z+0.3N"]  # nominal's cells not rerun
    assert resumed["cells_resumed"] == len(CANDIDATES)
    assert resumed["cells"] == whole["cells"] and resumed["robust"] == whole["robust"]
    # a finished run resumes with nothing to run
    calls.clear()
    again = robust_evaluation(TARGET, CANDIDATES, SCENARIOS, config=cfg, records_path=path,
                              run_cells=_fake_runner(calls))
    assert calls == [] and again["episodes_run"] == 0 and again["cells"] == whole["cells"]
    lines = path.read_text().splitlines()
    assert len(lines) == 1 + len(CANDIDATES) * len(SCENARIOS) and all(json.loads(x) for x in lines)
    # the records of another plan are refused, not mixed in
    with pytest.raises(RecordsError):
        robust_evaluation(TARGET, CANDIDATES, SCENARIOS, config=RobustConfig(starts=5), records_path=path,
                          run_cells=_fake_runner([]))


def test_a_tiny_run_on_the_simulation(tmp_path):
    """Three candidates on two scenarios, two starts of 25 periods: the same seeds everywhere, the stiff
    cell's true modulus in the plan, the best constant's own difference zero."""
    schedule = GainSchedule(0.7, 0.4, 0.7, 0.5, 0.7, 0.4, 0.5, 0.2, bounds=ScheduleBounds(scale_max=0.75))
    res = robust_evaluation(TARGET, {BEST_CONSTANT: 0.5, "constant_etcl": 1.0, "schedule": schedule},
                            SCENARIOS[:2], env_config=EnvConfig(max_steps=25), config=RobustConfig(starts=2),
                            processes=1, records_path=tmp_path / "r.jsonl")
    assert res["episodes"] == 12 and res["episodes_run"] == 12
    seeds = {tuple(c["per_start"]["seed"]) for cells in res["cells"].values() for c in cells.values()}
    assert seeds == {tuple(res["seeds"])}
    assert res["scenarios"][1]["absolute"]["foundation_modulus_n_per_m3"] == pytest.approx(3 * TARGET.k)
    best = res["cells"][BEST_CONSTANT]["nominal"]["vs_best_constant"]
    assert best["mean_difference"] == 0.0 and best["interval_90"] == [0.0, 0.0]
    assert res["robust_champion"] in res["candidates"]
    assert len(gain_table(res)) == 6
    plot_heatmap(res, tmp_path / "h.png")
    assert (tmp_path / "h.png").stat().st_size > 1000


def test_the_cli_on_a_schedule_file(tmp_path):
    """`refit experiment robustness` on a seed registry's search record: its scan gives the best constant;
    a bad scenario exits 2 naming the quantity."""
    from typer.testing import CliRunner

    from app.cli import app

    out = tmp_path / "a4"
    record = Path(__file__).resolve().parents[2] / "models_store" / "seed" / "A" / "4" / "schedule.json"
    args = ["experiment", "robustness", "A4", str(record), "--scenario", "nominal",
            "--scenario", "force_bias_z=0.3", "--starts", "2", "--processes", "1", "--out", str(out)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    data = json.loads(out.with_suffix(".json").read_text())
    assert data["candidates"][BEST_CONSTANT] == 0.25  # the search record's scan
    assert set(data["cells"]) == {BEST_CONSTANT, "constant_etcl", "schedule"}
    assert out.with_suffix(".png").is_file() and "robust champion" in res.output
    again = CliRunner().invoke(app, args)  # everything resumes from the records
    assert again.exit_code == 0 and "6 cells resumed" in again.output.replace("\n", " ")
    bad = CliRunner().invoke(app, args[:4] + ["--scenario", "stifness=3"])
    assert bad.exit_code == 2 and "scenario" in bad.output
