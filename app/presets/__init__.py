"""The paper's objects (Table 1) as presets: `load_group`, `preset`, `tuned_reference`."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from typing import Any

from app.control.etcl import Gains, Reference
from app.control.geometry import Assembly, parse_assembly_object

GROUPS = ("A", "B")


@dataclass(frozen=True)
class Preset:
    group: str
    label: int
    assembly: Assembly
    shape_status: str  # "known" or "guess"
    why: str
    table1: dict[str, Any]
    tuned_gains: Gains | None  # Table 1's tuned gains (cuboids only)

    @property
    def name(self) -> str:
        return self.assembly.name


@lru_cache(maxsize=1)
def _raw() -> dict[str, Any]:
    return json.loads(resources.files("app.presets").joinpath("paper_objects.json").read_text())


def load_group(group: str) -> list[Preset]:
    if group not in GROUPS:
        raise ValueError(f"group: must be one of {', '.join(GROUPS)}, got {group!r}")
    out = []
    for entry in _raw()["groups"][group]["objects"]:
        out.append(
            Preset(
                group=group,
                label=entry["label"],
                assembly=parse_assembly_object(entry["object"]),
                shape_status=entry["shape"],
                why=entry["why"],
                table1=entry["table1"],
                tuned_gains=Gains.from_dict(entry["gains"]) if "gains" in entry else None,
            )
        )
    return out


def all_presets() -> list[Preset]:
    return [p for g in GROUPS for p in load_group(g)]


def preset(group: str, label: int) -> Preset:
    for p in load_group(group):
        if p.label == label:
            return p
    raise KeyError(f"label: group {group} has no object {label}")


def by_name(name: str) -> Preset:
    for p in all_presets():
        if p.name == name:
            return p
    raise KeyError(f"no preset object named {name!r}")


def tuned_label(group: str) -> int:
    return _raw()["groups"][group]["tuned_label"]


def target_label(group: str) -> int:
    return _raw()["groups"][group]["target_label"]


def tuned_reference(group: str) -> Reference:
    """The group's cuboid with Table 1's manually tuned gains (the paper's robot's)."""
    p = preset(group, tuned_label(group))
    assert p.tuned_gains is not None
    return Reference(assembly=p.assembly, gains=p.tuned_gains)


#: where the base gains of the simulated task come from (docs/method.md, "Step 8"):
#: "insertion" - the group's cuboid tuned on the whole insertion in this simulation (the paper's
#: definition of K: the largest gains that keep the entire insertion stable, end stage included);
#: "table1" - Table 1's gains, measured on the paper's robot (the default before step 8)
BASE_GAINS = ("insertion", "table1")
INSERTION_GAINS_FILE = "insertion_gains.json"


@lru_cache(maxsize=1)
def insertion_gains() -> dict[str, Any]:
    """The shipped whole-insertion tuning of each group's cuboid (`refit sim tune-references`)."""
    return json.loads(resources.files("app.presets").joinpath(INSERTION_GAINS_FILE).read_text())


def recorded_insertion_tuning(assembly: Assembly) -> tuple[str, Gains] | None:
    """(group, gains) of the shipped whole-insertion tuning when `assembly` is a group's tuned cuboid
    (its geometry and material; the name may differ) and today's default environment and tuner
    settings are the ones it was recorded with; else None. `tune_insertion` runs seeded starts, so
    it would find these gains again (tests/sim/test_sim_cli.py reruns it on A3): `refit train --gains
    tuned` on a shipped cuboid reads them instead of spending a tuning (about 20 s of CPU) on them."""
    from app.sim.env import EnvConfig
    from app.sim.tuner import InsertionTunerConfig

    shipped = insertion_gains()
    if shipped["environment"] != EnvConfig().to_dict() or shipped["tuner"] != InsertionTunerConfig().to_dict():
        return None
    def unnamed(a: Assembly) -> dict[str, Any]:
        return {k: v for k, v in a.to_dict().items() if k != "name"}

    for group in GROUPS:
        ref = base_reference(group)  # the group's cuboid with exactly these shipped gains
        if unnamed(assembly) == unnamed(ref.assembly):
            return group, ref.gains
    return None


def base_reference(group: str, base: str = "insertion") -> Reference:
    """The group's cuboid with the base gains of the simulated task (`BASE_GAINS`)."""
    if base not in BASE_GAINS:
        raise ValueError(f"base: must be one of {', '.join(BASE_GAINS)}, got {base!r}")
    if base == "table1":
        return tuned_reference(group)
    p = preset(group, tuned_label(group))
    return Reference(assembly=p.assembly, gains=Gains.from_dict(insertion_gains()["groups"][group]["gains"]))
