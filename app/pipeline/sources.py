"""Reading the registry into the domain objects a stage works with (objects, gains, agents)."""

from __future__ import annotations

import io
from dataclasses import dataclass

from app.control.etcl import Gains
from app.control.geometry import Assembly, parse_assembly_object
from app.registry.agent_layout import Layout, derive, read_header, reconcile
from app.registry.db import Database
from app.registry.models import AssemblyObjectRow, Controller
from app.registry.store import ArtefactStore


class PipelineInputError(ValueError):
    """The job refers to something that is missing or unusable; the job fails with this message."""


@dataclass
class SourceController:
    id: int
    name: str
    assembly: Assembly
    gains: Gains
    actor_digest: str | None
    critic_digest: str | None
    network: dict | None
    #: the source's own searched gain schedule and its search record (stable limit, beats its constant)
    schedule: dict | None = None
    schedule_search: dict | None = None


def load_object(db: Database, object_id: int) -> Assembly:
    with db.session() as s:
        row = s.get(AssemblyObjectRow, object_id)
        if row is None:
            raise PipelineInputError(f"target_object_id: object {object_id} no longer exists")
        return parse_assembly_object(row.geometry)


def load_controller(db: Database, controller_id: int) -> SourceController:
    with db.session() as s:
        c = s.get(Controller, controller_id)
        if c is None:
            raise PipelineInputError(f"source_controller_ids: controller {controller_id} no longer exists")
        obj = s.get(AssemblyObjectRow, c.object_id)
        assert obj is not None  # RESTRICT foreign key
        return SourceController(
            id=c.id,
            name=c.name or obj.name,
            assembly=parse_assembly_object(obj.geometry),
            gains=Gains.from_dict(c.gains),
            actor_digest=c.actor_digest,
            critic_digest=c.critic_digest,
            network=(c.metrics or {}).get("network"),
            schedule=(c.metrics or {}).get("schedule"),
            schedule_search=(c.metrics or {}).get("schedule_search"),
        )


def stored_layout(src: SourceController, actor: bytes, critic: bytes) -> Layout:
    """The network to build for a stored agent: the layout its weights' headers describe, within the
    bounds, agreeing with the stored record (`metrics.network`, validated when it was stored). Checked
    before any network is built, so no record (one stored before the API checked, or edited in the
    database) can size a network beyond the weights that are there."""
    try:
        derived = derive(read_header(io.BytesIO(actor)), read_header(io.BytesIO(critic)))
        return reconcile(src.network, derived)
    except ValueError as exc:  # a LayoutError, or a header that does not parse
        raise PipelineInputError(f"agent of controller {src.id} ({src.name}): {exc}") from None


def load_agent_from_store(store: ArtefactStore, src: SourceController):
    """The source's trained agent as an `app.learning.agent.Agent` (weights read and digest-checked)."""
    from safetensors.torch import load as load_safetensors  # torch: here, not in the API that imports this module

    from app.learning.agent import Agent
    from app.learning.networks import Actor, Critic, NetworkSpec

    if not (src.actor_digest and src.critic_digest):
        raise PipelineInputError(f"source_controller_ids: controller {src.id} ({src.name}) has no trained agent")
    actor_bytes, critic_bytes = store.get(src.actor_digest), store.get(src.critic_digest)
    layout = stored_layout(src, actor_bytes, critic_bytes)
    actor_state, critic_state = load_safetensors(actor_bytes), load_safetensors(critic_bytes)
    spec = NetworkSpec(obs_dim=layout.obs_dim, act_dim=layout.act_dim, hidden=layout.hidden, activation=layout.activation)
    actor, critic = Actor(spec), Critic(spec)
    try:
        actor.load_state_dict(actor_state)
        critic.load_state_dict(critic_state)
    except RuntimeError as exc:
        raise PipelineInputError(f"agent of controller {src.id}: weights do not fit {spec.as_dict()['actor']}") from exc
    actor.eval()
    critic.eval()
    return Agent(actor=actor, critic=critic, record={"object": src.assembly.to_dict(), "gains": src.gains.as_dict()})

