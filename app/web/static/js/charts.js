// Plotly figures of a reconfiguration result (the job `result` contract of step 5); pure builders,
// and `plot`, which loads Plotly (4.8 MB) the first time a page draws a chart, so that pages without
// charts (and the first paint of those with charts) do not wait for it.
const DIM_LABEL = { x: "x", y: "y", z: "z", alpha: "α", beta: "β", gamma: "γ" };
const FONT = { family: "system-ui, DejaVu Sans, sans-serif", size: 12 };
export const CONFIG = { displaylogo: false, responsive: true, modeBarButtonsToRemove: ["lasso2d", "select2d"] };
let plotlyLoading = null;

/** Load /vendor/plotly.min.js once; resolves when `window.Plotly` is there. */
export function loadPlotly() {
  if (globalThis.Plotly) return Promise.resolve(globalThis.Plotly);
  plotlyLoading ||= new Promise((resolve, reject) => {
    const s = document.createElement("script");
    s.src = "/vendor/plotly.min.js";
    s.onload = () => resolve(globalThis.Plotly);
    s.onerror = () => { plotlyLoading = null; reject(new Error("the charting library (/vendor/plotly.min.js) did not load")); };
    document.head.append(s);
  });
  return plotlyLoading;
}

/** Below this width [px] a figure with two panels side by side stacks them (their axis labels met). */
export const NARROW_PX = 560;

/**
 * Draw (or redraw, `Plotly.react`) a figure into `div` once Plotly is loaded; a failure is said in the div.
 * `figure` is a figure, or a function of the div's width [px] that returns one (a layout for narrow
 * screens), drawn again when that width changes. A figure's `minPlotWidth` [px] is the least width of
 * its plot area: the figure is then drawn wider than its box (a box that scrolls) rather than narrower.
 * Each drawing ends with a bubbling `chart-drawn` event (a scroll box updates its cue on it).
 */
export function plot(div, figure) {
  const build = typeof figure === "function" ? figure : () => figure;
  const draw = async (P) => {
    const width = div.clientWidth;
    const fig = build(width);
    await P.react(div, fig.data, fig.layout, CONFIG);
    const short = fig.minPlotWidth ? fig.minPlotWidth - div._fullLayout._size.w : 0;
    if (short > 0.5) await P.relayout(div, { width: div._fullLayout.width + Math.ceil(short) });
    div.dataset.drawnWidth = String(width);
    div.dispatchEvent(new Event("chart-drawn", { bubbles: true }));
  };
  return loadPlotly().then(async (P) => {
    await draw(P);
    div.redraw = () => draw(P);
    if (!div.widthObserver && (typeof figure === "function" || figure.minPlotWidth)) {
      let pending = null;
      div.widthObserver = new ResizeObserver(() => {
        if (div.clientWidth === Number(div.dataset.drawnWidth)) return;
        clearTimeout(pending);
        pending = setTimeout(() => div.redraw(), 150);
      });
      div.widthObserver.observe(div);
    }
  }).catch((e) => { div.textContent = e.message; div.classList.add("field-error"); });
}

let measuring = null;
/** Width [px] of `text` in the charts' font at `size` px, as a canvas measures it. */
export function textWidth(text, size = FONT.size) {
  const ctx = (measuring ||= document.createElement("canvas").getContext("2d"));
  ctx.font = `${size}px ${FONT.family}`;
  return ctx.measureText(text).width;
}

const base = (extra) => ({ font: FONT, margin: { l: 70, r: 20, t: 30, b: 50 }, paper_bgcolor: "#fff", plot_bgcolor: "#fff", ...extra });

/** A horizontal legend above the plot area, where no axis title or tick label is: Plotly widens the top
 *  margin to hold it however many rows it wraps into. Below the plot, at a fraction of its height, a
 *  legend that wrapped on a narrow screen covered the x-axis title (and one placed in the container
 *  covered the tick labels: Plotly makes no room for it there). */
