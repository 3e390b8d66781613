"""The actor and critic networks: small MLPs with a documented, exportable architecture.

Actor: obs (12) -> Linear -> act -> ... -> Linear -> tanh -> action (6) in [-1, 1], the revision
factors a of eq. 12. Critic: concat(obs, action) (18) -> Linear -> act -> ... -> Linear -> Q (1).
Both are plain `nn.Sequential`s of `nn.Linear` and the activation, so ONNX export (step 6) needs
nothing custom: `torch.onnx.export(actor, torch.zeros(1, 12), ...)`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn

ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}


@dataclass(frozen=True)
class NetworkSpec:
    """The architecture shared by actor and critic (stored in agent.json as `network`)."""

    obs_dim: int = 12
    """Observation size: s = [r, F] (eq. 10), normalised by the environment."""
    act_dim: int = 6
    """Action size: one revision factor per compliance gain (x, y, z, alpha, beta, gamma)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of both networks."""
    activation: str = "relu"
    """Hidden activation, one of ACTIVATIONS. The actor's output is always tanh."""

    def as_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        d["actor"] = f"obs {self.obs_dim} -> {self.hidden} {self.activation} -> {self.act_dim} tanh"
        d["critic"] = f"obs+act {self.obs_dim + self.act_dim} -> {self.hidden} {self.activation} -> 1"
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "NetworkSpec":
        if d.get("activation", "relu") not in ACTIVATIONS:
            raise ValueError(f"network.activation: must be one of {', '.join(ACTIVATIONS)}, got {d.get('activation')!r}")
        return cls(
            obs_dim=int(d["obs_dim"]),
            act_dim=int(d["act_dim"]),
            hidden=tuple(int(h) for h in d["hidden"]),
            activation=d.get("activation", "relu"),
        )


def _mlp(sizes: list[int], activation: str) -> list[nn.Module]:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(ACTIVATIONS[activation]())
    return layers


class Actor(nn.Sequential):
    """Deterministic policy pi(s) in [-1, 1]^6. Output j is sub-policy j (method.md section 5)."""

    def __init__(self, spec: NetworkSpec = NetworkSpec()):
        super().__init__(*_mlp([spec.obs_dim, *spec.hidden, spec.act_dim], spec.activation), nn.Tanh())
        self.spec = spec


class Critic(nn.Module):
    """Action value Q(s, a)."""

    def __init__(self, spec: NetworkSpec = NetworkSpec()):
        super().__init__()
        self.spec = spec
        self.net = nn.Sequential(*_mlp([spec.obs_dim + spec.act_dim, *spec.hidden, 1], spec.activation))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, action], dim=-1)).squeeze(-1)
