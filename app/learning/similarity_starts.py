"""Start states of Algorithm 1: states met in contact along a domain's own insertions.

A start in free air shows no effect of any gain but z (the N-step reward is then the z term alone
and every connection graph looks alike), so only states whose true contact force |F| (of
info["contact_wrench"]) exceeds a threshold are kept. The domain runs its constant-gain controller
(zero action) from seeded resets; the seeds and the uniform picks come from one RNG seeded by the
configuration alone, so every domain sampled with the same settings draws the same numbers (common
random numbers): identical domains give identical snapshots, including the env RNG state that
get_state carries, and thus identical rollouts.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np


@dataclass
class StartSampling:
    """How the starts are drawn (a view of SimilarityConfig's fields)."""

    samples: int
    """Number of start states."""
    episodes: int
    """Zero-action episodes the starts are spread over (round robin)."""
    horizon: int
    """Rollout length that must fit before the episode's natural end."""
    contact_threshold_n: float
    """|F| [N] of the true contact force a start must exceed (0: every state qualifies)."""
    seed: int
    """Seeds the resets and the picks."""


@dataclass
class Start:
    snapshot: object
    obs: np.ndarray
    contact: bool
    """False when the episode met no contact state and an arbitrary one was taken instead."""


def _contact_force(info: dict) -> float:
    w = info.get("contact_wrench")
    return 0.0 if w is None else float(np.linalg.norm(np.asarray(w, float)[:3]))


def sample_starts(env: gym.Env, s: StartSampling) -> tuple[list[Start], int]:
    """`s.samples` starts in `env` and the env steps spent finding them."""
    base = env.unwrapped
    rng = np.random.default_rng(np.random.SeedSequence([s.seed, 0xA191]))
    act_dim = int(np.prod(env.action_space.shape))
    seeds = [int(rng.integers(0, 2**31 - 1)) for _ in range(s.episodes)]
    picks = rng.uniform(size=s.samples)  # drawn up front: the same numbers whatever each episode's length
    trails: list[tuple[list, list]] = []
    steps = 0
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        trail = [(base.get_state(), obs, 0.0)]
        done = False
        while not done:
            obs, _, term, trunc, info = base.step(np.zeros(act_dim, np.float32))
            steps += 1
            done = term or trunc
            if not done:
                trail.append((base.get_state(), obs, _contact_force(info)))
        # leave room for the n-step rollout before the episode's natural end
        room = trail[: max(1, len(trail) - s.horizon)]
        touching = [t for t in room if t[2] > s.contact_threshold_n]
        trails.append((touching, room))
    starts = []
    for k, u in enumerate(picks):
        touching, room = trails[k % s.episodes]
        pool = touching or room
        snap, obs, _ = pool[int(u * len(pool))]
        starts.append(Start(snap, np.asarray(obs, np.float32), bool(touching)))
    return starts, steps