const LEGEND_ABOVE = { orientation: "h", x: 0, xanchor: "left", y: 1.02, yanchor: "bottom" };

/** Row labels of the heatmap: source name and controller id (names alone may repeat). */
export function sourceLabels(sim) {
  const ids = sim.source_controller_ids || [];
  return sim.sources.map((name, i) => (ids[i] !== undefined ? `${name} (#${ids[i]})` : name));
}

/** The matrices of the similarity result the heatmap can show (Fig. 7 shows W). */
export const HEATMAP_MODES = {
  weights: { label: "W", title: "transfer weight W", zmin: 0, zmax: 1 },
  similarity: { label: "Sim", title: "similarity Sim" },
  n_step_reward: { label: "N-step", title: "N-step reward N" },
  graph_term: { label: "graph term", title: "graph term" },
};
const HOVER_NAMES = { weights: "W", similarity: "Sim", n_step_reward: "N", graph_term: "graph term" };

/** Bootstrap interval [low, high] of matrix `key` at (i, j), if the result carries one (step 9):
 *  `sim.intervals[key]` is an (sources × dimensions × 2) array. */
export function intervalOf(sim, key, i, j) {
  const m = sim.intervals && sim.intervals[key];
  const c = m && m[i] && m[i][j];
  return Array.isArray(c) && c.length === 2 && c.every((v) => typeof v === "number") ? c : null;
}

/** Fig. 7: one matrix (W by default) per source (rows) and action dimension (columns), its interval
 *  in the cell where recorded; every matrix and interval on hover. Each cell is at least as wide as
 *  its longest line of text (`minPlotWidth`): on a narrow screen the heatmap scrolls, it does not
 *  overprint its cells. */
export function similarityHeatmap(sim, mode = "weights") {
  const spec = HEATMAP_MODES[mode] || HEATMAP_MODES.weights;
  const z = sim[mode] || sim.weights;
  const r3 = (v) => (typeof v === "number" ? v.toFixed(3) : "–");
  const text = z.map((row, i) => row.map((v, j) => {
    const iv = intervalOf(sim, mode, i, j);
    return iv ? `${r3(v)}<br>[${r3(iv[0])}, ${r3(iv[1])}]` : r3(v);
  }));
  const hover = z.map((row, i) => row.map((_, j) => Object.entries(HOVER_NAMES).map(([key, name]) => {
    const v = sim[key] ? sim[key][i][j] : null;
    if (v === null || v === undefined) return null;
    const iv = intervalOf(sim, key, i, j);
    return `${name} = ${Number(v.toPrecision(4))}${iv ? ` [${Number(iv[0].toPrecision(4))}, ${Number(iv[1].toPrecision(4))}]` : ""}`;
  }).filter(Boolean).join("<br>")));
  const range = spec.zmin === undefined ? {} : { zmin: spec.zmin, zmax: spec.zmax };
  const textSize = sim.intervals ? 10 : 12;
  const longest = Math.max(...text.flat().flatMap((t) => t.split("<br>")).map((line) => textWidth(line, textSize)));
  const gap = 2;
  return {
    minPlotWidth: sim.dimensions.length * (longest + 8 + gap),
    data: [{
      type: "heatmap", z, x: sim.dimensions, y: sourceLabels(sim), text, customdata: hover, meta: mode,
      colorscale: "YlGnBu", reversescale: true, ...range, xgap: gap, ygap: gap,
      texttemplate: "%{text}", textfont: { size: textSize },
      hovertemplate: "source %{y}<br>dimension %{x}<br>%{customdata}<extra></extra>",
      colorbar: { title: { text: spec.label }, thickness: 14, xpad: 6 },  // thin: at 800 px the heatmap fits its box
    }],
    layout: base({
      height: 120 + 48 * sim.sources.length,
      xaxis: { title: { text: "action dimension" }, tickvals: sim.dimensions, ticktext: sim.dimensions.map((d) => DIM_LABEL[d] || d), side: "bottom" },
      yaxis: { title: { text: "source" }, autorange: "reversed", automargin: true },
      margin: { l: 20, r: 10, t: 20, b: 50 },
    }),
  };
}

