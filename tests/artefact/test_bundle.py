"""The controller bundle: ONNX against torch, digests, tampering, the standalone runtime."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from app.artefact.bundle import PolicyGraph, build_bundle, observation_divisors
from app.artefact.runtime import BundleError, Controller, read_verified
from app.control.controller import ControllerConfig, MHCCController, ObservationScale, observe
from app.learning.agent import save_agent
from app.learning.ddpg import init_networks
from app.learning.networks import NetworkSpec
from app.presets import preset
from policy_reference import FLOAT32_TOLERANCE

REPO = Path(__file__).resolve().parents[2]
GAINS = {"x": 8e-5, "y": 8e-5, "z": 4.8e-7, "alpha": 0.08, "beta": 0.08, "gamma": 0.0555}
CFG = ControllerConfig(depth_m=0.02)
SCALE = ObservationScale()


@pytest.fixture(scope="module")
def agent_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("agent")
    actor, critic = init_networks(NetworkSpec(), seed=3)
    with torch.no_grad():  # make the policy non-trivial: larger weights reach the tanh's curvature
        for p in actor.parameters():
            p.mul_(3.0)
    save_agent(d, actor, critic, {"method": "wdpd", "object": preset("A", 5).assembly.to_dict(), "gains": GAINS,
                                  "evaluation": {"success_rate": 1.0, "starts": 3, "mean_force_n": 1.0}})
    return d


@pytest.fixture(scope="module")
def bundle(agent_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bundle") / "controller.zip"
    build_bundle(agent_dir, out, lineage={"job_id": 1, "sources": ["A1", "A2"]}, controller=CFG,
                 observation_scale=SCALE, env_config={"max_steps": 400})
    return out


def test_bundle_layout_and_manifest(bundle):
    with zipfile.ZipFile(bundle) as zf:
        names = set(zf.namelist())
    runtime = {f"refit_runtime/{m}" for m in ("__init__.py", "controller.py", "schedule.py", "supervisor.py", "manifest.py",
                                               "runtime.py")}
    assert names == {"manifest.json", "manifest.sha256", "policy.onnx", "policy.safetensors", "ros2_controllers.yaml", "README.md",
                     *runtime}
    manifest, files = read_verified(bundle)
    assert manifest["format_version"] == 1 and manifest["gains"] == GAINS
    assert set(manifest["files"]) == names - {"manifest.json", "manifest.sha256"}
    for key in ("object", "object_sha256", "action", "observation", "frames", "controller", "lineage", "evaluation", "libraries"):
        assert key in manifest
    assert "K_eff = (1 + a) * K" in manifest["action"]["maps_to"]
    assert manifest["policy"]["kind"] == "learned"
    assert b"compliance_max" in files["ros2_controllers.yaml"]


def test_same_agent_same_bytes(agent_dir, bundle, tmp_path):
    again = tmp_path / "again.zip"
    build_bundle(agent_dir, again, lineage={"job_id": 1, "sources": ["A1", "A2"]}, controller=CFG,
                 observation_scale=SCALE, env_config={"max_steps": 400})
    assert again.read_bytes() == bundle.read_bytes()


def test_onnx_matches_the_float64_graph_on_10000_observations(agent_dir, bundle):
    """The exported graph (normalisation, actor, clip; float32) against the same module in float64."""
    from app.learning.agent import load_agent

    actor = load_agent(agent_dir).actor
    ctrl = Controller.load(bundle)
    rng = np.random.default_rng(0)
    div = observation_divisors(SCALE, CFG.depth_m)
    raw = (rng.normal(size=(10_000, 12)) * div * 4).astype(np.float32)  # up to ~4 units, some beyond the clip
    got = ctrl.policy(raw)
    graph = PolicyGraph(actor, div, SCALE.clip)
    assert np.abs(got - graph.in_float64(raw)).max() < FLOAT32_TOLERANCE
    assert np.abs(got).max() > 0.5  # the comparison exercised a non-trivial policy
    # a graph that normalised 1 % differently would be caught: the bound is not too loose to see it
    off = PolicyGraph(actor, div * 1.01, SCALE.clip)
    assert np.abs(got - off.in_float64(raw)).max() > 100 * FLOAT32_TOLERANCE
    # and the graph normalises as the environment does (`observe`, in float64 there)
    normalised = np.stack([observe(r[:6], r[6:], CFG.depth_m, SCALE) for r in raw.astype(np.float64)])
    assert np.abs(got - PolicyGraph.actor_only(actor).in_float64(normalised)).max() < FLOAT32_TOLERANCE


def test_runtime_step_is_the_mhcc_step(agent_dir, bundle):
    from app.learning.agent import load_agent

    actor = PolicyGraph.actor_only(load_agent(agent_dir).actor)
    ctrl = Controller.load(bundle)
    ref = MHCCController(GAINS, CFG)
    rng = np.random.default_rng(1)
    for _ in range(50):
        pose = rng.normal(size=6) * [1e-3, 1e-3, 5e-3, 0.01, 0.01, 0.01]
        wrench = rng.normal(size=6) * [5, 5, 5, 0.2, 0.2, 0.2]
        action = actor.in_float64(observe(pose, wrench, CFG.depth_m, SCALE)[None])[0]
        # float32 inside the graph vs float64 normalisation here: agree to 1e-8 m (rad) per period
        np.testing.assert_allclose(ctrl.step(pose, wrench), ref.step(pose, wrench, action), rtol=1e-4, atol=1e-8)


@pytest.mark.parametrize("member", ["manifest.json", "manifest.sha256", "policy.onnx", "policy.safetensors", "ros2_controllers.yaml", "README.md"])
def test_a_changed_byte_is_refused(bundle, tmp_path, member):
    with zipfile.ZipFile(bundle) as zf:
        files = {n: zf.read(n) for n in zf.namelist()}
    data = bytearray(files[member])
    i = len(data) // 2
    data[i] = (data[i] + 1) % 256  # one byte, inside the member
    files[member] = bytes(data)
    bad = tmp_path / "tampered.zip"
    with zipfile.ZipFile(bad, "w") as zf:
        for n, d in files.items():
            zf.writestr(n, d)
    with pytest.raises(BundleError):
        Controller.load(bad)


def test_a_changed_byte_of_the_zip_is_refused(bundle, tmp_path):
    raw = bytearray(bundle.read_bytes())
    raw[len(raw) // 3] ^= 0xFF
    bad = tmp_path / "flipped.zip"
    bad.write_bytes(bytes(raw))
    with pytest.raises(BundleError):
        Controller.load(bad)


def test_unknown_format_version_is_refused(bundle, tmp_path):
    manifest, files = read_verified(bundle)
    manifest["format_version"] = 99
    bad = tmp_path / "v99.zip"
    with zipfile.ZipFile(bad, "w") as zf:
        for n, d in files.items():
            if n not in ("manifest.json", "manifest.sha256"):
                zf.writestr(n, d)
        text = json.dumps(manifest).encode()
        zf.writestr("manifest.json", text)
        zf.writestr("manifest.sha256", hashlib.sha256(text).hexdigest())
    with pytest.raises(BundleError, match="format_version: 99 is not supported"):
        Controller.load(bad)


def test_runtime_runs_where_torch_mujoco_fastapi_sqlalchemy_cannot_be_imported(bundle):
    script = textwrap.dedent(f"""
        import sys
        BLOCKED = ("torch", "mujoco", "fastapi", "sqlalchemy", "pydantic", "shapely", "gymnasium", "celery")
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError(f"{{name}} is blocked in this test")
        sys.meta_path.insert(0, Block())
        import numpy as np
        from app.artefact.runtime import Controller
        ctrl = Controller.load({str(bundle)!r})
        dr = ctrl.step(np.zeros(6), np.array([1.0, 0, 2.0, 0, 0.01, 0]))
        assert dr.shape == (6,) and np.all(np.isfinite(dr))
        leaked = [m for m in sys.modules if m.split(".")[0] in BLOCKED]
        assert not leaked, leaked
        print("ok", dr.tolist())
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("ok")


