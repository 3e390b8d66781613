"""Seeding in one place: every random stream of a training run derives from its seed here.

torch is imported only by the functions that return its objects: the seed functions are used by
constant-gain and schedule episodes in processes that never build a network (app.learning's lazy
names, same reason).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch


def episode_seed(seed: int, episode: int) -> int:
    """The env reset seed of episode `episode` of a run seeded `seed`.

    Each episode is reset with its own seed, so a resumed run needs no environment RNG state and
    episode k starts from the same initial error whatever happened before it.
    """
    return (int(seed) * 1_000_003 + int(episode)) % (2**31 - 1)


def evaluation_seed(start: int) -> int:
    """Reset seed of evaluation start `start` (disjoint from the training seeds in practice)."""
    return 2_000_000_000 - int(start)


def search_seed(start: int) -> int:
    """Reset seed of start `start` of a schedule search or constant scan (step 14): a range of its own,
    below the evaluation's (2e9 - k) and above the training seeds of any practical seed."""
    return 1_500_000_000 + int(start)


def make_generators(seed: int) -> tuple[np.random.Generator, torch.Generator]:
    """The exploration noise generator and the torch generator (network init, minibatch sampling)."""
    import torch

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xD06]))
    tgen = torch.Generator().manual_seed(int(seed))
    return rng, tgen


def pick_device(device: str) -> torch.device:
    """`cpu` (default), `cuda` (fails clearly when absent) or `auto` (CUDA when present)."""
    import torch

    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("device: cuda was asked for but no CUDA device is present")
    if device not in ("cpu",) and not device.startswith("cuda"):
        raise ValueError(f"device: must be cpu, cuda[:N] or auto, got {device!r}")
    return torch.device(device)
