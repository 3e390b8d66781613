"""Resumable training checkpoints: tensors in safetensors, everything else in JSON (no pickle).

A checkpoint directory holds `tensors.safetensors` (actor, critic, their targets, the Adam states,
the torch RNG state and the replay buffer) and `state.json` (episode counter, per-episode returns,
the numpy RNG state, the optimisers' hyper-parameters and whatever the caller adds). It is written
to a temporary directory and renamed into place, so a job killed while saving keeps the previous one.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.numpy import load_file as load_np
from safetensors.numpy import save_file as save_np

TENSORS = "tensors.safetensors"
STATE = "state.json"


def exists(directory: str | Path) -> bool:
    d = Path(directory)
    return (d / TENSORS).is_file() and (d / STATE).is_file()


def optimizer_arrays(opt: torch.optim.Optimizer, prefix: str) -> tuple[dict[str, np.ndarray], list[dict]]:
    """Flatten an optimiser's state into named arrays plus its JSON-able parameter groups."""
    sd = opt.state_dict()
    arrays = {}
    for idx, st in sd["state"].items():
        for key, value in st.items():
            arrays[f"{prefix}.{idx}.{key}"] = torch.as_tensor(value).detach().cpu().numpy()
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in sd["param_groups"]]
    return arrays, groups


def restore_optimizer(opt: torch.optim.Optimizer, prefix: str, arrays: dict[str, np.ndarray], groups: list[dict]) -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, value in arrays.items():
        if not name.startswith(prefix + "."):
            continue
        _, idx, key = name.split(".", 2)
        state.setdefault(int(idx), {})[key] = torch.from_numpy(value.copy())
    opt.load_state_dict({"state": state, "param_groups": groups})


def module_arrays(module: torch.nn.Module, prefix: str) -> dict[str, np.ndarray]:
    return {f"{prefix}.{k}": v.detach().cpu().numpy() for k, v in module.state_dict().items()}


def restore_module(module: torch.nn.Module, prefix: str, arrays: dict[str, np.ndarray]) -> None:
    sd = {k[len(prefix) + 1:]: torch.from_numpy(v.copy()) for k, v in arrays.items() if k.startswith(prefix + ".")}
    module.load_state_dict(sd)


def save(directory: str | Path, arrays: dict[str, np.ndarray], state: dict[str, Any]) -> None:
    """Write a checkpoint atomically (previous one kept until the new one is complete)."""
    d = Path(directory)
    d.parent.mkdir(parents=True, exist_ok=True)
    tmp = d.with_name(d.name + ".saving")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    save_np({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(tmp / TENSORS))
    (tmp / STATE).write_text(json.dumps(state))
    old = d.with_name(d.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if d.exists():
        os.replace(d, old)
    os.replace(tmp, d)
    shutil.rmtree(old, ignore_errors=True)


def load(directory: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    d = Path(directory)
    return load_np(str(d / TENSORS)), json.loads((d / STATE).read_text())
