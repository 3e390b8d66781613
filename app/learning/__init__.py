"""DDPG source agents, dimensional similarity (Algorithm 1) and WDPD transfer (paper section 3.3).

Public API: `load_agent(dir) -> Agent` (with `.actor`, an `Actor` nn.Module: obs 12 -> hidden ->
6, tanh), `save_agent`, `DDPGConfig` / `train`, `SimilarityConfig` / `evaluate_similarity` /
`SimilarityResult`, `TransferConfig` / `transfer`, `METHODS`, `evaluate_policy`,
`train_source` / `transfer_to` (object to saved agent directory).

The names are imported on first use (PEP 562): importing a submodule that needs no network, such as
`app.learning.evaluation` in a constant-gain evaluation or schedule-search process, does not import
torch (about 2.5 s of CPU in every such process).
"""

from importlib import import_module
from typing import Any

_WHERE = {
    "Agent": "agent", "load_agent": "agent", "save_agent": "agent",
    "DDPGConfig": "ddpg", "TrainResult": "ddpg", "train": "ddpg",
    "episodes_to_threshold": "evaluation", "evaluate_policy": "evaluation",
    "Actor": "networks", "Critic": "networks", "NetworkSpec": "networks",
    "SimilarityConfig": "similarity", "SimilarityResult": "similarity", "evaluate_similarity": "similarity",
    "METHODS": "wdpd", "TransferConfig": "wdpd", "transfer": "wdpd",
}

__all__ = list(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'app.learning' has no attribute {name!r}")
    value = getattr(import_module(f"app.learning.{_WHERE[name]}"), name)
    globals()[name] = value
    return value
