"""Helpers of the browser tests: a page that records what went wrong in it, and screenshots."""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

from servers import ApiServer

SCREENSHOTS = Path(__file__).resolve().parents[2] / "test-artifacts" / "screenshots"


@dataclass
class PageLog:
    """What went wrong in the page: console errors, uncaught exceptions, requests off the origin."""

    origin: str
    console_errors: list[str] = field(default_factory=list)
    page_errors: list[str] = field(default_factory=list)
    foreign_requests: list[str] = field(default_factory=list)

    def unexpected_console_errors(self, allowed_statuses: tuple[int, ...] = ()) -> list[str]:
        """Console errors, less the browser's own 'Failed to load resource' lines for the given statuses."""
        return [e for e in self.console_errors
                if not any(f"status of {s} " in e for s in allowed_statuses)]


@contextmanager
def open_page(browser, server: ApiServer, key: str | None) -> Iterator[tuple]:
    """A fresh browser context with `key` already in local storage (the dialog is tested separately);
    yields (page, log) and closes the context afterwards."""
    context = browser.new_context(viewport={"width": 1360, "height": 900}, accept_downloads=True)
    if key:
        context.add_init_script(f"window.localStorage.setItem('refit.apiKey', {key!r});")
    page = context.new_page()
    log = PageLog(origin=server.base_url)
    page.on("console", lambda m: log.console_errors.append(f"{m.text} @ {m.location.get('url', '')}") if m.type == "error" else None)
    page.on("pageerror", lambda e: log.page_errors.append(str(e)))
    origin = urlsplit(server.base_url).netloc

    def check_request(req) -> None:
        if urlsplit(req.url).scheme in ("http", "https", "ws", "wss") and urlsplit(req.url).netloc != origin:
            log.foreign_requests.append(req.url)

    page.on("request", check_request)
    try:
        yield page, log
    finally:
        context.close()


def screenshot(page, name: str) -> Path:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    return path


def shown_value(text: str, unit: str) -> float:
    """The number of a formatted cell ("0.209 N", "95 %", "-41.16"), checked to carry its unit and at
    most 4 significant digits (numbers are rounded to their precision, never printed raw)."""
    m = re.fullmatch(rf"(-?[0-9.]+(?:e[-+]?\d+)?)\s*{re.escape(unit)}", text.strip())
    assert m, (text, unit)
    mantissa = m.group(1).split("e")[0].lstrip("-").replace(".", "").lstrip("0")
    assert len(mantissa) <= 4, f"{text!r} is not rounded"
    return float(m.group(1)) / (100 if unit == "%" else 1)


#: What overlaps in each Plotly chart of the page, by the boxes the browser laid out (a function, not an
#: expression: the page's CSP has no 'unsafe-eval' for Playwright's evaluation of expressions):
#: - a legend over an axis title, a tick label or a plot area, or out of its figure;
#: - one panel's plot area, tick labels or axis titles over another panel's (side-by-side subplots);
#: - a heatmap cell's text wider or taller than its cell (the cells are the plot area split evenly).
CHART_PROBLEMS_JS = """() => {
  const overlap = (a, b) => a.x < b.x + b.width - 1 && b.x < a.x + a.width - 1 && a.y < b.y + b.height - 1 && b.y < a.y + a.height - 1;
  const box = (e) => e.getBoundingClientRect();
  const texts = (root, sel) => [...root.querySelectorAll(sel)].filter((t) => t.textContent.trim()).map((t) => [t.textContent, box(t)]);
  const out = {};
  for (const gd of document.querySelectorAll(".js-plotly-plot")) {
    const problems = [];
    const figure = box(gd.querySelector(".main-svg"));
    const titles = texts(gd, ".infolayer [class*='title'] text");
    const ticks = texts(gd, ".xaxislayer-above text, .yaxislayer-above text");
    const plots = [...gd.querySelectorAll(".nsewdrag")].map(box);
    gd.querySelectorAll("g.legend").forEach((el, i) => {
      const l = box(el);
      for (const [t, b] of [...titles, ...ticks]) if (overlap(l, b)) problems.push(`legend ${i} covers "${t}"`);
      plots.forEach((p, k) => { if (overlap(l, p)) problems.push(`legend ${i} covers plot area ${k}`); });
      if (l.left < figure.left - 1 || l.right > figure.right + 1 || l.bottom > figure.bottom + 1) problems.push(`legend ${i} is outside the figure`);
    });
    const panels = Object.keys(gd._fullLayout._plots || {}).map((sp) => {
      const [, xa, ya] = sp.match(/^(x\\d*)(y\\d*)$/);
      const g = gd.querySelector(`.cartesianlayer g.subplot.${sp}`);
      const drag = gd.querySelector(`.nsewdrag[data-subplot="${sp}"]`);
      return [sp, [...(g ? texts(g, ".xaxislayer-above text, .yaxislayer-above text") : []),
        ...texts(gd, `.infolayer .g-${xa}title text, .infolayer .g-${ya}title text`), ...(drag ? [["plot area", box(drag)]] : [])]];
    });
    panels.forEach(([a, ea], i) => panels.slice(i + 1).forEach(([b, eb]) => {
      // panels that share an axis share its labels: only different elements can collide
      for (const [ta, ba] of ea) for (const [tb, bb] of eb) if (!(ta === tb && ta !== "plot area" && ba.x === bb.x && ba.y === bb.y) && overlap(ba, bb)) problems.push(`${a} "${ta}" overlaps ${b} "${tb}"`);
    }));
    const trace = gd.data && gd.data[0];
    if (trace && trace.type === "heatmap") {
      const area = box(gd.querySelector(".nsewdrag"));
      const w = area.width / trace.z[0].length, h = area.height / trace.z.length;
      for (const t of gd.querySelectorAll("g.heatmaplayer text")) {
        const b = box(t);
        const j = Math.floor((b.x + b.width / 2 - area.x) / w), i = Math.floor((b.y + b.height / 2 - area.y) / h);
        const cell = { x: area.x + j * w, y: area.y + i * h };
        if (b.x < cell.x - 0.5 || b.right > cell.x + w + 0.5 || b.y < cell.y - 0.5 || b.bottom > cell.y + h + 0.5)
          problems.push(`heatmap text "${t.textContent}" (${Math.round(b.width)} x ${Math.round(b.height)} px) spills out of its ${Math.round(w)} x ${Math.round(h)} px cell`);
      }
    }
    out[gd.id] = [...new Set(problems)];
  }
  return out;
}"""

#: Every chart of the page drawn (`plot` in charts.js marks a div with the width it was drawn for).
CHARTS_DRAWN_JS = "() => [...document.querySelectorAll('.chart')].every((c) => c.dataset.drawnWidth !== undefined)"


def chart_problems(page) -> dict[str, list[str]]:
    """{chart id: what overlaps in it} for every Plotly chart on the page, once all are drawn."""
    page.wait_for_function(CHARTS_DRAWN_JS)
    return page.evaluate(CHART_PROBLEMS_JS)
