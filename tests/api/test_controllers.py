"""Controllers over HTTP: JSON and multipart registration, safetensors only, downloads with digests,
and failures in the middle of an upload that leave no row, and no file that the store's garbage
collection does not reclaim (a request never deletes one: another may have stored the same bytes)."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import pickle
import socket
import time
from urllib.parse import urlparse

import httpx
import pytest
import sqlalchemy as sa

from api.helpers import GAINS, cuboid, store_files, weights

pytestmark = pytest.mark.services


@pytest.fixture()
def obj(client):
    return client.post("/api/v1/objects", json=cuboid()).json()


def _upload(client, object_id, actor: bytes, critic: bytes | None, **extra):
    files = {"actor": ("actor.safetensors", actor, "application/octet-stream")}
    if critic is not None:
        files["critic"] = ("critic.safetensors", critic, "application/octet-stream")
    data = {"object_id": str(object_id), "gains": json.dumps(GAINS), "name": "uploaded", **extra}
    return client.post("/api/v1/controllers", data=data, files=files)


def _count(url: str, table: str) -> int:
    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            return conn.execute(sa.text(f"SELECT count(*) FROM {table}")).scalar_one()
    finally:
        engine.dispose()


def _reclaimed_by_the_collection(api_server, before: list[str]) -> list[str]:
    """The files a failed request left: no row references them, so the store's garbage collection deletes
    them once they are older than its grace period (they are made so here); the store is `before` again."""
    from app.registry.db import Database
    from app.registry.gc import collect_garbage
    from app.registry.store import LocalArtefactStore

    left = sorted(set(store_files(api_server.store_dir)) - set(before))
    past = time.time() - 7200
    for name in left:
        os.utime(api_server.store_dir / name, (past, past))
    db = Database(api_server.database_url)
    try:
        collect_garbage(db, LocalArtefactStore(api_server.store_dir), grace_s=3600)
    finally:
        db.dispose()
    assert store_files(api_server.store_dir) == before
    return left


def test_json_registration_and_filters(client, obj):
    r = client.post("/api/v1/controllers", json={"object_id": obj["id"], "gains": GAINS, "metrics": {"success": 1.0}})
    assert r.status_code == 201, r.text
    c = r.json()
    assert c["kind"] == "source" and c["agent"] is None and c["gains"] == pytest.approx(GAINS)
    listed = client.get("/api/v1/controllers", params={"object_id": obj["id"], "kind": "source"}).json()["items"]
    assert [x["id"] for x in listed] == [c["id"]]
    assert client.get("/api/v1/controllers", params={"object_id": obj["id"], "kind": "reconfigured"}).json()["items"] == []
    assert client.get(f"/api/v1/controllers/{c['id']}/agent").status_code == 404


@pytest.mark.parametrize(
    "body,field",
    [
        ({"gains": GAINS}, "object_id"),
        ({"object_id": 1, "gains": {**GAINS, "x": -1}}, "gains.x"),
        ({"object_id": 1, "gains": {k: v for k, v in GAINS.items() if k != "gamma"}}, "gains.gamma"),
        ({"object_id": 1, "gains": GAINS, "colour": "red"}, "colour"),
        ({"object_id": 1, "gains": GAINS, "metrics": {"success": float("nan")}}, "metrics"),
        ({"object_id": 2**31, "gains": GAINS}, "object_id"),
    ],
)
def test_json_registration_errors_name_the_field(client, obj, body, field):
    r = client.post("/api/v1/controllers", content=json.dumps(body), headers={"content-type": "application/json"})  # NaN allowed through
    assert r.status_code == 422, r.text
    assert field in [e["field"] for e in r.json()["errors"]]


def test_an_object_id_that_names_nothing_is_404_naming_it(client):
    r = client.post("/api/v1/controllers", json={"object_id": 10**9, "gains": GAINS})
    assert r.status_code == 404 and [e["field"] for e in r.json()["errors"]] == ["object_id"], r.text


def test_a_schedule_out_of_its_bounds_is_refused_by_name_and_nothing_is_stored(client, obj):
    """Step 14: a source controller may carry its searched gain schedule; it is checked before storing."""
    from app.control.schedule import GainSchedule, ScheduleBounds

    good = GainSchedule(0.6, 0.2, 0.5, 0.15, 0.55, 0.25, 0.3, 0.1, bounds=ScheduleBounds(scale_max=0.7)).to_dict()
    before = len(client.get("/api/v1/controllers", params={"object_id": obj["id"]}).json()["items"])
    for change, field in ((("contact_axial", 0.9), "metrics.schedule.parameters.contact_axial"),
                          (("width_n", -1.0), "metrics.schedule.parameters.width_n")):
        bad = {**good, "parameters": {**good["parameters"], change[0]: change[1]}}
        r = client.post("/api/v1/controllers", json={"object_id": obj["id"], "gains": GAINS, "metrics": {"schedule": bad}})
        assert r.status_code == 422, r.text
        assert [e["field"] for e in r.json()["errors"]] == [field]
        assert "outside the stable bounds" in r.json()["errors"][0]["reason"]
    assert len(client.get("/api/v1/controllers", params={"object_id": obj["id"]}).json()["items"]) == before
    r = client.post("/api/v1/controllers", json={"object_id": obj["id"], "gains": GAINS, "metrics": {"schedule": good}})
    assert r.status_code == 201 and GainSchedule.from_dict(r.json()["metrics"]["schedule"]).to_dict() == good


def test_agent_upload_and_download_with_digests(client, obj, api_server):
    actor, critic = weights(1), weights(2, "critic")
    r = _upload(client, obj["id"], actor, critic)
    assert r.status_code == 201, r.text
    agent = r.json()["agent"]
    assert agent["actor"] == {"digest": hashlib.sha256(actor).hexdigest(), "size_bytes": len(actor)}
    for part, data in (("actor", actor), ("critic", critic)):
        d = client.get(f"/api/v1/controllers/{r.json()['id']}/agent", params={"part": part})
        assert d.status_code == 200 and d.content == data
        digest = hashlib.sha256(data)
        assert d.headers["etag"] == f'"{digest.hexdigest()}"'
        assert d.headers["digest"] == "sha-256=" + base64.b64encode(digest.digest()).decode()
        cached = client.get(f"/api/v1/controllers/{r.json()['id']}/agent", params={"part": part}, headers={"If-None-Match": d.headers["etag"]})
        assert cached.status_code == 304
    assert f"objects/{agent['actor']['digest'][:2]}/{agent['actor']['digest']}" in store_files(api_server.store_dir)


def test_pickle_and_other_bytes_are_refused(client, obj, api_server):
    before = store_files(api_server.store_dir)
    evil = pickle.dumps({"weights": [1, 2, 3]})
    for actor, critic in ((evil, weights(3, "critic")), (weights(4), b"\x00" * 100), (weights(5)[:-10], weights(6, "critic"))):
        r = _upload(client, obj["id"], actor, critic)
        assert r.status_code == 422, r.text
        assert {e["field"] for e in r.json()["errors"]} <= {"actor", "critic"}
        assert "safetensors" in r.json()["detail"]
    assert store_files(api_server.store_dir) == before
    one = _upload(client, obj["id"], weights(7), None)
    assert one.status_code == 422 and one.json()["errors"][0]["field"] == "critic"


def test_invalid_critic_after_a_stored_actor_leaves_nothing(client, obj, api_server):
    """The actor is valid, the critic's data is cut short: refused before the actor is stored."""
    rows = _count(api_server.database_url, "controllers"), _count(api_server.database_url, "artefacts")
    before = store_files(api_server.store_dir)
    r = _upload(client, obj["id"], weights(11), weights(12, "critic")[:-10])  # its header is whole, its data cut short
    assert r.status_code == 422
    assert store_files(api_server.store_dir) == before
    assert (_count(api_server.database_url, "controllers"), _count(api_server.database_url, "artefacts")) == rows


