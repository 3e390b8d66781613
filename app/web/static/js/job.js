// One reconfiguration: live state and every setting, what ships and why (the champion against the
// learned policy, the constants and the gain schedule), the constant scan and the schedule search, ETCL
// gains, similarity heatmap (Fig. 7), learning curve (Fig. 8), the shipped controller's test episode
// (Fig. 9) and TCP trajectory (Fig. 10), and the stages with their timings.
import { api, followJob, listAll, TERMINAL } from "./api.js";
import { badge, fmt, h, kv, loadOrExplain, notice, percent, scrollBox, table } from "./dom.js";
import { etclChart, HEATMAP_MODES, loadPlotly, plot, returnCurves, similarityHeatmap, tcpTrajectory, testingView } from "./charts.js";
import { championLine, evaluations, evaluationTable, searchPanel, shippedLabel, shipsPanel } from "./evaluation.js";
import { jobReturn, METHODS, objectLink, progressCell } from "./jobs.js";
import { namesakes, objectName } from "./objects.js";
import { jobDuration, seconds, stageRates, stagesOf, timeLeftText } from "./timing.js";

const DIMS = ["x", "y", "z", "alpha", "beta", "gamma"];
const UNIT = { x: "m/N", y: "m/N", z: "m/N", alpha: "rad/(N m)", beta: "rad/(N m)", gamma: "rad/(N m)" };

/** The names of what a job refers to: its target object and its source controllers (by id). */
async function names(job) {
  const p = job.params || {};
  const get = (path) => api(path).catch(() => null);
  const [target, ...sources] = await Promise.all([
    job.target_object_id ? get(`/api/v1/objects/${job.target_object_id}`) : null,
    ...(p.source_controller_ids || []).map((id) => get(`/api/v1/controllers/${id}`)),
  ]);
  // the target's namesakes: where another object has its name, the title shows the id beside it
  const same = target ? namesakes(await listAll("/api/v1/objects", { name: target.name }).catch(() => [target])) : new Map();
  return { target, targetName: target ? objectName(target, same) : null, sources: Object.fromEntries(sources.filter(Boolean).map((c) => [c.id, c])) };
}

export async function renderJob(view, id) {
  const job = await loadOrExplain(view, `/api/v1/reconfigurations/${id}`,
    { title: `Reconfiguration #${id}`, what: `reconfiguration #${id}`, id: "job-missing", list: ["#/jobs", "list of jobs"] });
  if (!job) return null;
  loadPlotly().catch(() => {});  // in parallel with the names; each chart says so if it fails
  const [refs, rates] = await Promise.all([names(job),
    TERMINAL.has(job.state) ? {} : listAll("/api/v1/reconfigurations").then(stageRates).catch(() => ({}))]);
  const title = h("h1", { id: "job-title" });
  const header = h("div", { class: "panel", id: "job-header" });
  const sections = h("div", { id: "job-sections" });
  view.replaceChildren(title, header, sections);
  const live = new LiveReturns();
  const heatmap = { mode: "weights" };
  let drawnKey = null;
  const draw = (j) => {
    live.add(j);
    drawTitle(title, j, refs);
    drawHeader(header, j, refs, rates);
    // Redraw the figures only when the parts of the result they show have changed.
    const r = j.result || {};
    const key = JSON.stringify([j.state, r.etcl, r.similarity, r.training && r.training.returns.length, r.baseline, r.evaluation, !!r.schedule, !!r.test_episode, live.size, r.timings]);
    if (key !== drawnKey) { drawnKey = key; drawSections(sections, j, live, heatmap); }
  };
  draw(job);
  if (!TERMINAL.has(job.state)) return followJob(id, draw);
  return null;
}

function drawTitle(el, j, refs) {
  const p = j.params || {};
  const target = refs.targetName || `object #${j.target_object_id}`;
  const ships = shippedLabel((j.result || {}).evaluation);
  el.replaceChildren(`Reconfiguration #${j.id}: `, h("span", { class: "method" }, METHODS[p.method] || p.method || "wdpd"), " → ", h("a", { class: "target", href: `#/objects/${j.target_object_id}` }, target),
    ...(ships ? [" · ships ", h("span", { class: "ships-label", id: "job-title-ships" }, ships)] : []));
}

export const controllerLink = (id, c) => h("a", { href: `#/controllers/${id}`, "data-controller-link": id }, c ? `${c.name} (#${id})` : `#${id}`);

function championName(ev) {
  const c = evaluations(ev).champion;
  if (c) return h("span", { id: "job-champion", "data-champion": c }, shippedLabel(ev));
  return ev ? h("span", { class: "muted", id: "job-champion" }, "not recorded") : "–";
}

