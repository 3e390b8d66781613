"""Environment factories: the MuJoCo peg-in-hole env of app.sim for a given object and gains."""

from __future__ import annotations

from typing import Any, Callable

import gymnasium as gym

from app.control.etcl import Gains

ENV_ID = "refit/PegInHole-v0"


def peg_in_hole(assembly_object: Any, gains: Gains | dict | None = None, config: Any = None,
                safety: Any = None) -> Callable[[], gym.Env]:
    """A factory for `refit/PegInHole-v0` (imports app.sim lazily, which registers it); `safety`: the step-17
    supervisor and tare (`app.control.supervisor.SafetyConfig` or its dict), None: none."""
    import app.sim  # noqa: F401  (registers the env id)

    def make() -> gym.Env:
        kwargs: dict[str, Any] = {"assembly_object": assembly_object, "gains": gains}
        if config is not None:
            kwargs["config"] = config
        if safety is not None:
            kwargs["safety"] = safety
        return gym.make(ENV_ID, **kwargs)

    return make


def tuned_gains(assembly, on_recorded: Callable[[str], None] | None = None) -> Gains:
    """Source gains tuned for the object itself on the whole insertion (step 8's tuner: the largest
    gains that keep the entire insertion stable, the paper's definition of K). A group's shipped
    cuboid in today's environment gets its recorded tuning (`app.presets.recorded_insertion_tuning`:
    the same gains the tuner finds), and `on_recorded(group)` is told so."""
    from app.presets import recorded_insertion_tuning
    from app.sim.tuner import tune_insertion

    recorded = recorded_insertion_tuning(assembly)
    if recorded is not None:
        if on_recorded is not None:
            on_recorded(recorded[0])
        return recorded[1]
    return tune_insertion(assembly).gains


def etcl_gains(group: str, label: int) -> Gains:
    """The gains the env uses for a preset by default: `env.unwrapped.gains` when the env exposes
    them, else ETCL from the group's cuboid with the base gains (step 8)."""
    from app.control.etcl import reconfigure
    from app.presets import base_reference, preset

    assembly = preset(group, label).assembly
    env = peg_in_hole(assembly.spec.model_dump(mode="json"), None)()
    gains = getattr(env.unwrapped, "gains", None)
    env.close()
    if isinstance(gains, Gains):
        return gains
    if isinstance(gains, dict):
        return Gains.from_dict(gains)
    return reconfigure(assembly, [base_reference(group)]).gains


def agent_domain(record: dict, env_maker: Callable[[Any, Any], Callable[[], gym.Env]] | None = None
                 ) -> Callable[[], gym.Env] | None:
    """The factory of the domain an agent was trained in (its record's object and gains), for
    Algorithm 1's source-domain graphs; None when the record does not name an object.
    `env_maker(assembly, gains)` replaces the MuJoCo env (runs.EnvMaker)."""
    obj = record.get("object")
    if not obj:
        return None
    gains = Gains.from_dict(record["gains"]) if record.get("gains") else None
    if env_maker is None:
        return peg_in_hole(obj, gains)
    from app.control.geometry import load_assembly_object

    return env_maker(load_assembly_object(obj), gains)
