"""`refit sim probe|run|plot|tune` and `refit experiment etcl-validation`, run as the console script."""

import json
import subprocess
import sys

import pytest

from app.presets import preset

REFIT = [sys.executable, "-m", "app.cli"]


def run(*args, check=True, timeout=300):
    proc = subprocess.run([*REFIT, *map(str, args)], capture_output=True, text=True, timeout=timeout)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture
def obj(tmp_path):
    path = tmp_path / "pentagon.json"
    path.write_text(json.dumps(preset("A", 5).assembly.to_dict()))
    return path


def test_probe_json(obj):
    out = json.loads(run("sim", "probe", obj, "--json").stdout)
    for key in ("stiffness_measured", "stiffness_fpm"):
        assert set(out[key]) == {"x", "y", "alpha", "beta"}
    assert out["penetration_mm_at_10n"] > 0
    for c in ("x", "y"):
        assert out["stiffness_measured"][c] == pytest.approx(out["stiffness_fpm"][c], rel=0.1)


def test_run_and_plot(obj, tmp_path):
    out = json.loads(run("sim", "run", obj, "--episodes", "2", "--seed", "4", "--json").stdout)
    assert [e["seed"] for e in out["episodes"]] == [4, 5]
    assert all(e["success"] for e in out["episodes"])
    gains = tmp_path / "g.json"
    gains.write_text(json.dumps({k: v * 0.5 for k, v in out["gains"].items()}))
    pics = tmp_path / "pics"
    run("sim", "plot", obj, "--out", pics, "--seed", "1", "--gains", gains)
    for name in ("fig9_forces.png", "fig10_trajectory.png"):
        assert (pics / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_input_is_a_readable_error(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "x", "section": {"kind": "circle", "radius_mm": -1}, "depth_mm": 20}))
    proc = run("sim", "probe", bad, check=False)
    assert proc.returncode != 0 and "radius_mm" in proc.stderr and "Traceback" not in proc.stderr
    proc = run("sim", "run", tmp_path / "missing.json", check=False)
    assert proc.returncode != 0 and "does not exist" in " ".join(proc.stderr.split())  # rich wraps lines


def test_tune_json_reports_static_and_whole_insertion_gains(tmp_path):
    """On group A's cuboid, whose shipped tuning `refit train --gains tuned` reads instead of tuning
    (app.presets.recorded_insertion_tuning): the tuner finds those gains again in today's environment."""
    from app.presets import insertion_gains

    obj = tmp_path / "cuboid.json"
    obj.write_text(json.dumps(preset("A", 3).assembly.to_dict()))
    out = json.loads(run("sim", "tune", obj, "--json", timeout=600).stdout)
    assert out["insertion"]["gains"] == pytest.approx(insertion_gains()["groups"]["A"]["gains"], rel=1e-12)
    for mode in ("static", "insertion"):
        assert set(out[mode]["gains"]) == {"x", "y", "z", "alpha", "beta", "gamma"}
        assert all(v > 0 for v in out[mode]["gains"].values())
    ins = out["insertion"]
    assert ins["config"]["combined_trial"]["success_rate"] == 1.0  # the tuned gains insert together
    # the limit is where the scan found the first unstable scale above a stable one
    lateral = ins["components"]["lateral"]["scan"]
    assert lateral[-1]["stable"] is False and any(r["stable"] for r in lateral)
    assert ins["components"]["x"]["gain"] == pytest.approx(out["static"]["gains"]["x"] * ins["components"]["x"]["scale"])


def test_insertion_gain_scale_rows(tmp_path):
    """`refit sim insertion --gain-scale` on a shape no preset covers: twice the base gains is past the
    end stage's stability limit (more RMS force over the hold than at x1)."""
    hexagon = tmp_path / "hexagon.json"
    hexagon.write_text(json.dumps({"name": "hexagon", "section": {"kind": "regular_polygon", "sides": 6, "circumradius_mm": 8.0},
                                   "depth_mm": 25.0, "clearance_mm": 0.1}))
    rows = {}
    for scale in ("1", "2"):
        res = json.loads(run("sim", "insertion", hexagon, "--episodes", "4", "--gain-scale", scale, "--json").stdout)
        rows[scale] = res["rows"][0]
        assert {"mean_return", "end_force_rms_n", "gain_scale"} <= set(rows[scale])
    assert rows["2"]["end_force_rms_n"] > 3 * rows["1"]["end_force_rms_n"]
    assert rows["2"]["mean_return"] < rows["1"]["mean_return"]
    proc = run("sim", "insertion", hexagon, "--base-gains", "nope", check=False)
    assert proc.returncode != 0 and "--base-gains" in proc.stderr


def test_etcl_validation_writes_its_group(tmp_path):
    out = tmp_path / "etcl.json"
    out.write_text(json.dumps({"groups": {"B": {"kept": True}}}))
    run("experiment", "etcl-validation", "--group", "A", "--out", out)
    data = json.loads(out.read_text())
    assert data["groups"]["B"] == {"kept": True}
    a = data["groups"]["A"]
    assert a["reference"]["name"] == "A3-cuboid"
    targets = [o for o in a["objects"] if o["role"] == "target"]
    assert len(targets) == 4
    assert set(a["better_law"]) == {"x", "y", "z", "alpha", "beta"}
    proc = run("experiment", "etcl-validation", "--group", "C", "--out", out, check=False)
    assert proc.returncode != 0 and "--group" in proc.stderr
