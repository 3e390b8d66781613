"""The production topology on loopback: PostgreSQL, Redis, two Celery worker processes and the API,
all real processes. Submit over HTTP, wait, download the result, and survive the faults of issue 6."""

from __future__ import annotations

import hashlib
import re

import pytest

from api.helpers import GAINS
from app.presets import preset
from pipeline.cluster import Cluster, RedisServer, start_cluster, wait_for
from servers import postgres_server  # noqa: F401  (fixture)
from servers import wait_until

pytestmark = [pytest.mark.services, pytest.mark.slow]


@pytest.fixture(scope="module")
def redis_server():
    server = RedisServer.start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def cluster(postgres_server, redis_server, tmp_path_factory):  # noqa: F811
    workdir = tmp_path_factory.mktemp("cluster")
    url = postgres_server.create_database("cluster")
    c = start_cluster(url, redis_server.url, workdir, workers=2)
    loaded = c.cli("seed", "load")
    assert loaded.returncode == 0, loaded.stderr
    yield c
    c.stop()


@pytest.fixture(scope="module")
def group_a(cluster: Cluster) -> dict:
    """The target object (A5) and the ids of group A's source controllers."""
    with cluster.client() as client:
        target = client.post("/api/v1/objects", json=preset("A", 5).assembly.to_dict()).raise_for_status().json()
        sources = [c["id"] for c in client.get("/api/v1/controllers", params={"kind": "source", "limit": 100}).json()["items"]
                   if c["name"].startswith("A")]
    assert len(sources) == 4
    return {"target": target["id"], "sources": sources}


def submit(client, group_a, key: str | None = None, sources: int = 4, **kw) -> dict:
    """A small WDPD job from the first `sources` of group A's sources (the fault tests take 2: they test
    the cluster, not Algorithm 1, which is half of such a job's CPU with 4)."""
    body = {"target_object_id": group_a["target"], "source_controller_ids": group_a["sources"][:sources], "method": "wdpd",
            "episodes": 6, "seed": 0, "eval_starts": 3, "similarity_samples": 2, "schedule_episodes": 0, "scan_starts": 1, **kw}
    headers = {"Idempotency-Key": key} if key else {}
    r = client.post("/api/v1/reconfigurations", json=body, headers=headers)
    assert r.status_code == 202, r.text
    return r.json()


@pytest.fixture(scope="module")
def first_job(cluster, group_a) -> tuple[dict, dict]:
    """The module's first job (4 sources) as submitted and as finished; the tests below only read it."""
    with cluster.client() as client:
        job = submit(client, group_a)
        done = wait_for(client, job["id"], timeout=600, logs=cluster.logs)
    return job, done


def test_submit_wait_download(cluster, group_a, first_job):
    job, done = first_job
    with cluster.client() as client:
        assert job["state"] == "queued"
        assert done["state"] == "succeeded", (done, cluster.logs())
        result = done["result"]
        for key in ("etcl", "similarity", "training", "evaluation", "test_episode", "controller_id", "artefact"):
            assert key in result
        sim = result["similarity"]
        assert len(sim["sources"]) == 4 and all(len(row) == 6 for row in sim["weights"])
        assert set(result["similarity_parts"]) == {str(i) for i in group_a["sources"]}
        ctrl = client.get(f"/api/v1/controllers/{result['controller_id']}").json()
        assert ctrl["kind"] == "reconfigured" and ctrl["parent_job_id"] == job["id"]
        assert ctrl["source_controller_ids"] == group_a["sources"]
        r = client.get(f"/api/v1/controllers/{result['controller_id']}/artefact")
        assert r.status_code == 200
        digest = hashlib.sha256(r.content).hexdigest()
        assert digest == result["artefact"]["sha256"] == r.headers["ETag"].strip('"')


def test_similarity_parts_ran_on_both_workers(cluster, first_job):
    """One message per source: with two workers both took parts of the first job's four (the logs name
    the task per worker)."""
    assert first_job[1]["state"] == "succeeded"
    # "Task refit.similarity_part[<id>] received", not the banner's task list (which every worker prints)
    busy = [w for w in cluster.workers if re.search(r"Task refit\.similarity_part\[[0-9a-f-]+\] received", w.log())]
    assert len(busy) == 2, cluster.logs()


def test_every_worker_is_listed_alive(cluster):
    with cluster.client() as client:
        listed = client.get("/api/v1/workers").raise_for_status().json()
    alive = sorted(w["name"].split("@")[0] for w in listed["items"] if w["alive"])
    assert alive[:2] == ["w0", "w1"] and listed["alive"] >= 2, listed


def test_same_idempotency_key_one_job(cluster, group_a):
    with cluster.client() as client:
        first = submit(client, group_a, key="idem-cluster-1", episodes=2, seed=7, sources=2)
        again = submit(client, group_a, key="idem-cluster-1", episodes=2, seed=7, sources=2)
        assert first["id"] == again["id"]
        jobs = client.get("/api/v1/reconfigurations", params={"limit": 100}).json()["items"]
        assert sum(1 for j in jobs if j["params"].get("seed") == 7) == 1
        assert wait_for(client, first["id"], logs=cluster.logs)["state"] == "succeeded"


