"""ETCL against the paper's Table 1 (within 1.5 %), and the two laws."""

import pytest

from app.control.etcl import Gains, Reference, reconfigure
from app.presets import load_group, preset, tuned_reference

TOL = 0.015


def test_group_a_cylinder_from_group_a_cuboid():
    res = reconfigure(preset("A", 1).assembly, [tuned_reference("A")], "theorem")
    assert res.gains.x == pytest.approx(4.29e-5, rel=TOL)
    assert res.gains.y == pytest.approx(4.29e-5, rel=TOL)
    assert res.gains.z == pytest.approx(2.16e-7, rel=TOL)
    paper = reconfigure(preset("A", 1).assembly, [tuned_reference("A")], "paper")
    assert paper.gains.alpha == pytest.approx(4.21e-2, rel=TOL)
    assert paper.gains.beta == pytest.approx(4.21e-2, rel=TOL)
    assert paper.gains.gamma == tuned_reference("A").gains.gamma  # K_gamma carried over


def test_group_b_cylinder_from_group_b_cuboid():
    res = reconfigure(preset("B", 2).assembly, [tuned_reference("B")])
    assert res.gains.x == pytest.approx(9.66e-5, rel=TOL)
    assert res.gains.z == pytest.approx(4.85e-7, rel=TOL)


def test_constant_holds_across_groups():
    res = reconfigure(preset("B", 4).assembly, [tuned_reference("A")])
    assert res.gains.x == pytest.approx(7.63e-5, rel=TOL)


def test_laws_differ_for_moments_when_depth_differs():
    target = preset("A", 5).assembly  # L = 20 mm, reference L = 30 mm
    th = reconfigure(target, [tuned_reference("A")], "theorem").gains
    pa = reconfigure(target, [tuned_reference("A")], "paper").gains
    assert th.x == pytest.approx(pa.x)
    assert th.alpha / pa.alpha == pytest.approx((30 / 20) ** 2)


def test_several_references_report_each_prediction_and_spread():
    target = preset("A", 5).assembly
    refs = [tuned_reference("A"), tuned_reference("B")]
    res = reconfigure(target, refs, "paper")
    assert [r["reference"] for r in res.per_reference] == ["A3-cuboid", "B4-cuboid"]
    xs = [r["gains"]["x"] for r in res.per_reference]
    assert min(xs) <= res.gains.x <= max(xs)
    assert res.spread["x"] == pytest.approx((max(xs) - min(xs)) / (sum(xs) / 2))
    assert res.spread["gamma"] == 0


def test_self_reference_is_identity():
    ref = tuned_reference("B")
    res = reconfigure(ref.assembly, [ref])
    assert res.gains.as_dict() == pytest.approx(ref.gains.as_dict())


def test_gains_validation_names_the_field():
    with pytest.raises(ValueError, match="gains.x"):
        Gains.from_dict({"x": -1, "y": 1, "z": 1, "alpha": 1, "beta": 1, "gamma": 1})
    with pytest.raises(ValueError, match="missing gamma"):
        Gains.from_dict({"x": 1, "y": 1, "z": 1, "alpha": 1, "beta": 1})


def test_every_preset_resolves_with_table1_r_hat():
    for g in "AB":
        for p in load_group(g):
            assert p.assembly.section.R_hat_mm == pytest.approx(p.table1["R_hat_mm"], rel=2e-3), p.name
            assert p.assembly.spec.depth_mm == p.table1["L_mm"]
