"""A small deterministic env with the peg-in-hole env's interface, for testing the learning maths.

12-d observation [p, F] with F = stiffness o p, 6-d action of revision factors: each step
p <- p - gain o (1 + a) o F + coupling, so action j acts mostly on state components j and j + 6,
and `coupling` mixes x into beta (like a tilt-lateral coupling). Reward -||F||. Not the product's
environment: a fixture whose answers are known.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class ToyCompliance(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, stiffness=None, gain: float = 0.3, coupling: float = 0.2, max_steps: int = 40):
        self.stiffness = np.ones(6) if stiffness is None else np.asarray(stiffness, float)
        self.gain, self.coupling, self.max_steps = gain, coupling, max_steps
        self.observation_space = gym.spaces.Box(-10, 10, (12,), np.float32)
        self.action_space = gym.spaces.Box(-1, 1, (6,), np.float32)
        self.p = np.zeros(6)
        self.t = 0

    def _obs(self):
        return np.concatenate([self.p, self.stiffness * self.p]).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.p = self.np_random.uniform(-1, 1, 6)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        a = np.clip(np.asarray(action, float), -1, 1)
        f = self.stiffness * self.p
        self.p = self.p - self.gain * (1 + a) * f
        self.p[4] += self.coupling * a[0] * self.p[0]
        self.t += 1
        f = self.stiffness * self.p
        reward = -float(np.linalg.norm(f))
        success = bool(np.linalg.norm(self.p) < 0.05)
        info = {"p": self.p.copy(), "success": success, "contact_wrench": f.copy()}
        return self._obs(), reward, success, self.t >= self.max_steps, info

    def get_state(self):
        return (self.p.copy(), self.t)

    def set_state(self, snapshot):
        self.p, self.t = snapshot[0].copy(), snapshot[1]