const ep = (returns) => returns.map((_, i) => i + 1);
export const PALETTE = ["#1f5f99", "#c0392b", "#2e8b57", "#8e44ad", "#d68910", "#17a2b8", "#6d4c41", "#e84393"];

/** Trailing mean over up to `window` episodes, shorter at the start (app.learning.evaluation.moving_average). */
export function movingAverage(values, window = 10) {
  const out = [];
  let sum = 0;
  values.forEach((v, i) => {
    sum += v;
    if (i >= window) sum -= values[i - window];
    out.push(sum / Math.min(i + 1, window));
  });
  return out;
}

/**
 * Fig. 8 for any number of runs: per run the raw return per episode (faint), its trailing mean over
 * `window` episodes (bold) and the evaluation's mean return over the seeded starts as a point after
 * the last episode; `lines` are horizontal references (the constant-gain baselines' evaluation).
 * Each trace's `meta` says {run, role} (raw, smoothed, evaluation, reference). Narrower than
 * `NARROW_PX` (`width`), the legend wraps into rows above the plot and the figure is taller by as much.
 */
export function returnCurves(runs, { window = 10, lines = [], warmup = null, width = 800, height = width < NARROW_PX ? 460 : 360 } = {}) {
  const data = [];
  runs.forEach((run, k) => {
    const color = run.color || PALETTE[k % PALETTE.length];
    const x = ep(run.returns);
    const group = `run${k}`;
    data.push({ type: "scatter", mode: "lines", name: `${run.name} (raw)`, x, y: run.returns, legendgroup: group, showlegend: false,
      line: { color, width: 1, dash: run.dash }, opacity: 0.3, hovertemplate: `${run.name}<br>episode %{x}: %{y:.4g}<extra>raw</extra>`, meta: { run: run.name, role: "raw" } });
    data.push({ type: "scatter", mode: "lines", name: run.name, x, y: movingAverage(run.returns, window), legendgroup: group,
      line: { color, width: 2.5, dash: run.dash }, hovertemplate: `${run.name}<br>episode %{x}: %{y:.4g}<extra>mean of ${window}</extra>`, meta: { run: run.name, role: "smoothed" } });
    if (run.evaluation && typeof run.evaluation.mean_return === "number") {
      data.push({ type: "scatter", mode: "markers", name: `${run.name}: evaluation`, x: [x.length], y: [run.evaluation.mean_return], legendgroup: group, showlegend: false,
        marker: { color, size: 12, symbol: "star", line: { color: "#fff", width: 1 } },
        hovertemplate: `${run.name}: evaluation over ${run.evaluation.starts ?? "?"} starts<br>mean return %{y:.4g}<extra></extra>`, meta: { run: run.name, role: "evaluation" } });
    }
  });
  const longest = Math.max(1, ...runs.map((r) => r.returns.length));
  lines.forEach((l, k) => data.push({ type: "scatter", mode: "lines", name: l.name, x: [1, longest], y: [l.value, l.value],
    line: { color: l.color || ["#555", "#999"][k % 2], width: 1.5, dash: "dot" }, hovertemplate: `${l.name}: %{y:.4g}<extra></extra>`, meta: { run: l.name, role: "reference" } }));
  const shapes = warmup ? [{ type: "line", xref: "x", yref: "paper", x0: warmup + 0.5, x1: warmup + 0.5, y0: 0, y1: 1, line: { color: "#888", dash: "dash", width: 1 } }] : [];
  const annotations = warmup ? [{ x: warmup + 0.5, y: 1, yref: "paper", text: "end of warm-up", showarrow: false, xanchor: "left", yanchor: "top", font: { size: 11, color: "#666" } }] : [];
  return { data, layout: base({ height, xaxis: { title: { text: "episode" } }, yaxis: { title: { text: "return" } }, shapes, annotations, legend: LEGEND_ABOVE, margin: { l: 70, r: 20, t: 10, b: 50 } }) };
}

