"""The reconfiguration page of step 12: names in the header, step 8's evaluation against the constant
gains (and "not recorded" for older jobs), the heatmap's matrices, readable ETCL and test-episode
charts, and a learning curve that grows while the job trains."""

from __future__ import annotations

import datetime as dt
import re

import pytest
from playwright.sync_api import expect

from app.registry.db import Database
from app.registry.models import Job
from browser.harness import open_page, screenshot, shown_value
from browser.seed import SeededRegistry, seed_registry
from servers import ApiServer

LABELS = {"policy": "learned policy", "constant_etcl": "constant ETCL gains", "best_constant": "best constant gains"}


@pytest.fixture(scope="module")
def seeded(web_server: ApiServer) -> SeededRegistry:
    return seed_registry(web_server)


def _clean(log) -> None:
    assert log.page_errors == [] and log.unexpected_console_errors() == [] and log.foreign_requests == [], (log.page_errors, log.console_errors)


METRIC_UNITS = {"success_rate": "%", "mean_return": "", "mean_force_n": "N", "peak_force_n": "N", "end_force_rms_n": "N",
                "mean_moment_nm": "N m", "mean_steps": "s", "starts": ""}


def test_header_names_the_method_target_and_sources_and_the_champion(browser, web_server, seeded):
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/jobs/{seeded.job_id}")
        expect(page.locator("#job-title")).to_have_text(re.compile(r"WDPD \(paper\) → A5-pentagon"))
        links = page.locator("#job-sources a")
        expect(links).to_have_count(len(seeded.source_ids))
        for i, (cid, name) in enumerate(zip(seeded.source_ids, seeded.source_names)):
            assert links.nth(i).get_attribute("href") == f"#/controllers/{cid}"
            assert name in links.nth(i).inner_text()
        expect(page.locator("#job-champion")).to_have_text("best constant gains (ETCL × 1.5)")
        _clean(log)


def test_the_policy_and_both_baselines_side_by_side_with_the_champion_marked(browser, web_server, seeded):
    ev = seeded.result["evaluation"]
    columns = {"policy": ev, **ev["baselines"]}
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/jobs/{seeded.job_id}")
        table = page.locator("#evaluation-table")
        table.wait_for()
        for key, unit in METRIC_UNITS.items():
            for controller, values in columns.items():
                cell = table.locator(f'tr[data-metric="{key}"] td[data-controller="{controller}"]')
                expected = values[key] * 0.01 if key == "mean_steps" else values[key]  # shown in seconds (10 ms periods)
                assert shown_value(cell.inner_text(), unit) == pytest.approx(expected, rel=5e-3), (key, controller)
        champion = table.locator('th.is-champion')
        expect(champion).to_have_count(1)
        assert "best constant gains (ETCL × 1.5)" in champion.inner_text() and "champion" in champion.inner_text()
        expect(page.locator("#evaluation .champion-line")).to_have_attribute("data-champion", "best_constant")
        page.locator("#evaluation").scroll_into_view_if_needed()
        screenshot(page, "job-evaluation")
        _clean(log)


def test_a_job_from_before_step_8_says_not_recorded(browser, web_server, seeded):
    old = seeded.old_result["evaluation"]
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/jobs/{seeded.old_job_id}")
        table = page.locator("#evaluation-table")
        table.wait_for()
        for key in METRIC_UNITS:
            assert table.locator(f'tr[data-metric="{key}"] td[data-controller="best_constant"]').inner_text() == "not recorded"
        # the old `constant_gain` is shown as the constant ETCL gains, on its own (fewer) starts
        cell = table.locator('tr[data-metric="mean_force_n"] td[data-controller="constant_etcl"]').inner_text()
        assert shown_value(cell, "N") == pytest.approx(old["constant_gain"]["mean_force_n"], rel=5e-3)
        assert table.locator('tr[data-metric="end_force_rms_n"] td[data-controller="policy"]').inner_text() == "not recorded"
        expect(page.locator("#evaluation .champion-line")).to_contain_text("not recorded")
        expect(page.locator("#job-champion")).to_have_text("not recorded")
        assert table.locator("th.is-champion").count() == 0
        # no similarity stage, no test episode: those sections are absent, not empty boxes
        assert page.locator("#heatmap").count() == 0 and page.locator("#testing-view").count() == 0
        page.wait_for_selector("#learning-curve .main-svg")
        hint = page.locator("#learning-curve-panel .hint").inner_text()
        assert "No direct-training baseline was requested" in hint
        _clean(log)


