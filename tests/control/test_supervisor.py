"""Step 17: the safety supervisor only lowers gains, catches chatter and the force ceiling, reports what it
did; the tare removes a constant bias; the manifest's blocks are validated; the runtime and the service's
evaluation give bit-identical increments; bundles and envs without the blocks are unchanged."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.control.controller import ControllerConfig, MHCCController, gravity_compensate, rotation
from app.control.supervisor import (
    SafetyConfig, SafetyLayer, Supervisor, SupervisorConfig, SupervisorError, Tare, TareConfig,
    calibrate_stiffness, calibrate_threshold,
)

FLOOR = 0.35


def quiet(n: int, rng: np.random.Generator, sigma: float = 0.05) -> list[np.ndarray]:
    return [np.r_[rng.normal(0, sigma, 3), np.zeros(3)] for _ in range(n)]


def run(sup: Supervisor, wrenches, scales=None) -> list[list[float]]:
    s = scales or [0.7, 0.7, 0.6, 0.7, 0.7, 1.0]
    return [list(sup.step(w, list(s))) for w in wrenches]


# -- only lowers -----------------------------------------------------------------------------------
scale = st.floats(0.0, 2.0, allow_nan=False)
force = st.floats(-60.0, 60.0, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(
    wrenches=st.lists(st.lists(force, min_size=6, max_size=6), min_size=1, max_size=60),
    schedules=st.lists(st.lists(scale, min_size=6, max_size=6), min_size=1, max_size=60),
    floor=st.lists(st.floats(0.01, 2.0), min_size=6, max_size=6),
    mode=st.sampled_from(["chatter", "stiffness", "both"]),
    threshold=st.floats(1e-6, 20.0),
    ceiling=st.floats(0.0, 60.0),
    recovery=st.integers(0, 5),
    growth=st.sampled_from([0.0, 1.5, 3.0]),
    approach=st.lists(st.floats(-1e-3, 1e-3), min_size=1, max_size=60),
)
def test_the_supervisor_only_lowers_gains_never_below_the_floor(wrenches, schedules, floor, mode, threshold, ceiling,
                                                                recovery, growth, approach):
    cfg = SupervisorConfig(mode=mode, floor_scales=tuple(floor), chatter_threshold_n=threshold, force_ceiling_n=ceiling,
                           recovery_periods=recovery, growth_ratio=growth, nominal_stiffness_n_per_m=1000.0,
                           stiffness_margin=0.0, window_periods=3)
    sup = Supervisor(cfg)
    travelled = 0.0
    for k, w in enumerate(wrenches):
        s = schedules[k % len(schedules)]
        travelled += approach[k % len(approach)]
        out = sup.step(w, list(s), travelled)
        for o, si, fl in zip(out, s, floor):
            assert o <= si  # never above the schedule
            assert o >= min(fl, si)  # never below the floor (or the schedule, where that is lower)


def test_an_idle_supervisor_returns_the_schedules_own_scales():
    sup = Supervisor(SupervisorConfig.for_best_constant(FLOOR))
    s = [0.7, 0.7, 0.6, 0.7, 0.7, 1.0]
    assert sup.step(np.zeros(6), s) is s
    off = Supervisor(SupervisorConfig.for_best_constant(FLOOR, enabled=False, force_ceiling_n=1.0))
    assert off.step(np.r_[50.0, 0, 0, 0, 0, 0], s) is s and not off.events


# -- detection and the report -----------------------------------------------------------------------
def test_injected_chatter_is_caught_and_reported():
    rng = np.random.default_rng(0)
    sup = Supervisor(SupervisorConfig.for_best_constant(FLOOR, chatter_threshold_n=1.0, force_ceiling_n=0.0), 0.01)
    calm = run(sup, quiet(40, rng))
    assert not sup.events and all(o == [0.7, 0.7, 0.6, 0.7, 0.7, 1.0] for o in calm)
    # a period-2 oscillation of 1 N amplitude on x: the second difference is 4 N
    osc = [np.r_[(-1.0) ** k, 0.0, 2.0, 0.0, 0.0, 0.0] for k in range(10)]
    out = run(sup, osc)
    assert len(sup.events) == 1
    e = sup.events[0]
    assert e.reason == "chatter" and e.step >= 40 and math.isclose(e.time_s, e.step * 0.01)
    assert e.scales_before == [0.7, 0.7, 0.6, 0.7, 0.7, 1.0] and e.scales_after == [FLOOR] * 5 + [1.0]
    assert out[-1] == [FLOOR] * 5 + [1.0]  # latched
    after = run(sup, quiet(30, rng))
    assert all(o == [FLOOR] * 5 + [1.0] for o in after)  # latched for the insertion
    report = sup.report()
    assert report["fired"] and report["capped"] and report["events"][0]["reason"] == "chatter"
    json.dumps(report)
    sup.reset()
    assert not sup.events and not sup.capped


def test_the_force_ceiling_and_where_the_schedule_is_below_the_floor():
    sup = Supervisor(SupervisorConfig.for_best_constant(FLOOR, chatter_threshold_n=1e9, force_ceiling_n=10.0))
    ramp = [np.r_[0.0, 0.0, f, 0.0, 0.0, 0.0] for f in np.linspace(0, 12, 25)]
    out = run(sup, ramp, scales=[0.1, 0.1, 0.6, 0.1, 0.1, 1.0])
    assert [e.reason for e in sup.events] == ["force ceiling"] and sup.events[0].value > 10.0
    assert out[-1] == [0.1, 0.1, FLOOR, 0.1, 0.1, 1.0]  # the free-motion scales below the floor are kept


def test_recovery_releases_the_cap_after_a_quiet_interval():
    rng = np.random.default_rng(1)
    sup = Supervisor(SupervisorConfig.for_best_constant(FLOOR, chatter_threshold_n=1.0, recovery_periods=5))
    run(sup, [np.r_[3.0 * (-1.0) ** k, 0, 0, 0, 0, 0] for k in range(6)])
    assert sup.capped
    out = run(sup, quiet(20, rng))
    assert [e.reason for e in sup.events] == ["chatter", "recovered"]
    assert out[-1] == [0.7, 0.7, 0.6, 0.7, 0.7, 1.0] and not sup.capped


def test_growth_detection():
    sup = Supervisor(SupervisorConfig.for_best_constant(FLOOR, chatter_threshold_n=1e9, growth_ratio=2.0, growth_min_n=0.3))
    grow = [np.r_[0.05 * 1.5 ** k * (-1.0) ** k, 0, 0, 0, 0, 0] for k in range(20)]
    run(sup, grow)
    assert sup.events and sup.events[0].reason == "growth"


def test_the_stiffness_mode_rescales_as_etcl_says():
    """A synthetic first contact: |F| builds at k_true per metre of commanded approach; the gains are divided by
    k_true / k_nominal, no lower than the floor; a nominal contact changes nothing."""
    def contact(k_true: float, floor: float) -> tuple[Supervisor, list]:
        sup = Supervisor(SupervisorConfig.for_best_constant(floor, mode="stiffness", nominal_stiffness_n_per_m=5000.0,
                                                            stiffness_margin=0.3, force_ceiling_n=0.0,
                                                            contact_force_n=1.0, stiffness_window_periods=3))
        out, approach = [], 0.0
        for k in range(12):
            approach += 1e-4
            f = max(0.0, approach - 5e-4) * k_true
            out.append(sup.step(np.r_[0.0, 0.0, f, 0.0, 0.0, 0.0], [0.7, 0.7, 0.6, 0.7, 0.7, 1.0], approach))
        return sup, out

    sup, out = contact(5000.0, 0.1)
    assert not sup.events and out[-1] == [0.7, 0.7, 0.6, 0.7, 0.7, 1.0]
    sup, out = contact(15000.0, 0.1)
    assert [e.reason for e in sup.events] == ["stiffness"]
    ratio = sup.events[0].value
    assert 2.0 < ratio < 4.0  # a 3x stiffer contact, read through the peak over the travel since free space
    np.testing.assert_allclose(out[-1][:5], np.array([0.7, 0.7, 0.6, 0.7, 0.7]) / ratio)
    sup, out = contact(15000.0, 0.5)
    assert out[-1] == [0.5, 0.5, 0.5, 0.5, 0.5, 1.0]  # floored
    assert calibrate_stiffness([1.0, 3.0, None, 2.0, math.inf]) == 2.0
    assert calibrate_threshold([0.5, 0.8], margin=1.25) == pytest.approx(1.0)


# -- configuration ----------------------------------------------------------------------------------
@pytest.mark.parametrize("bad, field", [
    ({"chatter_threshold_n": 0}, "supervisor.chatter_threshold_n"),
    ({"chatter_threshold_n": True}, "supervisor.chatter_threshold_n"),
    ({"window_periods": 0}, "supervisor.window_periods"),
    ({"floor_scales": [0.3] * 5}, "supervisor.floor_scales"),
    ({"floor_scales": [0.3, 0.3, 0.3, 0.3, 0.3, 3.0]}, "supervisor.floor_scales"),
    ({"mode": "panic"}, "supervisor.mode"),
    ({"mode": "stiffness"}, "supervisor.nominal_stiffness_n_per_m"),
    ({"growth_ratio": 0.5}, "supervisor.growth_ratio"),
    ({"force_ceiling_n": float("nan")}, "supervisor.force_ceiling_n"),
    ({"threshold": 1.0}, "supervisor.threshold"),
])
def test_bad_supervisor_configs_name_the_field(bad, field):
    with pytest.raises(SupervisorError) as exc:
        SupervisorConfig.from_dict({**SupervisorConfig().to_dict(), **bad} if "threshold" not in bad else bad)
    assert exc.value.field == field


def test_configs_round_trip():
    cfg = SupervisorConfig.for_best_constant(0.354, mode="both", nominal_stiffness_n_per_m=7000.0)
    assert SupervisorConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    safety = SafetyConfig(supervisor=cfg, tare=TareConfig(samples=7))
    assert SafetyConfig.from_dict(json.loads(json.dumps(safety.to_dict()))) == safety
    with pytest.raises(SupervisorError) as exc:
        TareConfig.from_dict({"samples": 0})
    assert exc.value.field == "tare.samples"


def test_the_manifest_validates_the_new_blocks():
    from app.artefact.manifest import ManifestError, _safety_block

    check = _safety_block(SupervisorConfig)
    check(SupervisorConfig().to_dict(), "supervisor")
    with pytest.raises(ManifestError) as exc:
        check({"chatter_threshold_n": -1.0}, "supervisor")
    assert exc.value.field == "supervisor.chatter_threshold_n"
    with pytest.raises(ManifestError) as exc:
        _safety_block(TareConfig)({"samples": "ten"}, "tare")
    assert exc.value.field == "tare.samples"
    with pytest.raises(ManifestError) as exc:
        check([1, 2], "supervisor")
    assert exc.value.field == "supervisor"


# -- the tare ---------------------------------------------------------------------------------------
def test_taring_removes_a_constant_bias():
    """A biased sensor with the tool's weight and noise: the tare's offset is the bias, and after it the
    compensated free-space reading is zero within the noise's mean over the samples."""
    cfg = ControllerConfig(tool_mass_kg=0.2, tool_com_to_tip_m=0.02, sensor_to_tip_m=0.04, wrench_filter_hz=10.0)
    pose = np.array([0.0, 0.0, 0.002, 0.02, -0.01, 0.0])
    weight = -np.array(gravity_compensate(np.zeros(6), rotation(pose[3:]), cfg))  # what the tool alone reads
    bias = np.array([0.3, -0.2, 0.4, 0.01, 0.0, -0.005])
    rng = np.random.default_rng(2)
    sensor = [weight + bias + np.r_[rng.normal(0, 0.1, 3), rng.normal(0, 0.005, 3)] for _ in range(400)]
    tare = Tare(TareConfig(samples=100, moments=True), cfg)
    for w in sensor[:100]:
        tare.add(pose, w)
    assert tare.done
    np.testing.assert_allclose(tare.offset, bias, atol=0.04)
    mhcc = MHCCController([1e-5] * 6, cfg)
    untared = [mhcc.read(pose, w).wrench_comp for w in sensor[100:]]
    mhcc.reset()
    mhcc.wrench_offset = tare.offset
    tared = [mhcc.read(pose, w).wrench_comp for w in sensor[100:]]
    assert abs(np.mean(untared, axis=0)[2] - 0.4) < 0.05
    assert np.all(np.abs(np.mean(tared, axis=0)) < 0.04)
    forces_only = Tare(TareConfig(samples=100), cfg)  # the default: the moments' offset is left at zero
    for w in sensor[:100]:
        forces_only.add(pose, w)
    assert forces_only.offset[3:] == (0.0, 0.0, 0.0) and forces_only.offset[:3] == tare.offset[:3]