/** Every setting of a job, as sent (defaults named where the job left one out). */
export function settingsRows(p) {
  const dflt = (v, d) => (v === undefined || v === null ? `${d} (default)` : fmt(v));
  return [
    ["episodes · seed", `${dflt(p.episodes, 200)} · ${dflt(p.seed, 0)}`],
    ["ETCL law", p.law || "theorem (default)"],
    ["evaluation starts", dflt(p.eval_starts, 100)],
    ["similarity starts", ["wdpd", "most", "least"].includes(p.method || "wdpd") ? dflt(p.similarity_samples, 16) : h("span", { class: "muted" }, "– (no similarity stage)")],
    ["schedule episodes · scan starts", `${dflt(p.schedule_episodes, "240 warm / 960 cold")} · ${dflt(p.scan_starts, 16)}`],
    ["schedule start · source reading", `${dflt(p.schedule_start, "auto")} · ${dflt(p.source_reading, "transfer")}`],
    ["direct-training baseline", p.with_direct_baseline ? "yes" : "no"],
  ];
}

function drawHeader(el, j, refs, rates) {
  const p = j.params || {};
  const r = j.result || {};
  const sources = p.source_controller_ids || [];
  const ret = jobReturn(j);
  el.replaceChildren(
    h("div", { class: "row wrap" },
      kv([["state", badge(j.state)], ["stage", j.stage || "–"], ["progress", progressCell(j)],
        [evaluations(r.evaluation).champion ? "return of what ships" : "return so far", h("span", { id: "job-return", title: ret.what }, fmt(ret.value, 4))],
        ["duration", seconds(jobDuration(j))], ["time left", h("span", { id: "job-eta" }, timeLeftText(j, rates))]]),
      kv([["method", METHODS[p.method] || p.method || "–"], ["target object", objectLink(j.target_object_id, refs.target && refs.target.name)],
        ["sources", sources.length ? h("span", { id: "job-sources" }, sources.map((c, i) => [i ? ", " : "", controllerLink(c, refs.sources[c])])) : "all"],
        ...settingsRows(p)]),
      kv([["controller", r.controller_id ? controllerLink(r.controller_id) : "–"],
        ["what ships", championName(r.evaluation)],
        ["artefact sha256", r.artefact ? h("code", { class: "sha" }, r.artefact.sha256) : "–"],
        ["created", new Date(j.created_at).toLocaleString()], ["finished", j.finished_at ? new Date(j.finished_at).toLocaleString() : "–"]])),
    ...[j.message ? h("p", { class: "muted", id: "job-message" }, j.message) : null, j.error ? notice("error", j.error) : null].filter(Boolean));
  el.dataset.state = j.state;
}

/**
 * The returns of the episodes seen live (`result.live` of each job event, per stage), so that the
 * learning curve grows while the job trains; the stored curve replaces them when the stage is done.
 */
class LiveReturns {
  constructor() { this.byStage = {}; this.size = 0; }
  add(j) {
    const l = j.result && j.result.live;
    if (!l || typeof l.episode !== "number" || typeof l.last_return !== "number" || TERMINAL.has(j.state)) return;
    const stage = j.stage === "baseline" ? "baseline" : "transfer";
    const m = (this.byStage[stage] ||= new Map());
    if (!m.has(l.episode)) this.size += 1;
    m.set(l.episode, l.last_return);
  }
  run(stage) {
    const m = this.byStage[stage];
    if (!m || !m.size) return null;
    const eps = [...m.keys()].sort((a, b) => a - b);
    return { x: eps, returns: eps.map((e) => m.get(e)) };
  }
}

function chartBox(id, title, figure, note, extra = null) {
  const div = h("div", { class: "chart", id });
  const box = h("section", { class: "panel", id: `${id}-panel` }, h("h2", {}, title), note ? h("p", { class: "hint" }, note) : null, extra, div);
  queueMicrotask(() => plot(div, figure));
  return box;
}

