"""The critical-gain tuner and the ETCL validation it supports."""

import pytest

from app.control.etcl import Gains, Reference, reconfigure
from app.control.fpm import plant_gains
from app.presets import preset
from app.sim.tuner import COMPONENTS, tune, tune_critical_gains


@pytest.fixture(scope="module")
def cuboid():
    asm = preset("A", 3).assembly
    return asm, tune(asm)


def test_tuner_is_complete(cuboid):  # its time is in benchmarks (docs/benchmarks.md), not asserted here
    asm, res = cuboid
    assert set(res.components) == set(COMPONENTS)
    assert res.gains.gamma == pytest.approx(0.0555)
    assert res.config["warnings"] == {}


def test_critical_loop_gains_are_of_the_expected_size(cuboid):
    """K g at the boundary: the static loop is critical at K g = 2; the robot's lag (the increment is
    executed as a ramp over the period) moves it up, the series compliance a little down."""
    asm, res = cuboid
    g = plant_gains(asm)
    for c in ("x", "y", "alpha", "beta"):
        assert 2.0 <= res.gains.as_dict()[c] * g[c] <= 6.0, c
    # z: the feed reverses when K_z mu N exceeds v T, i.e. K_z mu k R L s_z ~ v T / (preload displacement)
    assert 0.4 <= res.gains.z * g["z"] <= 1.2
    per_dir = res.components["x"]["per_direction"]
    assert per_dir["plus"]["gain"] == pytest.approx(per_dir["minus"]["gain"], rel=0.02)  # a square is symmetric


def test_theorem_predicts_the_triangle_from_the_cuboid(cuboid):
    asm, res = cuboid
    tri = preset("A", 4).assembly  # L = 20 mm against the cuboid's 30 mm
    tuned = tune_critical_gains(tri)
    theorem = reconfigure(tri, [Reference(asm, res.gains)], "theorem").gains
    paper = reconfigure(tri, [Reference(asm, res.gains)], "paper").gains
    for c in ("x", "y", "alpha", "beta"):
        assert getattr(theorem, c) / getattr(tuned, c) == pytest.approx(1.0, abs=0.15), c
    # the literal eq. 14 scales the tilt gains by 1/(R L s): off by (30/20)^2 here
    assert paper.alpha / tuned.alpha < 0.6


def test_the_shipped_tuning_is_served_for_the_cuboids_only():
    """A group's cuboid (renamed or not) gets its recorded whole-insertion gains; any other object none."""
    from app.control.geometry import parse_assembly_object
    from app.presets import insertion_gains, recorded_insertion_tuning

    a3, b4 = preset("A", 3).assembly, preset("B", 4).assembly
    assert recorded_insertion_tuning(a3) == ("A", Gains.from_dict(insertion_gains()["groups"]["A"]["gains"]))
    assert recorded_insertion_tuning(b4)[0] == "B"
    assert recorded_insertion_tuning(parse_assembly_object({**a3.to_dict(), "name": "my cuboid"}))[0] == "A"
    assert recorded_insertion_tuning(preset("A", 5).assembly) is None
    assert recorded_insertion_tuning(parse_assembly_object({**a3.to_dict(), "depth_mm": 31.0})) is None
