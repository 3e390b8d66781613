// Compare reconfigurations: pick several, see their learning curves overlaid, and their settings and
// what each shipped (the champion's own evaluation) in one table, one column per job, so that any
// number of metrics fits the page; a notice says when the jobs differ in what makes them comparable.
// The selection lives in the URL (#/compare/3,5,9), so a comparison can be shared.
import { listAll } from "./api.js";
import { badge, fmt, h, notice, percent, scrollBox, withUnit } from "./dom.js";
import { PALETTE, plot, returnCurves } from "./charts.js";
import { duration, evaluations, NOT_RECORDED, shippedEvaluation, shippedLabel } from "./evaluation.js";
import { METHODS, objectLink } from "./jobs.js";
import { namesakes, objectName } from "./objects.js";
import { jobDuration, seconds } from "./timing.js";

const nr = () => h("span", { class: "muted" }, NOT_RECORDED);
const param = (j, k) => (j.params || {})[k];
const shipped = (j, key, f) => { const s = shippedEvaluation((j.result || {}).evaluation); return s && s[key] !== undefined && s[key] !== null ? f(s[key]) : nr(); };
const usesSimilarity = (j) => ["wdpd", "most", "least"].includes(param(j, "method") || "wdpd");

/** The rows of the comparison table: key, label, cell(job, evaluations, ctx), what it means. */
const ROWS = [
  ["target", "target", (j, _e, ctx) => objectLink(j.target_object_id, ctx.objName[j.target_object_id])],
  ["method", "method", (j) => METHODS[param(j, "method")] || param(j, "method") || "–"],
  ["sources", "sources", (j) => String((param(j, "source_controller_ids") || []).length || "all")],
  ["seed", "seed", (j) => fmt(param(j, "seed"))],
  ["episodes", "episodes", (j) => fmt(param(j, "episodes"))],
  ["law", "ETCL law", (j) => param(j, "law") || "theorem"],
  ["eval_starts", "evaluation starts", (j) => fmt(param(j, "eval_starts") ?? 100)],
  ["similarity_samples", "similarity starts", (j) => (usesSimilarity(j) ? fmt(param(j, "similarity_samples") ?? 16) : "–")],
  ["schedule_episodes", "schedule episodes", (j) => fmt(param(j, "schedule_episodes") ?? j.result?.schedule?.config?.episodes ?? "auto")],
  ["schedule_start", "schedule start", (j) => {  // what was asked, and where the search began
    const asked = param(j, "schedule_start") || "auto";
    const began = j.result?.schedule?.start;
    return began ? `${asked}: ${began.from}${began.weights ? ` (${began.weights})` : ""}` : asked;
  }],
  ["scan_starts", "scan starts", (j) => fmt(param(j, "scan_starts") ?? 16)],
  ["direct", "direct baseline", (j) => (param(j, "with_direct_baseline") ? "yes" : "no")],
  ["state", "state", (j) => badge(j.state)],
  ["duration", "duration", (j) => seconds(jobDuration(j))],
  ["champion", "what ships", (j) => shippedLabel((j.result || {}).evaluation) || nr(), "the champion: the controller the bundle packages"],
  ["return", "its mean return", (j) => shipped(j, "mean_return", (v) => fmt(v, 4)), "a penalty: higher is better"],
  ["success", "its success", (j) => shipped(j, "success_rate", (v) => percent(v))],
  ["mean_force", "its mean force", (j) => shipped(j, "mean_force_n", (v) => withUnit(v, "N"))],
  ["peak_force", "its peak force", (j) => shipped(j, "peak_force_n", (v) => withUnit(v, "N"))],
  ["hold_rms", "its final-hold RMS", (j) => shipped(j, "end_force_rms_n", (v) => withUnit(v, "N"))],
  ["mean_duration", "its mean duration", (j) => shipped(j, "mean_steps", duration), "one control period is 10 ms"],
  ["policy_return", "learned policy's return", (_j, e) => (e.policy ? fmt(e.policy.mean_return, 4) : nr())],
  ["etcl_return", "constant ETCL return", (_j, e) => (e.constant_etcl ? fmt(e.constant_etcl.mean_return, 4) : nr())],
  ["best_constant_return", "best constant return", (_j, e) => (e.best_constant ? [fmt(e.best_constant.mean_return, 4), typeof e.best_constant.gain_scale === "number" ? ` (× ${fmt(e.best_constant.gain_scale, 3)})` : ""] : nr())],
  ["schedule_return", "gain schedule return", (_j, e) => (e.schedule ? fmt(e.schedule.mean_return, 4) : nr())],
];

/** What makes two jobs' numbers comparable, and how a difference is named. */
const COMPARABLE = [
  ["target", (j) => j.target_object_id, "target objects"],
  ["eval_starts", (j) => param(j, "eval_starts") ?? 100, "evaluation starts"],
  ["similarity_samples", (j) => (usesSimilarity(j) ? param(j, "similarity_samples") ?? 16 : null), "similarity starts"],
];

