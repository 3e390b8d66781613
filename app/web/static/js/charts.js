// Plotly figures of a reconfiguration result (the job `result` contract of step 5); pure builders.
const DIM_LABEL = { x: "x", y: "y", z: "z", alpha: "α", beta: "β", gamma: "γ" };
const FONT = { family: "system-ui, DejaVu Sans, sans-serif", size: 12 };
export const CONFIG = { displaylogo: false, responsive: true, modeBarButtonsToRemove: ["lasso2d", "select2d"] };
const base = (extra) => ({ font: FONT, margin: { l: 70, r: 20, t: 30, b: 50 }, paper_bgcolor: "#fff", plot_bgcolor: "#fff", ...extra });

/** Row labels of the heatmap: source name and controller id (names alone may repeat). */
export function sourceLabels(sim) {
  const ids = sim.source_controller_ids || [];
  return sim.sources.map((name, i) => (ids[i] !== undefined ? `${name} (#${ids[i]})` : name));
}

/** Fig. 7: weight W per source (rows) and action dimension (columns); Sim, N, graph term on hover. */
export function similarityHeatmap(sim) {
  const custom = sim.weights.map((row, i) => row.map((_, j) => [
    sim.similarity ? sim.similarity[i][j] : null,
    sim.n_step_reward ? sim.n_step_reward[i][j] : null,
    sim.graph_term ? sim.graph_term[i][j] : null,
  ]));
  return {
    data: [{
      type: "heatmap", z: sim.weights, x: sim.dimensions, y: sourceLabels(sim), customdata: custom,
      colorscale: "YlGnBu", reversescale: true, zmin: 0, zmax: 1, xgap: 2, ygap: 2,
      texttemplate: "%{z:.3f}", textfont: { size: 12 },
      hovertemplate: "source %{y}<br>dimension %{x}<br>W = %{z:.4f}<br>Sim = %{customdata[0]:.4g}<br>N = %{customdata[1]:.4g}<br>graph term = %{customdata[2]:.4g}<extra></extra>",
      colorbar: { title: { text: "W" } },
    }],
    layout: base({
      height: 120 + 48 * sim.sources.length,
      xaxis: { title: { text: "action dimension" }, tickvals: sim.dimensions, ticktext: sim.dimensions.map((d) => DIM_LABEL[d] || d), side: "bottom" },
      yaxis: { title: { text: "source" }, autorange: "reversed", automargin: true },
      margin: { l: 20, r: 20, t: 20, b: 50 },
    }),
  };
}

const ep = (returns) => returns.map((_, i) => i + 1);

/** Fig. 8: return per episode of this job's method, and of direct training where it was run. */
export function learningCurve(training, baseline) {
  const data = [{ type: "scatter", mode: "lines", name: training.method ? `${training.method} (this job)` : "this job", x: ep(training.returns), y: training.returns, line: { color: "#1f5f99" } }];
  if (baseline && baseline.returns && baseline.returns.length) {
    data.push({ type: "scatter", mode: "lines", name: "direct training", x: ep(baseline.returns), y: baseline.returns, line: { color: "#c0392b", dash: "dot" } });
  }
  const shapes = training.warmup_episodes ? [{ type: "line", xref: "x", yref: "paper", x0: training.warmup_episodes + 0.5, x1: training.warmup_episodes + 0.5, y0: 0, y1: 1, line: { color: "#888", dash: "dash", width: 1 } }] : [];
  const annotations = training.warmup_episodes ? [{ x: training.warmup_episodes + 0.5, y: 1, yref: "paper", text: "end of warm-up", showarrow: false, xanchor: "left", yanchor: "top", font: { size: 11, color: "#666" } }] : [];
  return { data, layout: base({ height: 340, xaxis: { title: { text: "episode" } }, yaxis: { title: { text: "return" } }, shapes, annotations, legend: { orientation: "h", y: 1.12 } }) };
}