const PANEL_COLORS = {
  f: ["#08519c", "#3182bd", "#6baed6"],
  m: ["#a50f15", "#de2d26", "#fc9272"],
  kt: ["#006d2c", "#31a354", "#74c476"],
  kr: ["#54278f", "#756bb1", "#9e9ac8"],
};

/** Fig. 9: force [N], moment [N m] and the effective gains over the test episode, the translational
 *  gains [m/N] and the rotational ones [rad/(N m)] on panels of their own, each with its legend. */
export function testingView(ep) {
  const t = ep.t_s;
  const col = (rows, i) => rows.map((r) => r[i]);
  const data = [];
  const line = (name, y, yaxis, group, color, unit) => data.push({ type: "scatter", mode: "lines", name, x: t, y, xaxis: "x", yaxis, line: { color, width: 1.6 },
    legend: group, hovertemplate: `${name} %{y:.4g} ${unit}<br>t %{x:.3f} s<extra></extra>` });
  ["Fx", "Fy", "Fz"].forEach((n, i) => line(n, col(ep.force_n, i), "y", "legend", PANEL_COLORS.f[i], "N"));
  ["Mx", "My", "Mz"].forEach((n, i) => line(n, col(ep.moment_nm, i), "y2", "legend2", PANEL_COLORS.m[i], "N m"));
  const gains = !!ep.gains_effective;
  if (gains) {
    ["K_x", "K_y", "K_z"].forEach((n, i) => line(n, col(ep.gains_effective, i), "y3", "legend3", PANEL_COLORS.kt[i], "m/N"));
    ["K_α", "K_β", "K_γ"].forEach((n, i) => line(n, col(ep.gains_effective, i + 3), "y4", "legend4", PANEL_COLORS.kr[i], "rad/(N m)"));
  }
  const d = gains ? [[0.79, 1], [0.53, 0.74], [0.27, 0.48], [0, 0.22]] : [[0.55, 1], [0, 0.45]];
  const legend = (k) => ({ x: 1.01, xanchor: "left", y: d[k][1], yanchor: "top", bgcolor: "rgba(255,255,255,0)" });
  const layout = base({
    height: gains ? 760 : 420,
    xaxis: { title: { text: "time [s]" }, anchor: gains ? "y4" : "y2" },
    yaxis: { title: { text: "force [N]" }, domain: d[0] },
    yaxis2: { title: { text: "moment [N m]" }, domain: d[1], exponentformat: "power" },
    legend: legend(0), legend2: legend(1),
    margin: { l: 80, r: 80, t: 20, b: 50 },
  });
  if (gains) {
    Object.assign(layout, {
      // log: K_z is some 300 times smaller than K_x and K_y, and would lie flat on a linear axis
      yaxis3: { title: { text: "K x, y, z [m/N]" }, domain: d[2], type: "log", exponentformat: "power" },
      yaxis4: { title: { text: "K α, β, γ [rad/(N m)]" }, domain: d[3], type: "log", exponentformat: "power" },
      legend3: legend(2), legend4: legend(3),
    });
  }
  return { data, layout };
}

/** Fig. 10: the TCP path in {W}, as its x-z and y-z projections in mm (2-D: no WebGL needed), side by
 *  side, or one above the other where the figure is narrower than `NARROW_PX`. */