/** The notices for the jobs' differences in target, evaluation starts and similarity starts. */
export function differences(jobs, ctx) {
  return COMPARABLE.map(([key, get, what]) => {
    const values = [...new Set(jobs.map(get).filter((v) => v !== null && v !== undefined))];
    if (values.length < 2) return null;
    const per = jobs.map((j) => `#${j.id}: ${key === "target" ? ctx.objLabel[get(j)] || `object #${get(j)}` : get(j)}`).join(", ");
    return h("div", { class: "notice warn", "data-differs": key, role: "status" },
      `These jobs differ in their ${what} (${per}): their numbers are not measured on the same footing.`);
  }).filter(Boolean);
}

export function parseIds(text) {
  return [...new Set((text || "").split(",").map(Number).filter((n) => Number.isInteger(n) && n > 0))];
}

export async function renderCompare(view, idsText) {
  const [jobs, objects] = await Promise.all([listAll("/api/v1/reconfigurations"), listAll("/api/v1/objects")]);
  const same = namesakes(objects);
  // objName for links (they add the id), objLabel for plain text (the id only where a name is shared)
  const ctx = { objName: Object.fromEntries(objects.map((o) => [o.id, o.name])), objLabel: Object.fromEntries(objects.map((o) => [o.id, objectName(o, same)])) };
  const byId = new Map(jobs.map((j) => [j.id, j]));
  const selected = new Set(parseIds(idsText));
  const unknown = [...selected].filter((id) => !byId.has(id));
  unknown.forEach((id) => selected.delete(id));
  const out = h("div", { id: "compare-out" });
  const draw = () => {
    history.replaceState(null, "", `#/compare${selected.size ? `/${[...selected].sort((a, b) => a - b).join(",")}` : ""}`);
    drawComparison(out, [...selected].sort((a, b) => a - b).map((id) => byId.get(id)), ctx);
  };
  if (!jobs.length) {
    view.replaceChildren(h("h1", {}, "Compare reconfigurations"),
      h("div", { class: "panel empty", id: "compare-empty" }, h("p", {}, "No reconfigurations yet. Start one on the ", h("a", { href: "#/jobs" }, "Jobs page"),
        " (or run ", h("code", {}, "make demo"), "), then come back to compare their curves and evaluations.")));
    return null;
  }
  const picker = h("div", { class: "picker inline", id: "compare-picker" }, [...jobs].reverse().map((j) => {
    const box = h("input", { type: "checkbox", value: j.id, checked: selected.has(j.id), "data-job-id": j.id });
    box.addEventListener("change", () => { if (box.checked) selected.add(j.id); else selected.delete(j.id); draw(); });
    const p = j.params || {};
    const ships = shippedLabel((j.result || {}).evaluation);
    return h("label", { class: "check" }, box, ` #${j.id} ${ctx.objLabel[j.target_object_id] || `object #${j.target_object_id}`} · ${p.method || "wdpd"} · seed ${p.seed ?? "–"} · ${p.episodes ?? "–"} ep.${ships ? ` · ships ${ships}` : ""} `, badge(j.state));
  }));
  view.replaceChildren(...[
    h("h1", {}, "Compare reconfigurations"),
    unknown.length ? notice("error", `No reconfiguration ${unknown.map((i) => `#${i}`).join(", ")}: left out of the comparison.`) : null,
    h("div", { class: "panel" }, h("h2", {}, "Runs"), h("p", { class: "hint" }, "Tick the reconfigurations to compare; the selection is kept in the page's address."), picker),
    out].filter(Boolean));
  draw();
  return null;
}

function drawComparison(el, jobs, ctx) {
  if (!jobs.length) {
    el.replaceChildren(h("div", { class: "panel empty", id: "compare-none" }, h("p", {}, "Select two or more reconfigurations above to overlay their learning curves and compare their evaluations.")));
    return;
  }
  const runs = jobs.filter((j) => j.result && j.result.training && j.result.training.returns && j.result.training.returns.length)
    .map((j, k) => ({ name: `#${j.id} ${(j.params || {}).method || ""}`.trim(), returns: j.result.training.returns, evaluation: evaluations(j.result.evaluation).policy, color: PALETTE[k % PALETTE.length] }));
  const chart = h("div", { class: "chart", id: "compare-curves" });
  const evs = jobs.map((j) => evaluations((j.result || {}).evaluation));
  const rows = ROWS.map(([key, label, cell, meaning]) => h("tr", { "data-row": key },
    h("th", { scope: "row", title: meaning || null }, label, meaning ? h("div", { class: "hint" }, meaning) : null),
    jobs.map((j, k) => h("td", { class: "num", "data-job-id": j.id, "data-row": key }, cell(j, evs[k], ctx)))));
  const tableEl = h("table", { id: "compare-table", class: "transposed" },
    h("thead", {}, h("tr", {}, h("th", {}, ""), jobs.map((j) => h("th", { class: "num", "data-job-id": j.id }, h("a", { href: `#/jobs/${j.id}` }, `job #${j.id}`))))),
    h("tbody", {}, rows));

  el.replaceChildren(...[
    ...differences(jobs, ctx),
    h("section", { class: "panel" }, h("h2", {}, "Learning curves"),
      runs.length ? [h("p", { class: "hint" }, "Return per episode (a penalty: higher is better); trailing mean over 10 episodes, raw returns faint; a star marks each learned policy's evaluation over its seeded starts."), chart]
        : h("p", { class: "muted", id: "compare-no-curves" }, "None of the selected jobs trained a policy (yet).")),
    h("section", { class: "panel" }, h("h2", {}, "Settings and what shipped"),
      h("p", { class: "hint" }, "One column per job; the “its …” rows are the shipped controller's own evaluation on the job's evaluation starts."),
      scrollBox(tableEl, { id: "compare-scroll", cue: "More jobs to the right: scroll the table sideways →" }))].filter(Boolean));
  if (runs.length) queueMicrotask(() => plot(chart, (width) => returnCurves(runs, { width })));
}
