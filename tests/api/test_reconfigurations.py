"""Reconfiguration jobs: 202 + queued, validation of the sources, listing, idempotency, the dispatcher seam."""

from __future__ import annotations

import pytest

from api.helpers import GAINS, cuboid, pentagon
from app.api import create_app
from app.api.dispatch import RecordingDispatcher
from app.settings import Settings

pytestmark = pytest.mark.services


@pytest.fixture()
def setup(client):
    ref = client.post("/api/v1/objects", json=cuboid()).json()
    target = client.post("/api/v1/objects", json=pentagon()).json()
    src = client.post("/api/v1/controllers", json={"object_id": ref["id"], "gains": GAINS}).json()
    return target, src


def test_create_is_202_queued_and_readable(client, setup):
    target, src = setup
    r = client.post("/api/v1/reconfigurations", json={"target_object_id": target["id"], "source_controller_ids": [src["id"]], "episodes": 5, "seed": 3})
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["state"] == "queued" and job["progress"] == 0 and job["result"] is None and job["error"] is None
    asked = {"target_object_id": target["id"], "source_controller_ids": [src["id"]], "method": "wdpd", "law": "theorem", "episodes": 5, "seed": 3}
    assert {k: job["params"][k] for k in asked} == asked
    assert client.get(f"/api/v1/reconfigurations/{job['id']}").json() == job
    listed = client.get("/api/v1/reconfigurations", params={"target_object_id": target["id"], "state": "queued"}).json()["items"]
    assert [j["id"] for j in listed] == [job["id"]]
    assert client.get("/api/v1/reconfigurations", params={"target_object_id": target["id"], "state": "running"}).json()["items"] == []
    # The target is busy: it cannot be deleted while its job is unfinished.
    assert client.delete(f"/api/v1/objects/{target['id']}").status_code == 409


def test_default_sources_are_all_sources(client, setup):
    target, src = setup
    job = client.post("/api/v1/reconfigurations", json={"target_object_id": target["id"]}).json()
    ids = job["params"]["source_controller_ids"]
    assert src["id"] in ids and ids == sorted(ids)


@pytest.mark.parametrize(
    "body,field",
    [
        ({"source_controller_ids": []}, "source_controller_ids"),
        ({"method": "magic"}, "method"),
        ({"episodes": 0}, "episodes"),
        ({"seed": -1}, "seed"),
        ({"similarity_samples": 0}, "similarity_samples"),
        ({"with_direct_baseline": 0}, "with_direct_baseline"),  # a boolean, not a number (strict, as the schema says)
    ],
)
def test_bad_submissions_name_the_field(client, setup, body, field):
    target, src = setup
    r = client.post("/api/v1/reconfigurations", json={"target_object_id": target["id"], **body})
    assert r.status_code == 422, r.text
    assert field in [e["field"] for e in r.json()["errors"]]


def test_ids_that_name_nothing_are_404_and_a_non_source_409_naming_the_field(client, setup, api_server):
    """The schema admits any id; one that names nothing is a 404 (as schemathesis' positive-data check
    expects), a controller that exists but is no source a 409 (it conflicts with what is stored)."""
    import sqlalchemy as sa

    target, src = setup
    for body, field in (({"target_object_id": 10**9}, "target_object_id"),
                        ({"target_object_id": target["id"], "source_controller_ids": [src["id"], 10**9]}, "source_controller_ids.1")):
        r = client.post("/api/v1/reconfigurations", json=body)
        assert r.status_code == 404 and [e["field"] for e in r.json()["errors"]] == [field], r.text
    engine = sa.create_engine(api_server.database_url)
    try:
        with engine.begin() as conn:
            conn.execute(sa.text("UPDATE controllers SET kind = 'reconfigured' WHERE id = :id"), {"id": src["id"]})
        r = client.post("/api/v1/reconfigurations", json={"target_object_id": target["id"], "source_controller_ids": [src["id"]]})
        assert r.status_code == 409 and [e["field"] for e in r.json()["errors"]] == ["source_controller_ids.0"], r.text
        assert "not a source" in r.json()["detail"]
    finally:
        with engine.begin() as conn:
            conn.execute(sa.text("UPDATE controllers SET kind = 'source' WHERE id = :id"), {"id": src["id"]})
        engine.dispose()


def test_same_submission_with_one_key_is_one_job(client, setup):
    target, src = setup
    body = {"target_object_id": target["id"], "source_controller_ids": [src["id"]]}
    key = f"job-{target['id']}"
    a = client.post("/api/v1/reconfigurations", json=body, headers={"Idempotency-Key": key})
    b = client.post("/api/v1/reconfigurations", json=body, headers={"Idempotency-Key": key})
    assert a.status_code == b.status_code == 202 and a.json()["id"] == b.json()["id"]
    assert len(client.get("/api/v1/reconfigurations", params={"target_object_id": target["id"]}).json()["items"]) == 1
    assert client.post("/api/v1/reconfigurations", json={**body, "seed": 9}, headers={"Idempotency-Key": key}).status_code == 409


def test_unknown_job_is_404(client):
    r = client.get("/api/v1/reconfigurations/999999999")
    assert r.status_code == 404 and r.json()["detail"]


def test_dispatcher_gets_each_new_job_once(tmp_path):
    """The seam that step 5 fills with Celery: committed jobs are handed over by id, replays are not."""
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'd.sqlite3'}", store_dir=tmp_path / "store", bootstrap_api_key="dispatcher-test-key-0000")
    dispatcher = RecordingDispatcher()
    app = create_app(settings, dispatcher=dispatcher)
    from fastapi.testclient import TestClient

    with TestClient(app, headers={"X-API-Key": "dispatcher-test-key-0000"}) as c:
        ref = c.post("/api/v1/objects", json=cuboid()).json()
        c.post("/api/v1/controllers", json={"object_id": ref["id"], "gains": GAINS})
        body = {"target_object_id": ref["id"]}
        j1 = c.post("/api/v1/reconfigurations", json=body, headers={"Idempotency-Key": "k"}).json()
        c.post("/api/v1/reconfigurations", json=body, headers={"Idempotency-Key": "k"})
        j2 = c.post("/api/v1/reconfigurations", json=body).json()
    assert dispatcher.dispatched == [j1["id"], j2["id"]]


def test_a_failing_dispatcher_leaves_the_job_queued(tmp_path):
    class Broken:
        def dispatch(self, job_id: int) -> None:
            raise ConnectionError("broker down")

    settings = Settings(database_url=f"sqlite:///{tmp_path / 'd.sqlite3'}", store_dir=tmp_path / "store", bootstrap_api_key="dispatcher-test-key-0000")
    from fastapi.testclient import TestClient

    with TestClient(create_app(settings, dispatcher=Broken()), headers={"X-API-Key": "dispatcher-test-key-0000"}) as c:
        ref = c.post("/api/v1/objects", json=cuboid()).json()
        c.post("/api/v1/controllers", json={"object_id": ref["id"], "gains": GAINS})
        r = c.post("/api/v1/reconfigurations", json={"target_object_id": ref["id"]})
        assert r.status_code == 202
        assert c.get(f"/api/v1/reconfigurations/{r.json()['id']}").json()["state"] == "queued"


