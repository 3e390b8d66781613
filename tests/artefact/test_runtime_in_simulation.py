"""The standalone runtime drives the MuJoCo plant: 100 seeded starts on the target object, and the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from app.artefact.bundle import build_bundle
from app.artefact.simulate import run_bundle
from app.learning.seed_registry import seed_agent_dir
from policy_reference import FLOAT32_TOLERANCE

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def target_bundle(tmp_path_factory) -> Path:
    """The bundle of the shipped agent for group A's target (the pentagonal prism)."""
    out = tmp_path_factory.mktemp("bundle") / "A5.zip"
    build_bundle(seed_agent_dir("A", 5), out, lineage={"method": "ddpg", "sources": []})
    return out


def test_runtime_succeeds_on_100_seeded_starts(target_bundle):
    summary = run_bundle(target_bundle, 100)
    assert summary["episodes"] == 100
    assert summary["success_rate"] >= 0.95, summary


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "app.cli", "artefact", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=600)


def test_cli_verify_inspect_run(target_bundle, tmp_path):
    assert "ok" in cli("verify", str(target_bundle)).stdout
    manifest = json.loads(cli("inspect", str(target_bundle), "--json").stdout)
    assert manifest["object"]["name"] == "A5-pentagon"
    run = json.loads(cli("run", str(target_bundle), "--episodes", "3", "--json").stdout)
    assert run["episodes"] == 3 and 0 <= run["success_rate"] <= 1
    bad = tmp_path / "bad.zip"
    bad.write_bytes(target_bundle.read_bytes()[:-40])
    proc = cli("verify", str(bad))
    assert proc.returncode != 0 and "error" in proc.stderr and "Traceback" not in proc.stderr


def test_cli_build_from_agent_dir(tmp_path):
    out = tmp_path / "b.zip"
    proc = cli("build", str(seed_agent_dir("B", 5)), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert out.is_file() and "B5" in proc.stdout
    proc = cli("build", str(tmp_path / "nope"))
    assert proc.returncode != 0 and "JOB_OR_DIR" in proc.stderr


def test_onnx_matches_the_float64_graph_for_the_trained_agent(target_bundle):
    """The shipped A5 policy: ONNX Runtime against the same graph in float64 on 10,000 observations."""
    import numpy as np

    from app.artefact.bundle import PolicyGraph, observation_divisors
    from app.artefact.runtime import Controller
    from app.control.controller import ControllerConfig, ObservationScale
    from app.learning.agent import load_agent

    ctrl = Controller.load(target_bundle)
    cfg = ControllerConfig.from_dict(ctrl.manifest["controller"])
    scale = ObservationScale(**ctrl.manifest["observation_scale"])
    div = observation_divisors(scale, cfg.depth_m)
    raw = (np.random.default_rng(7).normal(size=(10_000, 12)) * div * 4).astype(np.float32)
    graph = PolicyGraph(load_agent(seed_agent_dir("A", 5)).actor, div, scale.clip)
    assert np.abs(ctrl.policy(raw) - graph.in_float64(raw)).max() < FLOAT32_TOLERANCE