def test_the_env_tares_with_the_robot_still():
    from app.presets import preset
    from app.sim.env import EnvConfig, PegInHoleEnv

    bias = (0.0, 0.0, 0.4)
    env = PegInHoleEnv(preset("A", 5).assembly.to_dict(), None, EnvConfig(force_bias_n=bias),
                       safety={"tare": {"samples": 20}})
    env.reset(seed=5)
    assert len(env.tare_readings) == 20 and env.plant.warnings() == {}
    poses = np.array([p for p, _ in env.tare_readings])
    assert np.ptp(poses, axis=0).max() < 1e-5  # still
    np.testing.assert_allclose(env.controller.wrench_offset[:3], bias, atol=0.06)
    assert abs(env._dec.wrench_comp[2]) < 0.1  # the bias is gone from what the controller reads
    assert env.safety.report()["tare_samples"] == 20
    env.close()


# -- the runtime and the service, bit for bit; old bundles unchanged -------------------------------
def _without_safety(src, dst, manifest: dict) -> None:
    """`src` as build_bundle wrote it before step 17: no supervisor or tare block, no README section on them."""
    import zipfile

    from app.artefact.bundle import _readme
    from app.artefact.runtime import MANIFEST, MANIFEST_DIGEST, sha256

    with zipfile.ZipFile(src) as zf:
        files = {n: zf.read(n) for n in zf.namelist()}
    m = {k: v for k, v in manifest.items() if k not in ("supervisor", "tare", "files")}
    files["README.md"] = _readme(m).encode()
    m["files"] = {n: sha256(files[n]) for n in sorted(files) if n not in (MANIFEST, MANIFEST_DIGEST)}
    files[MANIFEST] = json.dumps(m, indent=2, sort_keys=True).encode()
    files[MANIFEST_DIGEST] = (sha256(files[MANIFEST]) + "\n").encode()
    with zipfile.ZipFile(dst, "w") as zf:
        for n in sorted(files):
            zf.writestr(n, files[n])


