"""The bundle manifest's schema: every field that the runtime, `refit artefact inspect` and `run` read,
checked before any of them reads it (issue 31, item 7).

This module ships inside the bundle (`refit_runtime/manifest.py`) with the runtime, which needs numpy
and onnxruntime only; so the schema is written with the standard library (a few small validators
composed into one tree) rather than pydantic or jsonschema. Every refusal is a `ManifestError` naming
the field by its dotted path (`controller.control_period_s`), as the API's 422s name theirs.

What the simulation alone reads (the object's geometry, the environment's configuration) is checked
further by `app.artefact.simulate.check_simulation`, which needs the rest of the package.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Callable
from typing import Any

from app.control.controller import DIMENSIONS, ControllerConfig
from app.control.schedule import GainSchedule, ScheduleError
from app.control.supervisor import SupervisorConfig, SupervisorError, TareConfig

FORMAT = "refit-controller-bundle"
FORMAT_VERSION = 1
POLICY_ONNX = "policy.onnx"
#: A manifest nested deeper than this is refused (the deepest one built, a union of polygons inside
#: `object`, is about 8 levels).
MAX_MANIFEST_DEPTH = 32
#: The manifest's own size bound (a manifest of a large polygon with its lineage is a few hundred kB).
MAX_MANIFEST_BYTES = 4 << 20
POLICY_KINDS = ("learned", "schedule", "constant")
_HEX64 = re.compile(r"[0-9a-f]{64}")
#: What a member's name may be made of: relative POSIX paths of plain names (no `..`, no drive letter,
#: no backslash, no control character), so that no unzip tool writes a member outside its folder.
_NAME_PART = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]*")

Check = Callable[[Any, str], None]


class ManifestError(ValueError):
    """A manifest that does not have the bundle format's shape; `field` is the dotted path."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"{field or '(manifest)'}: {reason}")
        self.field, self.reason = field, reason


def member_name_problem(name: str) -> str | None:
    """Why `name` is not acceptable as a bundle member's name, or None."""
    if not name or len(name) > 255:
        return "must be 1 to 255 characters"
    if name.startswith("/") or "\\" in name or ":" in name:
        return "must be a relative path (no leading /, backslash or drive letter)"
    parts = name.split("/")
    if any(p in ("", ".", "..") for p in parts):
        return "must not have empty, . or .. parts"
    if not all(_NAME_PART.fullmatch(p) for p in parts):
        return "may hold letters, digits and _ . + - only"
    return None


def parse(raw: bytes) -> dict[str, Any]:
    """manifest.json's bytes as a checked dict (size, JSON, depth, shape, then `check`)."""
    if len(raw) > MAX_MANIFEST_BYTES:
        raise ManifestError("", f"{len(raw):,} bytes; a manifest has at most {MAX_MANIFEST_BYTES:,}")
    try:
        manifest = json.loads(raw)
    except RecursionError:  # the C parser stops at the interpreter's recursion limit (about 1,000)
        raise ManifestError("", f"nested deeper than {MAX_MANIFEST_DEPTH} levels") from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, an integer of over 4,300 digits
        raise ManifestError("", f"not valid JSON ({exc})") from None
    if _depth_exceeds(manifest, MAX_MANIFEST_DEPTH):
        raise ManifestError("", f"nested deeper than {MAX_MANIFEST_DEPTH} levels")
    check(manifest)
    return manifest


def _depth_exceeds(value: Any, limit: int) -> bool:
    """Whether arrays and objects nest deeper than `limit` (iterative: no recursion on hostile input)."""
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) else None
        if children is None:
            continue
        if depth > limit:
            return True
        stack.extend((child, depth + 1) for child in children)
    return False


# validators: each takes (value, dotted path) and raises ManifestError -----------------------------


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _number(*, positive: bool = False, at_least: float | None = None) -> Check:
    def check(v: Any, where: str) -> None:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ManifestError(where, f"must be a finite number, got {_shown(v)}")
        if positive and not v > 0:
            raise ManifestError(where, f"must be positive, got {v!r}")
        if at_least is not None and v < at_least:
            raise ManifestError(where, f"must be at least {at_least:g}, got {v!r}")
    return check


def _of_type(kind: type, what: str) -> Check:
    def check(v: Any, where: str) -> None:
        if not isinstance(v, kind) or (kind is int and isinstance(v, bool)):
            raise ManifestError(where, f"must be {what}, got {_shown(v)}")
    return check


def _one_of(*values: Any) -> Check:
    def check(v: Any, where: str) -> None:
        if v not in values or isinstance(v, bool) != isinstance(values[0], bool):
            raise ManifestError(where, f"must be {' or '.join(repr(x) for x in values)}, got {_shown(v)}")
    return check


def _list(item: Check, length: int | None = None) -> Check:
    def check(v: Any, where: str) -> None:
        if not isinstance(v, list) or (length is not None and len(v) != length):
            raise ManifestError(where, f"must be a list of {length or 'any number of'} items, got {_shown(v)}")
        for i, x in enumerate(v):
            item(x, f"{where}[{i}]")
    return check


