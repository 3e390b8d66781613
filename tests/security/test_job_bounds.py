"""Jobs and event streams have bounds (issue 31, items 5 and 6): the per-key quota of queued and running
jobs (429 with Retry-After, race-safe), the queue's bound (503), the default source list capped at 64
and chosen by geometry (a source with out-of-range gains left out), the event streams' per-key and
process caps (429 / 503 with Retry-After) and their one shared poller. No worker runs: a job stays
queued, and cancelling a queued job ends it at once, which frees its share of the quota.

The cancel of a *running* stage is checked at unit level (the cancel check inside the schedule
episodes' loop); its wall-clock measure on a real job is `python -m benchmarks job_bounds`.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from sqlalchemy import create_engine, text

from api.helpers import GAINS, cuboid
from servers import start_api

QUOTA, QUEUE_MAX, STREAMS_PER_KEY, STREAMS_MAX = 3, 7, 2, 3


@pytest.fixture(scope="module")
def bounded(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("job-bounds")
    server = start_api(f"sqlite:///{workdir / 'refit.sqlite3'}", workdir, REFIT_JOB_QUOTA_PER_KEY=str(QUOTA),
                       REFIT_JOB_QUEUE_MAX=str(QUEUE_MAX), REFIT_EVENT_STREAMS_PER_KEY=str(STREAMS_PER_KEY),
                       REFIT_EVENT_STREAMS_MAX=str(STREAMS_MAX))
    with server.client(server.admin_key) as admin:
        target = admin.post("/api/v1/objects", json=cuboid(side=10.0)).json()
        near = admin.post("/api/v1/objects", json=cuboid(side=10.5)).json()
        source = admin.post("/api/v1/controllers", json={"object_id": near["id"], "gains": GAINS}).json()
    server.target_id, server.near_object_id, server.source_id = target["id"], near["id"], source["id"]
    yield server
    alive = server.process.poll() is None
    server.stop()
    assert alive, server.log()[-4000:]


def _key(server, scope: str = "write") -> str:
    with server.client(server.admin_key) as admin:
        r = admin.post("/api/v1/keys", json={"scope": scope, "label": "job bounds"})
        assert r.status_code == 201, r.text
        return r.json()["key"]


@pytest.fixture()
def write_key(bounded):
    """A fresh write key; afterwards every unfinished job is cancelled (queued: at once), so that each test
    starts from an empty queue."""
    yield _key(bounded)
    with bounded.client(bounded.admin_key) as admin:
        for state in ("queued", "running"):
            for job in admin.get("/api/v1/reconfigurations", params={"state": state, "limit": 200}).json()["items"]:
                admin.post(f"/api/v1/reconfigurations/{job['id']}/cancel")


def _job(server, c: httpx.Client) -> httpx.Response:
    return c.post("/api/v1/reconfigurations", json={"target_object_id": server.target_id,
                                                    "source_controller_ids": [server.source_id], "method": "schedule"})


def _assert_refused(r: httpx.Response, status: int, words: str) -> None:
    assert r.status_code == status, r.text
    assert int(r.headers["Retry-After"]) >= 1
    assert words in r.json()["detail"], r.json()


def test_a_key_at_its_quota_gets_429_with_retry_after_until_a_job_ends(bounded, write_key):
    with bounded.client(write_key) as c:
        jobs = [_job(bounded, c) for _ in range(QUOTA)]
        assert [r.status_code for r in jobs] == [202] * QUOTA, jobs[-1].text
        over = _job(bounded, c)
        _assert_refused(over, 429, "REFIT_JOB_QUOTA_PER_KEY")
        assert over.json()["errors"][0]["field"] == "X-API-Key"
        # a training job counts against the same quota
        assert c.post(f"/api/v1/controllers/{bounded.source_id}/train", json={"episodes": 2}).status_code == 429
        # another key is not held back by this one's jobs
        with bounded.client(_key(bounded)) as other:
            assert _job(bounded, other).status_code == 202
        assert c.post(f"/api/v1/reconfigurations/{jobs[0].json()['id']}/cancel").status_code == 202
        assert _job(bounded, c).status_code == 202


def test_racing_posts_at_quota_minus_one_admit_exactly_one(bounded, write_key):
    with bounded.client(write_key) as c:
        assert all(_job(bounded, c).status_code == 202 for _ in range(QUOTA - 1))
    barrier = threading.Barrier(6)

    def post(_: int) -> int:
        with bounded.client(write_key) as c:
            barrier.wait()
            return _job(bounded, c).status_code

    with ThreadPoolExecutor(6) as pool:
        codes = sorted(pool.map(post, range(6)))
    assert codes == [202] + [429] * 5, codes


def test_a_full_queue_answers_503_with_retry_after(bounded, write_key):
    keys = [write_key] + [_key(bounded) for _ in range(QUEUE_MAX // QUOTA)]
    codes = []
    for key in keys:
        with bounded.client(key) as c:
            codes += [_job(bounded, c).status_code for _ in range(QUOTA)]
    assert codes.count(202) == QUEUE_MAX, codes
    with bounded.client(_key(bounded)) as fresh:
        _assert_refused(_job(bounded, fresh), 503, "REFIT_JOB_QUEUE_MAX")


def test_the_default_sources_are_the_64_nearest_and_skip_out_of_range_gains(bounded, write_key):
    """70 sources (JSON gains only, milliseconds each): 40 on a far object, 30 on a near one, and one
    stored with 1e308 gains (as before the upload bound) on the target's own geometry."""
    with bounded.client(bounded.admin_key) as admin:
        far = admin.post("/api/v1/objects", json=cuboid(side=30.0)).json()
        near_twin = admin.post("/api/v1/objects", json=cuboid(side=10.0)).json()
        far_ids = [admin.post("/api/v1/controllers", json={"object_id": far["id"], "gains": GAINS}).json()["id"]
                   for _ in range(40)]
        near_ids = [admin.post("/api/v1/controllers", json={"object_id": bounded.near_object_id, "gains": GAINS})
                    .json()["id"] for _ in range(29)] + [bounded.source_id]
        bad = admin.post("/api/v1/controllers", json={"object_id": near_twin["id"], "gains": GAINS}).json()["id"]
    engine = create_engine(bounded.database_url)
    with engine.begin() as conn:  # what a row stored before the bound holds
        conn.execute(text("UPDATE controllers SET gains = :g WHERE id = :id"),
                     {"g": '{"x": 1e308, "y": 1e308, "z": 1e308, "alpha": 1e308, "beta": 1e308, "gamma": 1e308}', "id": bad})
    engine.dispose()
    with bounded.client(write_key) as c:
        r = c.post("/api/v1/reconfigurations", json={"target_object_id": bounded.target_id, "method": "schedule"})
        assert r.status_code == 202, r.text
        chosen = r.json()["params"]["source_controller_ids"]
        assert len(chosen) == 64 and chosen == sorted(chosen) and bad not in chosen
        assert set(near_ids) <= set(chosen) and set(chosen) - set(near_ids) == set(sorted(far_ids)[:34])
        named = c.post("/api/v1/reconfigurations", json={"target_object_id": bounded.target_id,
                                                         "source_controller_ids": [bounded.source_id, bad]})
        assert named.status_code == 409 and named.json()["errors"][0]["field"] == "source_controller_ids.1", named.text
        assert "cannot serve as a reference" in named.json()["detail"]