@pytest.fixture(scope="module")
def schedule_bundles(tmp_path_factory):
    from app.artefact.bundle import build_bundle
    from app.control.controller import ObservationScale
    from app.control.schedule import GainSchedule, ScheduleBounds
    from app.presets import preset
    from app.sim.env import EnvConfig, PegInHoleEnv

    asm = preset("A", 5).assembly.to_dict()
    env = PegInHoleEnv(asm)
    sched = GainSchedule(0.69, 0.12, 0.6, 0.05, 0.69, 0.14, 0.38, 0.21, bounds=ScheduleBounds(scale_max=0.7071))
    safety = SafetyConfig(supervisor=SupervisorConfig.for_best_constant(0.3536, chatter_threshold_n=0.5),
                          tare=TareConfig(samples=5)).to_dict()
    d = tmp_path_factory.mktemp("bundles")
    record = {"object": asm, "gains": env.gains.as_dict()}
    common = dict(record=record, schedule=sched.to_dict(), lineage={}, controller=env.controller_config,
                  observation_scale=ObservationScale(), env_config=EnvConfig().to_dict())
    manifest = build_bundle(None, d / "safe.zip", safety=safety, **common)
    _without_safety(d / "safe.zip", d / "old.zip", manifest)  # a bundle of before (one ONNX export less)
    env.close()
    return {"asm": asm, "schedule": sched, "safety": safety, "safe": d / "safe.zip", "old": d / "old.zip"}