def test_worker_killed_mid_transfer_resumes_from_checkpoint(cluster, group_a):
    with cluster.client() as client:
        job = submit(client, group_a, episodes=30, seed=2, sources=2)
        # past the first checkpoint (every 10 episodes), well before the end
        running = wait_for(client, job["id"], until=lambda j: ((j["result"] or {}).get("live") or {}).get("episode", 0) >= 13, logs=cluster.logs)
        assert running["stage"] == "transfer"
        for w in cluster.workers:
            if w.process.poll() is None:
                w.kill()
        replacement = cluster.start_worker("after-kill")
        done = wait_for(client, job["id"], timeout=600, logs=cluster.logs)
        assert done["state"] == "succeeded", (done, cluster.logs())
        assert done["result"]["training"]["resumed_from_episode"] >= 10
        assert done["attempts"] >= 2
        mine = [c for c in client.get("/api/v1/controllers", params={"kind": "reconfigured", "limit": 100}).json()["items"]
                if c["parent_job_id"] == job["id"]]
        assert len(mine) == 1
    assert replacement.process.poll() is None
    cluster.start_worker("w-restored")  # keep two workers for the tests after this one


def test_redis_restart_while_a_job_runs(cluster, group_a, redis_server):
    with cluster.client() as client:
        job = submit(client, group_a, episodes=20, seed=3, sources=2)
        wait_for(client, job["id"], until=lambda j: j["state"] == "running", logs=cluster.logs)
        redis_server.restart(down_s=3)
        done = wait_for(client, job["id"], timeout=600, logs=cluster.logs)
        assert done["state"] == "succeeded", (done, cluster.logs())
        # and the cluster still takes new work after the restart
        after = submit(client, group_a, episodes=2, seed=4, sources=2)
        assert wait_for(client, after["id"], logs=cluster.logs)["state"] == "succeeded"


def test_a_job_submitted_while_redis_is_down_is_sent_when_it_is_back(cluster, group_a, redis_server):
    """The API keeps the dispatch that failed and sends it again once Redis answers (not only the
    reapers' re-dispatch timer, 20 s here, 300 s by default)."""
    with cluster.client() as client:
        redis_server.stop(keep_data=True)
        try:
            job = submit(client, group_a, episodes=2, seed=8, method="direct")
            assert client.get(f"/api/v1/jobs/{job['id']}").json()["state"] == "queued"
        finally:
            redis_server._launch()
        done = wait_for(client, job["id"], timeout=600, logs=cluster.logs)
        assert done["state"] == "succeeded", done
    assert f"job {job['id']} dispatched after a failed first try" in cluster.api.log(), cluster.api.log()[-3000:]


def test_a_failing_job_fails_with_its_message_and_the_worker_goes_on(cluster, group_a):
    # A job the API accepts but a worker cannot run. Since step 11 every valid geometry simulates (the
    # sliver that once failed here builds its scene), so the failure is a source controller with
    # gains but no trained agent: WDPD needs its agent, and the worker finds it missing.
    with cluster.client() as client:
        gains_only = client.post("/api/v1/controllers", json={
            "object_id": group_a["target"], "name": "no agent", "gains": GAINS}).raise_for_status().json()
        bad = client.post("/api/v1/reconfigurations", json={
            "target_object_id": group_a["target"], "source_controller_ids": [group_a["sources"][0], gains_only["id"]],
            "method": "wdpd", "episodes": 2, "seed": 0, "eval_starts": 1, "schedule_episodes": 0, "scan_starts": 1}).raise_for_status().json()
        failed = wait_for(client, bad["id"], logs=cluster.logs)
        assert failed["state"] == "failed" and failed["error"], failed
        assert "Traceback" not in failed["error"] and "has no trained agent" in failed["error"], failed["error"]
        good = submit(client, group_a, episodes=2, seed=5, sources=2)
        assert wait_for(client, good["id"], logs=cluster.logs)["state"] == "succeeded"


def test_cancel_stops_at_the_next_episode(cluster, group_a):
    with cluster.client() as client:
        job = submit(client, group_a, episodes=200, seed=6, method="direct")
        wait_for(client, job["id"], until=lambda j: ((j["result"] or {}).get("live") or {}).get("episode", 0) >= 2, logs=cluster.logs)
        # the worker that trains it says so in its presence row (written every reaper round, 1 s here)
        running_on = wait_until(lambda: [w["name"] for w in client.get("/api/v1/workers").json()["items"]
                                         if w["alive"] and w["job_id"] == job["id"]], timeout=10)
        assert len(running_on) == 1, client.get("/api/v1/workers").json()
        at_cancel = client.get(f"/api/v1/reconfigurations/{job['id']}").json()["result"]["live"]["episode"]
        assert client.post(f"/api/v1/reconfigurations/{job['id']}/cancel").status_code == 202
        done = wait_for(client, job["id"], timeout=120, logs=cluster.logs)
        assert done["state"] == "cancelled"
        # the worker looks at the flag once per episode: it stops at the next one (or the one after, when an
        # episode ended between our reading and the cancel)
        assert done["result"]["live"]["episode"] <= at_cancel + 2, (at_cancel, done["result"]["live"])
