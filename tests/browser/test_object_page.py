"""Issue 23 item 4: a page per object (#/objects/ID: its drawing, features, CAD import report, the jobs
that target it and the controllers for it, as links), links to it from the lists and pages, two objects
of one name told apart by their ids (and warned of at creation), the stored object highlighted. One
seeded server for the module; a CAD file stored under the name of the seeded target makes the namesake."""

from __future__ import annotations

import io

import pytest
from playwright.sync_api import expect

from browser.harness import open_page, screenshot
from browser.seed import SeededRegistry, seed_registry
from cad.parts import HEXAGON, export, extrude
from servers import ApiServer

TARGET = "A5-pentagon"


@pytest.fixture(scope="module")
def seeded(web_server: ApiServer) -> SeededRegistry:
    return seed_registry(web_server)


@pytest.fixture(scope="module")
def namesake(web_server: ApiServer, seeded: SeededRegistry) -> dict:
    """An object read from an STL file and stored under the seeded target's name (the API allows it)."""
    with web_server.client(web_server.admin_key) as c:
        r = c.post("/api/v1/objects", data={"name": TARGET}, files={"file": ("hex.stl", io.BytesIO(export(extrude(HEXAGON, 18.0), "stl")))})
    assert r.status_code == 201, r.text
    return r.json()


def _clean(log) -> None:
    assert log.page_errors == [] and log.unexpected_console_errors() == [] and log.foreign_requests == [], (log.page_errors, log.console_errors)


def test_the_object_page_shows_drawing_features_import_and_what_uses_it(browser, web_server, seeded, namesake):
    target = seeded.object_ids[TARGET]
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        for width in (1400, 390):
            page.set_viewport_size({"width": width, "height": 900})
            page.goto(f"{web_server.base_url}/#/objects/{target}")
            page.wait_for_selector("#object-drawing svg polygon")
            expect(page.locator("#object-title")).to_contain_text(f"Object #{target}: {TARGET}")
            # its namesake is named, as a link
            expect(page.locator(f'.notice.warn a[href="#/objects/{namesake["id"]}"]')).to_be_visible()
            with web_server.client(web_server.admin_key) as c:
                obj = c.get(f"/api/v1/objects/{target}").json()
            features = page.locator("#object-features").inner_text()
            assert f"{obj['features']['R_hat_mm']:.4g}" in features and f"{obj['features']['area_mm2']:.4g}" in features
            s_x = page.locator('#object-gains tbody tr:first-child td').nth(1).inner_text()
            assert float(s_x) == pytest.approx(obj["features"]["shape_scale"]["x"], rel=1e-3)
            expect(page.locator("#object-import")).to_contain_text("not read from a CAD file")
            # every job that targets it and every controller for it, as links
            jobs = {int(a.get_attribute("data-job-link")) for a in page.locator("#object-jobs-table a[data-job-link]").all()}
            assert jobs == {seeded.job_id, seeded.old_job_id, seeded.schedule_job_id, seeded.policy_job_id, seeded.cancelled_job_id}
            ctrls = {int(a.get_attribute("data-controller-link")) for a in page.locator("#object-controllers-table a[data-controller-link]").all()}
            assert ctrls == {seeded.reconfigured_id, *(seeded.controllers or {}).values()}
            page.wait_for_load_state("networkidle")
            screenshot(page, f"object-{width}")
            overflow = page.evaluate("document.documentElement.scrollWidth - document.documentElement.clientWidth")
            assert overflow <= 0, f"the object page is {overflow} px wider than a {width} px window"
        # the CAD object's page carries its import report
        page.goto(f"{web_server.base_url}/#/objects/{namesake['id']}")
        report = page.locator("#object-import")
        expect(report).to_contain_text("hex.stl")
        assert "stl" in report.inner_text() and "regular_polygon" in report.inner_text()
        screenshot(page, "object-cad-390")
        # reached from the job page, the controller page and the objects list
        page.goto(f"{web_server.base_url}/#/jobs/{seeded.job_id}")
        page.click("#job-title a.target")
        expect(page.locator("#object-title")).to_contain_text(f"Object #{target}")
        page.goto(f"{web_server.base_url}/#/controllers/{seeded.reconfigured_id}")
        page.click(f'#controller-lineage a[data-object-link="{target}"]')
        expect(page.locator("#object-title")).to_contain_text(f"Object #{target}")
        page.goto(f"{web_server.base_url}/#/objects")
        page.click(f'.card[data-object-id="{target}"] h3 a')
        expect(page.locator("#object-title")).to_contain_text(f"Object #{target}")
        _clean(log)


def test_namesakes_show_their_ids_a_taken_name_is_warned_and_the_new_object_is_highlighted(browser, web_server, seeded, namesake):
    target, twin = seeded.object_ids[TARGET], namesake["id"]
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/jobs/{seeded.job_id}")
        expect(page.locator("#job-title a.target")).to_have_text(f"{TARGET} #{target}")
        page.goto(f"{web_server.base_url}/#/compare")
        expect(page.locator(f'#compare-picker label:has(input[data-job-id="{seeded.job_id}"])')).to_contain_text(f"{TARGET} #{target}")
        page.goto(f"{web_server.base_url}/#/objects")
        expect(page.locator(f'.card[data-object-id="{target}"] .namesake')).to_contain_text(f"#{twin}")
        expect(page.locator(f'.card[data-object-id="{twin}"] .namesake')).to_contain_text(f"#{target}")
        # a name that is taken is warned of (not refused); a free one is not
        page.fill("#f-name", TARGET)
        expect(page.locator("#name-taken")).to_contain_text(f"object #{target}")
        expect(page.locator("#name-taken")).to_contain_text(f"object #{twin}")
        page.fill("#f-name", "ui-fresh-circle")
        expect(page.locator("#name-taken")).to_be_empty()
        page.click("#geometry-submit")
        card = page.locator('.card.stored[data-object-name="ui-fresh-circle"]')
        expect(card).to_be_in_viewport()
        expect(card.locator(".badge.new")).to_be_visible()
        new_id = card.get_attribute("data-object-id")
        page.click(f'#object-stored a[href="#/objects/{new_id}"]')
        expect(page.locator("#object-title")).to_contain_text("ui-fresh-circle")
        _clean(log)
