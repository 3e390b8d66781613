"""The cell model (step 17, app/sim/cell.py): ranges, the scenario grid, and what a scenario changes."""

import numpy as np
import pytest

from app.control.schedule import GainSchedule
from app.presets import preset
from app.sim.cell import (CellRangeError, CellRanges, CellScenario, apply_scenario, declared_gains, scenario_from_spec,
                          scenario_grid)
from app.sim.env import EnvConfig, PegInHoleEnv

TARGET = preset("A", 5).assembly


@pytest.mark.parametrize("bad, field", [
    ({"contact_stiffness": [2.0, 3.0]}, "contact_stiffness"),  # the declared cell must lie inside
    ({"friction": [0.5]}, "friction"),
    ({"clearance": [0.5, "wide"]}, "clearance"),
    ({"servo_stiffness": [0.3, 20.0]}, "servo_stiffness"),
    ({"start_error": [0.0, 1.5]}, "start_error"),
    ({"force_noise_n": [0.3, 0.1]}, "force_noise_n"),
    ({"force_bias_n": -0.1}, "force_bias_n"),
    ({"moment_bias_nm": True}, "moment_bias_nm"),
    ({"control_latency_periods": [0, 1.5]}, "control_latency_periods"),
    ({"control_latency_periods": [1, 2]}, "control_latency_periods"),
    ({"stiffness": [0.5, 3.0]}, "stiffness"),  # unknown field, named
])
def test_bad_ranges_name_the_field(bad, field):
    with pytest.raises(CellRangeError) as exc:
        CellRanges.from_dict(bad)
    assert exc.value.field == field


def test_ranges_round_trip_and_defaults():
    r = CellRanges()
    assert CellRanges.from_dict(r.to_dict()) == r
    assert CellRanges.from_dict({}) == r
    assert r.contact_stiffness == (0.5, 3.0) and r.friction == (0.5, 2.0) and r.clearance == (0.5, 1.5)
    assert r.force_noise_n[1] == 0.3 and r.force_bias_n == 0.3 and r.start_error[1] == 1.5
    assert r.servo_stiffness == (0.3, 1.0)
    assert CellRanges.from_dict({"contact_stiffness": [1, 2]}).contact_stiffness == (1.0, 2.0)


def test_grid_is_deterministic_and_holds_nominal_and_extremes():
    a, b = scenario_grid(CellRanges(), 3, seed=7), scenario_grid(CellRanges(), 3, seed=7)
    assert a == b
    assert a[0].name == "nominal" and a[0].is_nominal
    names = [s.name for s in a]
    assert len(set(names)) == len(names)
    for name in ("contact_stiffness_x0.5", "contact_stiffness_x3", "friction_x0.5", "friction_x2", "clearance_x0.5",
                 "clearance_x1.5", "start_error_x1.5", "servo_stiffness_x0.3", "force_noise_0.3N",
                 "force_bias_z+0.3N", "force_bias_z-0.3N", "force_bias_x+0.3N", "moment_bias_x+0.015Nm"):
        assert name in names
    assert "latency_1" not in names  # off by default (a declared property of the robot)
    assert "latency_1" in [s.name for s in scenario_grid(CellRanges(control_latency_periods=(0, 1)), 0)]
    joints = [s for s in a if s.name.startswith("joint_")]
    assert len(joints) == 3
    other = [s for s in scenario_grid(CellRanges(), 3, seed=8) if s.name.startswith("joint_")]
    assert joints != other  # the seed draws them
    r = CellRanges()
    for s in joints:  # every draw inside the ranges
        assert r.contact_stiffness[0] <= s.contact_stiffness <= r.contact_stiffness[1]
        assert r.force_noise_n[0] <= s.force_noise_n <= r.force_noise_n[1]
        assert all(abs(v) <= r.force_bias_n for v in s.force_bias_n)
    assert [CellScenario.from_dict(s.to_dict()) for s in a] == a


