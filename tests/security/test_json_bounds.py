"""Free-form JSON, numbers and connections at their bounds (issue 31 items 3, 4, 8 and 9).

One `refit serve` for the module, with short header and body timeouts (1 s) so that the slow-client
cases take seconds: `metrics` past its bounds is a 422 naming it; lists of controllers carry no metrics
unless asked, and 20 controllers at the bounds listed 4 times at once leave the server under 600 MB;
a 5,000-digit integer and gains of 1e308 are 422s, not 500s; a second X-API-Key is a 400; a delete
racing a job's creation never answers 500 and never lets both succeed; a connection that sends half a
request head, or half a body, is closed within the timeouts.
"""

from __future__ import annotations

import datetime as dt
import json
import socket
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest

from app.api.json_bounds import MAX_FREE_JSON_BYTES, MAX_FREE_JSON_ELEMENTS
from servers import ApiServer, start_api

GAINS = {"x": 3.39e-5, "y": 3.39e-5, "z": 5.0e-5, "alpha": 1.2e-2, "beta": 1.2e-2, "gamma": 8.0e-3}
HEADER_TIMEOUT_S = BODY_TIMEOUT_S = 1.0


def _cuboid(name: str, width: float = 5.0) -> dict:
    return {"name": name, "section": {"kind": "rectangle", "width_mm": width, "height_mm": 8.0}, "depth_mm": 20.0}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ApiServer]:
    workdir = tmp_path_factory.mktemp("json-bounds")
    api = start_api(f"sqlite:///{workdir / 'refit.sqlite3'}", workdir, REFIT_HEADER_TIMEOUT_S=str(HEADER_TIMEOUT_S),
                    REFIT_BODY_TIMEOUT_S=str(BODY_TIMEOUT_S))
    yield api
    alive = api.process.poll() is None
    api.stop()
    assert alive, f"the server died:\n{api.log()[-4000:]}"


@pytest.fixture(scope="module")
def client(server: ApiServer) -> Iterator[httpx.Client]:
    with server.client(server.admin_key) as c:
        yield c


@pytest.fixture(scope="module")
def obj(client: httpx.Client) -> dict:
    r = client.post("/api/v1/objects", json=_cuboid("bounds-source"))
    assert r.status_code == 201, r.text
    return r.json()


def _fields(r: httpx.Response) -> dict[str, str]:
    return {e["field"]: e["reason"] for e in r.json()["errors"]}


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_metrics_past_their_bounds_are_refused_naming_the_field(client, obj):
    many = client.post("/api/v1/controllers", json={"object_id": obj["id"], "gains": GAINS,
                                                    "metrics": {"runs": [[]] * 349_000}})
    assert many.status_code == 422, many.text
    assert "holds at least 349,00" in _fields(many)["metrics"] and "more than 4,096" in _fields(many)["metrics"]
    # just past the bound, the decoded value is counted exactly
    over = client.post("/api/v1/controllers", json={"object_id": obj["id"], "gains": GAINS,
                                                    "metrics": {"runs": [0] * MAX_FREE_JSON_ELEMENTS}})
    assert over.status_code == 422 and "holds 4,098 elements, more than 4,096" in _fields(over)["metrics"], over.text
    big = client.post("/api/v1/controllers", json={"object_id": obj["id"], "gains": GAINS,
                                                   "metrics": {"note": "x" * (MAX_FREE_JSON_BYTES + 1)}})
    assert big.status_code == 422 and "bytes as JSON, more than 65,536" in _fields(big)["metrics"], big.text
    # the multipart form's metrics field has the same bounds
    fields = {"object_id": str(obj["id"]), "gains": json.dumps(GAINS), "metrics": json.dumps({"runs": [0] * MAX_FREE_JSON_ELEMENTS})}
    form = client.post("/api/v1/controllers", files={k: (None, v) for k, v in fields.items()})  # multipart, no file
    assert form.status_code == 422 and "elements, more than 4,096" in _fields(form)["metrics"], form.text


