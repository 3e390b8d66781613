import numpy as np
import pytest

from app.learning import checkpoint as ckpt
from app.learning.ddpg import DDPGConfig, train

TINY = dict(episodes=6, warmup_episodes=2, batch_size=16, hidden=(16, 16), train_every=1, checkpoint_every=2)


def test_same_seed_same_curve_and_different_seed_differs(toy_env_fn):
    a = train(toy_env_fn, DDPGConfig(seed=3, **TINY))
    b = train(toy_env_fn, DDPGConfig(seed=3, **TINY))
    c = train(toy_env_fn, DDPGConfig(seed=4, **TINY))
    assert a.returns == b.returns
    assert a.updates == b.updates > 0
    assert a.returns != c.returns
    for pa, pb in zip(a.actor.parameters(), b.actor.parameters()):
        assert (pa == pb).all()


def test_stop_and_resume_equals_an_uninterrupted_run(toy_env_fn, tmp_path):
    cfg = DDPGConfig(seed=5, **TINY)
    whole = train(toy_env_fn, cfg)
    seen = []

    def stop_after_three(ep, n, ret, info):
        seen.append((ep, n, info["phase"]))
        return ep < 3

    first = train(toy_env_fn, cfg, on_episode=stop_after_three, checkpoint_dir=tmp_path / "ck")
    assert first.stopped and len(first.returns) == 3
    assert seen[0] == (1, 6, "warmup") and seen[-1][2] == "train"
    assert ckpt.exists(tmp_path / "ck")
    rest = train(toy_env_fn, cfg, checkpoint_dir=tmp_path / "ck")
    assert rest.resumed_from == 3
    assert rest.returns == whole.returns
    for pa, pb in zip(rest.actor.parameters(), whole.actor.parameters()):
        assert (pa == pb).all()


def test_a_raising_callback_propagates_and_keeps_the_last_checkpoint(toy_env_fn, tmp_path):
    cfg = DDPGConfig(seed=1, **TINY)

    def cancel(ep, n, ret, info):
        if ep == 3:
            raise KeyboardInterrupt("cancelled")

    with pytest.raises(KeyboardInterrupt):
        train(toy_env_fn, cfg, on_episode=cancel, checkpoint_dir=tmp_path / "ck")
    _, state = ckpt.load(tmp_path / "ck")
    assert state["episode"] == 2  # the periodic checkpoint before the cancel
    resumed = train(toy_env_fn, cfg, checkpoint_dir=tmp_path / "ck")
    assert resumed.returns == train(toy_env_fn, cfg).returns


def test_resume_with_other_settings_is_refused(toy_env_fn, tmp_path):
    cfg = DDPGConfig(seed=1, **TINY)
    train(toy_env_fn, cfg, on_episode=lambda *a: False, checkpoint_dir=tmp_path / "ck")
    with pytest.raises(ValueError, match="different settings"):
        train(toy_env_fn, DDPGConfig(seed=2, **TINY), checkpoint_dir=tmp_path / "ck")


def test_invalid_config_names_the_field(toy_env_fn):
    with pytest.raises(ValueError, match="warmup_episodes"):
        train(toy_env_fn, DDPGConfig(episodes=3, warmup_episodes=3))


@pytest.mark.slow
def test_ddpg_learns_the_toy_task(toy_env_fn):
    res = train(toy_env_fn, DDPGConfig(seed=0, episodes=40, warmup_episodes=5, batch_size=64, hidden=(32, 32),
                                       train_every=1))
    assert np.mean(res.returns[-5:]) > np.mean(res.returns[:5])
