"""The residual on a gain schedule (app/learning/residual.py): r = 0 is the schedule, no residual leaves the
stable set, the reach is what it says, and DDPG trains on it from a near-zero first policy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from app.control.schedule import GainSchedule, ScheduleBounds
from app.learning import ddpg
from app.learning.envs import peg_in_hole
from app.learning.residual import DEFAULT_REACH, RESIDUAL_DIMENSIONS, ScheduleResidual, schedule_residual
from app.learning.seeding import evaluation_seed
from app.presets import preset
from learning.toy_env import ToyCompliance

#: A5's stable limit (x0.707) as the bound, with contact scales on it: the case a float round trip could clip
BOUNDS = ScheduleBounds(scale_min=0.05, scale_max=math.sqrt(0.5))
SCHEDULE = GainSchedule(contact_lateral=math.sqrt(0.5), free_lateral=0.065, contact_axial=0.70, free_axial=0.05,
                        contact_tilt=0.57, free_tilt=0.058, threshold_n=0.32, width_n=0.074, bounds=BOUNDS)


def observation_at(force_n: float, rest: float = 0.0) -> np.ndarray:
    """A normalised observation whose contact force is `force_n` along x (the other components `rest`)."""
    obs = np.full(12, rest, np.float32)
    obs[6:9] = (force_n / SCHEDULE.force_unit_n, 0.0, 0.0)
    return obs


def play(env, policy, seed: int) -> dict:
    """One episode: every reward and observation and the end state."""
    obs, _ = env.reset(seed=seed)
    rewards, observations = [], [obs]
    while True:
        obs, r, term, trunc, info = env.step(policy(obs))
        rewards.append(r)
        observations.append(obs)
        if term or trunc:
            return {"rewards": np.array(rewards), "observations": np.array(observations), "p": info["p"],
                    "success": info["success"], "gains": info["gains_effective"]}


@pytest.mark.slow
@pytest.mark.parametrize("start", [0, 1])
def test_zero_residual_is_the_schedule_episode(start):
    """On the MuJoCo env, r = 0 every step gives the schedule's own episode, step for step, to 1e-9."""
    env_fn = peg_in_hole(preset("A", 5).assembly.to_dict(), None)
    alone = play(env_fn(), SCHEDULE.action, evaluation_seed(start))
    residual = play(schedule_residual(env_fn, SCHEDULE)(), lambda obs: np.zeros(RESIDUAL_DIMENSIONS, np.float32),
                    evaluation_seed(start))
    assert len(residual["rewards"]) == len(alone["rewards"]) > 30
    np.testing.assert_allclose(residual["rewards"], alone["rewards"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(residual["observations"], alone["observations"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(residual["p"], alone["p"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(residual["gains"], alone["gains"], rtol=0, atol=1e-9)
    assert residual["success"] == alone["success"]
    # and a residual does change the episode (the test above could not pass by ignoring the action)
    moved = play(schedule_residual(env_fn, SCHEDULE)(), lambda obs: -np.ones(RESIDUAL_DIMENSIONS, np.float32),
                 evaluation_seed(start))
    assert not np.allclose(moved["gains"], alone["gains"], rtol=0.1)
    assert moved["rewards"].sum() != alone["rewards"].sum()


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-3, 3, allow_nan=False), min_size=5, max_size=5), st.floats(0, 60, allow_nan=False),
       st.floats(-3, 3, allow_nan=False))
def test_no_residual_leaves_the_stable_set(residual, force, rest):
    """Whatever the actor outputs (even outside [-1, 1]) and whatever the sensor reads, every scheduled gain
    stays in [scale_min, scale_max] of ETCL, and gamma at the schedule's x1."""
    env = ScheduleResidual(ToyCompliance(), SCHEDULE)
    scales = env.revision_factors(residual, observation_at(force, rest)).astype(float) + 1.0
    tol = 1e-6  # the float32 revision factors
    assert np.all(scales[:5] >= BOUNDS.scale_min - tol) and np.all(scales[:5] <= BOUNDS.scale_max + tol)
    assert scales[5] == 1.0


@settings(max_examples=200, deadline=None)
@given(st.floats(0, 60, allow_nan=False), st.floats(-3, 3, allow_nan=False))
def test_zero_residual_is_the_schedules_action_bit_for_bit(force, rest):
    obs = observation_at(force, rest)
    env = ScheduleResidual(ToyCompliance(), SCHEDULE)
    assert np.array_equal(env.revision_factors(np.zeros(5), obs), SCHEDULE.action(obs))


def test_the_reach_is_one_factor_each_way_inside_the_bounds():
    """Inside the bounds r = +-1 multiplies / divides a gain by the reach; r = +1 on a gain at the limit is
    clipped to it; and a schedule with room above shows the full factor."""
    env = ScheduleResidual(ToyCompliance(), SCHEDULE)
    free = observation_at(0.0)  # free motion: scales about 0.06, far from both bounds but below 0.05 x sqrt 2
    base = SCHEDULE.observed_scales(free)
    up = env.revision_factors(np.ones(5), free).astype(float) + 1.0
    np.testing.assert_allclose(up[:5], base[:5] * DEFAULT_REACH, rtol=1e-6)
    contact = observation_at(5.0)  # deep in contact: lateral scales on the limit
    at_limit = env.revision_factors(np.ones(5), contact).astype(float) + 1.0
    np.testing.assert_allclose(at_limit[:2], BOUNDS.scale_max, rtol=1e-6)
    down = env.revision_factors(-np.ones(5), contact).astype(float) + 1.0
    np.testing.assert_allclose(down[:5], SCHEDULE.observed_scales(contact)[:5] / DEFAULT_REACH, rtol=1e-6)
    with pytest.raises(ValueError, match="residual"):
        env.revision_factors([np.nan] * 5, contact)
    with pytest.raises(ValueError, match="reach"):
        ScheduleResidual(ToyCompliance(), SCHEDULE, reach=1.0)


def test_small_output_init_starts_the_actor_at_zero_and_leaves_the_critic_alone():
    spec = ddpg.DDPGConfig().network(12, 5)
    actor, critic = ddpg.init_networks(spec, 3, actor_output_init=3e-3)
    default_actor, default_critic = ddpg.init_networks(spec, 3)
    obs = torch.as_tensor(np.random.default_rng(0).uniform(-1, 1, (256, 12)), dtype=torch.float32)
    with torch.no_grad():
        assert actor(obs).abs().max() < 0.02 < default_actor(obs).abs().max()
    for a, b in zip(critic.state_dict().values(), default_critic.state_dict().values()):
        assert torch.equal(a, b)
    again, _ = ddpg.init_networks(spec, 3, actor_output_init=3e-3)
    assert all(torch.equal(a, b) for a, b in zip(actor.state_dict().values(), again.state_dict().values()))


def test_ddpg_trains_a_five_component_residual():
    cfg = ddpg.DDPGConfig(episodes=4, warmup_episodes=0, batch_size=16, seed=1)
    res = ddpg.train(schedule_residual(lambda: ToyCompliance(), SCHEDULE), cfg, actor_output_init=3e-3)
    assert res.actor.spec.act_dim == RESIDUAL_DIMENSIONS and res.updates > 0 and len(res.returns) == 4