def _open_stream(server, key: str, job_id: int, opened: threading.Event, stop: threading.Event, out: list) -> None:
    with server.client(key) as c, c.stream("GET", f"/api/v1/reconfigurations/{job_id}/events",
                                           params={"max_seconds": 30}) as r:
        out.append(r.status_code)
        opened.set()
        if r.status_code == 200:
            for _ in r.iter_lines():
                if stop.is_set():
                    return


def test_event_streams_are_capped_per_key_and_in_all(bounded, write_key):
    with bounded.client(write_key) as c:
        job_id = _job(bounded, c).json()["id"]
    read_a, read_b = _key(bounded, "read"), _key(bounded, "read")
    stop, threads, codes = threading.Event(), [], []
    try:
        for key in (read_a, read_a, read_b):  # the key's 2, then the process's 3rd
            opened = threading.Event()
            t = threading.Thread(target=_open_stream, args=(bounded, key, job_id, opened, stop, codes), daemon=True)
            t.start()
            threads.append(t)
            assert opened.wait(10)
        assert codes == [200, 200, 200]
        with bounded.client(read_a) as c:
            _assert_refused(c.get(f"/api/v1/reconfigurations/{job_id}/events"), 429, "REFIT_EVENT_STREAMS_PER_KEY")
        with bounded.client(_key(bounded, "read")) as c:
            _assert_refused(c.get(f"/api/v1/reconfigurations/{job_id}/events"), 503, "REFIT_EVENT_STREAMS_MAX")
        # the three streams see the cancel (one poll for all of them), end, and give their slots back
        with bounded.client(write_key) as c:
            assert c.post(f"/api/v1/reconfigurations/{job_id}/cancel").status_code == 202
        for t in threads:
            t.join(10)
            assert not t.is_alive()
    finally:
        stop.set()
    deadline = time.monotonic() + 5
    while True:  # the slots come back once the server has seen the streams end
        with bounded.client(read_a) as c, c.stream("GET", f"/api/v1/reconfigurations/{job_id}/events") as r:
            if r.status_code == 200 or time.monotonic() > deadline:
                break
        time.sleep(0.1)
    assert r.status_code == 200, "a finished stream kept its slot"


