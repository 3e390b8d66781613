"""Step 16 (issue 23): what the user sees is what ships. For a job whose champion is a constant, a gain
schedule and a learned policy, the job page, the controller page, the jobs list and the compare view
name the same controller; the numbers are explained where they stand; the forms protect the user; the
static files are compressed and cached and the first load is fast; no page overflows at 1400, 800 and
390 px and nothing in a chart overlaps there. One seeded server for the whole module."""

from __future__ import annotations

import gzip
import math
import time

import httpx
import pytest
from playwright.sync_api import expect

from browser.harness import chart_problems, open_page, screenshot, shown_value
from browser.seed import SCHEDULE, SeededRegistry, seed_registry
from servers import ApiServer


@pytest.fixture(scope="module")
def seeded(web_server: ApiServer) -> SeededRegistry:
    return seed_registry(web_server)


def _clean(log) -> None:
    assert log.page_errors == [] and log.unexpected_console_errors() == [] and log.foreign_requests == [], (log.page_errors, log.console_errors)


def _cases(s: SeededRegistry) -> list[tuple[int, str, str]]:
    """(job id, champion, the words that name what ships) for a constant, a schedule and a policy champion."""
    return [(s.job_id, "best_constant", "best constant gains (ETCL × 1.5)"), (s.schedule_job_id, "schedule", "gain schedule"),
            (s.policy_job_id, "policy", "learned policy")]


def test_every_surface_names_the_same_shipped_controller(browser, web_server, seeded):
    controllers = {**seeded.controllers, seeded.job_id: seeded.reconfigured_id}
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        for job_id, champion, words in _cases(seeded):
            page.goto(f"{web_server.base_url}/#/jobs/{job_id}")
            expect(page.locator("#job-title-ships")).to_have_text(words)
            expect(page.locator("#job-champion")).to_have_text(words)
            ships = page.locator("#ships")
            expect(ships).to_have_attribute("data-champion", champion)
            assert words in ships.locator("h2").inner_text()
            # the rule, stated with the numbers; every candidate not shipped is named with its return
            assert "the highest mean return on the evaluation's seeded starts" in ships.locator(".ships-rule").inner_text()
            ev = (seeded.results or {}).get(job_id, seeded.result)["evaluation"]
            candidates = {**ev["baselines"], **({"policy": ev} if "mean_return" in ev else {})}
            lost = {el.get_attribute("data-not-shipped") for el in ships.locator("[data-not-shipped]").all()}
            assert lost == set(candidates) - {champion}
            for k in lost:
                text = ships.locator(f'[data-not-shipped="{k}"]').inner_text()
                assert f"mean return {candidates[k]['mean_return']:.4g}" in text, text
            if champion == "schedule":
                p = SCHEDULE["parameters"]
                assert f"× {p['free_lateral']:g} in free motion → × {p['contact_lateral']:g} in contact" in ships.locator("#ships-what").inner_text()
                assert "90 % bootstrap interval [3.1, 6.8]" in ships.locator("#ships-vs-best").inner_text()
            if champion == "best_constant":
                assert "ETCL gains × 1.5" in ships.locator("#ships-what").inner_text()
            assert words in page.locator("#testing-view-panel h2").inner_text()  # the trace is of what ships
            # the controller it registered says the same, and what its K are
            page.goto(f"{web_server.base_url}/#/controllers/{controllers[job_id]}")
            expect(page.locator("#controller-ships")).to_contain_text(words)
            expect(page.locator("#controller-ships-panel")).to_have_attribute("data-champion", champion)
            note = page.locator("#controller-gains-note").inner_text()
            assert ("× 1.5" in note) if champion == "best_constant" else ("ETCL gains" in note and "× " not in note), note
        # the jobs list and the compare view
        page.goto(f"{web_server.base_url}/#/jobs")
        for job_id, champion, words in _cases(seeded):
            row = page.locator(f'#job-table tr[data-job-id="{job_id}"]')
            expect(row.locator("td.ships")).to_have_text(words)
            ev = (seeded.results or {}).get(job_id, seeded.result)["evaluation"]
            shipped = ev if champion == "policy" else ev["baselines"][champion]
            assert shown_value(row.locator("td.return").inner_text(), "") == pytest.approx(shipped["mean_return"], rel=5e-3)
        ids = [c[0] for c in _cases(seeded)]
        page.goto(f"{web_server.base_url}/#/compare/{','.join(map(str, sorted(ids)))}")
        for job_id, champion, words in _cases(seeded):
            cell = lambda row: page.locator(f'#compare-table td[data-job-id="{job_id}"][data-row="{row}"]').inner_text()  # noqa: E731
            expect(page.locator(f'#compare-table td[data-job-id="{job_id}"][data-row="champion"]')).to_have_text(words)
            ev = (seeded.results or {}).get(job_id, seeded.result)["evaluation"]
            shipped = ev if champion == "policy" else ev["baselines"][champion]
            assert shown_value(cell("return"), "") == pytest.approx(shipped["mean_return"], rel=5e-3)
            assert shown_value(cell("peak_force"), "N") == pytest.approx(shipped["peak_force_n"], rel=5e-3)
            assert shown_value(cell("mean_duration"), "s") == pytest.approx(shipped["mean_steps"] * 0.01, rel=5e-3)
        # job #1 was evaluated on 100 starts, the schedule job on 20: said, with the figures
        expect(page.locator('[data-differs="eval_starts"]')).to_contain_text(f"#{seeded.schedule_job_id}: 20")
        assert page.locator('[data-differs="target"]').count() == 0
        _clean(log)


