"""Same seed, same curve on the real MuJoCo environment (a short DDPG run and a short WDPD transfer)."""

from __future__ import annotations

import pytest

from app.learning import ddpg
from app.learning.agent import load_agent
from app.learning.envs import peg_in_hole
from app.learning.seed_registry import seed_agent_dir
from app.learning.similarity import SimilarityConfig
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
    tcfg = TransferConfig(method="wdpd", similarity=SimilarityConfig(samples=2, episodes=1, bootstrap=20))
    runs = [transfer(env_fn(), sources, CFG, tcfg) for _ in range(2)]
    assert runs[0].train.returns == runs[1].train.returns
    assert runs[0].similarity.weights == runs[1].similarity.weights


def test_identical_domain_gives_graph_term_1_on_the_mujoco_env():
    """The self-source (the seed agent trained on the target object, in its own domain) against A1."""
    from app.learning.envs import agent_domain
    from app.learning.similarity import evaluate_similarity

    agents = [load_agent(seed_agent_dir("A", label)) for label in (5, 1)]
    sources = [(f"A{label}", a.act, agent_domain(a.record)) for label, a in zip((5, 1), agents)]
    res = evaluate_similarity(env_fn(), sources, cfg=SimilarityConfig(samples=3, episodes=1, bootstrap=0))
    assert res.settings["contact_fraction"] == 1.0  # every start touches
    assert abs(sum(res.graph_term[0]) - 6.0) < 1e-9
    assert max(res.graph_term[1]) < 1.0