export function tcpTrajectory(ep, { width = 800 } = {}) {
  const narrow = width < NARROW_PX;
  const mm = (i) => ep.tcp_m.map((p) => p[i] * 1000);
  const z = mm(2);
  const marker = { color: ep.t_s, colorscale: "Viridis", size: 4, colorbar: { title: { text: "t [s]" }, x: 1.02, thickness: narrow ? 14 : 30 } };
  return {
    data: [
      { type: "scatter", mode: "lines+markers", name: "x-z", x: mm(0), y: z, xaxis: "x", yaxis: "y", marker, line: { color: "#aaa", width: 1 }, hovertemplate: "x %{x:.3f} mm<br>z %{y:.3f} mm<extra></extra>" },
      { type: "scatter", mode: "lines+markers", name: "y-z", x: mm(1), y: z, xaxis: "x2", yaxis: "y2", marker: { ...marker, showscale: false }, line: { color: "#aaa", width: 1 }, hovertemplate: "y %{x:.3f} mm<br>z %{y:.3f} mm<extra></extra>" },
    ],
    layout: base(narrow ? {
      height: 680, showlegend: false,
      xaxis: { title: { text: "x [mm]" } }, yaxis: { title: { text: "z [mm]" }, domain: [0.57, 1] },
      xaxis2: { title: { text: "y [mm]" }, anchor: "y2" }, yaxis2: { title: { text: "z [mm]" }, domain: [0, 0.43], anchor: "x2" },
    } : {
      height: 380, showlegend: false,
      xaxis: { title: { text: "x [mm]" }, domain: [0, 0.44] }, yaxis: { title: { text: "z [mm]" } },
      xaxis2: { title: { text: "y [mm]" }, domain: [0.54, 0.98] }, yaxis2: { title: { text: "z [mm]" }, anchor: "x2" },
    }),
  };
}

const SYMBOLS = ["circle-open", "square-open", "triangle-up-open", "diamond-open", "cross-thin-open", "x-thin-open", "star-open", "hexagon-open"];

/** ETCL gains and each reference's prediction per dimension: translational gains [m/N] and
 *  rotational ones [rad/(N m)] on panels of their own (log axes), side by side or, narrower than
 *  `NARROW_PX`, one above the other; the legend below both. */
export function etclChart(etcl, { width = 800 } = {}) {
  const narrow = width < NARROW_PX;
  const dims = Object.keys(etcl.gains);
  const trans = dims.filter((d) => ["x", "y", "z"].includes(d));
  const rot = dims.filter((d) => !trans.includes(d));
  const data = [];
  const refs = etcl.per_reference || [];
  // each series a little apart along x, so that equal predictions do not hide one another
  const offset = (k) => (k === "etcl" ? 0 : (k - (refs.length - 1) / 2) * (0.5 / Math.max(refs.length, 1)) + (k >= (refs.length - 1) / 2 ? 0.06 : -0.06));
  const pair = (name, gains, marker, k) => [[trans, "x", "y", "m/N"], [rot, "x2", "y2", "rad/(N m)"]].forEach(([ds, xa, ya, unit], side) => {
    if (!ds.length) return;
    data.push({ type: "scatter", mode: "markers", name, x: ds.map((_, i) => i + offset(k)), y: ds.map((d) => gains[d]), xaxis: xa, yaxis: ya,
      text: ds.map((d) => DIM_LABEL[d] || d),
      marker, legendgroup: `g${k}`, showlegend: side === 0 || !trans.length, hovertemplate: `${name}<br>K_%{text} = %{y:.4g} ${unit}<extra></extra>` });
  });
  refs.forEach((ref, k) => pair(`from ${ref.reference}`, ref.gains, { size: 10, symbol: SYMBOLS[k % SYMBOLS.length], color: PALETTE[(k + 1) % PALETTE.length], line: { width: 2 } }, k));
  pair(`ETCL (${etcl.law})`, etcl.gains, { size: 13, symbol: "diamond", color: "#111" }, "etcl");
  // [x domain, y domain] of the translation and rotation panels, and where each panel's label goes
  const [dt, dr] = narrow ? [[[0, 1], [0.6, 1]], [[0, 1], [0, 0.4]]] : [[[0, 0.45], [0, 1]], [[0.57, 1], [0, 1]]];
  const label = (text, [dx, dy]) => ({ text, x: (dx[0] + dx[1]) / 2, xref: "paper", y: dy[1] + 0.02, yref: "paper", yanchor: "bottom", showarrow: false, font: { size: 12, color: "#3a4656" } });
  return {
    data,
    layout: base({
      height: narrow ? 560 : 360,
      xaxis: { domain: dt[0], tickvals: trans.map((_, i) => i), ticktext: trans.map((d) => DIM_LABEL[d] || d), range: [-0.5, trans.length - 0.5], zeroline: false },
      xaxis2: { domain: dr[0], tickvals: rot.map((_, i) => i), ticktext: rot.map((d) => DIM_LABEL[d] || d), range: [-0.5, rot.length - 0.5], zeroline: false, anchor: "y2" },
      annotations: [label("translation", dt), label("rotation", dr)],
      yaxis: { type: "log", title: { text: "K [m/N]" }, exponentformat: "power", domain: dt[1] },
      yaxis2: { type: "log", title: { text: "K [rad/(N m)]" }, exponentformat: "power", anchor: "x2", domain: dr[1] },
      legend: { orientation: "h", y: narrow ? -0.08 : -0.12, x: 0 },
      margin: { l: 70, r: 20, t: 30, b: 60 },
    }),
  };
}

