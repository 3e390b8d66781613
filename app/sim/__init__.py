"""MuJoCo peg-in-hole simulation: scene builder, plant, Gymnasium environment, probes, tuner.

Importing this package registers the environment `refit/PegInHole-v0` with Gymnasium.
"""

from __future__ import annotations

import gymnasium as gym

from app.sim.env import ENV_ID, EnvConfig, PegInHoleEnv, default_gains
from app.sim.scene import SceneConfig, SceneError, build_scene

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="app.sim.env:PegInHoleEnv")

__all__ = ["ENV_ID", "EnvConfig", "PegInHoleEnv", "SceneConfig", "SceneError", "build_scene", "default_gains"]
