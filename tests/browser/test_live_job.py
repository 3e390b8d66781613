"""End to end in the browser: store a geometry through the form, start a small reconfiguration from
the Jobs page and watch its progress until it is done, on the embedded mode (`refit serve` with
REFIT_BROKER_URL empty starts the API and one worker), then open its reconfiguration view."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from playwright.sync_api import expect

from browser.harness import open_page, screenshot
from servers import ApiServer, start_api

REPO = Path(__file__).resolve().parents[2]
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not (REPO / "app/pipeline/runner.py").exists(),
                       reason="needs step 5's pipeline (app/pipeline/runner.py) and the embedded worker of `refit serve`"),
]
#: A job small enough for a 2-core CI machine: two sources, a few episodes, a short evaluation, no schedule
#: search and a short constant scan; 4 similarity starts, the fewest the form accepts.
EPISODES, EVAL_STARTS, N_SOURCES, SIMILARITY_STARTS, SCHEDULE_EPISODES, SCAN_STARTS = 4, 2, 2, 4, 0, 2


def _register_sources(server: ApiServer) -> None:
    """Two source controllers of group A, each with an untrained agent (seeded initial networks):
    the test is about the dashboard following a real job, not about what the sources learnt."""
    from safetensors.torch import save

    from app.control.etcl import reconfigure
    from app.learning.ddpg import DDPGConfig, init_networks
    from app.presets import preset, tuned_reference

    ref = tuned_reference("A")
    with server.client(server.admin_key) as c:
        for seed, label in enumerate((3, 1)[:N_SOURCES]):
            asm = preset("A", label).assembly
            obj = c.post("/api/v1/objects", json=asm.spec.model_dump(mode="json"))
            assert obj.status_code == 201, obj.text
            actor, critic = init_networks(DDPGConfig().network(), seed)
            gains = reconfigure(asm, [ref]).gains.as_dict()
            r = c.post("/api/v1/controllers", data={"object_id": str(obj.json()["id"]), "name": f"{asm.name} source", "gains": json.dumps(gains)},
                       files={"actor": ("actor.safetensors", save(actor.state_dict())), "critic": ("critic.safetensors", save(critic.state_dict()))})
            assert r.status_code == 201, r.text


@pytest.fixture(scope="module")
def embedded_server(tmp_path_factory: pytest.TempPathFactory):
    workdir = tmp_path_factory.mktemp("web-embedded")
    server = start_api(f"sqlite:///{workdir / 'refit.sqlite3'}", workdir, worker=True, REFIT_BROKER_URL="")
    try:
        _register_sources(server)
        yield server
    finally:
        server.stop()


def test_start_a_small_reconfiguration_and_watch_it_until_done(browser, embedded_server: ApiServer):
    server = embedded_server
    with open_page(browser, server, server.admin_key) as (page, log):
        page.goto(f"{server.base_url}/#/objects")
        page.fill("#f-name", "ui-hexagon")
        page.select_option("#f-section\\.kind", "regular_polygon")
        page.fill("#f-section\\.sides", "6")
        page.fill("#f-section\\.circumradius_mm", "6.5")
        page.click("#geometry-submit")
        page.locator('.card[data-object-name="ui-hexagon"]').wait_for()

        page.goto(f"{server.base_url}/#/jobs")
        expect(page.locator("#workers .worker")).to_have_count(1, timeout=60_000)  # the embedded worker, alive
        page.select_option("#job-target", label=page.locator("#job-target option", has_text="ui-hexagon").inner_text())
        boxes = page.locator("#job-form input[name=source]")
        for i in range(boxes.count()):
            boxes.nth(i).set_checked(i < N_SOURCES)
        page.fill("#job-episodes", str(EPISODES))
        page.fill("#job-eval-starts", str(EVAL_STARTS))
        page.fill("#job-similarity-samples", str(SIMILARITY_STARTS))
        page.fill("#job-schedule-episodes", str(SCHEDULE_EPISODES))
        page.fill("#job-scan-starts", str(SCAN_STARTS))
        page.click("#job-submit")
        expect(page.locator("#job-form-result .notice.ok")).to_contain_text("Queued job")
        job_id = int(page.locator("#job-queued-link").get_attribute("data-job-id"))
        row = page.locator(f'#job-table tr[data-job-id="{job_id}"]')
        # progress is shown while it runs: a stage and a fraction, live, without reloading the page
        try:
            expect(row.locator("td.stage")).not_to_have_text("–", timeout=120_000)
        except AssertionError:
            with server.client(server.admin_key) as c:
                job = c.get(f"/api/v1/reconfigurations/{job_id}").json()
            pytest.fail(f"job {job_id} never started in embedded mode (state {job['state']!r}, stage {job['stage']!r}); "
                        f"server log:\n{server.log()[-3000:]}")
        expect(page.locator("#no-jobs")).to_have_count(0)  # the list is no longer empty
        screenshot(page, "jobs-running")
        expect(row).to_have_attribute("data-state", "succeeded", timeout=540_000)
        assert row.locator("progress").get_attribute("value") == "100"
        screenshot(page, "jobs-done")

        page.goto(f"{server.base_url}/#/jobs/{job_id}")
        for chart in ("#etcl-chart", "#heatmap", "#learning-curve"):
            page.wait_for_selector(f"{chart} .main-svg")
        with server.client(server.admin_key) as c:
            job = c.get(f"/api/v1/reconfigurations/{job_id}").json()
        sim = job["result"]["similarity"]
        assert page.evaluate("document.getElementById('heatmap').data[0].z") == sim["weights"]
        assert len(sim["sources"]) == N_SOURCES
        assert sim["settings"]["samples"] == SIMILARITY_STARTS  # the form's field reached Algorithm 1
        screenshot(page, "reconfiguration-live-job")
        # The events stream of step 5 may not exist yet; its 404 is then the only tolerated error.
        errors = [e for e in log.unexpected_console_errors() if not ("status of 404" in e and e.rstrip().endswith("/events"))]
        assert errors == [] and log.page_errors == [] and log.foreign_requests == [], (errors, log.page_errors)