function drawSections(el, j, live, heatmap) {
  const r = j.result || {};
  const out = [];
  if (r.evaluation) {
    out.push(shipsPanel(r.evaluation, { etclGains: r.etcl && r.etcl.gains }), evaluationSection(r.evaluation));
  }
  const search = searchPanel(r.evaluation, r.schedule);
  if (search) out.push(search);
  if (r.etcl) out.push(etclSection(r.etcl));
  if (r.similarity) out.push(heatmapSection(r.similarity, heatmap));
  const curve = learningSection(j, live);
  if (curve) out.push(curve);
  if (r.test_episode) {
    const te = r.test_episode;
    const ships = shippedLabel(r.evaluation) || "the learned policy";
    out.push(chartBox("testing-view", `Test episode of what ships (${ships})${te.success === undefined ? "" : te.success ? ": inserted" : ": not inserted"}`, testingView(te),
      "Contact wrench and the effective compliance gains over time (paper Fig. 9), each quantity on its own axis and unit; one seeded start, time in seconds (10 ms control periods)."));
    if (te.tcp_m) out.push(chartBox("tcp-trajectory", `TCP trajectory in {W} (${ships})`, (width) => tcpTrajectory(te, { width }), "Projections of the tool-centre-point path, colour = time (paper Fig. 10)."));
  }
  const stages = stagesSection(j);
  if (stages) out.push(stages);
  if (!out.filter((x) => x && x.id !== "stages").length) {
    const failed = TERMINAL.has(j.state) && j.state !== "succeeded";
    const text = !TERMINAL.has(j.state)
      ? (j.state === "queued" ? "Queued: results appear here as the stages finish (a worker must be alive: see the Jobs page)." : "Results appear here as the stages finish.")
      : failed ? `This job ${j.state} before any stage finished. ` : "This job left no result.";
    out.unshift(h("div", { class: "panel empty", id: "job-empty" }, h("p", {}, text, failed ? ["Start a new one from the ", h("a", { href: "#/jobs" }, "Jobs page"), "."] : null)));
  }
  el.replaceChildren(...out.filter(Boolean));
}

/** The result key whose presence marks a stage done (app/pipeline/stages.py DONE_KEY). */
const DONE_KEY = { etcl: "etcl", similarity: "similarity", transfer: "training", baseline: "baseline", schedule: "schedule", train: "training",
  evaluate: "test_episode", package: "controller_id", store_agent: "controller_id" };

/** The job's stages: done (with their wall time), running, still to run, or not run (cancelled, failed). */
function stagesSection(j) {
  const r = j.result || {};
  const t = r.timings || {};
  const stages = stagesOf(j);
  if (j.state === "queued" && !Object.keys(r).length) return null;
  const rows = stages.map((s) => {
    const done = typeof t[s] === "number" || DONE_KEY[s] in r || j.state === "succeeded";
    const state = done ? "done" : s === j.stage && !TERMINAL.has(j.state) ? "running" : TERMINAL.has(j.state) ? "not run" : "to run";
    return h("tr", { "data-stage": s, "data-stage-state": state }, h("td", {}, s), h("td", {}, state), h("td", { class: "num" }, typeof t[s] === "number" ? seconds(t[s]) : "–"));
  });
  return h("section", { class: "panel", id: "stages" }, h("h2", {}, "Stages"),
    TERMINAL.has(j.state) && j.state !== "succeeded" ? h("p", { class: "hint" }, `The job ${j.state}: the stages it finished are kept above.`) : null,
    table(["stage", "state", { label: "wall time", class: "num" }], rows, { class: "compact", id: "stages-table" }));
}

function evaluationSection(ev) {
  const e = evaluations(ev);
  const baselines = !!(ev.baselines || ev.constant_gain);
  const starts = (e.policy || e.best_constant || e.constant_etcl || {}).starts;
  return h("section", { class: "panel", id: "evaluation" }, h("h2", {}, "Evaluation of every candidate"),
    h("p", { class: "hint" }, e.best_constant || (ev.baselines && ev.baselines.constant_etcl)
      ? `Each controller on the same ${fmt(starts)} seeded starts in simulation (never the starts the search or the scan used). Hover or read under each row what it measures.`
      : baselines ? "Older job (before step 8): its constant ETCL gains were evaluated on at most 20 of the starts (see the last row), and no best constant gains were searched."
        : "Older job: no constant-gain baselines were recorded."),
    championLine(ev), evaluationTable(ev, { id: "evaluation-table" }));
}

