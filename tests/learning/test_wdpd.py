import numpy as np
import pytest
import torch

from app.learning.agent import Agent
from app.learning.ddpg import DDPGConfig, init_networks
from app.learning.networks import NetworkSpec
from app.learning.similarity import SimilarityResult
from app.learning.wdpd import TransferConfig, WeightedDistillation, method_weights, transfer


def _sim(values):
    v = np.asarray(values, float)
    from app.learning.similarity import similarity_weights

    return SimilarityResult(sources=[f"s{i}" for i in range(len(v))], dimensions=list("xyzabg"),
                            n_step_reward=v.tolist(), graph_term=np.zeros_like(v).tolist(), similarity=v.tolist(),
                            weights=similarity_weights(v).tolist())


def test_method_weights():
    sim = _sim([[1, 1, 1, 1, 1, 1], [3, 0, 3, 3, 3, 3], [2, 2, 2, 2, 2, 9]])
    assert method_weights("direct", 3, None) is None
    np.testing.assert_allclose(method_weights("equal", 3, None), 1 / 3)
    most, least = method_weights("most", 3, sim), method_weights("least", 3, sim)
    assert most[2].sum() == 6 and most.sum() == 6  # source 2 has the largest total
    assert least[0].sum() == 6 and least.sum() == 6
    w = method_weights("wdpd", 3, sim)
    np.testing.assert_allclose(w.sum(axis=0), 1.0)
    assert w[1, 1] == 0.0 and w[2, 5] == pytest.approx(0.8)
    with pytest.raises(ValueError, match="similarity"):
        method_weights("wdpd", 3, None)
    with pytest.raises(ValueError, match="method"):
        TransferConfig(method="kick").validate()


def test_distillation_terms_match_eq22_by_hand():
    spec = NetworkSpec(hidden=(8,))
    a1, c1 = init_networks(spec, 1)
    a2, c2 = init_networks(spec, 2)
    w = np.array([[1.0, 0, 0, 0, 0, 0.5], [0, 1.0, 1.0, 1.0, 1.0, 0.5]])
    d = WeightedDistillation([a1, a2], [c1, c2], w, omega_a=2.0, omega_c=5.0)
    obs = torch.randn(32, 12, generator=torch.Generator().manual_seed(0))
    act = torch.rand(32, 6, generator=torch.Generator().manual_seed(1)) * 2 - 1
    pi = torch.zeros(32, 6)
    q = torch.zeros(32)
    with torch.no_grad():
        t = torch.stack([a1(obs), a2(obs)])
        expect_a = 2.0 * sum(w[i, j] * ((t[i, :, j]) ** 2).mean() for i in range(2) for j in range(6))
        qs = torch.stack([c1(obs, act), c2(obs, act)])
        expect_c = 5.0 * sum(w[i].sum() * (qs[i] ** 2).mean() for i in range(2))
    # float32 sums in another order than the hand-written one: 1e-4, not isclose's 1e-5
    assert torch.isclose(d.actor_term(obs, pi), expect_a.float(), rtol=1e-4)
    assert torch.isclose(d.critic_term(obs, act, q), expect_c.float(), rtol=1e-4)


def test_distillation_pulls_the_target_towards_the_weighted_source(toy_env_fn):
    spec = NetworkSpec(hidden=(16, 16))
    teacher_actor, teacher_critic = init_networks(spec, 99)
    with torch.no_grad():  # a teacher that says +0.8 on every dimension
        teacher_actor[-2].weight.zero_()
        teacher_actor[-2].bias.fill_(1.1)
    src = [("teacher", Agent(teacher_actor, teacher_critic))]
    cfg = DDPGConfig(seed=0, episodes=20, warmup_episodes=2, batch_size=32, hidden=(16, 16), train_every=1,
                     actor_lr=3e-3)
    direct = transfer(toy_env_fn, src, cfg, TransferConfig(method="direct"))
    distilled = transfer(toy_env_fn, src, cfg, TransferConfig(method="equal", omega_a=50.0, omega_c=0.0))
    obs = torch.randn(64, 12, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        gap_direct = (direct.train.actor(obs) - teacher_actor(obs)).abs().mean()
        gap_distilled = (distilled.train.actor(obs) - teacher_actor(obs)).abs().mean()
    assert gap_distilled < 0.5 * gap_direct
    assert direct.weights is None and distilled.similarity is None


def test_wdpd_transfer_evaluates_similarity_and_reuses_it_on_resume(toy_env_fn, tmp_path):
    spec = NetworkSpec(hidden=(16, 16))
    srcs = [(f"s{k}", Agent(*init_networks(spec, k))) for k in range(2)]
    cfg = DDPGConfig(seed=0, episodes=4, warmup_episodes=1, batch_size=16, hidden=(16, 16), checkpoint_every=1)
    tcfg = TransferConfig(method="wdpd")
    tcfg.similarity.samples = 2
    domains = [toy_env_fn] * len(srcs)  # the toy agents' records name no object: their domain is given
    first = transfer(toy_env_fn, srcs, cfg, tcfg, on_episode=lambda ep, *a: ep < 2, checkpoint_dir=tmp_path / "ck",
                     source_env_fns=domains)
    assert first.train.stopped and (tmp_path / "ck.similarity.json").is_file()
    rest = transfer(toy_env_fn, srcs, cfg, tcfg, checkpoint_dir=tmp_path / "ck", source_env_fns=domains)
    assert rest.similarity.weights == first.similarity.weights
    assert rest.similarity.intervals == first.similarity.intervals
    whole = transfer(toy_env_fn, srcs, cfg, tcfg, source_env_fns=domains)
    assert rest.train.returns == whole.train.returns
    np.testing.assert_allclose(np.asarray(whole.weights).sum(axis=0), 1.0)
