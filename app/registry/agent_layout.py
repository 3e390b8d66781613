"""The layout of a controller's agent (its actor and critic MLPs), derived from the safetensors headers.

An agent's network is what its weights say, never what a client declares: the API reads the layout
from the uploaded files' headers (tensor names, dtypes and shapes; no tensor is read) at POST time,
refuses one outside the bounds below or one that contradicts a declared `metrics.network`, and stores
the derived layout; the worker derives it again from the stored weights and compares it with the
stored record before it builds a network. So a network's size is bounded by bytes that were uploaded
and checked, not by a number in `metrics` (issue 20: `hidden: [9000, 9000]` beside tiny weights grew
a worker by 630 MB before the weights failed to load).

The layout is that of app/learning/networks.py (kept torch-free here because the API imports it):
the actor is an `nn.Sequential` of Linear layers at even indices (`0.weight`, `0.bias`, `2.weight`,
...) from the observation (12) through the hidden widths to the action (6); the critic is the same
under `net.` from observation + action (18) to one value, with the actor's hidden widths.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Any, BinaryIO

from app.control.geometry import FieldError

OBS_DIM = 12
"""The environment's observation size (TCP pose and wrench)."""
ACT_DIM = 6
"""The action size: one revision factor per compliance gain."""
MAX_HIDDEN_LAYERS = 4
MAX_WIDTH = 1024
#: Actor and critic together: 4 MiB as float32, about 100x the seed agents (64-64: 10,823), room for
#: DDPG's classic 400-300 (255k) or one 1024-wide layer; a job may take 64 sources, so their teachers
#: stay within 256 MiB of a worker's memory.
MAX_PARAMETERS = 1 << 20
#: A header of the largest layout allowed is under 1.5 kB; this leaves room for `__metadata__`.
MAX_HEADER_BYTES = 64 << 10
ACTIVATIONS = ("relu", "tanh", "elu")
"""Hidden activations app/learning/networks.py builds (the weights do not say which; `relu` by default)."""
FLOAT_DTYPES = ("F16", "BF16", "F32", "F64")
DECLARABLE = ("obs_dim", "act_dim", "hidden", "activation", "actor", "critic")
"""Keys a client may give in `metrics.network` (those of NetworkSpec.as_dict(), as agent.json holds them)."""

_LINEAR = re.compile(r"^(\d+)\.(weight|bias)$")


class LayoutError(ValueError):
    """An agent whose files are not an actor and critic of the documented layout, within the bounds."""

    def __init__(self, errors: list[FieldError]):
        self.errors = errors
        super().__init__("; ".join(str(e) for e in errors))


@dataclass(frozen=True)
class Layout:
    """The architecture shared by actor and critic (what NetworkSpec holds)."""

    hidden: tuple[int, ...]
    activation: str = "relu"
    obs_dim: int = OBS_DIM
    act_dim: int = ACT_DIM

    def parameters(self) -> int:
        """Weights and biases of actor and critic together."""
        return _parameters([self.obs_dim, *self.hidden, self.act_dim]) + _parameters([self.obs_dim + self.act_dim, *self.hidden, 1])

    def as_dict(self) -> dict[str, Any]:
        """The record stored as `metrics.network` (the keys and texts of NetworkSpec.as_dict())."""
        hidden = tuple(self.hidden)
        return {
            "obs_dim": self.obs_dim, "act_dim": self.act_dim, "hidden": list(hidden), "activation": self.activation,
            "actor": f"obs {self.obs_dim} -> {hidden} {self.activation} -> {self.act_dim} tanh",
            "critic": f"obs+act {self.obs_dim + self.act_dim} -> {hidden} {self.activation} -> 1",
        }


def _parameters(sizes: list[int]) -> int:
    return sum(sizes[i] * sizes[i + 1] + sizes[i + 1] for i in range(len(sizes) - 1))


def hidden_error(hidden: Any) -> str | None:
    """Why `hidden` is not an allowed list of hidden widths, or None."""
    if not isinstance(hidden, list) or not all(isinstance(h, int) and not isinstance(h, bool) for h in hidden):
        return "must be a list of integers (the hidden layers' widths)"
    if not 1 <= len(hidden) <= MAX_HIDDEN_LAYERS or not all(1 <= h <= MAX_WIDTH for h in hidden):
        return f"at most {MAX_HIDDEN_LAYERS} hidden layers of 1 to {MAX_WIDTH} units, got {_short(hidden)}"
    if (n := Layout(tuple(hidden)).parameters()) > MAX_PARAMETERS:
        return f"{_short(hidden)} has {n:,} parameters in actor and critic; at most {MAX_PARAMETERS:,} are accepted"
    return None


