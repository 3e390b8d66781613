"""Objects over HTTP against a real uvicorn server (SQLite and PostgreSQL): CRUD, 422s, paging, idempotency, ETCL."""

from __future__ import annotations

import pytest

from api.helpers import GAINS, cuboid, pentagon, unique
from app.control.etcl import Gains, Reference, features, reconfigure
from app.control.geometry import GeometryError, parse_assembly_object

pytestmark = pytest.mark.services


def test_create_get_and_features(client):
    body = pentagon()
    r = client.post("/api/v1/objects", json=body)
    assert r.status_code == 201, r.text
    out = r.json()
    assert r.headers["location"] == f"/api/v1/objects/{out['id']}"
    expected = features(parse_assembly_object(body))
    for k in ("R_hat_mm", "area_mm2", "depth_mm"):
        assert out["features"][k] == pytest.approx(expected[k], rel=1e-12)
    assert out["features"]["shape_scale"] == pytest.approx(expected["shape_scale"], rel=1e-12)
    assert out["features"]["plant_gain"] == pytest.approx(expected["plant_gain"], rel=1e-12)
    assert out["geometry"]["section"]["sides"] == 5
    got = client.get(f"/api/v1/objects/{out['id']}")
    assert got.status_code == 200 and got.json() == out


BAD = [
    {"name": "zero", "section": {"kind": "polygon", "vertices_mm": [[0, 0], [1, 1], [2, 2]]}, "depth_mm": 10},
    {"name": "bowtie", "section": {"kind": "polygon", "vertices_mm": [[0, 0], [5, 5], [5, 0], [0, 5]]}, "depth_mm": 10},
    {"name": "loose", "section": {"kind": "circle", "radius_mm": 1.0}, "depth_mm": 10, "clearance_mm": 2.0},
    {"name": "apart", "section": {"kind": "union", "parts": [{"kind": "circle", "radius_mm": 1}, {"kind": "circle", "radius_mm": 1, "offset_mm": [10, 0]}]}, "depth_mm": 10},
    {"name": "neg", "section": {"kind": "circle", "radius_mm": -3}, "depth_mm": 10},
    {"name": "extra", "section": {"kind": "circle", "radius_mm": 3, "colour": "red"}, "depth_mm": 10},
    {"name": "kind", "section": {"kind": "star", "points": 5}, "depth_mm": 10},
    {"name": "nodepth", "section": {"kind": "rectangle", "width_mm": 3, "height_mm": 3}},
]


@pytest.mark.parametrize("bad", BAD, ids=[b["name"] for b in BAD])
def test_bad_geometry_gets_the_cli_messages(client, bad):
    with pytest.raises(GeometryError) as cli:
        parse_assembly_object(bad)  # what `refit geometry show` reports
    before = client.get("/api/v1/objects", params={"name": bad["name"]}).json()["items"]
    r = client.post("/api/v1/objects", json=bad)
    assert r.status_code == 422, r.text
    assert r.json()["errors"] == cli.value.as_dicts()
    assert all(e["field"] in r.json()["detail"] for e in r.json()["errors"])
    assert client.get("/api/v1/objects", params={"name": bad["name"]}).json()["items"] == before


