"""Dimensional similarity evaluation (Algorithm 1, eq. 17-20).

For each start state s_0 and each policy, the n-step rollout is repeated from the same saved
simulator state for every coalition S of action components (a_t = mask_S o pi(s_t); S = {} is the
all-zero action, the counterfactual of Algorithm 1, and S = {j} is "activate sub-policy j only").
From these:

- N_i^j (eq. 18): mean over starts of the n-step return of the singleton coalition {j}, in the
  target domain (how well sub-policy j of source i suits the target).
- Connection graph (eq. 19): phi(u, v) is the exact Shapley value of action component u for the
  coalition value v_S = mean over the n steps of (obs_t^S - obs_t^{}) (state component v),
  averaged over starts signed or as |phi| (`shapley`), normalised by `graph_norm`.
- Which graphs are compared (`graph_domain`, docs/method.md "Step 9"):
  "source" (default): G_i = graph of pi_i in source domain i (its object, gains, its own contact
  starts), G_theta,i = graph of the same pi_i in the target domain: the term compares how the two
  DOMAINS respond to the same policy, so identical domains give identical graphs (common random
  numbers) and a term of exactly 1, as the paper requires. Each source then needs its env factory.
  "target" (Algorithm 1's loop read literally): both graphs in the target env, G_i of pi_i and
  G_theta of the target's current policy (its initial, random actor in WDPD).
- Sim_i^j = N_i^j + upsilon G_i(j,:) G_theta(j,:)^T (eq. 17), upsilon by the paper's magnitude rule
  ("auto", the value used is recorded in settings) or fixed.
- W (eq. 20) with `weight_norm`: "per_dimension" (default: for each j, over sources i) or
  "per_source" (the printed formula: for each i, over dimensions j). All-equal similarities give
  uniform weights.
- Bootstrap intervals over the starts (paired across sources) for Sim, N, the graph term and W.

Start states (app.learning.similarity_starts): states in contact along each domain's zero-action
insertions, with common random numbers across domains. n = 12 (the state dimension).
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
from app.learning.similarity_starts import Start, StartSampling, sample_starts
from app.learning.similarity_stats import (GRAPH_NORMS, SHAPLEY_MODES, UPSILON_RULES, WEIGHT_NORMS,
                                           bootstrap_intervals, criteria, graphs, normalise_graph,
                                           similarity_weights, summarise, upsilon_value)

Policy = Callable[[np.ndarray], np.ndarray]
EnvFactory = Callable[[], gym.Env]
Source = tuple[str, Policy] | tuple[str, Policy, EnvFactory]
"""(name, policy) or (name, policy, env factory of the source domain: needed by graph_domain 'source')."""
GRAPH_DOMAINS = ("source", "target")
__all__ = ["SimilarityConfig", "SimilarityResult", "evaluate_similarity", "normalise_graph", "similarity_weights",
           "result_from_samples", "GRAPH_DOMAINS", "GRAPH_NORMS", "WEIGHT_NORMS", "SHAPLEY_MODES", "UPSILON_RULES"]


@dataclass
class SimilarityConfig:
    """Arguments of Algorithm 1."""

    samples: int = 16
    """ST: sampled start states (shared by all sources, so their comparison is paired)."""
    horizon: int = 12
    """n: rollout length, the state dimension as in the paper."""
    upsilon: float | str = "auto"
    """Coefficient of the graph term in eq. 17: 'auto' (the paper's rule: mean|N| / mean|graph term|),
    'spread' (std over sources of N / of the graph term) or a number (the paper's run: 100)."""
    graph_norm: str = "row"
    """'row' (default) or 'column' normalisation of the connection graph (eq. 19)."""
    weight_norm: str = "per_dimension"
    """'per_dimension' (default: over sources for each dimension) or 'per_source' (eq. 20 as printed)."""
    graph_domain: str = "source"
    """'source' (G_i of pi_i in source domain i against pi_i in the target) or 'target' (both graphs in
    the target env, G_theta of the target's policy: Algorithm 1's loop)."""
    shapley: str = "signed"
    """'signed' (mean phi over starts, keeping the sign) or 'abs' (mean |phi|)."""
    episodes: int = 4
    """Zero-action insertions the starts are drawn from (round robin), in each domain."""
    contact_threshold_n: float = 0.2
    """A start's true contact force |F| must exceed this [N] (0: free-motion states too)."""
    bootstrap: int = 200
    """Bootstrap resamples of the starts for the intervals (0: none)."""
    confidence: float = 0.9
    """Coverage of the percentile intervals."""
    seed: int = 0
    """Seeds the start-state resets and picks, and the bootstrap."""

    def validate(self) -> None:
        if self.graph_norm not in GRAPH_NORMS:
            raise ValueError(f"graph_norm: must be one of {', '.join(GRAPH_NORMS)}, got {self.graph_norm!r}")
        if self.weight_norm not in WEIGHT_NORMS:
            raise ValueError(f"weight_norm: must be one of {', '.join(WEIGHT_NORMS)}, got {self.weight_norm!r}")
        if self.graph_domain not in GRAPH_DOMAINS:
            raise ValueError(f"graph_domain: must be one of {', '.join(GRAPH_DOMAINS)}, got {self.graph_domain!r}")
        if self.shapley not in SHAPLEY_MODES:
            raise ValueError(f"shapley: must be one of {', '.join(SHAPLEY_MODES)}, got {self.shapley!r}")
        if isinstance(self.upsilon, str) and self.upsilon not in UPSILON_RULES:
            raise ValueError(f"upsilon: must be a number or one of {', '.join(UPSILON_RULES)}, got {self.upsilon!r}")
        if self.samples < 1 or self.horizon < 1:
            raise ValueError("samples and horizon: must be at least 1")
        if self.episodes < 1:
            raise ValueError(f"episodes: must be at least 1, got {self.episodes}")
        if self.contact_threshold_n < 0:
            raise ValueError(f"contact_threshold_n: must be >= 0, got {self.contact_threshold_n}")
        if self.bootstrap < 0:
            raise ValueError(f"bootstrap: must be >= 0, got {self.bootstrap}")
        if not 0 < self.confidence < 1:
            raise ValueError(f"confidence: must lie in (0, 1), got {self.confidence}")

    def sampling(self) -> StartSampling:
        return StartSampling(self.samples, self.episodes, self.horizon, self.contact_threshold_n, self.seed)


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
    intervals: dict[str, list] = field(default_factory=dict)
    """Bootstrap intervals: key (one of the matrices) -> sources x dimensions x [lo, hi]; empty in old records."""
    per_start: dict[str, list] = field(default_factory=dict)
    """n_step (sources x starts x m), phi_graph and phi_ref (sources x starts x m x n): what the matrices
    and intervals are recomputed from (combining per-source parts, reweighting); empty in old records."""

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
        d["settings"] = {**self.settings, "weight_norm": weight_norm}
        if self.per_start:
            return result_from_samples(self.sources, self.per_start, d["settings"], self.env_steps, self.wall_s)
        d["weights"] = similarity_weights(np.asarray(self.similarity), weight_norm).tolist()
        d["intervals"] = {}  # an old record: no samples to recompute them from
        return SimilarityResult.from_dict(d)


def result_from_samples(names: Sequence[str], per_start: dict, settings: dict, env_steps: int = 0,
                        wall_s: float = 0.0) -> SimilarityResult:
    """Eq. 17-20 and the intervals from per-start arrays, for the sources `names` together.

    `settings` holds the SimilarityConfig fields; upsilon "auto"/"spread" is resolved over these
    sources and the value used is recorded as settings["upsilon_value"]."""
    arrays = {k: np.asarray(per_start[k], float) for k in ("n_step", "phi_graph", "phi_ref")}
    kw = {"shapley": settings.get("shapley", "abs"), "graph_norm": settings.get("graph_norm", "row")}
    n, term = criteria(arrays["n_step"], arrays["phi_graph"], arrays["phi_ref"], **kw)
    ups = upsilon_value(settings.get("upsilon", 100.0), n, term)
    kw |= {"weight_norm": settings.get("weight_norm", "per_dimension"), "upsilon": ups}
    out = summarise(arrays["n_step"], arrays["phi_graph"], arrays["phi_ref"], **kw)
    intervals = {}
    if int(settings.get("bootstrap", 0)) > 0:
        intervals = bootstrap_intervals(arrays["n_step"], arrays["phi_graph"], arrays["phi_ref"], **kw,
                                        resamples=int(settings["bootstrap"]), confidence=float(settings.get("confidence", 0.9)),
                                        seed=int(settings.get("seed", 0)))
    g_graph = graphs(arrays["phi_graph"], kw["shapley"], kw["graph_norm"])
    g_ref = graphs(arrays["phi_ref"], kw["shapley"], kw["graph_norm"])
    ref_suffix = " in target" if settings.get("graph_domain") == "source" else " vs target"
    graph_dict = {name: g_graph[k].tolist() for k, name in enumerate(names)}
    if settings.get("graph_domain") == "source":
        graph_dict |= {name + ref_suffix: g_ref[k].tolist() for k, name in enumerate(names)}
    elif len(names):
        graph_dict["target"] = g_ref[0].tolist()  # one target graph, the same in every row
    return SimilarityResult(
        sources=list(names),
        dimensions=list(DIMENSIONS),
        n_step_reward=out["n_step_reward"].tolist(),
        graph_term=out["graph_term"].tolist(),
        similarity=out["similarity"].tolist(),
        weights=out["weights"].tolist(),
        graphs=graph_dict,
        settings={**settings, "upsilon_value": ups},
        env_steps=int(env_steps),
        wall_s=float(wall_s),
        intervals=intervals,
        per_start={k: v.tolist() for k, v in arrays.items()},
    )


def _coalition_rollouts(env: gym.Env, start: Start, policy: Policy | None, masks: np.ndarray,
                        horizon: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Per coalition: the n observations after each step (held after an early end) and the n-step return."""
    base = env.unwrapped
    obs_traj = np.zeros((len(masks), horizon, start.obs.shape[0]))
    returns = np.zeros(len(masks))
    steps = 0
    for c, mask in enumerate(masks):
        base.set_state(start.snapshot)
        obs = start.obs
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


def _shapley_at(env: gym.Env, start: Start, policy: Policy, masks: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Signed Shapley values (m x n) of the policy's action components at one start, and the singleton returns."""
    traj, rets, steps = _coalition_rollouts(env, start, policy, masks, horizon)
    value = (traj - traj[0][None]).mean(axis=1)  # (coalitions, state dims), relative to the zero action
    m = masks.shape[1]
    return exact_shapley(value), rets[1 << np.arange(m)], steps


def _parse_sources(sources: Sequence[Source], cfg: SimilarityConfig) -> list[tuple[str, Policy, EnvFactory | None]]:
    parsed = []
    for s in sources:
        if len(s) not in (2, 3):
            raise ValueError(f"sources: each is (name, policy) or (name, policy, env factory), got {len(s)} items")
        env_fn = s[2] if len(s) == 3 else None
        if cfg.graph_domain == "source" and env_fn is None:
            raise ValueError(f"sources: graph_domain 'source' needs the env factory of source {s[0]!r}")
        parsed.append((s[0], s[1], env_fn))
    return parsed


def evaluate_similarity(
    env_fn: EnvFactory,
    sources: Sequence[Source],
    target_policy: Policy | None = None,
    cfg: SimilarityConfig = SimilarityConfig(),
    on_progress: Callable[[int, int], None] | None = None,
) -> SimilarityResult:
    """Algorithm 1 for every source against the target domain `env_fn` (see the module docstring).

    `target_policy` is needed by graph_domain 'target' only (G_theta is its graph there)."""
    cfg.validate()
    parsed = _parse_sources(sources, cfg)
    if cfg.graph_domain == "target" and target_policy is None:
        raise ValueError("target_policy: graph_domain 'target' compares every source with the target's policy")
    t0 = time.perf_counter()
    env = env_fn()
    act_dim = int(np.prod(env.action_space.shape))
    masks = coalition_masks(act_dim)
    starts, env_steps = sample_starts(env, cfg.sampling())
    obs_dim = starts[0].obs.shape[0]
    shape = (len(parsed), cfg.samples, act_dim)
    n_step, phi_graph, phi_ref = np.zeros(shape), np.zeros((*shape, obs_dim)), np.zeros((*shape, obs_dim))
    units = cfg.samples * (len(parsed) + (cfg.graph_domain == "target"))
    done = 0
    if on_progress is not None:  # the starts are sampled (whole episodes): a sign of life before the rollouts
        on_progress(0, units)

    def tick() -> None:
        nonlocal done
        done += 1
        if on_progress is not None:
            on_progress(done, units)

    target_phi = []
    if cfg.graph_domain == "target":
        for start in starts:
            phi, _, steps = _shapley_at(env, start, target_policy, masks, cfg.horizon)
            target_phi.append(phi)
            env_steps += steps
            tick()
    for i, (_, policy, source_env_fn) in enumerate(parsed):
        source_env = source_starts = None
        if cfg.graph_domain == "source":
            source_env = source_env_fn()
            source_starts, steps = sample_starts(source_env, cfg.sampling())  # same seeds: common random numbers
            env_steps += steps
        for st, start in enumerate(starts):
            phi, n_step[i, st], steps = _shapley_at(env, start, policy, masks, cfg.horizon)
            env_steps += steps
            if source_env is not None:
                phi_graph[i, st], _, steps = _shapley_at(source_env, source_starts[st], policy, masks, cfg.horizon)
                phi_ref[i, st] = phi
                env_steps += steps
            else:
                phi_graph[i, st], phi_ref[i, st] = phi, target_phi[st]
            tick()
        if source_env is not None:
            source_env.close()
    contact = float(np.mean([s.contact for s in starts]))
    env.close()
    settings = {**asdict(cfg), "contact_fraction": contact}
    return result_from_samples([p[0] for p in parsed], {"n_step": n_step, "phi_graph": phi_graph, "phi_ref": phi_ref},
                               settings, env_steps, time.perf_counter() - t0)
