"""Crafted requests that used to answer 500 (found from outside, issue 13), and the step-10 security
and protocol rules: every case runs on SQLite and on PostgreSQL against a real `refit serve`."""

from __future__ import annotations

import base64
import json
from concurrent.futures import ThreadPoolExecutor

from urllib.parse import urlparse

import pytest

from api.helpers import GAINS, cuboid, weights
from api.test_service import _raw

pytestmark = pytest.mark.services

LISTS = ("/api/v1/objects", "/api/v1/controllers", "/api/v1/reconfigurations", "/api/v1/keys")


def _cursor(after) -> str:
    return base64.urlsafe_b64encode(json.dumps({"after": after}).encode()).decode().rstrip("=")


def _nested(depth: int) -> dict:
    value: dict = {}
    for _ in range(depth):
        value = {"a": value}
    return value


def _problem(r, status: int, field: str | None = None) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    body = r.json()
    assert body["status"] == status and body["title"] and body["type"] == "about:blank" and body["detail"], body
    if field is not None:
        assert field in [e["field"] for e in body["errors"]], body
    return body


def test_a_tiny_parts_gains_are_stored_listed_and_read(client):
    """alpha of a 0.2 mm radius, 0.5 mm deep cylinder is about 3.4e5 rad/(N m): above the old output
    limit of 1000, after which every controller list and the ETCL route answered 500."""
    ref = client.post("/api/v1/objects", json=cuboid()).json()
    ref_ctrl = client.post("/api/v1/controllers", json={"object_id": ref["id"], "gains": GAINS}).json()
    tiny = client.post("/api/v1/objects", json={"name": "tiny", "section": {"kind": "circle", "radius_mm": 0.2},
                                                "depth_mm": 0.5, "clearance_mm": 0.01})
    assert tiny.status_code == 201, tiny.text
    etcl = client.get(f"/api/v1/objects/{tiny.json()['id']}/etcl", params={"reference": ref_ctrl["id"]})
    assert etcl.status_code == 200, etcl.text
    gains = etcl.json()["gains"]
    assert gains["alpha"] > 1e3
    stored = client.post("/api/v1/controllers", json={"object_id": tiny.json()["id"], "gains": gains})
    assert stored.status_code == 201, stored.text
    assert client.get(f"/api/v1/controllers/{stored.json()['id']}").json()["gains"] == gains
    assert client.get("/api/v1/controllers", params={"limit": 200}).status_code == 200
    bad = client.post("/api/v1/controllers", json={"object_id": ref["id"], "gains": {**GAINS, "x": -1.0}})
    _problem(bad, 422, "gains.x")


@pytest.mark.parametrize("after", [2**63, 2**31, -1, "1", None, 1.5])
def test_a_cursor_out_of_range_is_422_on_every_list(api_server, keys, after):
    with api_server.client(keys["admin"]) as c:
        for path in LISTS:
            _problem(c.get(path, params={"cursor": _cursor(after)}), 422, "cursor")


def test_deep_json_is_422_on_every_route(api_server, keys):
    deep = _nested(600)
    with api_server.client(keys["admin"]) as c:
        obj = c.post("/api/v1/objects", json=cuboid()).json()
        for path, body in (("/api/v1/controllers", {"object_id": obj["id"], "gains": GAINS, "metrics": deep}),
                           ("/api/v1/objects", {**cuboid(), "section": deep}),
                           ("/api/v1/reconfigurations", {"target_object_id": obj["id"], "x": deep}),
                           ("/api/v1/keys", {"scope": "read", "label": deep})):
            _problem(c.post(path, json=body), 422, "(body)")
        # 40 levels pass the body's bound (64) but not that of `metrics` (32); in a form field too
        r = c.post("/api/v1/controllers", json={"object_id": obj["id"], "gains": GAINS, "metrics": _nested(40)})
        _problem(r, 422, "metrics")
        r = c.post("/api/v1/controllers", data={"object_id": str(obj["id"]), "gains": json.dumps(GAINS),
                                                "metrics": json.dumps(deep)},
                   files={"actor": ("a", weights(1)), "critic": ("c", weights(2, "critic"))})
        _problem(r, 422, "metrics")
        ok = c.post("/api/v1/controllers", json={"object_id": obj["id"], "gains": GAINS, "metrics": _nested(20)})
        assert ok.status_code == 201, ok.text


def test_nul_in_a_text_filter_is_422(client):
    _problem(client.get("/api/v1/objects", params={"name": "a\x00b"}), 422, "name")
    assert client.get("/api/v1/objects", params={"name": "no such name"}).json()["items"] == []


def test_racing_train_requests_with_one_key_make_one_job(client, api_server, keys):
    obj = client.post("/api/v1/objects", json=cuboid()).json()
    ctrl = client.post("/api/v1/controllers", json={"object_id": obj["id"], "gains": GAINS}).json()
    key = f"race-{ctrl['id']}"

    def post(_):
        with api_server.client(keys["write"]) as c:
            return c.post(f"/api/v1/controllers/{ctrl['id']}/train", json={"episodes": 3}, headers={"Idempotency-Key": key})

    with ThreadPoolExecutor(16) as pool:
        answers = list(pool.map(post, range(16)))
    assert [r.status_code for r in answers] == [202] * 16, [r.text for r in answers if r.status_code != 202]
    assert len({r.json()["id"] for r in answers}) == 1
    assert {r.headers["Location"] for r in answers} == {f"/api/v1/jobs/{answers[0].json()['id']}"}
    # the job no worker runs here is cancelled at once (queued, nobody holds it), and only once
    job_id = answers[0].json()["id"]
    cancelled = client.post(f"/api/v1/reconfigurations/{job_id}/cancel")
    assert cancelled.status_code == 202 and cancelled.json()["state"] == "cancelled", cancelled.text
    _problem(client.post(f"/api/v1/reconfigurations/{job_id}/cancel"), 409)
    _problem(client.post("/api/v1/reconfigurations/2147483000/cancel"), 404)