/** The dimension groups of a gain schedule (app/control/schedule.py GROUPS) and their colours. */
export const SCHEDULE_GROUPS = [["lateral", "lateral (x, y)", "#1f5f99"], ["axial", "axial (z)", "#c0392b"], ["tilt", "tilt (α, β)", "#2e8b57"]];

/** s = free + (contact - free) * sigmoid((|F| - threshold) / width) (app/control/schedule.py). */
export function scheduleScale(p, group, forceN) {
  const w = 0.5 * (1 + Math.tanh(0.5 * (forceN - p.threshold_n) / p.width_n));
  return p[`free_${group}`] + (p[`contact_${group}`] - p[`free_${group}`]) * w;
}

/** A gain schedule: scale of the ETCL gains against the filtered contact force, one line per group,
 *  the best constant (dashed) and the stable limit (dotted) beside it (app/sim/plots.py schedule_plot). */
export function schedulePlot(schedule, { bestConstant = null, height = 340 } = {}) {
  const p = schedule.parameters;
  const hi = Math.max(3 * p.threshold_n + 4 * p.width_n, 1);
  const force = Array.from({ length: 121 }, (_, i) => (hi * i) / 120);
  const data = SCHEDULE_GROUPS.map(([g, name, color]) => ({
    type: "scatter", mode: "lines", name, x: force, y: force.map((f) => scheduleScale(p, g, f)), line: { color, width: 2.5 },
    hovertemplate: `${name}<br>|F| %{x:.3g} N: × %{y:.3g} ETCL<extra></extra>`, meta: { role: "group", group: g },
  }));
  const limit = schedule.bounds && schedule.bounds.scale_max;
  const line = (name, y, color, dash, role) => data.push({ type: "scatter", mode: "lines", name, x: [0, hi], y: [y, y], line: { color, dash, width: 1.5 },
    hovertemplate: `${name}<extra></extra>`, meta: { role } });
  if (typeof bestConstant === "number") line(`best constant × ${Number(bestConstant.toPrecision(3))}`, bestConstant, "#555", "dash", "best_constant");
  if (typeof limit === "number") line(`stable limit × ${Number(limit.toPrecision(3))}`, limit, "#d35400", "dot", "stable_limit");
  const top = Math.max(limit || 0, bestConstant || 0, ...data.flatMap((t) => t.y)) * 1.15;
  return {
    data,
    layout: base({
      height, xaxis: { title: { text: "filtered contact force |F| [N]" }, range: [0, hi] }, yaxis: { title: { text: "gain scale (× ETCL)" }, range: [0, top] },
      shapes: [{ type: "line", x0: p.threshold_n, x1: p.threshold_n, y0: 0, y1: 1, yref: "paper", line: { color: "#888", width: 1 } }],
      annotations: [{ x: p.threshold_n, y: 1, yref: "paper", text: `threshold ${Number(p.threshold_n.toPrecision(3))} N`, showarrow: false, xanchor: "left", yanchor: "top", font: { size: 11, color: "#666" } }],
      legend: LEGEND_ABOVE, margin: { l: 60, r: 20, t: 10, b: 50 },
    }),
  };
}