def test_the_schedule_plot_the_scan_and_the_search_curve(browser, web_server, seeded):
    ev = seeded.results[seeded.schedule_job_id]["evaluation"]
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/jobs/{seeded.schedule_job_id}")
        for chart in ("#schedule-chart", "#scan-chart", "#search-chart"):
            page.wait_for_selector(f"{chart} .main-svg")
        traces = page.evaluate("document.getElementById('schedule-chart').data.map(t => [t.meta, t.x, t.y])")
        p = SCHEDULE["parameters"]
        groups = [t for t in traces if t[0]["role"] == "group"]
        assert [t[0]["group"] for t in groups] == ["lateral", "axial", "tilt"]
        for meta, xs, ys in groups:  # s = free + (contact - free) * sigmoid((|F| - threshold) / width)
            g = meta["group"]
            for f, y in list(zip(xs, ys))[::20]:
                w = 1 / (1 + math.exp(-(f - p["threshold_n"]) / p["width_n"]))
                assert y == pytest.approx(p[f"free_{g}"] + (p[f"contact_{g}"] - p[f"free_{g}"]) * w, rel=1e-9)
        best = [t for t in traces if t[0]["role"] == "best_constant"][0]
        assert best[2] == [0.5, 0.5]
        scan = page.evaluate("document.getElementById('scan-chart').data.map(t => [t.meta.role, t.x, t.y])")
        search = ev["baselines"]["best_constant"]["search"]["mean_return"]
        assert len(scan[0][1]) == len(search) and scan[1][0] == "winner" and scan[1][1] == [0.5]
        assert page.locator("#scan-edge").count() == 0  # x0.5 lies inside x0.125 ... x2
        curve = page.evaluate("document.getElementById('search-chart').data[0].y")
        assert curve == pytest.approx([g["best_fitness"] for g in seeded.results[seeded.schedule_job_id]["schedule"]["generations"]])
        # numbers explained where they stand
        assert "higher is better" in page.locator('#evaluation-table tr[data-metric="mean_return"] td').first.inner_text()
        assert "10 ms" in page.locator('#evaluation-table tr[data-metric="mean_steps"] td').first.inner_text()
        cell = page.locator('#evaluation-table tr[data-metric="mean_steps"] td[data-controller="schedule"]').inner_text()
        assert shown_value(cell, "s") == pytest.approx(ev["baselines"]["schedule"]["mean_steps"] * 0.01, rel=5e-3)
        # every setting on the page
        header = page.locator("#job-header").inner_text()
        for label in ("evaluation starts", "similarity starts", "schedule episodes · scan starts", "ETCL law", "direct-training baseline"):
            assert label in header
        assert "480 · 16" in header
        page.locator("#search").scroll_into_view_if_needed()
        screenshot(page, "job-schedule-search")
        _clean(log)


