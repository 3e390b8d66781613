"""The saved-agent contract: `actor.safetensors`, `critic.safetensors` and `agent.json`.

agent.json keys: `format` ("refit-agent/1"), `object` (the assembly-object JSON), `gains` (the
compliance gains K the agent's revision factors multiply), `settings` (the training arguments),
`network` (NetworkSpec.as_dict(): obs_dim, act_dim, hidden, activation), `observation_space`,
`action_space`, `episode_returns`, `evaluation` (success_rate, mean_force_n, ...), and optional
`method`, `sources`, `similarity`, `timing`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from app.learning.networks import Actor, Critic, NetworkSpec

FORMAT = "refit-agent/1"
ACTOR_FILE = "actor.safetensors"
CRITIC_FILE = "critic.safetensors"
RECORD_FILE = "agent.json"


@dataclass
class Agent:
    """A trained MHCC agent: its actor (the policy), critic and record."""

    actor: Actor
    critic: Critic
    record: dict[str, Any] = field(default_factory=dict)

    @property
    def spec(self) -> NetworkSpec:
        return self.actor.spec

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action for one observation (numpy in, numpy out)."""
        with torch.no_grad():
            return self.actor(torch.as_tensor(np.asarray(obs, np.float32))[None])[0].numpy()


def save_agent(directory: str | Path, actor: Actor, critic: Critic, record: dict[str, Any]) -> Path:
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().cpu().contiguous() for k, v in actor.state_dict().items()}, str(d / ACTOR_FILE))
    save_file({k: v.detach().cpu().contiguous() for k, v in critic.state_dict().items()}, str(d / CRITIC_FILE))
    full = {"format": FORMAT, "network": actor.spec.as_dict(), **record}
    (d / RECORD_FILE).write_text(json.dumps(full, indent=2))
    return d


def load_agent(directory: str | Path) -> Agent:
    """Load a saved agent; raises ValueError naming the missing or malformed part."""
    d = Path(directory)
    for name in (ACTOR_FILE, CRITIC_FILE, RECORD_FILE):
        if not (d / name).is_file():
            raise ValueError(f"agent {d}: missing {name}")
    try:
        record = json.loads((d / RECORD_FILE).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"agent {d}: {RECORD_FILE} is not valid JSON ({exc.msg})") from exc
    if record.get("format") != FORMAT:
        raise ValueError(f"agent {d}: format must be {FORMAT!r}, got {record.get('format')!r}")
    spec = NetworkSpec.from_dict(record["network"])
    actor, critic = Actor(spec), Critic(spec)
    try:
        actor.load_state_dict(load_file(str(d / ACTOR_FILE)))
        critic.load_state_dict(load_file(str(d / CRITIC_FILE)))
    except (RuntimeError, KeyError) as exc:
        raise ValueError(f"agent {d}: weights do not match network {spec.as_dict()['actor']}: {exc}") from exc
    actor.eval()
    critic.eval()
    return Agent(actor=actor, critic=critic, record=record)