def test_401_names_the_scheme_and_comes_before_the_body(api_server):
    with api_server.client() as anon:
        r = anon.get("/api/v1/objects")
        _problem(r, 401)
        assert r.headers["WWW-Authenticate"].startswith("ApiKey")
    with api_server.client("rk_unknown") as bogus:
        assert bogus.post("/api/v1/objects", json=cuboid()).headers["WWW-Authenticate"].startswith("ApiKey")
    # a declared 1 GB upload without a key: the 401 comes at once, no byte of the body is sent or read
    u = urlparse(api_server.base_url)
    for path, ctype in (("/api/v1/controllers", "multipart/form-data; boundary=x"), ("/api/v1/objects", "application/json")):
        head = f"POST {path} HTTP/1.1\r\nHost: {u.netloc}\r\nContent-Type: {ctype}\r\nContent-Length: {10**9}\r\n\r\n"
        status, body = _raw(api_server, head)
        assert status == 401 and b"API key" in body


def test_the_upload_limit_is_only_for_the_upload_route(api_server, keys):
    """TEST_LIMITS: JSON 256 KiB, uploads 2 MiB. A 1 MiB multipart body is too large for any other route."""
    u = urlparse(api_server.base_url)
    head = (f"POST /api/v1/objects HTTP/1.1\r\nHost: {u.netloc}\r\nX-API-Key: {keys['write']}\r\n"
            f"Content-Type: multipart/form-data; boundary=x\r\nContent-Length: {1 << 20}\r\n\r\n")
    status, body = _raw(api_server, head)
    assert status == 413 and b"larger than the limit of 262144" in body
    with api_server.client(keys["write"]) as c:
        obj = c.post("/api/v1/objects", json=cuboid()).json()
        files = {"actor": ("a", weights(7, hidden=(256, 256))), "critic": ("c", weights(8, "critic", hidden=(256, 256)))}  # 2 x 276 KiB
        r = c.post("/api/v1/controllers", data={"object_id": str(obj["id"]), "gains": json.dumps(GAINS)}, files=files)
        assert r.status_code == 201, r.text  # over the JSON limit, under the upload limit


def test_created_resources_have_a_location(api_server, keys):
    with api_server.client(keys["admin"]) as c:
        k = c.post("/api/v1/keys", json={"scope": "read", "label": "located"})
        assert k.status_code == 201 and c.get(k.headers["Location"]).json()["id"] == k.json()["id"]
        first = c.post("/api/v1/objects", json=cuboid("located"), headers={"Idempotency-Key": "loc-1"})
        again = c.post("/api/v1/objects", json=cuboid("located"), headers={"Idempotency-Key": "loc-1"})
        assert first.status_code == again.status_code == 201
        assert first.headers["Location"] == again.headers["Location"] == f"/api/v1/objects/{first.json()['id']}"
        assert again.headers["Idempotent-Replayed"] == "true"
        assert c.get(first.headers["Location"]).status_code == 200


def test_downloads_are_streamed_with_etag_and_range(api_server, keys):
    actor = weights(91, hidden=(64, 64))
    with api_server.client(keys["write"]) as c:
        obj = c.post("/api/v1/objects", json=cuboid()).json()
        ctrl = c.post("/api/v1/controllers", data={"object_id": str(obj["id"]), "gains": json.dumps(GAINS)},
                      files={"actor": ("a", actor), "critic": ("c", weights(92, "critic", hidden=(64, 64)))}).json()
        url = f"/api/v1/controllers/{ctrl['id']}/agent"
        whole = c.get(url)
        assert whole.status_code == 200 and whole.content == actor and whole.headers["accept-ranges"] == "bytes"
        etag = whole.headers["ETag"]
        assert etag == f'"{ctrl["agent"]["actor"]["digest"]}"'
        part = c.get(url, headers={"Range": "bytes=8-23"})
        assert part.status_code == 206 and part.content == actor[8:24], part.headers
        assert part.headers["content-range"] == f"bytes 8-23/{len(actor)}"
        assert c.get(url, headers={"If-None-Match": etag}).status_code == 304
        stale = c.get(url, headers={"Range": "bytes=0-3", "If-Range": '"0000"'})  # a changed ETag: the whole file
        assert stale.status_code == 200 and stale.content == actor


def test_an_unknown_query_parameter_is_422(client):
    """Found by schemathesis' negative_data_rejection: `?kindd=source` used to list every controller."""
    _problem(client.get("/api/v1/controllers", params={"kindd": "source"}), 422, "kindd")
    assert client.get("/api/v1/controllers", params={"kind": "source", "limit": 1}).status_code == 200