/** The schedule search (CMA-ES): the best objective of each generation against the episodes spent. */
export function searchCurve(generations, { height = 300 } = {}) {
  const x = generations.map((g) => g.episodes_done ?? g.generation + 1);
  const y = generations.map((g) => g.best_fitness);
  const best = y.reduce((acc, v, i) => [...acc, i ? Math.max(acc[i - 1], v) : v], []);
  return {
    data: [
      { type: "scatter", mode: "lines+markers", name: "best of the generation", x, y, line: { color: "#1f5f99" }, marker: { size: 5 },
        hovertemplate: "after %{x} episodes: %{y:.4g}<extra></extra>", meta: { role: "generation" } },
      { type: "scatter", mode: "lines", name: "best so far", x, y: best, line: { color: "#2e8b57", dash: "dot" }, hovertemplate: "best so far %{y:.4g}<extra></extra>", meta: { role: "best" } },
    ],
    layout: base({ height, xaxis: { title: { text: "search episodes" } }, yaxis: { title: { text: "objective (return; higher is better)" } },
      legend: LEGEND_ABOVE, margin: { l: 70, r: 20, t: 10, b: 50 } }),
  };
}

/** The best-constant scan: mean return per scale of the ETCL gains (log axis), the winner marked,
 *  the stable limit as a line. `points` is [[scale, mean_return], ...]. */
export function scanPlot(points, { winner = null, stableLimit = null, height = 260 } = {}) {
  const sorted = [...points].sort((a, b) => a[0] - b[0]);
  const data = [{ type: "scatter", mode: "lines+markers", name: "mean return", x: sorted.map((p) => p[0]), y: sorted.map((p) => p[1]),
    line: { color: "#1f5f99" }, marker: { size: 7 }, hovertemplate: "× %{x:.3g} ETCL: mean return %{y:.4g}<extra></extra>", meta: { role: "scan" } }];
  const w = sorted.find((p) => winner !== null && Math.abs(p[0] - winner) <= 1e-6 * winner);
  if (w) data.push({ type: "scatter", mode: "markers", name: "best constant", x: [w[0]], y: [w[1]], marker: { size: 13, symbol: "star", color: "#d68910" },
    hovertemplate: "best constant × %{x:.3g}<extra></extra>", meta: { role: "winner" } });
  const shapes = typeof stableLimit === "number" ? [{ type: "line", x0: stableLimit, x1: stableLimit, y0: 0, y1: 1, yref: "paper", line: { color: "#d35400", dash: "dot", width: 1.5 } }] : [];
  const annotations = shapes.length ? [{ x: Math.log10(stableLimit), y: 0, yref: "paper", text: "stable limit", showarrow: false, xanchor: "right", yanchor: "bottom", font: { size: 11, color: "#d35400" } }] : [];
  return { data, layout: base({ height, showlegend: false, shapes, annotations,
    xaxis: { title: { text: "gain scale (× ETCL)" }, type: "log", tickvals: sorted.map((p) => p[0]), ticktext: sorted.map((p) => String(Number(p[0].toPrecision(2)))), tickangle: 0 }, yaxis: { title: { text: "mean return" } }, margin: { l: 60, r: 15, t: 15, b: 50 } }) };
}