def test_malformed_json_is_a_422_with_a_message(client):
    r = client.post("/api/v1/objects", content=b'{"name": ', headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert r.json()["errors"][0]["field"] == "(body)"


def test_pagination_is_stable_and_complete(client):
    name = unique("paged")
    ids = [client.post("/api/v1/objects", json=cuboid(name, side=5 + i)).json()["id"] for i in range(7)]
    seen, cursor, pages = [], None, 0
    while True:
        params = {"name": name, "limit": 3, **({"cursor": cursor} if cursor else {})}
        page = client.get("/api/v1/objects", params=params).json()
        seen += [o["id"] for o in page["items"]]
        pages += 1
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert seen == ids and pages == 3
    # Objects created after a page was served do not disturb the order of the pages already seen.
    first = client.get("/api/v1/objects", params={"name": name, "limit": 3}).json()
    assert [o["id"] for o in first["items"]] == ids[:3]


@pytest.mark.parametrize("params", [{"limit": 0}, {"limit": 201}, {"cursor": "not-a-cursor"}, {"cursor": "eyJhZnRlciI6IC0xfQ"}])
def test_bad_page_parameters(client, params):
    r = client.get("/api/v1/objects", params=params)
    assert r.status_code == 422
    assert r.json()["errors"][0]["field"] in ("limit", "cursor")


def test_idempotency_key_replays_and_conflicts(client):
    key = unique("idem")
    body = cuboid()
    first = client.post("/api/v1/objects", json=body, headers={"Idempotency-Key": key})
    again = client.post("/api/v1/objects", json=body, headers={"Idempotency-Key": key})
    assert first.status_code == again.status_code == 201
    assert again.json() == first.json() and again.headers.get("idempotent-replayed") == "true"
    assert len(client.get("/api/v1/objects", params={"name": body["name"]}).json()["items"]) == 1
    other = client.post("/api/v1/objects", json={**body, "depth_mm": 30.0}, headers={"Idempotency-Key": key})
    assert other.status_code == 409 and "Idempotency-Key" in other.json()["detail"]
    fresh = client.post("/api/v1/objects", json=body)  # without a key, a second object
    assert fresh.status_code == 201 and fresh.json()["id"] != first.json()["id"]


def test_delete_refused_while_a_controller_uses_it(client):
    obj = client.post("/api/v1/objects", json=cuboid()).json()
    ctrl = client.post("/api/v1/controllers", json={"object_id": obj["id"], "gains": GAINS})
    assert ctrl.status_code == 201, ctrl.text
    r = client.delete(f"/api/v1/objects/{obj['id']}")
    assert r.status_code == 409 and "controller" in r.json()["detail"]
    lone = client.post("/api/v1/objects", json=cuboid()).json()
    assert client.delete(f"/api/v1/objects/{lone['id']}").status_code == 204
    assert client.get(f"/api/v1/objects/{lone['id']}").status_code == 404
    assert client.delete(f"/api/v1/objects/{lone['id']}").status_code == 404


@pytest.mark.parametrize("law", ["theorem", "paper"])
def test_etcl_matches_the_library(client, law):
    ref_body, target_body = cuboid(), pentagon()
    ref = client.post("/api/v1/objects", json=ref_body).json()
    target = client.post("/api/v1/objects", json=target_body).json()
    ctrl = client.post("/api/v1/controllers", json={"object_id": ref["id"], "gains": GAINS}).json()
    r = client.get(f"/api/v1/objects/{target['id']}/etcl", params={"reference": ctrl["id"], "law": law})
    assert r.status_code == 200, r.text
    expected = reconfigure(parse_assembly_object(target_body), [Reference(parse_assembly_object(ref_body), Gains.from_dict(GAINS))], law)
    assert r.json()["gains"] == pytest.approx(expected.gains.as_dict(), rel=1e-12)
    assert r.json()["per_reference"][0]["controller_id"] == ctrl["id"]
    missing = client.get(f"/api/v1/objects/{target['id']}/etcl", params={"reference": 10**9})
    assert missing.status_code == 404 and missing.json()["errors"][0]["field"] == "reference"


def test_racing_requests_with_one_idempotency_key_make_one_object(client, api_server, keys):
    """Eight simultaneous POSTs with one key: one object, eight identical answers."""
    from concurrent.futures import ThreadPoolExecutor

    body, key = cuboid(), unique("race")

    def post(_):
        with api_server.client(keys["write"]) as c:
            return c.post("/api/v1/objects", json=body, headers={"Idempotency-Key": key})

    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(post, range(8)))
    assert {r.status_code for r in answers} == {201}
    assert len({r.json()["id"] for r in answers}) == 1
    assert len(client.get("/api/v1/objects", params={"name": body["name"]}).json()["items"]) == 1