/** Fig. 9: force, moment and effective gains over the test episode (three stacked panels). */
export function testingView(ep) {
  const t = ep.t_s;
  const col = (rows, i) => rows.map((r) => r[i]);
  const colors = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"];
  const data = [];
  ["Fx", "Fy", "Fz"].forEach((n, i) => data.push({ type: "scatter", mode: "lines", name: `${n} [N]`, x: t, y: col(ep.force_n, i), xaxis: "x", yaxis: "y", line: { color: colors[i] }, legendgroup: "f" }));
  ["Mx", "My", "Mz"].forEach((n, i) => data.push({ type: "scatter", mode: "lines", name: `${n} [N m]`, x: t, y: col(ep.moment_nm, i), xaxis: "x", yaxis: "y2", line: { color: colors[i] }, legendgroup: "m" }));
  if (ep.gains_effective) {
    ["K_x", "K_y", "K_z", "K_α", "K_β", "K_γ"].forEach((n, i) => data.push({ type: "scatter", mode: "lines", name: n, x: t, y: col(ep.gains_effective, i), xaxis: "x", yaxis: "y3", line: { color: colors[i] }, legendgroup: "k" }));
  }
  return {
    data,
    layout: base({
      height: 640,
      xaxis: { title: { text: "time [s]" }, anchor: "y3" },
      yaxis: { title: { text: "force [N]" }, domain: [0.70, 1] },
      yaxis2: { title: { text: "moment [N m]" }, domain: [0.36, 0.66] },
      yaxis3: { title: { text: "gain (log)" }, type: "log", domain: [0, 0.32], exponentformat: "e" },
      legend: { orientation: "v", x: 1.02, y: 1 },
      margin: { l: 70, r: 110, t: 20, b: 50 },
    }),
  };
}

/** Fig. 10: the TCP path in {W}, as its x-z and y-z projections in mm (2-D: no WebGL needed). */
export function tcpTrajectory(ep) {
  const mm = (i) => ep.tcp_m.map((p) => p[i] * 1000);
  const z = mm(2);
  const marker = { color: ep.t_s, colorscale: "Viridis", size: 4, colorbar: { title: { text: "t [s]" }, x: 1.02 } };
  return {
    data: [
      { type: "scatter", mode: "lines+markers", name: "x-z", x: mm(0), y: z, xaxis: "x", yaxis: "y", marker, line: { color: "#aaa", width: 1 }, hovertemplate: "x %{x:.3f} mm<br>z %{y:.3f} mm<extra></extra>" },
      { type: "scatter", mode: "lines+markers", name: "y-z", x: mm(1), y: z, xaxis: "x2", yaxis: "y2", marker: { ...marker, showscale: false }, line: { color: "#aaa", width: 1 }, hovertemplate: "y %{x:.3f} mm<br>z %{y:.3f} mm<extra></extra>" },
    ],
    layout: base({
      height: 380, showlegend: false,
      xaxis: { title: { text: "x [mm]" }, domain: [0, 0.44] }, yaxis: { title: { text: "z [mm]" } },
      xaxis2: { title: { text: "y [mm]" }, domain: [0.54, 0.98] }, yaxis2: { title: { text: "z [mm]" }, anchor: "x2" },
    }),
  };
}

/** ETCL gains and each reference's prediction per dimension (log scale: the units differ). */
export function etclChart(etcl) {
  const dims = Object.keys(etcl.gains);
  const data = (etcl.per_reference || []).map((ref) => ({
    type: "scatter", mode: "markers", name: ref.reference, x: dims.map((d) => DIM_LABEL[d] || d), y: dims.map((d) => ref.gains[d]),
    marker: { size: 9, symbol: "circle-open", line: { width: 2 } },
  }));
  data.push({ type: "scatter", mode: "markers", name: `ETCL (${etcl.law})`, x: dims.map((d) => DIM_LABEL[d] || d), y: dims.map((d) => etcl.gains[d]), marker: { size: 13, symbol: "diamond", color: "#111" } });
  return { data, layout: base({ height: 320, yaxis: { type: "log", title: { text: "gain (m/N, rad/(N m))" }, exponentformat: "e" }, xaxis: { title: { text: "dimension" } }, legend: { orientation: "h", y: 1.15 } }) };
}