def test_database_failure_mid_upload_leaves_no_row_and_no_file(client, obj, api_server):
    """A trigger makes the INSERT of the controller fail after both files were written to the store: no row,
    and the files wait for the garbage collection."""
    url = api_server.database_url
    engine = sa.create_engine(url)
    if url.startswith("sqlite"):
        create = ["CREATE TRIGGER inject_failure BEFORE INSERT ON controllers BEGIN SELECT RAISE(ABORT, 'injected failure'); END"]
        drop = "DROP TRIGGER inject_failure"
    else:
        create = [
            "CREATE FUNCTION inject_failure() RETURNS trigger AS $$ BEGIN RAISE EXCEPTION 'injected failure'; END $$ LANGUAGE plpgsql",
            "CREATE TRIGGER inject_failure BEFORE INSERT ON controllers FOR EACH ROW EXECUTE FUNCTION inject_failure()",
        ]
        drop = "DROP TRIGGER inject_failure ON controllers; DROP FUNCTION inject_failure()"
    rows = _count(url, "controllers"), _count(url, "artefacts")
    before = store_files(api_server.store_dir)
    with engine.begin() as conn:
        for stmt in create:
            conn.execute(sa.text(stmt))
    try:
        r = _upload(client, obj["id"], weights(21), weights(22, "critic"))
    finally:
        with engine.begin() as conn:
            for stmt in drop.split("; "):
                conn.execute(sa.text(stmt))
        engine.dispose()
    assert r.status_code == 500 and r.json()["detail"]
    assert len(_reclaimed_by_the_collection(api_server, before)) == 2
    assert (_count(url, "controllers"), _count(url, "artefacts")) == rows
    ok = _upload(client, obj["id"], weights(21), weights(22, "critic"))  # the same upload works once the fault is gone
    assert ok.status_code == 201