def test_a_constant_champion_is_a_bundle_whose_action_is_zero(agent_dir, tmp_path):
    """Step 8: when a constant controller beats the policy, the bundle packages it: its gains, and a
    policy that answers zero for every observation (said in the manifest)."""
    constant_gains = {k: v * 0.5 for k, v in GAINS.items() if k != "gamma"} | {"gamma": GAINS["gamma"]}
    out = tmp_path / "constant.zip"
    build_bundle(agent_dir, out, controller=CFG, observation_scale=SCALE, env_config={"max_steps": 400},
                 constant={"name": "best_constant", "gain_scale": 0.5, "gains": constant_gains})
    ctrl = Controller.load(out)
    assert ctrl.manifest["policy"]["kind"] == "constant" and ctrl.manifest["gains"] == constant_gains
    assert ctrl.manifest["policy"]["constant"] == {"name": "best_constant", "gain_scale": 0.5}
    rng = np.random.default_rng(4)
    div = observation_divisors(SCALE, CFG.depth_m)
    obs = (rng.normal(size=(1000, 12)) * div * 4).astype(np.float32)
    assert np.array_equal(ctrl.policy(obs), np.zeros((1000, 6), np.float32))
    ref = MHCCController(constant_gains, CFG)
    pose, wrench = np.array([2e-4, -1e-4, -0.01, 0.002, 0.0, 0.0]), np.array([-3.0, 1.0, 0.5, 0.05, -0.02, 0.0])
    np.testing.assert_allclose(ctrl.step(pose, wrench), ref.step(pose, wrench, np.zeros(6)), rtol=1e-12, atol=1e-15)
