"""The new-object form with a CAD file: the extracted section is previewed, with its sizes and shape
scales, before it is stored; a refused file shows the server's reason next to the file field, in the
form's words, and stores nothing; a cone and a twisted prism are refused each with its own reason."""

from __future__ import annotations

import numpy as np
import pytest
from playwright.sync_api import expect

from browser.harness import open_page, screenshot
from cad.parts import HEXAGON, cone, dxf_bytes, export, extrude, loft, ring, rotated
from servers import ApiServer


@pytest.fixture()
def page_(browser, web_server: ApiServer):
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/objects")
        page.wait_for_selector("#geometry-form")
        page.select_option("#f-section\\.kind", "cad_file")
        yield page, log


def _stored(server: ApiServer) -> dict[str, dict]:
    with server.client(server.admin_key) as c:
        return {o["name"]: o for o in c.get("/api/v1/objects", params={"limit": 200}).json()["items"]}


def _choose(page, name: str, data: bytes) -> None:
    page.set_input_files("#f-file", files=[{"name": name, "mimeType": "application/octet-stream", "buffer": data}])


def test_an_stl_is_previewed_then_stored(page_, web_server):
    page, log = page_
    page.fill("#f-name", "ui-hex-prism")
    _choose(page, "hex.stl", export(extrude(HEXAGON, 18.0), "stl"))
    expect(page.locator("#cad-summary")).to_contain_text("regular_polygon section, depth 18 mm")
    page.wait_for_selector("#section-preview svg polygon")
    # the sizes, to check the units before storing: the hexagon's circumradius 8 mm spans 16 x 13.86 mm
    dims = page.locator("#cad-dimensions").inner_text()
    assert "6 · 8" in dims and "16 × 13.86" in dims and "18" in dims and "shape scales" in dims, dims
    assert "ui-hex-prism" not in _stored(web_server)  # previewing stores nothing
    screenshot(page, "objects-cad-preview")
    page.click("#geometry-submit")
    page.wait_for_selector('.notice.ok:has-text("ui-hex-prism")')
    page.locator('.card[data-object-name="ui-hex-prism"] .section svg polygon').wait_for()
    stored = _stored(web_server)["ui-hex-prism"]["geometry"]
    assert stored["section"]["kind"] == "regular_polygon" and stored["section"]["sides"] == 6 and stored["depth_mm"] == 18.0
    assert log.console_errors == [] and log.page_errors == [] and log.foreign_requests == []


def test_a_dxf_needs_its_depth_and_a_taper_is_refused_next_to_the_file(page_, web_server):
    page, log = page_
    before = set(_stored(web_server))
    page.fill("#f-name", "ui-disc")
    _choose(page, "disc.dxf", dxf_bytes(lambda m: m.add_circle((0, 0), 6)))
    expect(page.locator('[data-error-for="depth_mm"]')).to_contain_text("required")
    page.fill("#f-depth_mm", "12")
    expect(page.locator("#cad-summary")).to_contain_text("circle section, depth 12 mm")
    _choose(page, "taper.stl", export(loft(ring(5.0), ring(4.6), 20.0), "stl"))
    page.fill("#f-depth_mm", "")
    expect(page.locator('[data-error-for="file"]')).to_contain_text("not columnar")
    refusal = page.locator('[data-error-for="file"]').inner_text()
    assert "the “Insertion axis” field" in refusal and "--axis" not in refusal, refusal  # the form's field, not the CLI's flag
    page.click("#geometry-submit")
    expect(page.locator('[data-error-for="file"]')).to_contain_text("not columnar")
    screenshot(page, "objects-cad-refused")
    assert set(_stored(web_server)) == before
    assert log.page_errors == [] and log.unexpected_console_errors(allowed_statuses=(422,)) == [], log.console_errors


def test_a_cone_and_a_twisted_prism_are_refused_each_with_its_own_reason(page_, web_server):
    # issue 23: both got the same generic reason ("a tapered, twisted or stepped part, ...")
    page, log = page_
    before = set(_stored(web_server))
    page.fill("#f-name", "ui-cone")
    error = page.locator('[data-error-for="file"]')
    _choose(page, "cone.stl", export(cone(6.0, 20.0), "stl"))
    expect(error).to_contain_text("a taper")
    taper = error.inner_text()
    assert "cone.stl" in taper and "the section's area shrinks by" in taper and "twist" not in taper, taper
    hexagon = np.asarray(HEXAGON)
    _choose(page, "twist.stl", export(loft(hexagon, rotated(hexagon, 10.0), 20.0), "stl"))
    expect(error).to_contain_text("a twist")
    twist = error.inner_text()
    assert "twist.stl" in twist and "the outline turns by" in twist and "taper" not in twist, twist
    assert "the “Insertion axis” field" in twist and "a peg must have the same section at every height" in twist, twist
    screenshot(page, "objects-cad-twist-refused")
    assert set(_stored(web_server)) == before
    assert log.page_errors == [] and log.unexpected_console_errors(allowed_statuses=(422,)) == [], log.console_errors

def test_leaving_the_file_kind_restores_the_depth(page_):
    page, log = page_
    assert page.input_value("#f-depth_mm") == ""  # a mesh's depth is its length unless given
    depth = page.locator("#f-depth_mm")  # its placeholder fits the box (the rest is said below it)
    assert depth.evaluate("e => { const c = document.createElement('canvas').getContext('2d'); c.font = getComputedStyle(e).font;"
                          " return c.measureText(e.placeholder).width <= e.clientWidth - 8; }")
    expect(page.locator("#depth-hint")).to_contain_text("required")
    page.select_option("#f-section\\.kind", "circle")
    assert page.input_value("#f-depth_mm") == "20"
    assert page.locator("#material-row").is_visible()
    assert log.console_errors == [] and log.page_errors == []
