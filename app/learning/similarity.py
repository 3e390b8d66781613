"""Dimensional similarity evaluation (Algorithm 1, eq. 17-20), run in the target domain.

For each sampled start state s_0 of the target environment and each policy (every source actor and
the target's current actor), the n-step rollout is repeated from the same saved simulator state for
every coalition S of action components (a_t = mask_S o pi(s_t); S = {} is the all-zero action, the
counterfactual of Algorithm 1, and S = {j} is "activate sub-policy j only"). From these:

- N_i^j (eq. 18): mean over starts of the n-step return of the singleton coalition {j}.
- Connection graph (eq. 19): phi(u, v) is the exact Shapley value of action component u for the
  coalition value v_S = mean over the n steps of (obs_t^S - obs_t^{}) (state component v); G is the
  mean over starts of |phi| (so that effects of opposite sign at different starts do not cancel),
  normalised by `graph_norm`: "row" (default, unit rows so G_i(j,:) G_theta(j,:) = 1 when the
  domains coincide) or "column" (the printed formula, unit columns).
- Sim_i^j = N_i^j + upsilon G_i(j,:) G_theta(j,:)^T (eq. 17).
- W (eq. 20) with `weight_norm`: "per_dimension" (default: for each j, over sources i) or
  "per_source" (the printed formula: for each i, over dimensions j). All-equal similarities give
  uniform weights.

Start states: the target runs its constant-gain controller (zero action) from a seeded reset and a
state is picked uniformly from that episode, so that starts lie on the states the controller meets
(a start in free air, before contact, would show no effect of any gain). n = 12 (the state dimension).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import gymnasium as gym
import numpy as np

from app.control.fpm import DIMENSIONS
from app.learning.shapley import coalition_masks, exact_shapley

Policy = Callable[[np.ndarray], np.ndarray]
GRAPH_NORMS = ("row", "column")
WEIGHT_NORMS = ("per_dimension", "per_source")


@dataclass
class SimilarityConfig:
    """Arguments of Algorithm 1."""

    samples: int = 6
    """ST: sampled start states (shared by all sources, so their comparison is paired)."""
    horizon: int = 12
    """n: rollout length, the state dimension as in the paper."""
    upsilon: float = 100.0
    """Coefficient of the connection-graph term in eq. 17 (paper: 100)."""
    graph_norm: str = "row"
    """'row' (default) or 'column' normalisation of the connection graph (eq. 19)."""
    weight_norm: str = "per_dimension"
    """'per_dimension' (default: over sources for each dimension) or 'per_source' (eq. 20 as printed)."""
    seed: int = 0
    """Seeds the start-state resets and picks."""

    def validate(self) -> None:
        if self.graph_norm not in GRAPH_NORMS:
            raise ValueError(f"graph_norm: must be one of {', '.join(GRAPH_NORMS)}, got {self.graph_norm!r}")
        if self.weight_norm not in WEIGHT_NORMS:
            raise ValueError(f"weight_norm: must be one of {', '.join(WEIGHT_NORMS)}, got {self.weight_norm!r}")
        if self.samples < 1 or self.horizon < 1:
            raise ValueError("samples and horizon: must be at least 1")


@dataclass
class SimilarityResult:
    """The similarity record (stored by the registry, drawn by the dashboard). Matrices are sources x dimensions."""

    sources: list[str]
    dimensions: list[str]
    n_step_reward: list[list[float]]
    graph_term: list[list[float]]
    similarity: list[list[float]]
    weights: list[list[float]]
    graphs: dict[str, list[list[float]]] = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    env_steps: int = 0
    wall_s: float = 0.0

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SimilarityResult":
        return cls(**d)

    def write(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.as_dict(), indent=2))

    @classmethod
    def read(cls, path: str | Path) -> "SimilarityResult":
        return cls.from_dict(json.loads(Path(path).read_text()))

    def weight_matrix(self) -> np.ndarray:
        return np.asarray(self.weights, float)

    def reweighted(self, weight_norm: str) -> "SimilarityResult":
        """The same evaluation with the other weight normalisation (no new rollouts)."""
        d = self.as_dict()
        d["weights"] = similarity_weights(np.asarray(self.similarity), weight_norm).tolist()
        d["settings"] = {**self.settings, "weight_norm": weight_norm}
        return SimilarityResult.from_dict(d)


def normalise_graph(g: np.ndarray, how: str) -> np.ndarray:
    """Unit rows ('row') or unit columns ('column'); an all-zero row/column stays zero."""
    axis = 1 if how == "row" else 0
    norm = np.linalg.norm(g, axis=axis, keepdims=True)
    return np.divide(g, norm, out=np.zeros_like(g), where=norm > 0)


def similarity_weights(sim: np.ndarray, weight_norm: str = "per_dimension") -> np.ndarray:
    """Eq. 20: (Sim - min) / sum(Sim - min), over sources per dimension or over dimensions per source."""
    sim = np.asarray(sim, float)
    axis = 0 if weight_norm == "per_dimension" else 1
    shifted = sim - sim.min(axis=axis, keepdims=True)
    total = shifted.sum(axis=axis, keepdims=True)
    uniform = np.full_like(sim, 1.0 / sim.shape[axis])
    return np.where(total > 1e-12, shifted / np.where(total > 1e-12, total, 1.0), uniform)


def _sample_starts(env: gym.Env, cfg: SimilarityConfig) -> tuple[list, list[np.ndarray], int]:
    """Snapshots (and their observations) of ST states met by the zero-action controller."""
    base = env.unwrapped
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0xA191]))
    snapshots, observations, steps = [], [], 0
    act_dim = int(np.prod(env.action_space.shape))
    for st in range(cfg.samples):
        obs, _ = env.reset(seed=int(rng.integers(0, 2**31 - 1)))
        trail = [(base.get_state(), obs)]
        done = False
        while not done:
            obs, _, term, trunc, _ = base.step(np.zeros(act_dim, np.float32))
            steps += 1
            done = term or trunc
            if not done:
                trail.append((base.get_state(), obs))
        # leave room for the n-step rollout before the episode's natural end
        last = max(1, len(trail) - cfg.horizon)
        pick = trail[int(rng.integers(0, last))]
        snapshots.append(pick[0])
        observations.append(np.asarray(pick[1], np.float32))
    return snapshots, observations, steps


def _coalition_rollouts(env: gym.Env, snapshot, obs0: np.ndarray, policy: Policy | None, masks: np.ndarray,
                        horizon: int, skip_empty: bool) -> tuple[np.ndarray, np.ndarray, int]:
    """Per coalition: the n observations after each step (held after an early end) and the n-step return."""
    base = env.unwrapped
    obs_traj = np.zeros((len(masks), horizon, obs0.shape[0]))
    returns = np.zeros(len(masks))
    steps = 0
    for c, mask in enumerate(masks):
        if skip_empty and c == 0:
            continue
        base.set_state(snapshot)
        obs = obs0
        done = False
        for t in range(horizon):
            if not done:
                action = np.zeros_like(mask) if c == 0 else mask * np.asarray(policy(obs), np.float32)
                obs, r, term, trunc, _ = base.step(action.astype(np.float32))
                returns[c] += float(r)
                steps += 1
                done = term or trunc
            obs_traj[c, t] = obs
    return obs_traj, returns, steps


def evaluate_similarity(
    env_fn: Callable[[], gym.Env],
    sources: Sequence[tuple[str, Policy]],
    target_policy: Policy,
    cfg: SimilarityConfig = SimilarityConfig(),
    on_progress: Callable[[int, int], None] | None = None,
) -> SimilarityResult:
    """Algorithm 1 for every source and the target's current policy, in the target environment."""
    cfg.validate()
    t0 = time.perf_counter()
    env = env_fn()
    act_dim = int(np.prod(env.action_space.shape))
    masks = coalition_masks(act_dim)
    snapshots, observations, env_steps = _sample_starts(env, cfg)
    policies = [*sources, ("target", target_policy)]
    n_pol = len(policies)
    abs_phi = np.zeros((n_pol, act_dim, observations[0].shape[0]))
    n_step = np.zeros((n_pol, act_dim))
    total, done_units = cfg.samples * n_pol, 0
    if on_progress is not None:  # the starts are sampled (whole episodes): a sign of life before the rollouts
        on_progress(0, total)
    for snap, obs0 in zip(snapshots, observations):
        zero_traj, _, steps = _coalition_rollouts(env, snap, obs0, None, masks[:1], cfg.horizon, False)
        env_steps += steps
        for p, (_, policy) in enumerate(policies):
            traj, rets, steps = _coalition_rollouts(env, snap, obs0, policy, masks, cfg.horizon, True)
            env_steps += steps
            traj[0] = zero_traj[0]
            value = (traj - zero_traj[0][None]).mean(axis=1)  # (coalitions, state dims)
            abs_phi[p] += np.abs(exact_shapley(value))
            n_step[p] += rets[1 << np.arange(act_dim)]
            done_units += 1
            if on_progress is not None:
                on_progress(done_units, total)
    env.close()
    abs_phi /= cfg.samples
    n_step /= cfg.samples
    graphs = np.stack([normalise_graph(g, cfg.graph_norm) for g in abs_phi])
    g_target = graphs[-1]
    graph_term = np.einsum("ijv,jv->ij", graphs[:-1], g_target)
    sim = n_step[:-1] + cfg.upsilon * graph_term
    weights = similarity_weights(sim, cfg.weight_norm)
    names = [name for name, _ in sources]
    return SimilarityResult(
        sources=names,
        dimensions=list(DIMENSIONS),
        n_step_reward=n_step[:-1].tolist(),
        graph_term=graph_term.tolist(),
        similarity=sim.tolist(),
        weights=weights.tolist(),
        graphs={name: graphs[k].tolist() for k, name in enumerate([*names, "target"])},
        settings={**asdict(cfg), "target_n_step_reward": n_step[-1].tolist()},
        env_steps=env_steps,
        wall_s=time.perf_counter() - t0,
    )