def test_runtime_and_service_evaluation_give_bit_identical_increments(schedule_bundles):
    from app.artefact.runtime import Controller
    from app.sim.env import EnvConfig, PegInHoleEnv

    b = schedule_bundles
    env = PegInHoleEnv(b["asm"], None, EnvConfig(force_noise_n=0.2, force_bias_n=(0.1, 0.0, 0.3)), safety=b["safety"])
    increments, readings = [], []
    execute = env.plant.step
    obs, _ = env.reset(seed=3)
    env.plant.step = lambda inc: (increments.append(np.array(inc)), execute(inc))[1]
    done = False
    while not done:
        readings.append((env.plant.pose(), env.reading))
        obs, _, term, trunc, _ = env.step(b["schedule"].action(obs))
        done = term or trunc
    service = env.safety.report()
    assert service["supervisor"]["fired"]  # the comparison covers the supervisor's lowering too
    ctrl = Controller.load(b["safe"])
    ctrl.reset()
    for pose, reading in env.tare_readings:
        assert ctrl.taring and not np.any(ctrl.step(pose, reading))
    runtime = [ctrl.step(pose, reading) for pose, reading in readings]
    assert all(np.array_equal(a, c) for a, c in zip(runtime, increments)) and len(runtime) == len(increments)
    assert ctrl.report() == {"steps": len(runtime), **service}
    env.close()