def test_the_schedule_episodes_stop_at_the_cancel_check():
    """The check runs after every episode's result, so a cancel stops a batch (the constant scan's 2,304
    episodes at the caps) within an episode: here after the third of 40."""
    from app.learning.schedule_episodes import ScheduleEpisodes
    from app.pipeline.jobs import JobCancelled

    seen = []

    def check() -> None:
        seen.append(1)
        if len(seen) == 3:
            raise JobCancelled("cancelled")

    obj = {"name": "c", "section": {"kind": "rectangle", "width_mm": 10.0, "height_mm": 10.0}, "depth_mm": 2.0,
           "clearance_mm": 0.1}
    with ScheduleEpisodes(obj, GAINS, processes=1, check=check) as run, pytest.raises(JobCancelled):
        run([1.0] * 40, [0])
    assert len(seen) == 3


def test_open_streams_cost_two_queries_a_round_in_all_while_nothing_changes(tmp_path):
    """The hub's poller, in process: 60 subscriptions on 6 jobs and 3 keys; while no job changes, each round
    is one query for the jobs' versions and one for the keys, however many streams are open (the old
    streams made two sessions a second each: 120 here). A job that changes reaches every one of its streams."""
    import asyncio

    from sqlalchemy import event, update

    from app.api.job_events import JobEventHub
    from app.registry.db import Database
    from app.registry.keys import create_key
    from app.registry.models import Base, Job

    db = Database(f"sqlite:///{tmp_path / 'hub.sqlite3'}")
    Base.metadata.create_all(db.engine)
    with db.session() as s:
        keys = [create_key(s, "read")[0].id for _ in range(3)]
        s.flush()
        jobs = [Job(kind="reconfigure", state="queued", params={}) for _ in range(6)]
        s.add_all(jobs)
        s.commit()
        job_ids = [j.id for j in jobs]
    statements = []
    event.listen(db.engine, "before_cursor_execute", lambda *a, **k: statements.append(a[2]))

    async def follow() -> tuple[JobEventHub, list]:
        hub = JobEventHub(db, lambda job: {"id": job.id, "state": job.state}, poll_s=0.05, per_key=100, total=100)
        subs = [hub.subscribe(job_ids[i % 6], keys[i % 3]) for i in range(60)]
        await asyncio.sleep(0.2)  # the first round reads every job whole (it has seen no version yet)
        for sub in subs:
            sub.changed.clear()
        statements.clear()
        rounds = hub.polls
        await asyncio.sleep(0.5)
        idle = (hub.polls - rounds, len(statements), [sub for sub in subs if sub.changed.is_set()])
        with db.session() as s:
            s.execute(update(Job).where(Job.id == job_ids[0]).values(state="cancelled"))
            s.commit()
        await asyncio.sleep(0.3)
        for sub in subs:
            hub.unsubscribe(sub)
        return hub, [idle, [sub.snapshot for sub in subs if sub.job_id == job_ids[0]]]

    # a loop of its own in a thread: a browser test's Playwright may have left one running in this worker's main thread
    with ThreadPoolExecutor(1) as pool:
        hub, (idle, seen) = pool.submit(asyncio.run, follow()).result(60)
    rounds, queries, woken = idle
    assert rounds >= 3 and queries <= 2 * (rounds + 1) and woken == []
    assert seen == [{"id": job_ids[0], "state": "cancelled"}] * 10
    assert hub.open_streams == 0
    db.dispose()
