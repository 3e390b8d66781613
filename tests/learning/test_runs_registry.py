import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from app.cli import app
from app.learning.agent import load_agent
from app.learning.ddpg import DDPGConfig
from app.learning.runs import train_source, transfer_to
from app.learning.seed_registry import load_seed, verify_seed, write_manifest
from app.learning.wdpd import TransferConfig
from app.presets import preset
from learning.conftest import toy_maker

CFG = dict(episodes=4, warmup_episodes=1, batch_size=16, hidden=(16, 16))


@pytest.fixture
def source_dirs(tmp_path):
    dirs = []
    for label in (1, 3):
        d = tmp_path / "seed" / "A" / str(label)
        rec = train_source(preset("A", label).assembly, d, DDPGConfig(seed=label, **CFG), eval_starts=3,
                           env_maker=toy_maker)
        assert rec is not None
        dirs.append(d)
    return dirs


def test_saved_agent_contract(source_dirs):
    d = source_dirs[0]
    assert {p.name for p in d.iterdir()} >= {"actor.safetensors", "critic.safetensors", "agent.json", "curve.png"}
    assert not (d / "checkpoint").exists()
    agent = load_agent(d)
    rec = agent.record
    assert rec["network"]["hidden"] == [16, 16] and rec["network"]["activation"] == "relu"
    assert rec["object"]["name"] == preset("A", 1).name
    assert len(rec["episode_returns"]) == 4
    assert set(rec["evaluation"]) >= {"success_rate", "mean_force_n"}
    assert rec["observation_space"]["shape"] == [12] and rec["action_space"]["shape"] == [6]
    out = agent.actor(torch.zeros(3, 12))
    assert out.shape == (3, 6) and torch.all(out.abs() <= 1)
    assert isinstance(agent.actor[-1], torch.nn.Tanh)


def test_load_agent_names_what_is_wrong(source_dirs, tmp_path):
    (source_dirs[0] / "critic.safetensors").unlink()
    with pytest.raises(ValueError, match="critic.safetensors"):
        load_agent(source_dirs[0])


def test_transfer_writes_agent_similarity_and_curve(source_dirs, tmp_path):
    tcfg = TransferConfig(method="wdpd")
    tcfg.similarity.samples = 2
    rec = transfer_to(preset("A", 5).assembly, source_dirs, tmp_path / "t", DDPGConfig(seed=0, **CFG), tcfg,
                      eval_starts=2, env_maker=toy_maker)
    sim = json.loads((tmp_path / "t" / "similarity.json").read_text())
    assert sim["sources"] == [preset("A", 1).name, preset("A", 3).name]
    assert np.asarray(sim["weights"]).shape == (2, 6)
    assert rec["method"] == "wdpd" and json.loads((tmp_path / "t" / "curve.json").read_text())["returns"]
    assert not (tmp_path / "t" / "checkpoint.similarity.json").exists()


def test_seed_manifest_verifies_and_detects_tampering(source_dirs, tmp_path):
    root = tmp_path / "seed"
    manifest = write_manifest(root)
    assert [(e["group"], e["label"]) for e in manifest["agents"]] == [("A", 1), ("A", 3)]
    seen = []
    load_seed(root, loader=lambda entry, d: seen.append((entry["name"], d.name)))
    assert seen == [(preset("A", 1).name, "1"), (preset("A", 3).name, "3")]
    res = CliRunner().invoke(app, ["seed", "load", "--verify-only", "--root", str(root)])
    assert res.exit_code == 0 and '"label": 3' in res.output
    f = root / "A" / "3" / "actor.safetensors"
    f.write_bytes(f.read_bytes()[:-4] + b"\0\0\0\0")
    with pytest.raises(ValueError, match="A/3: actor.safetensors does not match"):
        verify_seed(root)
    res = CliRunner().invoke(app, ["seed", "load", "--verify-only", "--root", str(root)])
    assert res.exit_code == 2 and "does not match" in res.output


def test_cli_rejects_bad_arguments(tmp_path):
    r = CliRunner().invoke(app, ["transfer", "x.json", "--out", str(tmp_path), "--method", "kick"])
    assert r.exit_code == 2 and "--method" in r.output
    r = CliRunner().invoke(app, ["transfer", "x.json", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--source" in r.output
    r = CliRunner().invoke(app, ["seed", "load", "--verify-only", "--root", str(tmp_path)])
    assert r.exit_code == 2 and "manifest.json" in r.output
    obj = tmp_path / "a5.json"
    obj.write_text(json.dumps(preset("A", 5).assembly.spec.model_dump(mode="json")))
    for flag, value in (("--shapley", "squared"), ("--graph-domain", "both"), ("--upsilon", "large")):
        r = CliRunner().invoke(app, ["transfer", str(obj), "--out", str(tmp_path / "t"), "--source", str(tmp_path), flag, value])
        assert r.exit_code == 2 and flag[2:].replace("-", "_") in r.output, (flag, r.output)
    assert not (tmp_path / "t").exists()