def test_a_cancelled_job_keeps_its_curve_and_its_stages(browser, web_server, seeded):
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/jobs/{seeded.cancelled_job_id}")
        page.wait_for_selector("#learning-curve .main-svg")
        raw = page.evaluate("document.getElementById('learning-curve').data.filter(t => t.meta.role === 'raw')[0].y")
        assert raw == pytest.approx(seeded.results[seeded.cancelled_job_id]["live"]["returns"])
        states = {r.get_attribute("data-stage"): r.get_attribute("data-stage-state") for r in page.locator("#stages-table tbody tr").all()}
        assert states == {"etcl": "done", "similarity": "done", "transfer": "not run", "schedule": "not run", "evaluate": "not run", "package": "not run"}
        _clean(log)


def test_the_form_preselects_the_group_refuses_few_similarity_starts_and_links_the_job(browser, web_server, seeded):
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.goto(f"{web_server.base_url}/#/jobs")
        page.select_option("#job-target", str(seeded.object_ids["A5-pentagon"]))
        ticked = sorted(int(b.get_attribute("value")) for b in page.locator("input[name=source]:checked").all())
        assert ticked == sorted(seeded.source_ids)  # group A's sources, not the target's own
        expect(page.locator("#job-sources-rule")).to_contain_text("group A")
        assert 0 < int(page.input_value("#job-episodes")) <= 120 and int(page.input_value("#job-eval-starts")) <= 50
        expect(page.locator("#job-budget")).to_contain_text("Estimated run time: about")
        with web_server.client(web_server.admin_key) as c:
            before = len(c.get("/api/v1/reconfigurations", params={"limit": 200}).json()["items"])
        page.fill("#job-similarity-samples", "1")
        page.click("#job-submit")
        expect(page.locator("#job-form-result .notice.error")).to_contain_text("zero width")
        with web_server.client(web_server.admin_key) as c:
            assert len(c.get("/api/v1/reconfigurations", params={"limit": 200}).json()["items"]) == before  # nothing sent
        page.fill("#job-similarity-samples", "5")
        expect(page.locator("#job-similarity-warning")).to_contain_text("wide intervals")
        page.fill("#job-episodes", "3")
        page.click("#job-submit")
        link = page.locator("#job-queued-link")
        expect(link).to_be_visible()
        job_id = int(link.get_attribute("data-job-id"))
        with web_server.client(web_server.admin_key) as c:
            params = c.get(f"/api/v1/reconfigurations/{job_id}").json()["params"]
        assert params["similarity_samples"] == 5 and params["source_controller_ids"] == sorted(seeded.source_ids)
        # cancel asks first: "Keep running" leaves it alone, "Yes, cancel" cancels
        row = page.locator(f'#job-table tr[data-job-id="{job_id}"]')
        row.locator("button[data-cancel]").click()
        row.locator("button[data-keep]").click()
        with web_server.client(web_server.admin_key) as c:
            assert c.get(f"/api/v1/reconfigurations/{job_id}").json()["cancel_requested"] is False
        row.locator("button[data-cancel]").click()
        row.locator("button[data-confirm-cancel]").click()
        expect(row).to_have_attribute("data-state", "cancelled")
        link_href = page.locator(f'#job-table tr[data-job-id="{job_id}"] a').first.get_attribute("href")
        assert link_href == f"#/jobs/{job_id}"
        _clean(log)


def test_static_files_are_compressed_and_cached(web_server):
    with httpx.Client(base_url=web_server.base_url, timeout=30) as c:
        for path in ("/vendor/plotly.min.js", "/static/js/job.js", "/static/style.css"):
            r = c.get(path, headers={"Accept-Encoding": "gzip"})
            assert r.status_code == 200 and r.headers["content-encoding"] == "gzip", path
            assert "max-age=" in r.headers["cache-control"] and r.headers["vary"] == "Accept-Encoding" and r.headers["etag"]
            plain = c.get(path, headers={"Accept-Encoding": "identity"})
            assert "content-encoding" not in plain.headers and plain.content == r.content  # httpx inflated the first
            raw = c.build_request("GET", path, headers={"Accept-Encoding": "gzip"})
            sent = c.send(raw, stream=True)
            body = b"".join(sent.iter_raw())
            assert gzip.decompress(body) == plain.content and len(body) < len(plain.content) / 2
            assert c.get(path, headers={"If-None-Match": r.headers["etag"]}).status_code == 304


