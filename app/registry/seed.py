"""Register the shipped seed registry (models_store/seed) into a configured registry: `refit seed load`.

Objects for every preset, and a source controller (gains + trained agent in the store) for every
preset that is not its group's target, since the paper transfers the first four objects of a group
to the fifth. Idempotent: an object with the same name and geometry, and a controller of that
object with the same actor digest, are reused, so running it twice changes nothing.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.control.etcl import features
from app.control.geometry import parse_assembly_object
from app.registry.db import Database
from app.registry.models import Artefact, AssemblyObjectRow, Controller
from app.registry.store import ArtefactStore

SAFETENSORS = "application/vnd.safetensors"
#: Overrides where the seed registry is read from (a folder with manifest.json).
SEED_DIR_ENV = "REFIT_SEED_DIR"


def default_seed_root() -> Path:
    """Where `refit seed load` reads the seed registry: $REFIT_SEED_DIR, else the copy an installed wheel
    carries (app/registry/seed_data, put there by setup.py), else the checkout's models_store/seed."""
    if os.environ.get(SEED_DIR_ENV):
        return Path(os.environ[SEED_DIR_ENV])
    packaged = Path(str(resources.files("app.registry").joinpath("seed_data")))
    if (packaged / "manifest.json").is_file():
        return packaged
    from app.learning import seed_registry

    return Path(seed_registry.DEFAULT_ROOT)


def _object(s: Session, geometry: dict) -> tuple[AssemblyObjectRow, bool]:
    asm = parse_assembly_object(geometry)
    canonical = asm.to_dict()
    for row in s.scalars(select(AssemblyObjectRow).where(AssemblyObjectRow.name == asm.name)):
        if row.geometry == canonical:
            return row, False
    row = AssemblyObjectRow(name=asm.name, geometry=canonical, features=features(asm))
    s.add(row)
    s.flush()
    return row, True


def _artefact(s: Session, store: ArtefactStore, path: Path) -> str:
    with path.open("rb") as f:
        put = store.put(f)
    if s.get(Artefact, put.digest) is None:
        s.add(Artefact(digest=put.digest, size_bytes=put.size_bytes, media_type=SAFETENSORS))
    return put.digest


def source_schedule_metrics(record: dict) -> dict:
    """A source's own searched schedule (seed_registry.SCHEDULE_FILE) as controller metrics: `schedule`
    (the GainSchedule, checked as `POST /controllers` checks it) and `schedule_search` (its object's
    stable limit, which carries it to another object, and whether it beats its own best constant)."""
    from app.control.schedule import GainSchedule

    return {"schedule": GainSchedule.from_dict(record["schedule"]).to_dict(),
            "schedule_search": {"stable_limit": record["scan"]["stable_limit"], "best_scale": record["scan"]["best_scale"],
                                "vs_best_constant": record["vs_best_constant"],
                                "beats_best_constant": record["beats_best_constant"], "search": record["search"]}}


def register_seed(db: Database, store: ArtefactStore, root: str | Path | None = None) -> dict:
    """Verify the shipped manifest and register its objects and source controllers; returns counts."""
    import json

    from app.learning import seed_registry
    from app.learning.seed_registry import SCHEDULE_FILE
    from app.presets import target_label

    root = Path(root) if root else default_seed_root()
    manifest = seed_registry.verify_seed(root)
    created = {"objects": 0, "controllers": 0, "reused": 0}
    with db.session() as s:
        for entry in manifest["agents"]:
            obj, new_obj = _object(s, entry["object"])
            created["objects"] += int(new_obj)
            if entry["label"] == target_label(entry["group"]):
                continue
            d = root / entry["dir"]
            actor = _artefact(s, store, d / "actor.safetensors")
            existing = s.scalar(select(Controller).where(Controller.object_id == obj.id, Controller.kind == "source",
                                                         Controller.actor_digest == actor))
            if existing is not None:
                created["reused"] += 1
                continue
            critic = _artefact(s, store, d / "critic.safetensors")
            record = json.loads((d / "agent.json").read_text())
            schedule = json.loads((d / SCHEDULE_FILE).read_text()) if SCHEDULE_FILE in entry["files"] else None
            s.flush()
            s.add(Controller(
                object_id=obj.id, kind="source", name=f"{entry['name']} (seed)", gains=entry["gains"],
                actor_digest=actor, critic_digest=critic,
                metrics={"evaluation": entry.get("metrics", {}), "network": record["network"],
                         "seed": {"group": entry["group"], "label": entry["label"]},
                         "final_return": entry.get("final_return"),
                         **(source_schedule_metrics(schedule) if schedule else {})},
            ))
            created["controllers"] += 1
        s.commit()
    return created