def test_lists_carry_metrics_only_when_asked_and_stay_small(server, client, obj):
    # 20 controllers at the bounds: 3,802 elements and about 64.6 kB of metrics each
    metrics = {"runs": ["r" * 14] * 3800}
    assert len(json.dumps(metrics, separators=(",", ":"))) <= MAX_FREE_JSON_BYTES
    for i in range(20):
        r = client.post("/api/v1/controllers", json={"object_id": obj["id"], "name": f"big-{i}", "gains": GAINS,
                                                     "metrics": metrics})
        assert r.status_code == 201, r.text
    plain = client.get("/api/v1/controllers", params={"object_id": obj["id"], "limit": 200})
    assert plain.status_code == 200 and len(plain.json()["items"]) >= 20
    assert all(c["metrics"] is None for c in plain.json()["items"])
    assert len(plain.content) < 20_000  # a page of 20 without metrics, against 1.3 MB with them

    def listing(_: int) -> int:
        with server.client(server.admin_key) as c:
            page = c.get("/api/v1/controllers", params={"object_id": obj["id"], "limit": 200, "include": "metrics"})
            assert page.status_code == 200
            assert all(c["metrics"] == metrics for c in page.json()["items"] if c["name"].startswith("big-"))
            return len(page.content)

    with ThreadPoolExecutor(4) as pool:
        sizes = list(pool.map(listing, range(8)))
    assert min(sizes) > 20 * 60_000
    assert _rss_mb(server.process.pid) < 600
    detail = client.get(f"/api/v1/controllers/{plain.json()['items'][-1]['id']}")
    assert detail.json()["metrics"] == metrics  # the detail route always has them