function heatmapSection(sim, state) {
  const div = h("div", { class: "chart", id: "heatmap" });
  const draw = () => {
    plot(div, similarityHeatmap(sim, state.mode));
  };
  const buttons = Object.entries(HEATMAP_MODES).filter(([key]) => sim[key]).map(([key, spec]) => {
    const b = h("button", { type: "button", class: `secondary toggle${key === state.mode ? " active" : ""}`, "data-mode": key, "aria-pressed": String(key === state.mode) }, spec.label);
    b.addEventListener("click", () => {
      state.mode = key;
      toggles.querySelectorAll("button").forEach((x) => { x.classList.toggle("active", x === b); x.setAttribute("aria-pressed", String(x === b)); });
      draw();
    });
    return b;
  });
  const toggles = h("div", { class: "toggles", id: "heatmap-mode", role: "group", "aria-label": "matrix shown" }, buttons);
  queueMicrotask(draw);
  const withIntervals = !!sim.intervals;
  return h("section", { class: "panel", id: "heatmap-panel" }, h("h2", {}, "Similarity (sources × action dimensions)"),
    h("p", { class: "hint" }, "W: dimensional transfer weight of each source's sub-policy (paper Fig. 7); Sim, the N-step reward N and the graph term behind it. ",
      withIntervals ? "Cells show the bootstrap interval under the value." : "No bootstrap intervals were recorded for this job.", " Hover a cell for every value."),
    toggles, scrollBox(div, { id: "heatmap-scroll", cue: "More dimensions to the right: scroll the heatmap sideways →" }));
}

function learningSection(j, live) {
  const r = j.result || {};
  const p = j.params || {};
  const ev = evaluations(r.evaluation);
  const runs = [];
  const method = (r.training && r.training.method) || p.method || "wdpd";
  // a cancelled or failed job keeps the episodes it trained (`result.live.returns`, where the pipeline records them)
  const partial = r.live && Array.isArray(r.live.returns) && r.live.returns.length ? { returns: r.live.returns } : null;
  const mine = r.training && r.training.returns && r.training.returns.length ? { returns: r.training.returns } : partial || live.run("transfer");
  if (mine) runs.push({ name: `${method} (this job)`, ...mine, evaluation: r.training ? ev.policy : null, color: "#1f5f99" });
  const direct = r.baseline && r.baseline.returns && r.baseline.returns.length ? { returns: r.baseline.returns } : live.run("baseline");
  if (direct) runs.push({ name: "direct training", ...direct, color: "#c0392b", dash: "dot" });
  if (!runs.length) return null;
  const lines = [["constant_etcl", "constant ETCL gains (evaluation)"], ["best_constant", "best constant gains (evaluation)"], ["schedule", "gain schedule (evaluation)"]]
    .filter(([k]) => ev[k] && typeof ev[k].mean_return === "number").map(([k, name]) => ({ name, value: ev[k].mean_return }));
  const streaming = !TERMINAL.has(j.state) && (!r.training || (p.with_direct_baseline && !r.baseline));
  let note = "Return per episode (a penalty: higher is better; faint) and its trailing mean over 10 episodes; the star is the learned policy's evaluation over the seeded starts, the dotted lines the other candidates'.";
  if (TERMINAL.has(j.state) && j.state !== "succeeded" && !r.training) note += ` The job ${j.state} during training: these are the episodes it finished.`;
  if (streaming) note += " Live: episodes are added as the job trains (from when this page was opened).";
  if (!direct) note += p.with_direct_baseline ? " The direct-training baseline runs after the transfer." : " No direct-training baseline was requested for this job.";
  return chartBox("learning-curve", "Learning curve", (width) => returnCurves(runs, { lines, warmup: r.training ? r.training.warmup_episodes : null, width }), note);
}

function etclSection(etcl) {
  const refs = etcl.per_reference || [];
  const rows = DIMS.filter((d) => d in etcl.gains).map((d) => h("tr", { "data-dim": d },
    h("td", {}, d), h("td", { class: "muted nowrap" }, UNIT[d]),
    h("td", { class: "num etcl-gain" }, fmt(etcl.gains[d])),
    refs.map((ref) => h("td", { class: "num" }, fmt(ref.gains[d]))),
    h("td", { class: "num" }, etcl.spread ? percent(etcl.spread[d], 2) : "–")));
  const div = h("div", { class: "chart", id: "etcl-chart" });
  queueMicrotask(() => plot(div, (width) => etclChart(etcl, { width })));
  return h("section", { class: "panel", id: "etcl" },
    h("h2", {}, `ETCL gains (${etcl.law} law)`),
    h("p", { class: "hint" }, "The gains for the target, and what each reference controller's object predicts; spread = (max − min) / mean over the references."),
    h("div", {},
      scrollBox(table(["dim", "unit", { label: "ETCL", class: "num" }, ...refs.map((r) => ({ label: `from ${r.reference}`, class: "num" })), { label: "spread", class: "num" }], rows, { id: "etcl-table" }),
        { id: "etcl-table-scroll", cue: "More references to the right: scroll the table sideways →" }),
      div));
}
