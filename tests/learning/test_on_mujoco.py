"""Same seed, same curve on the real MuJoCo environment (a short DDPG run and a short WDPD transfer)."""

from __future__ import annotations

import pytest

from app.learning import ddpg
from app.learning.agent import load_agent
from app.learning.envs import peg_in_hole
from app.learning.seed_registry import seed_agent_dir
from app.learning.wdpd import TransferConfig, transfer
from app.presets import preset

pytestmark = pytest.mark.slow
CFG = ddpg.DDPGConfig(episodes=4, warmup_episodes=1, seed=5, batch_size=32)


def env_fn():
    return peg_in_hole(preset("A", 5).assembly.to_dict(), None)


def test_same_seed_same_curve_on_the_mujoco_env():
    a = ddpg.train(env_fn(), CFG)
    b = ddpg.train(env_fn(), CFG)
    assert a.returns == b.returns and a.env_steps == b.env_steps
    c = ddpg.train(env_fn(), ddpg.DDPGConfig(**{**CFG.as_dict(), "seed": 6, "hidden": tuple(CFG.hidden)}))
    assert c.returns != a.returns


def test_same_seed_same_wdpd_transfer_on_the_mujoco_env():
    sources = [(f"A{label}", load_agent(seed_agent_dir("A", label))) for label in (1, 3)]
    runs = [transfer(env_fn(), sources, CFG, TransferConfig(method="wdpd")) for _ in range(2)]
    assert runs[0].train.returns == runs[1].train.returns
    assert runs[0].similarity.weights == runs[1].similarity.weights