def test_client_disconnect_mid_upload_leaves_nothing(client, obj, api_server, keys):
    """Half a multipart body, then the connection closes."""
    rows = _count(api_server.database_url, "controllers")
    before = store_files(api_server.store_dir)
    req = httpx.Request(
        "POST", f"{api_server.base_url}/api/v1/controllers", headers={"X-API-Key": keys["write"]},
        data={"object_id": str(obj["id"]), "gains": '{"x": 1}'}, files={"actor": ("a", weights(31, hidden=(256, 256))), "critic": ("c", weights(32, "critic", hidden=(256, 256)))},
    )
    body = req.read()
    u = urlparse(api_server.base_url)
    with socket.create_connection((u.hostname, u.port)) as s:
        head = f"POST /api/v1/controllers HTTP/1.1\r\nHost: {u.netloc}\r\nX-API-Key: {keys['write']}\r\nContent-Type: {req.headers['content-type']}\r\nContent-Length: {len(body)}\r\n\r\n"
        s.sendall(head.encode() + body[: len(body) // 2])
    # The server notices the disconnect; give it a moment, then check through the API that it still serves.
    assert client.get("/api/v1/health").status_code == 200
    assert store_files(api_server.store_dir) == before
    assert _count(api_server.database_url, "controllers") == rows


def test_corrupted_artefact_is_not_served(client, obj, api_server):
    actor = weights(41)
    r = _upload(client, obj["id"], actor, weights(42, "critic"))
    digest = r.json()["agent"]["actor"]["digest"]
    path = api_server.store_dir / "objects" / digest[:2] / digest
    original = path.read_bytes()
    path.write_bytes(original[:-1] + bytes([original[-1] ^ 1]))
    try:
        d = client.get(f"/api/v1/controllers/{r.json()['id']}/agent")
        assert d.status_code == 500 and "corrupted" in d.json()["detail"]
    finally:
        path.write_bytes(original)


def test_upload_idempotency(client, obj, api_server):
    key = f"upload-{obj['id']}"
    data = {"object_id": str(obj["id"]), "gains": json.dumps(GAINS)}

    def files(seed):
        return {"actor": ("a", weights(seed)), "critic": ("c", weights(seed + 1, "critic"))}

    first = client.post("/api/v1/controllers", data=data, files=files(51), headers={"Idempotency-Key": key})
    again = client.post("/api/v1/controllers", data=data, files=files(51), headers={"Idempotency-Key": key})
    assert first.status_code == again.status_code == 201 and first.json() == again.json()
    before = store_files(api_server.store_dir)
    other = client.post("/api/v1/controllers", data=data, files=files(61), headers={"Idempotency-Key": key})
    assert other.status_code == 409
    assert len(_reclaimed_by_the_collection(api_server, before)) == 2  # the refused request's files
