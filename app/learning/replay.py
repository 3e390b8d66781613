"""A fixed-size transition buffer stored as numpy arrays, so a checkpoint can save it as safetensors.

Hand-written rather than SB3's ReplayBuffer: SB3's buffer only serialises through pickle, and a
checkpoint here must be plain tensors (the house rule: untrusted input never reaches pickle).
"""

from __future__ import annotations

import numpy as np
import torch


class ReplayBuffer:
    """Ring buffer of (obs, action, reward, next_obs, terminal) transitions."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, act_dim), np.float32)
        self.rewards = np.zeros((capacity,), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.terminals = np.zeros((capacity,), np.float32)
        self.pos = 0
        self.size = 0

    def add(self, obs, action, reward: float, next_obs, terminal: bool) -> None:
        i = self.pos
        self.obs[i] = obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.next_obs[i] = next_obs
        self.terminals[i] = float(terminal)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, gen: torch.Generator, device: torch.device) -> tuple[torch.Tensor, ...]:
        idx = torch.randint(0, self.size, (batch_size,), generator=gen).numpy()
        return tuple(
            torch.as_tensor(a[idx], device=device)
            for a in (self.obs, self.actions, self.rewards, self.next_obs, self.terminals)
        )

    def arrays(self) -> dict[str, np.ndarray]:
        """The filled part, for a checkpoint."""
        n = self.size
        return {
            "obs": self.obs[:n].copy(), "actions": self.actions[:n].copy(), "rewards": self.rewards[:n].copy(),
            "next_obs": self.next_obs[:n].copy(), "terminals": self.terminals[:n].copy(),
        }

    def restore(self, arrays: dict[str, np.ndarray], pos: int) -> None:
        n = len(arrays["rewards"])
        for name in ("obs", "actions", "rewards", "next_obs", "terminals"):
            getattr(self, name)[:n] = arrays[name]
        self.size = n
        self.pos = int(pos)
