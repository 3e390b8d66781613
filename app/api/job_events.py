"""One poller for every open job event stream of the API process (`GET /reconfigurations/{id}/events`).

Each stream used to look at its job and its key twice a second, a database session each time, in the
thread pool that every other request needs too: 400 open streams on one key held /health at 1.9 s,
1,000 at 6.0 s (issue 31). Here one asyncio task, running while any stream is open, looks every
`event_poll_s` at all the watched jobs and keys at once: one session, one query for the jobs'
`updated_at` (their version: every write of a job row sets it), one for the keys; only a job whose
`updated_at` moved is read whole and serialised, once for all its streams. A stream only waits for
its subscription's event, so an open stream costs no query and no thread while its job is unchanged.

The number of streams is bounded per key (`event_streams_per_key`, 429) and in all
(`event_streams_max`, 503), both with Retry-After; a stream's slot is taken before it starts and
given back when it ends, however it ends. The bounds are per API process.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import logging
from collections import Counter
from dataclasses import dataclass, field

from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from app.api.errors import ApiError
from app.registry.db import Database
from app.registry.keys import check_key_id
from app.registry.models import ApiKey, Job

log = logging.getLogger("refit.api")
#: Retry-After of a refused stream: streams end with their job or their `max_seconds`
STREAM_RETRY_AFTER_S = 10


@dataclass(eq=False)
class Subscription:
    """One open stream: its job, its key, and what the poller last saw for them."""

    job_id: int
    key_id: int
    #: the job as JSON, set by the poller whenever its `updated_at` moves
    snapshot: dict | None = None
    #: why the key no longer admits the stream (revoked, expired), or that the job is gone
    ended: str | None = None
    changed: asyncio.Event = field(default_factory=asyncio.Event)


class JobEventHub:
    """The process's open streams and the one task that polls for them (module docstring)."""

    def __init__(self, db: Database, serialise, poll_s: float, per_key: int, total: int):  # noqa: ANN001
        self.db, self.serialise, self.poll_s = db, serialise, poll_s
        self.per_key, self.total = per_key, total
        self._subs: dict[int, set[Subscription]] = {}
        self._per_key: Counter[int] = Counter()
        self._versions: dict[int, dt.datetime] = {}
        self._task: asyncio.Task | None = None
        self.polls = 0  # rounds of the poller (tests and the benchmark read it)

    @property
    def open_streams(self) -> int:
        return sum(self._per_key.values())

    def subscribe(self, job_id: int, key_id: int) -> Subscription:
        """A slot for a new stream, or ApiError 429 (this key holds its share) / 503 (the process is full)."""
        retry = {"Retry-After": str(STREAM_RETRY_AFTER_S)}
        if self._per_key[key_id] >= self.per_key:
            raise ApiError(429, f"this API key has {self._per_key[key_id]} open event streams, its limit "
                                f"(REFIT_EVENT_STREAMS_PER_KEY={self.per_key}); close one or poll the job", headers=retry)
        if self.open_streams >= self.total:
            raise ApiError(503, f"the API has {self.open_streams} open event streams, its limit "
                                f"(REFIT_EVENT_STREAMS_MAX={self.total}); poll the job or try again later", headers=retry)
        sub = Subscription(job_id, key_id)
        self._subs.setdefault(job_id, set()).add(sub)
        self._per_key[key_id] += 1
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run(), name="refit-job-events")
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        subs = self._subs.get(sub.job_id)
        if subs is None or sub not in subs:
            return
        subs.discard(sub)
        if not subs:
            del self._subs[sub.job_id]
            self._versions.pop(sub.job_id, None)
        self._per_key[sub.key_id] -= 1
        if self._per_key[sub.key_id] <= 0:
            del self._per_key[sub.key_id]

    async def _run(self) -> None:
        """Poll while any stream is open; the task ends with the last one (the next stream starts another)."""
        while self._subs:
            await asyncio.sleep(self.poll_s)
            if not self._subs:
                break
            jobs, keys = set(self._subs), set(self._per_key)
            try:
                changed, gone, refused = await run_in_threadpool(self._poll, jobs, keys, dict(self._versions))
            except Exception:  # noqa: BLE001 - the database may be back at the next round; streams wait
                log.warning("job event poll failed", exc_info=True)
                continue
            self.polls += 1
            for job_id, (version, snapshot) in changed.items():
                if job_id in self._subs:
                    self._versions[job_id] = version
                for sub in self._subs.get(job_id, ()):
                    sub.snapshot = snapshot
                    sub.changed.set()
            for job_subs in list(self._subs.values()):
                for sub in job_subs:
                    reason = refused.get(sub.key_id) or (f"job {sub.job_id} no longer exists" if sub.job_id in gone else None)
                    if reason is not None:
                        sub.ended = reason
                        sub.changed.set()

    def _poll(self, job_ids: set[int], key_ids: set[int], versions: dict[int, dt.datetime]):
        """One session: the jobs whose `updated_at` moved (read whole), the jobs gone, the keys refused."""
        with self.db.session() as s:
            current = dict(s.execute(select(Job.id, Job.updated_at).where(Job.id.in_(job_ids))).all())
            moved = [j for j, v in current.items() if versions.get(j) != v]
            changed = {}
            if moved:
                for job in s.scalars(select(Job).where(Job.id.in_(moved))):
                    changed[job.id] = (job.updated_at, self.serialise(job))
            # held in a list: the identity map is weak, and check_key_id's session.get reads it without a query
            rows = s.scalars(select(ApiKey).where(ApiKey.id.in_(key_ids))).all()  # noqa: F841
            refused = {k: r for k in key_ids if (r := check_key_id(s, k)) is not None}
        return changed, job_ids - set(current), refused


def hub_for(app, settings) -> JobEventHub:  # noqa: ANN001 - the FastAPI app, its Settings
    """The app's hub, made on the first stream (no lifespan hook needed: its task runs only while streams do)."""
    hub = getattr(app.state, "job_event_hub", None)
    if hub is None:
        from app.api.routers.reconfigurations import job_out

        hub = JobEventHub(app.state.db, lambda job: job_out(job).model_dump(mode="json"), settings.event_poll_s,
                          settings.event_streams_per_key, settings.event_streams_max)
        app.state.job_event_hub = hub
    return hub