def test_old_bundles_and_envs_are_unchanged(schedule_bundles):
    from app.artefact.runtime import Controller, read_verified
    from app.learning.schedule_episodes import _make_env, run_one

    b = schedule_bundles
    manifest, files = read_verified(b["old"])
    assert "supervisor" not in manifest and "tare" not in manifest and b"Taring" not in files["README.md"]
    assert b"free space" in read_verified(b["safe"])[1]["README.md"]
    assert "refit_runtime/supervisor.py" in manifest["files"]
    ctrl = Controller.load(b["old"])
    assert ctrl.safety is None and ctrl.schedule is None and ctrl.report()["supervisor"] is None
    # an env without safety: the record of before, no new key; an idle supervisor changes no number
    plain = run_one(_make_env(b["asm"], None, None), b["schedule"], 11)
    idle = run_one(_make_env(b["asm"], None, None, {"supervisor": SupervisorConfig(enabled=False).to_dict()}), b["schedule"], 11)
    assert "safety" not in plain and idle.pop("safety")["supervisor"]["events"] == []
    assert idle == plain


def test_cli_run_no_supervisor(schedule_bundles):
    from typer.testing import CliRunner

    from app.cli.artefact_cmds import artefact_app

    runner = CliRunner()
    on = runner.invoke(artefact_app, ["run", str(schedule_bundles["safe"]), "--episodes", "1", "--json"])
    off = runner.invoke(artefact_app, ["run", str(schedule_bundles["safe"]), "--episodes", "1", "--json", "--no-supervisor"])
    assert on.exit_code == 0 and off.exit_code == 0, on.output + off.output
    on_s, off_s = json.loads(on.stdout[on.stdout.index("{"):]), json.loads(off.stdout[off.stdout.index("{"):])
    assert on_s["safety"]["supervisor"]["enabled"] and not off_s["safety"]["supervisor"]["enabled"]
    assert off_s["safety"]["supervisor"]["insertions_fired"] == 0


def test_the_layer_without_a_supervisor_passes_actions_through():
    layer = SafetyLayer(ControllerConfig(), SafetyConfig(tare=TareConfig(samples=2)))
    a = np.zeros(6, np.float32)
    assert layer.revise(a, (0.0,) * 6) is a
    assert layer.taring
    layer.add_tare_reading(np.zeros(6), np.r_[0.0, 0.0, 1.0, 0, 0, 0])
    layer.add_tare_reading(np.zeros(6), np.r_[0.0, 0.0, 3.0, 0, 0, 0])
    assert not layer.taring and layer.tare_offset[2] == 2.0


def test_a_bundles_manifest_with_a_bad_block_is_refused_naming_the_field(schedule_bundles):
    import copy

    from app.artefact.manifest import ManifestError, check
    from app.artefact.runtime import read_verified

    manifest, _ = read_verified(schedule_bundles["safe"])
    check(manifest)
    for block, key, value in (("supervisor", "chatter_threshold_n", -1.0), ("supervisor", "floor_scales", [0.3]),
                              ("supervisor", "windows", 3), ("tare", "samples", 0)):
        bad = copy.deepcopy(manifest)
        bad[block][key] = value
        with pytest.raises(ManifestError) as exc:
            check(bad)
        assert exc.value.field == f"{block}.{key}", exc.value
