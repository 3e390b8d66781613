"""Weighted Dimensional Policy Distillation (eq. 21-22) and the paper's Fig. 8 baselines.

Methods (`METHODS`):
- ``wdpd``: weights W_i^j from the dimensional similarity (Algorithm 1, eq. 20).
- ``equal``: W_i^j = 1 / (number of sources) for every dimension.
- ``most`` / ``least``: all weight (every dimension) on the source with the highest / lowest total
  similarity sum_j Sim_i^j.
- ``direct``: plain DDPG, no distillation.

Losses (eq. 22), on every minibatch of the target's replay buffer:
  L_a = -Q(s, pi(s)) + omega_a sum_j sum_i W_i^j MSE(pi^j(s), pi_i^j(s))
  L_c = TD MSE + omega_c sum_i (sum_j W_i^j) MSE(Q(s, a), Q_i(s, a))
with the paper's omega_a = 2 and omega_c = 5. Every method shares the seed's initial networks and
warm-up episodes, so their curves differ only by the distillation terms.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from app.learning import ddpg
from app.learning.agent import Agent
from app.learning.envs import agent_domain
from app.learning.networks import Actor, Critic
from app.learning.similarity import SimilarityConfig, SimilarityResult, evaluate_similarity

METHODS = ("wdpd", "equal", "most", "least", "direct")
NEEDS_SIMILARITY = ("wdpd", "most", "least")


@dataclass
class TransferConfig:
    """Arguments of a transfer on top of the DDPG ones."""

    method: str = "wdpd"
    """One of METHODS."""
    omega_a: float = 2.0
    """Scale of the actor distillation term (paper: 2)."""
    omega_c: float = 5.0
    """Scale of the critic distillation term (paper: 5)."""
    similarity: SimilarityConfig = field(default_factory=SimilarityConfig)
    """Algorithm 1's arguments (its seed is replaced by the run's seed)."""

    def validate(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method: must be one of {', '.join(METHODS)}, got {self.method!r}")
        self.similarity.validate()


def method_weights(method: str, n_sources: int, similarity: SimilarityResult | None) -> np.ndarray | None:
    """The (sources x 6) weight matrix a method distils with (None for direct)."""
    if method == "direct":
        return None
    if n_sources < 1:
        raise ValueError(f"sources: method {method} needs at least one source agent")
    if method == "equal":
        return np.full((n_sources, 6), 1.0 / n_sources)
    if similarity is None:
        raise ValueError(f"method {method}: needs a similarity result")
    if method == "wdpd":
        return similarity.weight_matrix()
    total = np.asarray(similarity.similarity).sum(axis=1)
    pick = int(np.argmax(total) if method == "most" else np.argmin(total))
    w = np.zeros((n_sources, 6))
    w[pick] = 1.0
    return w


class WeightedDistillation:
    """The eq. 22 terms for a set of frozen source actors and critics."""

    def __init__(self, actors: Sequence[Actor], critics: Sequence[Critic], weights: np.ndarray,
                 omega_a: float, omega_c: float, device: torch.device | str = "cpu"):
        self.actors = [a.to(device).eval() for a in actors]
        self.critics = [c.to(device).eval() for c in critics]
        for net in (*self.actors, *self.critics):
            net.requires_grad_(False)
        self.w = torch.as_tensor(np.asarray(weights), dtype=torch.float32, device=device)  # (sources, 6)
        self.w_critic = self.w.sum(dim=1)  # sum_j W_i^j
        self.omega_a, self.omega_c = float(omega_a), float(omega_c)

    def actor_term(self, obs: torch.Tensor, pi: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            teacher = torch.stack([a(obs) for a in self.actors])  # (sources, batch, 6)
        mse = ((pi[None] - teacher) ** 2).mean(dim=1)  # (sources, 6): MSE per sub-policy
        return self.omega_a * (self.w * mse).sum()

    def critic_term(self, obs: torch.Tensor, action: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            teacher = torch.stack([c(obs, action) for c in self.critics])  # (sources, batch)
        mse = ((q[None] - teacher) ** 2).mean(dim=1)
        return self.omega_c * (self.w_critic * mse).sum()


@dataclass
class TransferResult:
    train: ddpg.TrainResult
    weights: np.ndarray | None
    similarity: SimilarityResult | None
    similarity_s: float = 0.0


def transfer(
    env_fn: ddpg.EnvFactory,
    sources: Sequence[tuple[str, Agent]],
    cfg: ddpg.DDPGConfig,
    tcfg: TransferConfig,
    *,
    similarity: SimilarityResult | None = None,
    on_episode: ddpg.OnEpisode | None = None,
    checkpoint_dir: str | Path | None = None,
    source_env_fns: Sequence[ddpg.EnvFactory | None] | None = None,
) -> TransferResult:
    """Train a target agent by `tcfg.method`, evaluating similarity first where the method needs it.

    The similarity is computed with the target's initial actor (the one DDPG starts from, which the
    warm-up does not change), so evaluating it before the warm-up equals evaluating it during it.
    A similarity saved next to the checkpoint is reused on resume. `source_env_fns` are the source
    domains (Algorithm 1's graph_domain 'source'); by default each agent's record names its own.
    """
    tcfg.validate()
    t0 = time.perf_counter()
    sim_path = Path(checkpoint_dir).with_name(Path(checkpoint_dir).name + ".similarity.json") if checkpoint_dir else None
    if tcfg.method in NEEDS_SIMILARITY and similarity is None:
        if sim_path is not None and sim_path.is_file():
            similarity = SimilarityResult.read(sim_path)
        else:
            env = env_fn()
            spec = cfg.network(int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape)))
            env.close()
            target_actor, _ = ddpg.init_networks(spec, cfg.seed)
            target = Agent(actor=target_actor, critic=Critic(spec))
            scfg = SimilarityConfig(**{**asdict(tcfg.similarity), "seed": cfg.seed})
            domains = source_env_fns if source_env_fns is not None else [agent_domain(a.record) for _, a in sources]
            listed = [(n, a.act) if d is None else (n, a.act, d) for (n, a), d in zip(sources, domains)]
            similarity = evaluate_similarity(env_fn, listed, target.act, scfg)
            if sim_path is not None:
                sim_path.parent.mkdir(parents=True, exist_ok=True)
                similarity.write(sim_path)
    sim_s = time.perf_counter() - t0
    weights = method_weights(tcfg.method, len(sources), similarity)
    distill = None
    if weights is not None:
        device = torch.device("cpu") if cfg.device == "cpu" else ddpg.pick_device(cfg.device)
        distill = WeightedDistillation(
            [a.actor for _, a in sources], [a.critic for _, a in sources], weights, tcfg.omega_a, tcfg.omega_c, device
        )
    result = ddpg.train(env_fn, cfg, distillation=distill, on_episode=on_episode, checkpoint_dir=checkpoint_dir,
                        extra_state={"method": tcfg.method})
    return TransferResult(train=result, weights=weights, similarity=similarity, similarity_s=sim_s)
