"""Step 14's gain schedules: bounds, the search's resume, the bundle round trip, bad files."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.artefact.bundle import build_bundle, observation_divisors
from app.artefact.runtime import Controller, read_verified
from app.control.controller import ObservationScale
from app.control.schedule import PARAMETERS, GainSchedule, ScheduleBounds, ScheduleError
from app.learning.schedule_search import (
    ParameterSpace, ScanConfig, ScanResult, ScheduleSearchConfig, SearchCancelled, cvar, objective, search_schedule)
from app.presets import preset

REPO = Path(__file__).resolve().parents[2]
BOUNDS = ScheduleBounds(scale_min=0.1, scale_max=0.7)
unit = st.lists(st.floats(-0.5, 1.5, allow_nan=False), min_size=8, max_size=8)


@settings(max_examples=200, deadline=None)
@given(unit, st.floats(0, 200, allow_nan=False))
def test_no_parameter_or_force_leaves_the_stable_set(u, force):
    """Whatever CMA-ES proposes (even outside the unit cube) and whatever the sensor reads, the gains
    stay inside [scale_min, scale_max] of ETCL, and gamma at x1."""
    sched = ParameterSpace(BOUNDS).to_schedule(np.array(u))
    lo, hi = BOUNDS.low_high()
    assert np.all(sched.vector() >= lo) and np.all(sched.vector() <= hi)
    s = sched.scales(force)
    assert np.all(s[:5] >= BOUNDS.scale_min - 1e-12) and np.all(s[:5] <= BOUNDS.scale_max + 1e-12) and s[5] == 1.0
    obs = np.zeros(12, np.float32)
    obs[6] = force / sched.force_unit_n
    assert np.allclose(sched.action(obs), sched.scales(force) - 1.0, atol=1e-6)


def test_a_constant_is_the_special_case():
    sched = GainSchedule.constant(0.5)
    assert sched.is_constant()
    for f in (0.0, 0.3, 50.0):
        assert np.allclose(sched.scales(f), [0.5] * 5 + [1.0])


@pytest.mark.parametrize("change, field", [
    ({"contact_lateral": 0.9}, "parameters.contact_lateral"),  # above the stable limit 0.7
    ({"width_n": 0.0}, "parameters.width_n"),
    ({"threshold_n": float("nan")}, "parameters.threshold_n"),
    ({"free_axial": "low"}, "parameters.free_axial"),
    ({"gain": 1.0}, "parameters.gain"),
])
def test_out_of_bounds_or_malformed_parameters_are_refused_by_name(change, field):
    d = GainSchedule.constant(0.5, BOUNDS).to_dict()
    d["parameters"].update(change)
    with pytest.raises(ScheduleError) as exc:
        GainSchedule.from_dict(d)
    assert exc.value.field == field
    with pytest.raises(ScheduleError, match="bounds.scale_max"):
        GainSchedule.from_dict({**GainSchedule.constant(0.5).to_dict(), "bounds": {"scale_max": 3.0}})


def test_cvar_objective_weights_the_worst_starts():
    r = [-10.0, -10.0, -10.0, -50.0]
    assert cvar(r, 0.25) == -50.0
    assert objective(r, ScheduleSearchConfig(cvar_weight=0.5, cvar_fraction=0.25)) == pytest.approx(0.5 * -20.0 + 0.5 * -50.0)


class ToyRunner:
    """A deterministic stand-in for the simulator's episodes: the return of a schedule on a seed is a
    smooth function of its parameters plus a seed-dependent offset, so the search has a real optimum
    (contact scales high, free scales low) and common random numbers matter."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, schedules, seeds):
        self.calls += 1
        out = []
        for s in schedules:
            v = GainSchedule.constant(s).vector() if isinstance(s, float) else s.vector()
            target = np.array([0.6, 0.2, 0.6, 0.2, 0.6, 0.2, 0.3, 0.1])
            base = -10.0 - 20.0 * float(np.sum((np.log(v) - np.log(target)) ** 2))
            out.append([{"return": base - (seed % 7) * 0.3, "success": True, "peak_force_n": 1.0,
                         "end_force_rms_n": 0.1 * float(v[0])} for seed in seeds])
        return out


SCAN = ScanResult(best_scale=0.35, stable_limit=0.71, rows=[], starts=4, episodes=0)


def test_search_improves_on_the_constant_and_resumes_bit_identically(tmp_path):
    cfg = ScheduleSearchConfig(episodes=8 * 6 * 12, seed=3)
    full = search_schedule(ToyRunner(), cfg, scan=SCAN)
    toy = ToyRunner()
    start = objective([e["return"] for e in toy([GainSchedule.constant(0.35, SCAN.bounds())], [1, 2, 3])[0]], cfg)
    end = objective([e["return"] for e in toy([full.schedule], [1, 2, 3])[0]], cfg)
    assert end > start + 1.0

    def stop_after_five(done, total, rec):
        return rec["generation"] < 4

    with pytest.raises(SearchCancelled):
        search_schedule(ToyRunner(), cfg, scan=SCAN, checkpoint_dir=tmp_path, on_generation=stop_after_five)
    assert len(json.loads((tmp_path / "schedule_search.json").read_text())["generations"]) == 5
    resumed_runner = ToyRunner()
    resumed = search_schedule(resumed_runner, cfg, scan=SCAN, checkpoint_dir=tmp_path)
    assert resumed.resumed_from_generation == 5 and resumed_runner.calls == 12 - 5
    assert resumed.schedule.to_dict() == full.schedule.to_dict()
    with pytest.raises(ValueError, match="other settings"):
        search_schedule(ToyRunner(), ScheduleSearchConfig(episodes=96, seed=4), scan=SCAN, checkpoint_dir=tmp_path)