@pytest.mark.parametrize("path", ["/api/v1/objects", "/api/v1/objects/preview", "/api/v1/controllers"])
def test_an_integer_of_5000_digits_is_a_422(client, obj, path):
    digits = "7" * 5000
    body = {"/api/v1/controllers": f'{{"object_id": {obj["id"]}, "gains": {json.dumps(GAINS)}, "metrics": {{"n": {digits}}}}}',
            }.get(path, f'{{"name": "long", "section": {{"kind": "rectangle", "width_mm": {digits}, "height_mm": 8}}, "depth_mm": 20}}')
    r = client.post(path, content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert "5,000 digits" in _fields(r)["(body)"]


def test_gains_outside_the_physical_range_are_refused_at_entry(client, obj):
    for bad, field in (({**GAINS, "x": 1e308}, "gains.x"), ({**GAINS, "gamma": 1e-300}, "gains.gamma")):
        r = client.post("/api/v1/controllers", json={"object_id": obj["id"], "gains": bad})
        assert r.status_code == 422 and field in _fields(r), r.text
    assert client.post("/api/v1/controllers", json={"object_id": obj["id"], "gains": {**GAINS, "alpha": 3.4e5}}).status_code == 201


def test_a_second_api_key_header_is_a_400(server):
    with httpx.Client(base_url=server.base_url, timeout=10) as c:
        r = c.get("/api/v1/objects", headers=[("X-API-Key", "not-a-key-at-all-000"), ("X-API-Key", server.admin_key)])
    assert r.status_code == 400 and "more than one X-API-Key" in r.json()["detail"], r.text


def test_a_delete_racing_a_job_never_answers_500_and_never_both_succeed(server, client, obj):
    source = client.post("/api/v1/controllers", json={"object_id": obj["id"], "name": "race-source", "gains": GAINS})
    assert source.status_code == 201, source.text
    outcomes = []
    for i in range(10):
        target = client.post("/api/v1/objects", json=_cuboid(f"race-{i}", 5.0 + 0.1 * i)).json()
        start = threading.Barrier(2)

        def delete() -> httpx.Response:
            with server.client(server.admin_key) as c:
                start.wait()
                return c.delete(f"/api/v1/objects/{target['id']}")

        def queue() -> httpx.Response:
            with server.client(server.admin_key) as c:
                start.wait()
                return c.post("/api/v1/reconfigurations", json={"target_object_id": target["id"], "method": "schedule",
                                                                "source_controller_ids": [source.json()["id"]]})

        with ThreadPoolExecutor(2) as pool:
            deleted, queued = (f.result() for f in [pool.submit(delete), pool.submit(queue)])
        assert deleted.status_code in (204, 409), deleted.text
        assert queued.status_code in (202, 404, 409), queued.text
        assert not (deleted.status_code == 204 and queued.status_code == 202), "a queued job lost its target"
        if queued.status_code == 202:  # keep the key under its job quota
            client.post(f"/api/v1/reconfigurations/{queued.json()['id']}/cancel")
        outcomes.append((deleted.status_code, queued.status_code))
    assert len(outcomes) == 10


def _closed_within(sock: socket.socket, seconds: float) -> tuple[float, bytes]:
    """(seconds until the server closed the connection, what it sent before)."""
    sock.settimeout(seconds)
    t0, received = time.monotonic(), b""
    while chunk := sock.recv(4096):
        received += chunk
    return time.monotonic() - t0, received


def test_a_half_sent_request_head_is_closed_within_the_header_timeout(server):
    host, port = server.base_url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as idle, \
            socket.create_connection((host, int(port)), timeout=10) as half:
        half.sendall(b"GET /api/v1/health HTTP/1.1\r\nHost: x\r\nX-Partial: ")
        for sock in (idle, half):
            took, received = _closed_within(sock, HEADER_TIMEOUT_S + 5)
            assert received == b"" and took < HEADER_TIMEOUT_S + 3
    with socket.create_connection((host, int(port)), timeout=10) as kept:  # a whole request is answered as before
        kept.sendall(b"GET /api/v1/health HTTP/1.1\r\nHost: x\r\n\r\n")
        assert kept.recv(4096).startswith(b"HTTP/1.1 200")


def test_a_body_that_stops_half_way_is_a_408_within_the_body_timeout(server):
    host, port = server.base_url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as sock:
        sock.sendall(b"POST /api/v1/objects HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                     b"X-API-Key: " + server.admin_key.encode() + b"\r\nContent-Length: 100\r\n\r\n{\"name\":")
        took, received = _closed_within(sock, BODY_TIMEOUT_S + 5)
    assert received.startswith(b"HTTP/1.1 408"), received[:200]
    assert took < BODY_TIMEOUT_S + 3


def test_a_remembered_key_is_forgotten_when_revoked_here_and_never_outlives_its_expiry(server, client):
    from app.api.key_cache import KeyCache
    from app.registry.keys import KeyRefused

    key = client.post("/api/v1/keys", json={"scope": "read", "label": "cached"}).json()
    with server.client(key["key"]) as reader:
        assert reader.get("/api/v1/objects").status_code == 200  # now remembered for REFIT_KEY_CACHE_S
        assert client.delete(f"/api/v1/keys/{key['id']}").status_code == 204
        assert reader.get("/api/v1/objects").status_code == 401  # forgotten by the revocation, not 1 s later

    now = [0.0]
    calls: list[str] = []

    class Found:
        key_id, scope, expires_at = 7, "read", None

    def lookup(k: str) -> Found:
        calls.append(k)
        if k == "bad":
            raise KeyRefused("unknown")
        return Found()

    cache = KeyCache(lookup, ttl_s=1.0, clock=lambda: now[0])
    cache("good"), cache("good")
    assert calls == ["good"]  # the second within the second is remembered
    now[0] = 1.5
    cache("good")
    assert calls == ["good", "good"]  # and looked up again after it
    for _ in range(2):
        with pytest.raises(KeyRefused):
            cache("bad")
    assert calls.count("bad") == 2  # a refused key is never remembered
    cache.forget(7)
    cache("good")
    assert calls[-1] == "good" and len(calls) == 5
    Found.expires_at = dt.datetime(2000, 1, 1)  # already expired: not remembered at all
    cache.forget(7)
    now[0] = 10.0
    cache("good"), cache("good")
    assert len(calls) == 7