def _object(fields: dict[str, Check] | None = None, *, required: tuple[str, ...] = (), values: Check | None = None,
            keys: Check | None = None, closed: bool = False, then: Callable[[dict, str], None] | None = None) -> Check:
    """A JSON object: `required` keys present; each key in `fields` checked by its validator, any other
    by `values` (or refused when `closed`); `keys` checks every key; `then` runs on the whole."""
    fields = fields or {}

    def check(v: Any, where: str) -> None:
        if not isinstance(v, dict):
            raise ManifestError(where, f"must be an object, got {_shown(v)}")
        for key in required:
            if key not in v:
                raise ManifestError(_join(where, key), "missing")
        for key, item in v.items():
            if keys is not None:
                keys(key, _join(where, key))
            spec = fields.get(key, values)
            if spec is None and closed:
                raise ManifestError(_join(where, key), "unknown field")
            if spec is not None:
                spec(item, _join(where, key))
        if then is not None:
            then(v, where)
    return check


def _optional(spec: Check) -> Check:
    def check(v: Any, where: str) -> None:
        if v is not None:
            spec(v, where)
    return check


def _shown(v: Any) -> str:
    """A value in a message: its JSON type for containers, a short repr otherwise."""
    if isinstance(v, (dict, list)):
        return "an object" if isinstance(v, dict) else "a list"
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _member_name(v: Any, where: str) -> None:
    problem = member_name_problem(v)
    if problem:
        raise ManifestError(where, f"{v!r} is not a member name: {problem}")


def _digest(v: Any, where: str) -> None:
    if not isinstance(v, str) or not _HEX64.fullmatch(v):
        raise ManifestError(where, f"must be a sha256 (64 lower-case hex digits), got {_shown(v)}")


def dataclass_schema(cls: type, *, construct: bool = True) -> Check:
    """The JSON form of a config dataclass (`ControllerConfig`, the environment's `EnvConfig`), each field
    checked by the type of its default (the dataclass is the schema: a field added there is checked
    here), unknown fields refused; with `construct`, then built with the class's `from_dict`, whose
    checks (a positive control period, ...) become ManifestErrors too."""
    fields: dict[str, Check] = {}
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        if isinstance(default, bool):
            fields[f.name] = _of_type(bool, "true or false")
        elif isinstance(default, int):
            fields[f.name] = _of_type(int, "an integer")
        elif isinstance(default, float):
            fields[f.name] = _number()
        elif isinstance(default, str):
            fields[f.name] = _of_type(str, "a string")
        elif isinstance(default, tuple):
            fields[f.name] = _list(_number(), len(default))
        elif dataclasses.is_dataclass(default):
            fields[f.name] = dataclass_schema(type(default), construct=False)

    def build(v: dict, where: str) -> None:
        try:
            cls.from_dict(v)
        except (TypeError, ValueError) as exc:
            raise ManifestError(where, str(exc)) from None

    return _object(fields, closed=True, then=build if construct else None)


def _policy_values(v: dict, where: str) -> None:
    if v["kind"] != "schedule":
        return
    if "schedule" not in v:
        raise ManifestError(_join(where, "schedule"), "missing (policy.kind is 'schedule')")
    try:
        GainSchedule.from_dict(v["schedule"])
    except ScheduleError as exc:
        raise ManifestError(_join(where, f"schedule.{exc.field}"), exc.reason) from None
    except (TypeError, ValueError) as exc:
        raise ManifestError(_join(where, "schedule"), str(exc)) from None


def _safety_block(cls: type) -> Check:
    """Step 17's `supervisor` / `tare` block: built with the class's `from_dict`, whose refusals name the
    field (`supervisor.chatter_threshold_n: must be positive`). Absent in older bundles: nothing to check."""
    def check(v: Any, where: str) -> None:
        try:
            cls.from_dict(v)
        except SupervisorError as exc:
            raise ManifestError(exc.field, exc.reason) from None
        except (TypeError, ValueError) as exc:
            raise ManifestError(where, str(exc)) from None
    return check


def _files_values(v: dict, where: str) -> None:
    if POLICY_ONNX not in v:
        raise ManifestError(_join(where, POLICY_ONNX), "missing (the runtime loads it)")


_SCHEMA: Check = _object(
    {
        "files": _object(keys=_member_name, values=_digest, then=_files_values),
        "object": _object({"name": _of_type(str, "a string")}, required=("name",)),
        "gains": _object({k: _number(positive=True) for k in DIMENSIONS}, required=DIMENSIONS, closed=True),
        "controller": dataclass_schema(ControllerConfig),
        "observation": _object({"divide_by": _list(_number(positive=True), 12)}, required=("divide_by",)),
        "policy": _object({"kind": _one_of(*POLICY_KINDS)}, required=("kind",), then=_policy_values),
        "environment": _object(),
        "lineage": _object(),
        "supervisor": _safety_block(SupervisorConfig),
        "tare": _safety_block(TareConfig),
        "evaluation": _optional(_object({
            "success_rate": _number(), "mean_force_n": _number(), "peak_force_n": _number(),
            "mean_return": _number(), "starts": _optional(_number(at_least=0)),
        })),
    },
    required=("files", "object", "gains", "controller", "observation", "policy", "environment", "lineage"),
)


def check(manifest: Any) -> None:
    """Raise ManifestError unless `manifest` has every field the runtime, inspect and run read, in shape.

    Format and version come first, so that a bundle of another format is named as such."""
    if not isinstance(manifest, dict):
        raise ManifestError("", f"must be a JSON object, got {_shown(manifest)}")
    if manifest.get("format") != FORMAT:
        raise ManifestError("format", f"{_shown(manifest.get('format'))} is not {FORMAT!r}")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION or isinstance(version, bool):
        raise ManifestError("format_version", f"{_shown(version)} is not supported (this runtime reads {FORMAT_VERSION})")
    _SCHEMA(manifest, "")