def test_stable_limit_follows_the_tuners_rule():
    from app.learning.schedule_search import _stable_limit

    rows = [{"scale": s, "success_rate": 1.0, "end_force_rms_n": rms}
            for s, rms in ((0.25, 0.05), (0.35, 0.07), (0.5, 0.1), (0.71, 0.15), (1.0, 2.5), (1.41, 7.0))]
    assert _stable_limit(rows, 2.5) == 0.71  # x1 grows 25x against x0.5
    rows[2]["success_rate"] = 0.9
    assert _stable_limit(rows, 2.5) == 0.35  # the first failure going up ends the stable range
    rows[3]["end_force_rms_n"] = None  # a start that never reached full depth: not stable either
    assert _stable_limit(rows, 2.5) == 0.35
    for r in rows:
        r["success_rate"] = 0.5
    assert _stable_limit(rows, 2.5) == 0.25  # nothing stable: never above the smallest scale tried


@pytest.fixture(scope="module")
def schedule_bundle(tmp_path_factory):
    sched = GainSchedule(0.6, 0.2, 0.5, 0.15, 0.55, 0.25, 0.3, 0.1, bounds=BOUNDS)
    obj = preset("A", 5).assembly.to_dict()
    gains = {"x": 8e-5, "y": 8e-5, "z": 4.8e-7, "alpha": 0.08, "beta": 0.08, "gamma": 0.0555}
    out = tmp_path_factory.mktemp("bundle") / "controller.zip"
    build_bundle(None, out, record={"object": obj, "gains": gains, "method": "schedule search"},
                 schedule=sched.to_dict(), evaluation={"champion": "schedule", "baselines": {"schedule": {
                     "mean_return": -20.0, "success_rate": 1.0, "starts": 3, "mean_force_n": 0.5, "peak_force_n": 1.0}}})
    return sched, out


def test_bundle_runs_the_schedule_to_1e_6(schedule_bundle):
    sched, path = schedule_bundle
    manifest, _ = read_verified(path)
    assert manifest["policy"]["kind"] == "schedule"
    assert GainSchedule.from_dict(manifest["policy"]["schedule"]) == sched
    ctrl = Controller.load(path)
    divisors = observation_divisors(ObservationScale(), ctrl.config.depth_m)
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (400, 12)).astype(np.float32)
    obs[:, 6:9] *= np.linspace(0, 0.2, 400)[:, None]  # |F| from 0 to about 3.5 N: across the threshold
    raw = (obs.astype(np.float64) * divisors).astype(np.float32)
    got = ctrl.policy(raw)
    want = np.stack([sched.action(o) for o in obs])
    assert np.max(np.abs(got - want)) < 1e-6
    readme = (manifest["policy"]["summary"])
    assert "gain schedule" in readme


def test_cli_refuses_a_bad_schedule_file(tmp_path):
    obj = tmp_path / "a5.json"
    obj.write_text(json.dumps(preset("A", 5).assembly.to_dict()))
    bad = GainSchedule.constant(0.5, BOUNDS).to_dict()
    bad["parameters"]["contact_tilt"] = 5.0
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    (tmp_path / "broken.json").write_text("{not json")
    for name, needle in (("bad.json", "parameters.contact_tilt"), ("broken.json", "not valid JSON")):
        run = subprocess.run([sys.executable, "-m", "app.cli", "schedule", "evaluate", str(obj), str(tmp_path / name),
                              "--starts", "1"], capture_output=True, text=True, cwd=REPO, timeout=120)
        assert run.returncode == 2, run.stderr
        message = " ".join(run.stderr.split())  # rich wraps long lines
        assert needle in message and "Traceback" not in message


@pytest.mark.slow
def test_cli_search_killed_mid_search_resumes_to_the_same_schedule(tmp_path):
    """A real kill (SIGKILL) of `refit schedule search` after its first generations; the rerun with the
    same --out resumes from the checkpoint and writes the schedule an uninterrupted run writes."""
    import os
    import signal
    import time

    # B4 (the cuboid) has the fastest episodes of the presets (docs/benchmarks.md, step 14: 3.3x A1's);
    # what is checked, a kill between generations and an identical resumed result, holds for any object
    obj = tmp_path / "b4.json"
    obj.write_text(json.dumps(preset("B", 4).assembly.to_dict()))
    args = [sys.executable, "-m", "app.cli", "schedule", "search", str(obj), "--episodes", "144", "--scan-starts", "1",
            "--processes", "1"]
    whole = subprocess.run([*args, "--out", str(tmp_path / "whole")], capture_output=True, text=True, cwd=REPO, timeout=600)
    assert whole.returncode == 0, whole.stderr
    proc = subprocess.Popen([*args, "--out", str(tmp_path / "killed")], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    ckpt = tmp_path / "killed" / "checkpoint" / "schedule_search.json"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        if ckpt.is_file() and json.loads(ckpt.read_text())["generations"]:
            break
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(json.loads(ckpt.read_text())["generations"])
    assert 1 <= done < 3
    again = subprocess.run([*args, "--out", str(tmp_path / "killed")], capture_output=True, text=True, cwd=REPO, timeout=600)
    assert again.returncode == 0, again.stderr
    record = json.loads((tmp_path / "killed" / "search.json").read_text())
    assert record["resumed_from_generation"] == done
    assert (tmp_path / "killed" / "schedule.json").read_text() == (tmp_path / "whole" / "schedule.json").read_text()
    assert math.isfinite(record["schedule"]["parameters"]["threshold_n"])