def test_scenario_from_spec():
    assert scenario_from_spec("contact_stiffness=2") == CellScenario("contact_stiffness_x2", contact_stiffness=2.0)
    assert scenario_from_spec("force_noise_n=0.25").force_noise_n == 0.25
    assert scenario_from_spec("force_bias_z=0.3").force_bias_n == (0.0, 0.0, 0.3)
    assert scenario_from_spec("moment_bias_y=0.01").moment_bias_nm == (0.0, 0.01, 0.0)
    assert scenario_from_spec("nominal").is_nominal
    with pytest.raises(CellRangeError):
        scenario_from_spec("stiffness=2")


def test_apply_scenario_changes_only_the_simulation():
    declared = declared_gains(TARGET)
    cfg = EnvConfig()
    for s in scenario_grid(CellRanges(), 2, seed=0):
        sim = apply_scenario(TARGET, cfg, s)
        assert sim.gains == declared  # the controller's gains stay the declared model's
        assert sim.declared.to_dict() == TARGET.to_dict()
        assert sim.assembly.section.vertices_mm.tolist() == TARGET.section.vertices_mm.tolist()
        assert sim.assembly.k == pytest.approx(TARGET.k * s.contact_stiffness)
        assert sim.assembly.mu == pytest.approx(TARGET.mu * s.friction)
        assert sim.assembly.spec.clearance_mm == pytest.approx(TARGET.spec.clearance_mm * s.clearance)
        c = sim.env_config
        assert c.scene.robot_stiffness_n_per_m == pytest.approx(cfg.scene.robot_stiffness_n_per_m * s.servo_stiffness)
        assert c.initial_tilt_deg == pytest.approx(cfg.initial_tilt_deg * s.start_error)
        assert c.residual_force_bias_n == s.force_bias_n and c.residual_moment_bias_nm == s.moment_bias_nm
        assert c.force_bias_n == (0.0, 0.0, 0.0) and c.control_latency_periods == s.control_latency_periods
        noise = cfg.force_noise_n if s.force_noise_n is None else s.force_noise_n
        assert c.force_noise_n == noise and c.moment_noise_nm == pytest.approx(noise * 0.05)
        # the controller's schedule, period, feed and limits are untouched
        for f in ("control_period_s", "feed_speed_m_per_s", "max_increment", "force_limit_n", "wrench_filter_hz",
                  "hold_steps", "max_steps"):
            assert getattr(c, f) == getattr(cfg, f)
    nominal = apply_scenario(TARGET, cfg, CellScenario("nominal"))
    assert nominal.assembly is TARGET and nominal.env_config is cfg
    # given base gains are kept, whatever the true cell
    g = declared.scaled(0.5)
    assert apply_scenario(TARGET, cfg, scenario_from_spec("contact_stiffness=3"), g).gains == g
    env = apply_scenario(TARGET, cfg, scenario_from_spec("contact_stiffness=3")).make_env()
    assert env.gains == declared
    env.close()


def test_a_true_cell_that_is_not_an_object_names_the_field():
    with pytest.raises(CellRangeError) as exc:
        apply_scenario(TARGET, None, CellScenario("slippery", friction=10.0))  # 3.0 > the contract's 2
    assert exc.value.field == "friction"


def test_default_env_config_is_unchanged():
    # the cell fields are left out at their defaults: the presets' recorded tuning compares this dict
    d = EnvConfig().to_dict()
    assert not {"force_bias_n", "moment_bias_nm", "residual_force_bias_n", "residual_moment_bias_nm",
                "control_latency_periods"} & set(d)
    c = EnvConfig(force_bias_n=(0.0, 0.0, 0.3), moment_bias_nm=(0.01, 0.0, 0.0), control_latency_periods=1)
    assert EnvConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError, match="force_bias_n"):
        EnvConfig(force_bias_n=(0.0, 0.3))


