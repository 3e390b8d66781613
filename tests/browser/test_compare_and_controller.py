"""Step 12's comparison of runs and the controller page (every page at 1400, 800 and 390 px: test_what_ships.py)."""

from __future__ import annotations

import hashlib

import pytest
from playwright.sync_api import expect

from app.learning.evaluation import moving_average
from browser.harness import open_page, screenshot, shown_value
from browser.seed import SeededRegistry, seed_registry
from servers import ApiServer


@pytest.fixture(scope="module")
def seeded(web_server: ApiServer) -> SeededRegistry:
    return seed_registry(web_server)


def _clean(log, allowed=()) -> None:
    assert log.page_errors == [] and log.unexpected_console_errors(allowed) == [] and log.foreign_requests == [], (log.page_errors, log.console_errors)


def test_select_runs_and_see_their_curves_overlaid_and_their_metrics_in_one_table(browser, web_server, seeded):
    new, old = seeded.job_id, seeded.old_job_id
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/jobs")
        page.click("#compare-link")
        expect(page.locator("#compare-none")).to_be_visible()  # nothing ticked yet: it says what to do
        page.check(f'#compare-picker input[data-job-id="{new}"]')
        page.check(f'#compare-picker input[data-job-id="{old}"]')
        assert page.evaluate("location.hash") == f"#/compare/{min(new, old)},{max(new, old)}"
        page.wait_for_selector("#compare-curves .main-svg")
        traces = page.evaluate("document.getElementById('compare-curves').data.map(t => [t.meta.run, t.meta.role, t.y])")
        by = {(run, role): y for run, role, y in traces}
        for jid, result, method in ((new, seeded.result, "wdpd"), (old, seeded.old_result, "equal")):
            returns = result["training"]["returns"]
            assert by[(f"#{jid} {method}", "raw")] == pytest.approx(returns)
            assert by[(f"#{jid} {method}", "smoothed")] == pytest.approx(moving_average(returns, 10).tolist())
            assert by[(f"#{jid} {method}", "evaluation")] == pytest.approx([result["evaluation"]["mean_return"]])
        columns = page.locator("#compare-table thead th[data-job-id]")
        expect(columns).to_have_count(2)
        cell = lambda jid, row: page.locator(f'#compare-table td[data-job-id="{jid}"][data-row="{row}"]').inner_text()  # noqa: E731
        ev = seeded.result["evaluation"]
        shipped = ev["baselines"]["best_constant"]  # the champion: its own metrics are shown
        assert cell(new, "method") == "WDPD (paper)" and cell(old, "method") == "equal weights"
        assert cell(new, "seed") == "0" and cell(old, "seed") == "1" and cell(new, "episodes") == "60" and cell(old, "episodes") == "40"
        assert cell(new, "sources") == str(len(seeded.source_ids)) and cell(old, "sources") == "2"
        assert shown_value(cell(new, "success"), "%") == pytest.approx(shipped["success_rate"])
        assert shown_value(cell(new, "mean_force"), "N") == pytest.approx(shipped["mean_force_n"], rel=5e-3)
        assert shown_value(cell(new, "hold_rms"), "N") == pytest.approx(shipped["end_force_rms_n"], rel=5e-3)
        assert shown_value(cell(new, "policy_return"), "") == pytest.approx(ev["mean_return"], rel=5e-3)
        assert cell(new, "best_constant_return").startswith(f"{shipped['mean_return']:.4g}")
        assert cell(new, "champion") == "best constant gains (ETCL × 1.5)"
        assert cell(old, "champion") == "not recorded" and cell(old, "hold_rms") == "not recorded"
        assert cell(old, "best_constant_return") == "not recorded"
        page.wait_for_load_state("networkidle")
        screenshot(page, "compare")
        # the selection is in the address: reloading shows the same comparison; unticking drops a run
        page.reload()
        expect(page.locator("#compare-table thead th[data-job-id]")).to_have_count(2)
        page.uncheck(f'#compare-picker input[data-job-id="{old}"]')
        expect(page.locator("#compare-table thead th[data-job-id]")).to_have_count(1)
        assert page.evaluate("location.hash") == f"#/compare/{new}"
        _clean(log)


def test_an_unknown_job_in_the_comparison_is_named_and_left_out(browser, web_server, seeded):
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/compare/{seeded.job_id},9999")
        expect(page.locator(".notice.error")).to_contain_text("No reconfiguration #9999")
        expect(page.locator("#compare-table thead th[data-job-id]")).to_have_count(1)
        _clean(log)


def test_the_controller_page_links_its_lineage_and_shows_its_evaluation_and_bundle(browser, web_server, seeded):
    cid = seeded.reconfigured_id
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/controllers")
        page.click(f'tr[data-controller-id="{cid}"] td:first-child a')
        expect(page.locator("#controller-title")).to_contain_text(f"Controller #{cid}: A5-pentagon reconfigured")
        links = page.locator("#controller-lineage .lineage a")
        expect(links).to_have_count(len(seeded.source_ids))
        assert [links.nth(i).get_attribute("href") for i in range(links.count())] == [f"#/controllers/{s}" for s in seeded.source_ids]
        assert page.locator("#controller-job").get_attribute("href") == f"#/jobs/{seeded.job_id}"
        # evaluation: the same table as the job's, champion included
        ev = seeded.result["evaluation"]
        cell = page.locator('#evaluation-table tr[data-metric="peak_force_n"] td[data-controller="constant_etcl"]').inner_text()
        assert shown_value(cell, "N") == pytest.approx(ev["baselines"]["constant_etcl"]["peak_force_n"], rel=5e-3)
        expect(page.locator("#controller-evaluation .champion-line")).to_have_attribute("data-champion", "best_constant")
        # bundle: size, the whole sha256, a download checked against it
        art = seeded.result["artefact"]
        bundle = page.locator('#artefact-table tr[data-part="bundle"]')
        assert bundle.locator("code.sha").inner_text() == art["sha256"]
        assert bundle.locator('[data-size="bundle"]').inner_text() == f"{art['size_bytes']} B"
        with page.expect_download() as dl:
            bundle.locator('button[data-part="bundle"]').click()
        assert hashlib.sha256(open(dl.value.path(), "rb").read()).hexdigest() == art["sha256"]
        assert dl.value.suggested_filename == f"controller-{cid}-bundle.zip"
        expect(bundle.locator(".verified")).to_contain_text("sha256 verified")
        page.wait_for_load_state("networkidle")
        screenshot(page, "controller")
        # a source in the lineage opens its own page, which lists what was transferred from it
        links.first.click()
        expect(page.locator("#controller-title")).to_contain_text(f"Controller #{seeded.source_ids[0]}")
        expect(page.locator("#controller-children a").first).to_have_text(f"A5-pentagon reconfigured (#{cid})")
        n = seeded.agent_sizes["actor"]
        assert page.locator('#artefact-table tr[data-part="actor"] [data-size="actor"]').inner_text() == (f"{n} B" if n < 1024 else f"{n / 1024:.1f} KiB")
        _clean(log)