@pytest.mark.parametrize("mode", ["similarity", "n_step_reward", "graph_term", "weights"])
def test_the_heatmap_toggles_between_w_sim_n_step_and_the_graph_term(browser, web_server, seeded, mode):
    sim = seeded.result["similarity"]
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/jobs/{seeded.job_id}")
        page.wait_for_selector("#heatmap .main-svg")
        if mode != "weights":  # W is the default; go elsewhere first, then back
            page.click('#heatmap-mode button[data-mode="weights"]')
        page.click(f'#heatmap-mode button[data-mode="{mode}"]')
        expect(page.locator(f'#heatmap-mode button[data-mode="{mode}"]')).to_have_attribute("aria-pressed", "true")
        page.wait_for_function("m => document.getElementById('heatmap').data[0].meta === m", arg=mode)
        z = page.evaluate("document.getElementById('heatmap').data[0].z")
        assert z == sim[mode]
        labels = page.locator("#heatmap g.heatmaplayer text").all_text_contents()
        intervals = sim["intervals"].get(mode)
        for i, row in enumerate(sim[mode]):
            for j, v in enumerate(row):
                label = f"{v:.3f}" + (f"[{intervals[i][j][0]:.3f}, {intervals[i][j][1]:.3f}]" if intervals else "")
                assert label in labels, (mode, i, j, label)
        assert page.locator("#heatmap-mode button[aria-pressed=true]").count() == 1
        if mode == "similarity":
            screenshot(page, "heatmap-sim")
        _clean(log)


def _boxes_overlap(a: dict, b: dict) -> bool:
    return a["x"] < b["x"] + b["width"] and b["x"] < a["x"] + a["width"] and a["y"] < b["y"] + b["height"] and b["y"] < a["y"] + a["height"]


def test_etcl_chart_has_an_axis_per_unit_and_a_legend_off_the_points(browser, web_server, seeded):
    etcl = seeded.result["etcl"]
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/jobs/{seeded.job_id}")
        page.wait_for_selector("#etcl-chart .main-svg")
        titles = page.evaluate("(() => { const l = document.getElementById('etcl-chart').layout; return [l.yaxis.title.text, l.yaxis2.title.text]; })()")
        assert titles == ["K [m/N]", "K [rad/(N m)]"]
        traces = page.evaluate("document.getElementById('etcl-chart').data.map(t => [t.name, t.yaxis, t.text, t.y, t.x])")
        etcl_rot = [t for t in traces if t[0] == "ETCL (theorem)" and t[1] == "y2"][0]
        assert etcl_rot[2] == ["α", "β", "γ"] and etcl_rot[3] == pytest.approx([etcl["gains"][d] for d in ("alpha", "beta", "gamma")])
        # equal predictions stay visible: no two series share an x position
        assert len({tuple(t[4]) for t in traces if t[1] == "y2"}) == len(etcl["per_reference"]) + 1
        assert {t[0] for t in traces} == {f"from {r['reference']}" for r in etcl["per_reference"]} | {"ETCL (theorem)"}
        # the legend lies outside both plot areas, so it hides no point (it hid alpha and beta before)
        legend = page.locator("#etcl-chart g.legend").bounding_box()
        for plot in page.locator("#etcl-chart .nsewdrag").all():
            assert not _boxes_overlap(legend, plot.bounding_box())
        # spread: a percentage rounded to 2 decimals (float noise such as 1.5e-16 reads 0 %)
        for cell in page.locator("#etcl-table tbody td:last-child").all_text_contents():
            assert re.fullmatch(r"\d+(\.\d{1,2})? %", cell), cell
        _clean(log)


def test_testing_view_has_a_panel_and_unit_per_quantity(browser, web_server, seeded):
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/jobs/{seeded.job_id}")
        page.wait_for_selector("#testing-view .main-svg")
        layout = page.evaluate("(() => { const l = document.getElementById('testing-view').layout; return ['yaxis', 'yaxis2', 'yaxis3', 'yaxis4'].map(a => [l[a].title.text, l[a].type || 'linear']); })()")
        assert layout == [["force [N]", "linear"], ["moment [N m]", "linear"], ["K x, y, z [m/N]", "log"], ["K α, β, γ [rad/(N m)]", "log"]]
        traces = page.evaluate("document.getElementById('testing-view').data.map(t => [t.name, t.yaxis, t.line.color, t.legend])")
        panels = {}
        for name, yaxis, color, legend in traces:
            panels.setdefault(yaxis, set()).add(color)
            assert legend == {"y": "legend", "y2": "legend2", "y3": "legend3", "y4": "legend4"}[yaxis], name
        assert [len(c) for c in panels.values()] == [3, 3, 3, 3]
        all_colors = [c for cs in panels.values() for c in cs]
        assert len(set(all_colors)) == 12  # no colour shared between force, moment and gain panels
        _clean(log)