def test_bias_appears_in_the_reading():
    quiet = EnvConfig(force_noise_n=0.0, moment_noise_nm=0.0)
    biased = EnvConfig(force_noise_n=0.0, moment_noise_nm=0.0, force_bias_n=(0.1, -0.2, 0.3),
                       moment_bias_nm=(0.01, 0.0, -0.02))
    a, b = PegInHoleEnv(TARGET, None, quiet), PegInHoleEnv(TARGET, None, biased)
    a.reset(seed=3)
    b.reset(seed=3)
    np.testing.assert_allclose(b.reading - a.reading, [0.1, -0.2, 0.3, 0.01, 0.0, -0.02], atol=1e-12)
    # the noise draws are the same with and without a bias (common random numbers across scenarios)
    n1 = PegInHoleEnv(TARGET, None, EnvConfig())
    n2 = PegInHoleEnv(TARGET, None, EnvConfig(force_bias_n=(0.0, 0.0, 0.3)))
    n1.reset(seed=5)
    n2.reset(seed=5)
    np.testing.assert_allclose(n2.reading - n1.reading, [0, 0, 0.3, 0, 0, 0], atol=1e-12)
    # the cell model's bias (left after taring) reads the same as an offset when nothing tares
    r = apply_scenario(TARGET, quiet, CellScenario("b", force_bias_n=(0.1, -0.2, 0.3),
                                                   moment_bias_nm=(0.01, 0.0, -0.02))).make_env()
    r.reset(seed=3)
    np.testing.assert_allclose(r.reading, b.reading, atol=1e-12)
    for e in (a, b, n1, n2, r):
        e.close()


def test_a_tare_removes_the_offset_but_not_the_bias_left_after_taring():
    quiet = dict(force_noise_n=0.0, moment_noise_nm=0.0)
    offset = PegInHoleEnv(TARGET, None, EnvConfig(**quiet, force_bias_n=(0.0, 0.0, 0.3)), safety={"tare": {"samples": 5}})
    left = PegInHoleEnv(TARGET, None, EnvConfig(**quiet, residual_force_bias_n=(0.0, 0.0, 0.3)),
                        safety={"tare": {"samples": 5}})
    offset.reset(seed=2)
    left.reset(seed=2)
    assert offset.controller.wrench_offset[2] == pytest.approx(0.3, abs=1e-6)  # the tare saw the offset
    assert left.controller.wrench_offset[2] == pytest.approx(0.0, abs=1e-6)  # and not the residual
    assert left.reading[2] - offset.reading[2] == pytest.approx(0.0, abs=1e-9)  # both in the reading after it
    offset.close()
    left.close()


def test_latency_holds_the_increment_back():
    env = PegInHoleEnv(TARGET, None, EnvConfig(control_latency_periods=1))
    env.reset(seed=0)
    target = env.plant.target()
    env.step(np.zeros(6, np.float32))  # executes the zero increment queued at reset
    np.testing.assert_allclose(env.plant.target(), target, atol=1e-12)
    snap = env.get_state()
    _, r1, *_ = env.step(np.zeros(6, np.float32))  # now the first period's feed runs
    assert env.plant.target()[2] < target[2]
    env.set_state(snap)
    _, r2, *_ = env.step(np.zeros(6, np.float32))
    assert r1 == r2  # the queue is part of the snapshot
    env.close()


def test_every_extreme_steps_without_mujoco_warnings():
    """One short episode (into contact) per scenario of the default grid, at the gains' stable limit."""
    top = GainSchedule.constant(0.707)  # the demo schedule's contact scales sit at this bound
    for s in scenario_grid(CellRanges(control_latency_periods=(0, 1)), 2, seed=0):
        env = apply_scenario(TARGET, None, s).make_env()
        obs, _ = env.reset(seed=11)
        for _ in range(70):  # the feed reaches the chamfer in ~4 periods: 66 periods of contact
            obs, _, term, trunc, _ = env.step(top.action(obs))
            if term or trunc:
                break
        assert env.unwrapped.plant.warnings() == {}, s.name
        env.close()
