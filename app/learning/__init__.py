"""DDPG source agents, dimensional similarity (Algorithm 1) and WDPD transfer (paper section 3.3).

Public API: `load_agent(dir) -> Agent` (with `.actor`, an `Actor` nn.Module: obs 12 -> hidden ->
6, tanh), `save_agent`, `DDPGConfig` / `train`, `SimilarityConfig` / `evaluate_similarity` /
`SimilarityResult`, `TransferConfig` / `transfer`, `METHODS`, `evaluate_policy`,
`train_source` / `transfer_to` (object to saved agent directory). Torch is imported on use.
"""

from app.learning.agent import Agent, load_agent, save_agent
from app.learning.ddpg import DDPGConfig, TrainResult, train
from app.learning.evaluation import episodes_to_threshold, evaluate_policy
from app.learning.networks import Actor, Critic, NetworkSpec
from app.learning.similarity import SimilarityConfig, SimilarityResult, evaluate_similarity
from app.learning.wdpd import METHODS, TransferConfig, transfer

__all__ = [
    "Agent", "load_agent", "save_agent", "DDPGConfig", "TrainResult", "train", "episodes_to_threshold",
    "evaluate_policy", "Actor", "Critic", "NetworkSpec", "SimilarityConfig", "SimilarityResult",
    "evaluate_similarity", "METHODS", "TransferConfig", "transfer",
]