def _set_job(server: ApiServer, job_id: int, **fields) -> None:
    db = Database(server.database_url)
    try:
        with db.session() as s:
            job = s.get(Job, job_id)
            for k, v in fields.items():
                setattr(job, k, v)
            job.updated_at = dt.datetime.now(dt.timezone.utc)
            s.commit()
    finally:
        db.dispose()


def test_the_learning_curve_grows_while_the_job_trains(browser, web_server, seeded):
    """A running job whose `result.live` is advanced in the database, as a worker does: the page,
    following the job's server-sent events, draws each new episode, then the stored curve at the end."""
    etcl = seeded.result["etcl"]
    db = Database(web_server.database_url)
    try:
        with db.session() as s:
            job = Job(kind="reconfigure", state="running", stage="transfer", progress=0.3, target_object_id=seeded.object_ids["A5-pentagon"],
                      params={"target_object_id": seeded.object_ids["A5-pentagon"], "source_controller_ids": seeded.source_ids, "episodes": 6, "seed": 2,
                              "law": "theorem", "method": "equal"},
                      result={"etcl": etcl, "live": {"episode": 1, "episodes": 6, "last_return": -80.0, "eta_s": 10.0}})
            s.add(job)
            s.commit()
            job_id = job.id
    finally:
        db.dispose()
    live_x = "(() => { const t = (document.getElementById('learning-curve') || {}).data; return t ? t.filter(x => x.meta.role === 'raw').map(x => [x.x, x.y]) : null; })()"
    # a function, not an expression: the page's CSP has no 'unsafe-eval' for Playwright's polling
    grown = "([part, n]) => { const t = (document.getElementById('learning-curve') || {}).data; const r = t && t.filter(x => x.meta.role === 'raw'); return !!(r && r.length && r[0][part].length === n); }"
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/jobs/{job_id}")
        page.wait_for_selector("#learning-curve .main-svg")
        assert page.evaluate(live_x) == [[[1], [-80.0]]]
        expect(page.locator("#learning-curve-panel .hint")).to_contain_text("Live")
        for episode, ret in ((2, -75.0), (3, -71.5)):
            _set_job(web_server, job_id, result={"etcl": etcl, "live": {"episode": episode, "episodes": 6, "last_return": ret, "eta_s": 5.0}})
            page.wait_for_function(grown, arg=["x", episode])
        assert page.evaluate(live_x) == [[[1, 2, 3], [-80.0, -75.0, -71.5]]]
        stored = [-81.0, -76.0, -70.0, -66.0, -64.0, -60.0]
        _set_job(web_server, job_id, state="succeeded", progress=1.0,
                 result={"etcl": etcl, "training": {"returns": stored, "warmup_episodes": 2, "method": "equal"}})
        expect(page.locator("#job-header")).to_have_attribute("data-state", "succeeded")
        page.wait_for_function(grown, arg=["y", len(stored)])
        assert page.evaluate(live_x) == [[[1, 2, 3, 4, 5, 6], stored]]
        _clean(log)


def test_the_job_form_can_ask_for_the_direct_baseline(browser, web_server, seeded):
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/jobs")
        page.fill("#job-episodes", "3")
        page.check("#job-direct")
        page.click("#job-submit")
        expect(page.locator("#job-form-result .notice.ok")).to_contain_text("Queued job")
        job_id = int(page.locator("#job-queued-link").get_attribute("data-job-id"))
        with web_server.client(web_server.admin_key) as c:
            params = c.get(f"/api/v1/reconfigurations/{job_id}").json()["params"]
        assert params["with_direct_baseline"] is True and params["episodes"] == 3
        page.goto(f"{web_server.base_url}/#/jobs/{job_id}")  # queued, no worker: the page says what it waits for
        expect(page.locator("#job-empty")).to_contain_text("a worker must be alive")
        _clean(log)