def test_the_first_load_is_under_a_second(browser, web_server, seeded):
    """A cold browser (empty cache) opens the dashboard: the page and its assets are loaded (the load
    event) within 1 s; Plotly (1.4 MB compressed) loads only where a chart is drawn. The best of three
    cold loads; the time until the objects are drawn (API calls included) is printed beside it."""
    figures = []
    for _ in range(3):
        with open_page(browser, web_server, web_server.admin_key) as (page, log):
            t0 = time.perf_counter()
            page.goto(f"{web_server.base_url}/#/objects")
            page.wait_for_selector("#object-list .card .section svg")
            shown = time.perf_counter() - t0
            load = page.evaluate("performance.getEntriesByType('navigation')[0].loadEventEnd")
            figures.append((shown, load / 1000))
            _clean(log)
    print("first load (objects drawn, load event) [s]:", [(round(a, 3), round(b, 3)) for a, b in figures])
    assert min(f[1] for f in figures) < 1.0, figures


def _pages(s: SeededRegistry) -> list[tuple[str, str, str]]:
    """(name, fragment, what shows it is drawn) of every page, a job of each kind of champion included."""
    return [("objects", "#/objects", "#object-list .card .section svg"), ("controllers", "#/controllers", "#controller-table"),
            ("controller", f"#/controllers/{s.reconfigured_id}", "#artefact-table"), ("jobs", "#/jobs", "#job-table tbody tr"),
            ("job-constant", f"#/jobs/{s.job_id}", "#tcp-trajectory .main-svg"), ("job-old", f"#/jobs/{s.old_job_id}", "#learning-curve .main-svg"),
            ("job-schedule", f"#/jobs/{s.schedule_job_id}", "#search-chart .main-svg"),
            ("compare", f"#/compare/{s.job_id},{s.schedule_job_id},{s.policy_job_id}", "#compare-curves .main-svg"),
            ("controller-schedule", f"#/controllers/{s.controllers[s.schedule_job_id]}", "#schedule-chart .main-svg")]


@pytest.mark.parametrize("width", [1400, 800, 390])
def test_no_page_overflows_and_wide_tables_say_they_scroll(browser, web_server, seeded, width):
    """No page is wider than the window (wide tables and the heatmap scroll inside their box, with a
    cue), no two plots overlap, and inside each plot no legend covers an axis title, a tick label or a
    plot area, no panel's labels run into another panel, and the heatmap's values and intervals stay in
    their cells (issue 23: at 800 px they spilled out, at 390 px the TCP panels overlapped); a
    screenshot of each page at each width (test-artifacts/screenshots/)."""
    with open_page(browser, web_server, web_server.admin_key) as (page, log):
        page.set_viewport_size({"width": width, "height": 900})
        for name, fragment, ready in _pages(seeded):
            page.goto(f"{web_server.base_url}/{fragment}")
            page.wait_for_selector(ready)
            page.wait_for_load_state("networkidle")
            overflow = page.evaluate("document.documentElement.scrollWidth - document.documentElement.clientWidth")
            assert overflow <= 0, f"{name} is {overflow} px wider than a {width} px window"
            problems = chart_problems(page)
            assert not any(problems.values()), (name, width, problems)
            # whatever is wider than its box scrolls with the cue; what fits shows none
            for box in page.locator(".scroll").all():
                more = box.evaluate("b => b.scrollWidth - b.clientWidth > 2")
                cue = box.locator("xpath=following-sibling::p[contains(@class, 'scroll-cue')]")
                assert (cue.count() == 1 and cue.is_visible()) if more else (cue.count() == 0 or not cue.is_visible()), (name, width, box.get_attribute("id"))
            # plots do not overlap one another
            boxes = [b.bounding_box() for b in page.locator(".chart").all() if b.is_visible()]
            for i, a in enumerate(boxes):
                for b in boxes[i + 1:]:
                    assert not (a["x"] < b["x"] + b["width"] - 1 and b["x"] < a["x"] + a["width"] - 1 and
                                a["y"] < b["y"] + b["height"] - 1 and b["y"] < a["y"] + a["height"] - 1), (name, width)
            screenshot(page, f"{name}-{width}")
        _clean(log)
