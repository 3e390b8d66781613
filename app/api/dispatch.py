"""The seam between the API and the workers: a `JobDispatcher` is told the id of each new job.

The API commits the job first and dispatches second, so the database is the source of truth: a
dispatch that fails leaves a queued job that the workers' reaper sends again. The default does nothing
(jobs stay queued: tests of the API alone); `refit serve` passes `workers.tasks.CeleryDispatcher`.
"""

from __future__ import annotations

from typing import Protocol


class JobDispatcher(Protocol):
    def dispatch(self, job_id: int) -> None:
        """Hand the job to whatever runs jobs; must not block for long."""


class NoopDispatcher:
    """Keeps jobs queued; used until a worker transport is configured."""

    def dispatch(self, job_id: int) -> None:
        return None


class RecordingDispatcher:
    """Remembers the ids it was given (for the embedded mode's introspection and tests)."""

    def __init__(self) -> None:
        self.dispatched: list[int] = []

    def dispatch(self, job_id: int) -> None:
        self.dispatched.append(job_id)
