"""The critical-gain tuner and the ETCL validation it supports."""

import pytest

from app.control.etcl import Reference, reconfigure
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