def _short(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 80 else text[:77] + "..."


def read_header(stream: BinaryIO) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Tensor name -> (dtype, shape) from a safetensors file's header, reading at most
    8 + MAX_HEADER_BYTES bytes from the stream's position (no tensor data). ValueError if unreadable."""
    prefix = stream.read(8)
    if len(prefix) < 8:
        raise ValueError("not a safetensors file (shorter than its 8-byte header length)")
    n = int.from_bytes(prefix, "little")
    if n > MAX_HEADER_BYTES:
        raise ValueError(f"safetensors header of {n} bytes; an agent's is at most {MAX_HEADER_BYTES}")
    raw = stream.read(n)
    if len(raw) < n:
        raise ValueError("not a safetensors file (its header is cut short)")
    try:
        header = json.loads(raw)
    except (ValueError, RecursionError) as exc:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise ValueError(f"not a safetensors file (its header is not JSON: {exc})") from None
    if not isinstance(header, dict):
        raise ValueError("not a safetensors file (its header is not a JSON object)")
    tensors: dict[str, tuple[str, tuple[int, ...]]] = {}
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        shape = entry.get("shape") if isinstance(entry, dict) else None
        dtype = entry.get("dtype") if isinstance(entry, dict) else None
        if not isinstance(dtype, str) or not isinstance(shape, list) or not all(
                isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
            raise ValueError(f"not a safetensors file (tensor {_short(name)} has no dtype and shape)")
        tensors[name] = (dtype, tuple(shape))
    return tensors


def _chain(tensors: dict[str, tuple[str, tuple[int, ...]]], prefix: str, inputs: int, outputs: int) -> list[int]:
    """The hidden widths of a Sequential of Linear layers named `{prefix}{2k}.weight|bias`; ValueError naming what is off."""
    found: dict[int, set[str]] = {}
    for name, (dtype, _) in tensors.items():
        m = _LINEAR.match(name[len(prefix):]) if name.startswith(prefix) else None
        if m is None or int(m.group(1)) % 2:
            raise ValueError(f"unexpected tensor {_short(name)} (expected {prefix}0.weight, {prefix}0.bias, "
                             f"{prefix}2.weight, ...: Linear layers with an activation between them)")
        if dtype not in FLOAT_DTYPES:
            raise ValueError(f"tensor {name} is {dtype}; weights must be one of {', '.join(FLOAT_DTYPES)}")
        found.setdefault(int(m.group(1)), set()).add(m.group(2))
    layers = len(found)
    if not 2 <= layers <= MAX_HIDDEN_LAYERS + 1:
        raise ValueError(f"{layers} Linear layers; an agent has 1 to {MAX_HIDDEN_LAYERS} hidden layers (2 to {MAX_HIDDEN_LAYERS + 1} Linear layers)")
    if sorted(found) != list(range(0, 2 * layers, 2)) or any(parts != {"weight", "bias"} for parts in found.values()):
        raise ValueError(f"Linear layers must be {prefix}0, {prefix}2, ... each with weight and bias; got {_short(sorted(tensors))}")
    widths, fan_in = [], inputs
    for k in range(layers):
        w, b = tensors[f"{prefix}{2 * k}.weight"][1], tensors[f"{prefix}{2 * k}.bias"][1]
        last = k == layers - 1
        if len(w) != 2 or w[1] != fan_in or (last and w[0] != outputs) or b != w[:1]:
            want = f"[{outputs if last else 'width'}, {fan_in}]"
            raise ValueError(f"{prefix}{2 * k}.weight is {list(w)} with bias {list(b)}; expected {want} and a bias of its first size")
        if not last:
            if not 1 <= w[0] <= MAX_WIDTH:
                raise ValueError(f"hidden layer {k + 1} has {w[0]} units; at most {MAX_WIDTH} are accepted")
            widths.append(w[0])
        fan_in = w[0]
    return widths


def derive(actor: dict[str, tuple[str, tuple[int, ...]]], critic: dict[str, tuple[str, tuple[int, ...]]]) -> Layout:
    """The layout the two headers describe; LayoutError (fields `actor`, `critic`) if it is not an agent's or out of bounds."""
    errors: list[FieldError] = []
    widths: dict[str, list[int]] = {}
    for part, tensors, prefix, inputs, outputs in (("actor", actor, "", OBS_DIM, ACT_DIM),
                                                   ("critic", critic, "net.", OBS_DIM + ACT_DIM, 1)):
        try:
            widths[part] = _chain(tensors, prefix, inputs, outputs)
        except ValueError as exc:
            errors.append(FieldError(part, str(exc)))
    if not errors and widths["actor"] != widths["critic"]:
        errors.append(FieldError("critic", f"hidden widths {widths['critic']} differ from the actor's {widths['actor']}"))
    if not errors and (reason := hidden_error(widths["actor"])):
        errors.append(FieldError("actor", reason))
    if errors:
        raise LayoutError(errors)
    return Layout(tuple(widths["actor"]))


def declared_errors(declared: Any, field: str = "metrics.network") -> list[FieldError]:
    """What is wrong with a declared network on its own (type, keys, bounds), before any weights are seen."""
    if not isinstance(declared, dict):
        return [FieldError(field, "must be an object (obs_dim, act_dim, hidden, activation)")]
    errors = [FieldError(f"{field}.{key}", "unknown field") for key in declared if key not in DECLARABLE]
    if "hidden" in declared and (reason := hidden_error(declared["hidden"])):
        errors.append(FieldError(f"{field}.hidden", reason))
    if declared.get("activation", "relu") not in ACTIVATIONS:
        errors.append(FieldError(f"{field}.activation", f"must be one of {', '.join(ACTIVATIONS)}"))
    return errors


def reconcile(declared: Any, derived: Layout, field: str = "metrics.network") -> Layout:
    """The derived layout with the declared activation; LayoutError naming each declared key that
    contradicts the weights (or is malformed). `declared` None: the weights' layout with relu."""
    if declared is None:
        return derived
    errors = declared_errors(declared, field)
    if errors:
        raise LayoutError(errors)
    layout = Layout(derived.hidden, declared.get("activation", "relu"))
    truth = layout.as_dict()
    mismatched = [FieldError(f"{field}.{key}", f"{_short(value)} does not match the uploaded weights ({_short(truth[key])})")
                  for key, value in declared.items() if value != truth[key]]
    if mismatched:
        raise LayoutError(mismatched)
    return layout
