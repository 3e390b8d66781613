"""POST /api/v1/objects with a CAD file (multipart, step 11) and /objects/preview: 201 with the object
as for JSON, 422 naming the field and the reason, the upload limit, idempotent replays."""

from __future__ import annotations

import pytest

from app.control.etcl import features
from app.control.geometry import parse_assembly_object
from cad.parts import HEXAGON, cylinder, dxf_bytes, export, extrude, loft, ring, rotated

pytestmark = pytest.mark.services

STL = "application/octet-stream"


def test_an_stl_is_stored_as_its_object(client):
    files = {"file": ("pin-d10.stl", export(cylinder(5.0, 20.0, 64), "stl"), STL)}
    r = client.post("/api/v1/objects", files=files, data={"clearance_mm": "0.05"})
    assert r.status_code == 201, r.text
    out = r.json()
    assert out["name"] == "pin-d10" and out["geometry"]["section"] == {"kind": "circle", "radius_mm": 5.0, "offset_mm": [0.0, 0.0]}
    assert out["geometry"]["clearance_mm"] == 0.05 and out["geometry"]["depth_mm"] == 20.0
    assert out["features"]["shape_scale"] == pytest.approx(features(parse_assembly_object(out["geometry"]))["shape_scale"])
    assert client.get(f"/api/v1/objects/{out['id']}").json() == out
    # the import report is kept with the object (its page shows it); JSON geometry has none
    assert out["cad_import"]["file"] == "pin-d10.stl" and out["cad_import"]["format"] == "stl" and out["cad_import"]["kind"] == "circle"
    listed = client.get("/api/v1/objects", params={"limit": 200}).json()["items"]
    assert next(o for o in listed if o["id"] == out["id"]) == out


def test_a_dxf_with_its_depth_name_and_units(client):
    data = dxf_bytes(lambda m: m.add_lwpolyline(HEXAGON, close=True), units=0)  # unitless drawing
    r = client.post("/api/v1/objects", files={"file": ("hex.dxf", data, "image/vnd.dxf")},
                    data={"name": "hex-C1", "depth_mm": "15", "units": "mm"})
    assert r.status_code == 201, r.text
    g = r.json()["geometry"]
    assert g["name"] == "hex-C1" and g["depth_mm"] == 15 and g["section"]["kind"] == "regular_polygon"


@pytest.mark.parametrize(("filename", "data", "form", "field", "words"), [
    ("taper.stl", export(loft(ring(5.0), ring(4.8), 20.0), "stl"), {}, "file", "not columnar"),
    ("twist.stl", export(loft(HEXAGON, rotated(HEXAGON, 10.0), 20.0), "stl"), {}, "file", "not columnar"),
    ("notes.stl", b"meeting notes, not a mesh\n" * 10, {}, "file", "no triangle mesh"),
    ("part.step.txt", b"hello", {}, "file", "unknown file type"),
    ("disc.dxf", dxf_bytes(lambda m: m.add_circle((0, 0), 5)), {}, "depth_mm", "required"),
    ("pin.stl", export(cylinder(), "stl"), {"depth_mm": "deep"}, "depth_mm", "valid number"),
    ("pin.stl", export(cylinder(), "stl"), {"depth_mm": "nan"}, "depth_mm", "finite number"),
    ("pin.stl", export(cylinder(), "stl"), {"units": "furlong"}, "units", "'mm', 'cm'"),
    # the form has the JSON contract's rules, as the OpenAPI form says (schemathesis found "" refused late)
    ("pin.stl", export(cylinder(), "stl"), {"name": ""}, "name", "at least 1 character"),
    ("pin.stl", export(cylinder(), "stl"), {"axis": "diagonal"}, "axis", "three numbers"),
    ("pin.stl", export(cylinder(), "stl"), {"clearance_mm": "9"}, "clearance_mm", "inscribed"),
    ("pin.stl", export(cylinder(), "stl"), {"colour": "red"}, "colour", "unknown field"),
])
def test_refused_uploads_are_422_with_the_field(client, filename, data, form, field, words):
    before = client.get("/api/v1/objects", params={"limit": 200}).json()["items"]
    r = client.post("/api/v1/objects", files={"file": (filename, data, STL)}, data=form)
    assert r.status_code == 422, r.text
    errors = r.json()["errors"]
    assert [e["field"] for e in errors] == [field] and words in errors[0]["reason"], errors
    assert client.get("/api/v1/objects", params={"limit": 200}).json()["items"] == before


def test_a_form_without_a_file(client):
    r = client.post("/api/v1/objects", data={"name": "nothing"}, files={"file2": ("x.stl", b"x", STL)})
    assert r.status_code == 422
    assert {e["field"] for e in r.json()["errors"]} == {"file", "file2"}


def test_the_upload_limit_applies(client):
    big = export(cylinder(5.0, 20.0, 12_000), "stl")  # 48,000 faces: 2.4 MB, over the test limit of 2 MiB
    assert len(big) > 2 * 1024 * 1024
    r = client.post("/api/v1/objects", files={"file": ("big.stl", big, STL)})
    assert r.status_code == 413


def test_an_idempotent_upload_replays_and_another_file_conflicts(client):
    key = {"Idempotency-Key": "cad-upload-1"}
    files = {"file": ("hex.stl", export(extrude(HEXAGON, 12.0), "stl"), STL)}
    first = client.post("/api/v1/objects", files=files, headers=key)
    again = client.post("/api/v1/objects", files=files, headers=key)
    assert first.status_code == again.status_code == 201 and again.json()["id"] == first.json()["id"]
    other = client.post("/api/v1/objects", files={"file": ("hex.stl", export(extrude(HEXAGON, 13.0), "stl"), STL)}, headers=key)
    assert other.status_code == 409


def test_preview_stores_nothing(client, keys, api_server):
    before = client.get("/api/v1/objects", params={"limit": 200}).json()["items"]
    with api_server.client(keys["read"]) as reader:
        r = reader.post("/api/v1/objects/preview", files={"file": ("pin.stl", export(cylinder(4.0, 10.0, 48), "stl"), STL)})
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["object"]["section"]["kind"] == "circle" and body["import"]["format"] == "stl"
        assert body["features"]["R_hat_mm"] == pytest.approx(4.0)
        bad = reader.post("/api/v1/objects/preview", files={"file": ("t.stl", export(loft(ring(5.0), ring(4.5), 20.0), "stl"), STL)})
        assert bad.status_code == 422 and bad.json()["errors"][0]["field"] == "file"
        # JSON works too (the same contract)
        j = reader.post("/api/v1/objects/preview", json={"name": "c", "section": {"kind": "circle", "radius_mm": 3}, "depth_mm": 10})
        assert j.status_code == 200 and j.json()["import"] is None
    assert client.get("/api/v1/objects", params={"limit": 200}).json()["items"] == before


def test_other_content_types_are_415(client):
    r = client.post("/api/v1/objects", content=b"solid x", headers={"Content-Type": "model/stl"})
    assert r.status_code == 415
