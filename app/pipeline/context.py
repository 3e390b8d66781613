"""What a pipeline stage needs from the outside world, in one object."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from app.registry.db import Database, database_for
from app.registry.store import ArtefactStore, LocalArtefactStore
from app.settings import Settings


def _no_dispatch(*_args) -> None:  # pragma: no cover - replaced by the transport
    raise RuntimeError("no job transport configured")


@dataclass
class PipelineContext:
    """Database, artefact store, scratch folder and the ways to hand work on.

    `dispatch_advance(job_id)` queues the next step of a job; `dispatch_part(job_id, source_id)`
    queues one source's similarity evaluation; `dispatch_chunks(job_id)` asks one more worker to help
    with the job's open schedule-search chunks (on the cluster only: app/pipeline/schedule_fanout.py).
    The Celery tasks pass functions that send messages; tests and the embedded runner can pass plain calls.
    """

    settings: Settings
    db: Database
    store: ArtefactStore
    work_root: Path
    owner: str
    lease_s: float = 120.0
    dispatch_advance: Callable[[int], None] = _no_dispatch
    dispatch_part: Callable[[int, int], None] = _no_dispatch
    dispatch_chunks: Callable[[int], None] = _no_dispatch
    #: torch threads per worker process; one keeps two workers on two cores from fighting
    torch_threads: int = 1

    @classmethod
    def from_settings(cls, settings: Settings, owner: str, **kw) -> "PipelineContext":
        db = database_for(settings)
        store = LocalArtefactStore(settings.store_dir)
        work_root = Path(settings.store_dir).resolve() / "jobs"
        return cls(settings=settings, db=db, store=store, work_root=work_root, owner=owner,
                   lease_s=settings.job_lease_s, **kw)

    def job_dir(self, job_id: int) -> Path:
        """Scratch space of a job on the shared store volume (checkpoints, the new agent)."""
        d = self.work_root / f"job-{job_id}"
        d.mkdir(parents=True, exist_ok=True)
        return d
