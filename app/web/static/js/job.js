// One reconfiguration: live state, ETCL gains, similarity heatmap (Fig. 7), learning curve (Fig. 8),
// the testing view (Fig. 9), the TCP trajectory (Fig. 10) and the evaluation.
import { api, followJob, TERMINAL } from "./api.js";
import { badge, fmt, h, kv, notice, table } from "./dom.js";
import { CONFIG, etclChart, learningCurve, similarityHeatmap, tcpTrajectory, testingView } from "./charts.js";
import { eta, progressCell, returnSoFar } from "./jobs.js";

const DIMS = ["x", "y", "z", "alpha", "beta", "gamma"];
const UNIT = { x: "m/N", y: "m/N", z: "m/N", alpha: "rad/(N m)", beta: "rad/(N m)", gamma: "rad/(N m)" };

export async function renderJob(view, id) {
  const job = await api(`/api/v1/reconfigurations/${id}`);
  const header = h("div", { class: "panel", id: "job-header" });
  const sections = h("div", { id: "job-sections" });
  view.replaceChildren(h("h1", {}, `Reconfiguration #${id}`), header, sections);
  let drawnKey = null;
  const draw = (j) => {
    drawHeader(header, j);
    // Redraw the figures only when the parts of the result they show have changed.
    const r = j.result || {};
    const key = JSON.stringify([j.state, r.etcl, r.similarity, r.training && r.training.returns.length, r.baseline, r.evaluation, !!r.test_episode]);
    if (key !== drawnKey) { drawnKey = key; drawSections(sections, j); }
  };
  draw(job);
  if (!TERMINAL.has(job.state)) return followJob(id, draw);
  return null;
}

function drawHeader(el, j) {
  const p = j.params || {};
  el.replaceChildren(
    h("div", { class: "row" },
      kv([["state", badge(j.state)], ["stage", j.stage || "–"], ["progress", progressCell(j)], ["return so far", fmt(returnSoFar(j))], ["time left", eta(j)]]),
      kv([["target object", `#${j.target_object_id}`], ["sources", (p.source_controller_ids || []).map((c) => `#${c}`).join(", ") || "all"],
        ["episodes", p.episodes ?? "–"], ["seed", p.seed ?? "–"], ["law", p.law || "–"]]),
      kv([["controller", j.result && j.result.controller_id ? h("a", { href: "#/controllers" }, `#${j.result.controller_id}`) : "–"],
        ["artefact sha256", j.result && j.result.artefact ? h("code", { class: "sha" }, j.result.artefact.sha256) : "–"],
        ["created", new Date(j.created_at).toLocaleString()], ["finished", j.finished_at ? new Date(j.finished_at).toLocaleString() : "–"]])),
    ...[j.message ? h("p", { class: "muted", id: "job-message" }, j.message) : null, j.error ? notice("error", j.error) : null].filter(Boolean));
  el.dataset.state = j.state;
}

function chartBox(id, title, figure, note) {
  const div = h("div", { class: "chart", id });
  const box = h("section", { class: "panel" }, h("h2", {}, title), note ? h("p", { class: "hint" }, note) : null, div);
  queueMicrotask(() => Plotly.newPlot(div, figure.data, figure.layout, CONFIG));
  return box;
}

function drawSections(el, j) {
  const r = j.result || {};
  const out = [];
  if (r.etcl) out.push(etclSection(r.etcl));
  if (r.similarity) {
    out.push(chartBox("heatmap", "Similarity weights (sources × action dimensions)", similarityHeatmap(r.similarity),
      "Dimensional transfer weight W of each source's sub-policy (paper Fig. 7); hover a cell for Sim, the N-step reward N and the graph term."));
  }
  if (r.training && r.training.returns && r.training.returns.length) {
    out.push(chartBox("learning-curve", "Learning curve", learningCurve(r.training, r.baseline),
      r.baseline ? "Return per episode, with the directly trained baseline (paper Fig. 8)." : "Return per episode (no direct-training baseline was run for this job)."));
  }
  if (r.test_episode) {
    const te = r.test_episode;
    out.push(chartBox("testing-view", `Test episode: force, moment and gains${te.success === undefined ? "" : te.success ? " (inserted)" : " (not inserted)"}`, testingView(te),
      "Contact wrench and the effective compliance gains over time (paper Fig. 9)."));
    if (te.tcp_m) out.push(chartBox("tcp-trajectory", "TCP trajectory in {W}", tcpTrajectory(te), "Projections of the tool-centre-point path, colour = time (paper Fig. 10)."));
  }
  if (r.evaluation) {
    out.push(h("section", { class: "panel", id: "evaluation" }, h("h2", {}, "Evaluation"),
      kv(Object.entries(r.evaluation).filter(([, v]) => typeof v !== "object").map(([k, v]) => [k, fmt(v)]))));
  }
  if (!out.length) out.push(h("p", { class: "muted" }, TERMINAL.has(j.state) ? "This job left no result." : "Results appear here as the stages finish."));
  el.replaceChildren(...out);
}

function etclSection(etcl) {
  const refs = etcl.per_reference || [];
  const rows = DIMS.filter((d) => d in etcl.gains).map((d) => h("tr", { "data-dim": d },
    h("td", {}, d), h("td", { class: "muted" }, UNIT[d]),
    h("td", { class: "num etcl-gain" }, fmt(etcl.gains[d])),
    refs.map((ref) => h("td", { class: "num" }, fmt(ref.gains[d]))),
    h("td", { class: "num" }, etcl.spread ? fmt(etcl.spread[d], 3) : "–")));
  const div = h("div", { class: "chart", id: "etcl-chart" });
  const fig = etclChart(etcl);
  queueMicrotask(() => Plotly.newPlot(div, fig.data, fig.layout, CONFIG));
  return h("section", { class: "panel", id: "etcl" },
    h("h2", {}, `ETCL gains (${etcl.law})`),
    h("div", { class: "cols2" },
      table(["dim", "unit", { label: "ETCL", class: "num" }, ...refs.map((r) => ({ label: `from ${r.reference}`, class: "num" })), { label: "spread", class: "num" }], rows, { id: "etcl-table" }),
      div));
}
