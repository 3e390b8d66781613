"""The cheaper contact (step 14, issue 21 item 2) leaves the dynamics alone: the wall pieces behind the band
that no longer collide were never touched, and the probes give the same figures; the optional layouts
with the elements in welded bodies keep the peg's mass, inertia and calibration and read the same wrench."""

import mujoco
import numpy as np
import pytest

from app.control.geometry import parse_assembly_object
from app.presets import all_presets, preset
from app.sim.env import EnvConfig, PegInHoleEnv
from app.sim.experiments import run_episode
from app.sim.plant import Plant
from app.sim.probes import stiffness
from app.sim.scene import SceneConfig, build_scene

from .test_tight_outlines import TIGHT

BEFORE = SceneConfig(hidden_block_collides=True)  # the scene as it was
ONE_BODY = SceneConfig()  # every element in the peg body
PRESETS = {p.name: p.assembly for p in all_presets()}
SPLIT = {"tip ring body": SceneConfig(tip_ring_body=True), "side sectors": SceneConfig(contact_sectors=4)}


def _mass_matrix(scene, qpos) -> np.ndarray:
    m = scene.model
    d = mujoco.MjData(m)
    d.qpos[:6] = qpos
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    return full


def _element_positions(scene) -> np.ndarray:
    d = mujoco.MjData(scene.model)
    mujoco.mj_forward(scene.model, d)
    return d.geom_xpos[scene.element_geoms].copy()


@pytest.mark.parametrize("split", sorted(SPLIT))
@pytest.mark.parametrize("label", [("A", 1), ("B", 5), ("A", 3)])
def test_element_bodies_keep_the_mass_inertia_and_calibration(label, split):
    asm = preset(*label).assembly
    one, many = build_scene(asm, ONE_BODY), build_scene(asm, SPLIT[split])
    assert len(one.peg_bodies) == 1 and len(many.peg_bodies) == many.info["element_bodies"] > 1
    assert many.model.body_subtreemass[many.robot_body] == pytest.approx(one.model.body_subtreemass[one.robot_body], rel=1e-12)
    for qpos in ([0, 0, 0, 0, 0, 0], [1e-3, -2e-3, -0.01, 0.05, -0.03, 0.2]):  # joint-space inertia at two poses
        assert np.allclose(_mass_matrix(many, qpos), _mass_matrix(one, qpos), rtol=1e-12, atol=1e-15)
    # every element body has the peg's inverse weight, so each element's calibrated solref is as before
    assert np.allclose(many.model.body_invweight0[many.peg_bodies, 0], one.model.body_invweight0[one.peg_body, 0], rtol=1e-12)
    assert np.allclose(many.model.geom_solref[many.element_geoms], one.model.geom_solref[one.element_geoms], rtol=1e-12)
    assert np.allclose(many.model.geom_size[many.element_geoms], one.model.geom_size[one.element_geoms])
    # the same spheres in the same places (their geoms sit in other bodies now)
    assert np.allclose(_element_positions(many), _element_positions(one), atol=1e-15)


def _reading(asm, cfg, pose, descend_periods=0):
    plant = Plant(build_scene(asm, cfg))
    plant.set_pose(pose)
    for _ in range(descend_periods):  # lowered 20 um a period (onto the chamfer)
        plant.step([0, 0, -2e-5, 0, 0, 0])
    plant.hold(8)
    bodies = set(plant.model.geom_bodyid[plant.data.contact.geom.ravel()].tolist()) if plant.data.ncon else set()
    return plant.sensor_wrench(), plant.contact_wrench(), bodies & set(plant.scene.peg_bodies.tolist())


@pytest.mark.parametrize("label", [("A", 1), ("B", 5)])
def test_the_split_peg_reads_the_same_wrench_in_contact(label):
    asm = preset(*label).assembly
    c, depth = asm.clearance_m, asm.depth_m
    poses = {"pressed and tilted at l = L": ([c + 4e-5, 0, -depth, 0.002, 0.001, 0], 0),
             "tip lowered onto the chamfer": ([c + 8e-4, 0, 2e-4, 0, 0, 0], 40)}
    for split, cfg in SPLIT.items():
        touched = set()
        for where, (pose, periods) in poses.items():
            s0, c0, _ = _reading(asm, ONE_BODY, pose, periods)
            s1, c1, bodies = _reading(asm, cfg, pose, periods)
            touched |= bodies
            assert np.abs(c0).max() > 0.1, where
            assert np.allclose(s1, s0, rtol=1e-9, atol=1e-12 * np.abs(s0).max()), (split, where)
            assert np.allclose(c1, c0, rtol=1e-9, atol=1e-12 * np.abs(c0).max()), (split, where)
        assert len(touched) >= 2, (split, touched)  # the wrench was summed over several bodies


@pytest.mark.parametrize("shape", [p.name for p in all_presets()] + ["figure-eight"])
def test_the_hidden_wall_pieces_are_never_touched(shape):
    # if an element ever touched a wall piece behind the band, the episode would differ once those
    # pieces stop colliding; it is the same, bit for bit (the figure-eight uses the buffer construction)
    asm = parse_assembly_object(TIGHT[shape]) if shape in TIGHT else PRESETS[shape]
    out = []
    for cfg in (SceneConfig(hidden_block_collides=True), SceneConfig()):
        env = PegInHoleEnv(asm, config=EnvConfig(scene=cfg))
        out.append([run_episode(env, s) for s in (0, 1)])
        env.close()
    for a, b in zip(*out):
        assert a["success"] and a["warnings"] == {} and b["warnings"] == {}
        assert (a["return"], a["steps"]) == (b["return"], b["steps"])


@pytest.mark.parametrize("label", [("A", 1), ("B", 1)])
def test_probe_stiffness_is_unchanged_within_3_percent(label):
    asm = preset(*label).assembly
    before, after = stiffness(asm, BEFORE), stiffness(asm, SceneConfig())
    for c in ("x", "y", "alpha", "beta"):
        assert after["stiffness_measured"][c] == pytest.approx(before["stiffness_measured"][c], rel=0.03), c
    assert after["warnings"] == {}
