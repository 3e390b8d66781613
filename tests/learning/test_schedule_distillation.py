"""WDPD with gain-schedule teachers (issue 22 item 3): the batched teacher, eq. 22's actor term, the pull."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from app.control.schedule import GainSchedule, ScheduleBounds
from app.learning.schedule_distillation import ScheduleDistillation, ScheduleTeacher, distillation_target
from app.learning.schedule_transfer import carried
from app.learning.schedule_transfer import SourceSchedule

BOUNDS = ScheduleBounds(scale_min=0.05, scale_max=1.0)


def _schedules() -> list[GainSchedule]:
    return [GainSchedule.from_vector([0.9, 0.2, 0.8, 0.1, 0.7, 0.3, 0.3, 0.1], BOUNDS),
            GainSchedule.from_vector([0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 1.0, 0.5], BOUNDS),
            GainSchedule.from_vector([1.0, 0.05, 0.6, 0.25, 0.9, 0.1, 0.05, 0.02], BOUNDS)]


def _observations(n: int = 256) -> np.ndarray:
    rng = np.random.default_rng(0)
    obs = rng.normal(0.0, 1.0, (n, 12)).astype(np.float32)
    obs[: n // 4, 6:9] = 0.0  # free motion: the free-motion scales
    obs[n // 4: n // 2, 6:9] *= 0.01  # near the threshold
    return obs


def test_batched_teacher_equals_schedule_action_row_by_row():
    obs = _observations()
    for s in _schedules():
        batched = ScheduleTeacher(s)(torch.from_numpy(obs)).numpy()
        rows = np.stack([s.action(o) for o in obs])
        np.testing.assert_allclose(batched, rows, atol=2e-6)
        assert np.all(batched[:, 5] == 0.0)  # gamma is not scheduled


def test_actor_term_is_eq22s_and_its_minimum_the_weighted_mean_of_the_teachers():
    schedules = _schedules()
    w = np.array([[0.5, 0.5, 0.2, 0.0, 0.0, 1 / 3], [0.25, 0.25, 0.8, 0.0, 1.0, 1 / 3], [0.25, 0.25, 0.0, 1.0, 0.0, 1 / 3]])
    d = ScheduleDistillation(schedules, w, omega_a=2.0)
    obs = torch.from_numpy(_observations(64))
    teach = np.stack([np.stack([s.action(o) for o in obs.numpy()]) for s in schedules])  # (3, 64, 6)
    pi = torch.zeros(64, 6)
    expect = 2.0 * sum(w[i, j] * np.mean(teach[i, :, j] ** 2) for i in range(3) for j in range(6))
    assert float(d.actor_term(obs, pi)) == pytest.approx(expect, rel=1e-5)
    # the student that minimises the term: per dimension the W-weighted mean of the teachers' actions
    best = torch.from_numpy(np.einsum("ij,inj->nj", w, teach).astype(np.float32))
    for eps in (0.05, -0.05):
        assert float(d.actor_term(obs, best)) < float(d.actor_term(obs, best + eps))
    assert float(d.critic_term(obs, pi, torch.zeros(64))) == 0.0
    policy = distillation_target(schedules, w)  # that minimum, run as a policy on one observation at a time
    np.testing.assert_allclose(np.stack([policy(o) for o in obs.numpy()]), best.numpy(), atol=1e-6)
    with pytest.raises(ValueError, match="weights"):
        ScheduleDistillation(schedules, w[:2], omega_a=2.0)


def test_distillation_pulls_the_student_to_the_teacher(toy_env_fn):
    from app.learning import ddpg

    teacher = GainSchedule.from_vector([0.3] * 6 + [0.3, 0.1], BOUNDS)  # a = -0.7 on x..beta, 0 on gamma
    cfg = ddpg.DDPGConfig(episodes=20, warmup_episodes=2, batch_size=32, hidden=(16, 16), train_every=1, actor_lr=3e-3)
    free = ddpg.train(toy_env_fn, cfg)
    pulled = ddpg.train(toy_env_fn, cfg, distillation=ScheduleDistillation([teacher], np.ones((1, 6)), omega_a=50.0))
    obs = torch.randn(64, 12, generator=torch.Generator().manual_seed(0))
    target = ScheduleTeacher(teacher)(obs)
    with torch.no_grad():
        gap = lambda actor: float((actor(obs) - target).abs().mean())  # noqa: E731
        assert gap(pulled.actor) < 0.5 * gap(free.actor)


def test_carried_teacher_is_the_source_in_units_of_the_stable_limit():
    src = SourceSchedule("s", GainSchedule.from_vector([1.0, 0.2, 0.8, 0.2, 0.6, 0.2, 0.3, 0.1], BOUNDS), stable_limit=1.0)
    target = ScheduleBounds(scale_min=0.05, scale_max=0.5)
    got = carried(src, target, 0.5).vector()
    np.testing.assert_allclose(got, [0.5, 0.1, 0.4, 0.1, 0.3, 0.1, 0.3, 0.1])
