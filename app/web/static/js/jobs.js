// Jobs: the list with live progress (server-sent events), what each shipped, how long it took and how
// long it has left; a new job with sources preselected for its target and a time estimate; cancel.
import { api, ApiError, followJob, idempotencyKey, listAll, TERMINAL } from "./api.js";
import { badge, fmt, h, notice, scrollBox } from "./dom.js";
import { evaluations, shippedEvaluation, shippedLabel } from "./evaluation.js";
import { namesakes, objectName } from "./objects.js";
import { jobDuration, seconds, stageRates, timeLeftText } from "./timing.js";

/** The latest return of a job: the shipped controller's mean return once evaluated, else the live
 *  figure of the last training episode; {value, what}. */
export function jobReturn(job) {
  const r = job.result || {};
  const shipped = shippedEvaluation(r.evaluation);
  if (shipped && typeof shipped.mean_return === "number") return { value: shipped.mean_return, what: `mean return of what ships on ${shipped.starts} evaluation starts` };
  if (r.live && typeof r.live.last_return === "number") return { value: r.live.last_return, what: "return of the last training episode (live)" };
  const returns = r.training && r.training.returns;
  if (returns && returns.length) return { value: returns[returns.length - 1], what: "return of the last training episode (not evaluated)" };
  return { value: null, what: "" };
}

export function progressCell(job) {
  const pct = Math.round((job.progress || 0) * 100);
  return h("span", { class: "nowrap" }, h("progress", { max: 100, value: pct }), ` ${pct}%`);
}

export const objectLink = (id, name) => h("a", { href: `#/objects/${id}`, "data-object-link": id }, name ? `${name} (#${id})` : `object #${id}`);

const WORKERS_POLL_MS = 5000;

/** Who runs the jobs: the live workers, or a warning that queued jobs will wait for one. */
export function workersPanel(workers) {
  const live = workers.items.filter((w) => w.alive);
  if (!live.length) {
    const warning = notice("error", `No worker is alive (none seen in the last ${workers.stale_after_s} s): queued jobs wait until one starts: `);
    warning.append(h("code", {}, "refit worker"), ", or ", h("code", {}, "refit serve"), " with the embedded broker.");
    return h("div", { id: "workers" }, warning);
  }
  return h("p", { id: "workers", class: "muted" }, `Workers alive: ${live.length} — `,
    live.map((w, i) => h("span", { class: "worker", "data-worker": w.name },
      `${i ? ", " : ""}${w.name}${w.job_id ? ` (job #${w.job_id})` : ""}`)));
}

export async function renderJobs(view) {
  const [jobs, objects, controllers, workers] = await Promise.all([
    listAll("/api/v1/reconfigurations"), listAll("/api/v1/objects"), listAll("/api/v1/controllers", { kind: "source" }),
    api("/api/v1/workers"),
  ]);
  const objName = Object.fromEntries(objects.map((o) => [o.id, o.name]));
  const stops = [];
  const rows = new Map();
  const tbody = h("tbody", {});
  let rates = stageRates(jobs);
  const drawRow = (job) => {
    const ret = jobReturn(job);
    const ev = (job.result || {}).evaluation;
    const e = evaluations(ev);
    const tr = h("tr", { "data-job-id": job.id, "data-state": job.state },
      h("td", {}, h("a", { href: `#/jobs/${job.id}` }, `#${job.id}`)),
      h("td", { class: "nowrap" }, objectLink(job.target_object_id, objName[job.target_object_id])),
      h("td", { class: "method" }, METHODS[(job.params || {}).method || "wdpd"] || (job.params || {}).method),
      h("td", { class: "state" }, badge(job.state)),
      h("td", { class: "stage" }, job.stage || "–"),
      h("td", { class: "progress" }, progressCell(job)),
      h("td", { class: "ships", "data-champion": e.champion || "" }, e.champion ? shippedLabel(ev) : h("span", { class: "muted" }, job.state === "succeeded" ? "not recorded" : TERMINAL.has(job.state) ? "nothing" : "–")),
      h("td", { class: "num return", title: ret.what }, fmt(ret.value, 4), ret.value !== null && !e.champion ? h("div", { class: "hint" }, "last episode") : null),
      h("td", { class: "num duration" }, seconds(jobDuration(job))),
      h("td", { class: "num eta" }, timeLeftText(job, rates)),
      h("td", { class: "message" }, job.error ? h("span", { class: "field-error" }, job.error) : (job.message || "")),
      h("td", { class: "nowrap" }, TERMINAL.has(job.state) ? "" : cancelButton(job)));
    if (TERMINAL.has(job.state) && job.state === "succeeded") rates = stageRates([...jobs.filter((j) => j.id !== job.id), job]);
    const old = rows.get(job.id);
    if (old) old.replaceWith(tr); else tbody.prepend(tr);
    view.querySelector("#no-jobs")?.remove();  // the first job, submitted from this page
    rows.set(job.id, tr);
  };
  jobs.forEach(drawRow);
  let panel = workersPanel(workers);
  const refreshWorkers = setInterval(async () => {
    try {
      const fresh = workersPanel(await api("/api/v1/workers"));
      panel.replaceWith(fresh);
      panel = fresh;
    } catch { /* the next round tries again */ }
  }, WORKERS_POLL_MS);
  stops.push(() => clearInterval(refreshWorkers));
  const follow = (job) => { if (!TERMINAL.has(job.state)) stops.push(followJob(job.id, drawRow)); };
  jobs.forEach(follow);

  const list = h("table", { id: "job-table" },
    h("thead", {}, h("tr", {}, [["job"], ["target"], ["method"], ["state"], ["stage"], ["progress"], ["ships", "the champion: the controller the bundle packages"],
      ["return", "the shipped controller's mean return on the evaluation's starts (a penalty: higher is better); while training, the last episode's"],
      ["duration"], ["time left", "every stage still to run, from the stage timings of earlier jobs"], ["message"], [""]]
      .map(([c, title]) => h("th", { title: title || null }, c)))),
    tbody);
  view.replaceChildren(
    h("h1", {}, "Reconfiguration jobs"),
    panel,
    h("div", { class: "cols" },
      h("div", { class: "panel" }, h("h2", {}, "New reconfiguration"), newJobForm(objects, controllers, () => rates, (job) => { drawRow(job); follow(job); })),
      h("div", { class: "panel" }, h("p", { class: "hint" }, h("a", { href: "#/compare", id: "compare-link" }, "Compare runs"), ": overlay the learning curves and the evaluations of several jobs."),
        scrollBox(list, { id: "job-table-scroll", cue: "More columns to the right (time left, message, cancel): scroll sideways →" }),
        jobs.length ? null : h("p", { class: "muted", id: "no-jobs" }, "No jobs yet: start one with the form (the target object and its sources must be registered first, e.g. with `refit seed load`)."))),
  );
  return () => stops.forEach((s) => s());
}

/** Cancel, after asking: the first click asks, "Yes, cancel" sends it, "Keep running" takes it back. */
function cancelButton(job) {
  const slot = h("span", { class: "cancel-slot" });
  const ask = () => {
    const yes = h("button", { type: "button", class: "danger", "data-confirm-cancel": job.id }, "Yes, cancel");
    const no = h("button", { type: "button", class: "secondary", "data-keep": job.id }, "Keep running");
    yes.addEventListener("click", async () => {
      yes.disabled = no.disabled = true;
      try {
        await api(`/api/v1/reconfigurations/${job.id}/cancel`, { method: "POST" });
        slot.replaceChildren(h("span", { class: "muted" }, "cancelling…"));
      } catch (e) {
        slot.replaceChildren(notice("error", e.message));
      }
    });
    no.addEventListener("click", idle);
    slot.replaceChildren(h("span", { class: "confirm" }, `Cancel job #${job.id}? Its finished stages are kept. `, yes, " ", no));
  };
  const idle = () => {
    const b = h("button", { type: "button", class: "secondary cancel", "data-cancel": job.id }, "Cancel");
    b.addEventListener("click", ask);
    slot.replaceChildren(b);
  };
  idle();
  return slot;
}

/** The paper's group of an object from its name ("A5-pentagon" -> "A"), or null. */
export const groupOf = (name) => { const m = /^([A-Za-z]+)\d/.exec(name || ""); return m ? m[1].toUpperCase() : null; };

function featureDistance(a, b) {
  const fa = a.features || {}, fb = b.features || {};
  const sa = fa.shape_scale || {}, sb = fb.shape_scale || {};
  const terms = ["x", "y", "z", "alpha", "beta"].filter((d) => sa[d] > 0 && sb[d] > 0).map((d) => Math.log(sa[d] / sb[d]) ** 2);
  if (fa.R_hat_mm > 0 && fb.R_hat_mm > 0) terms.push(Math.log(fa.R_hat_mm / fb.R_hat_mm) ** 2);
  return terms.length ? Math.sqrt(terms.reduce((x, y) => x + y, 0)) : Infinity;
}

/** The sources to tick for a target: those on objects of the target's group (the paper transfers within
 *  a group), else the 4 whose objects are nearest in shape scales and R_hat. {ids, rule}. */
export function preselect(target, sources, objects) {
  const byId = Object.fromEntries(objects.map((o) => [o.id, o]));
  const others = sources.filter((c) => c.object_id !== target.id);
  const g = groupOf(target.name);
  const same = g ? others.filter((c) => groupOf((byId[c.object_id] || {}).name) === g) : [];
  if (same.length) return { ids: same.map((c) => c.id), rule: `the ${same.length} sources on group ${g}'s other objects (the group is the letter before the digit in the name; the paper transfers within a group)` };
  const near = [...others].sort((a, b) => featureDistance(target, byId[a.object_id] || {}) - featureDistance(target, byId[b.object_id] || {})).slice(0, 4);
  return { ids: near.map((c) => c.id), rule: `the ${near.length} sources whose objects are nearest the target in shape scales and R_hat (no group in the name)` };
}

/** Below this many similarity starts the bootstrap intervals are degenerate (zero width, weights of 0
 *  or 1); below the warning level they are wide. */
export const SIMILARITY_MIN = 4;
const SIMILARITY_WARN = 8;

export const METHODS = { wdpd: "WDPD (paper)", equal: "equal weights", most: "most similar source", least: "least similar source", direct: "direct training",
  schedule: "gain-schedule search alone" };

/** Form defaults: the demo's budget (app/demo.py: 120 episodes), a shorter evaluation; the schedule search's
 * budget is left to the service (960 episodes from the best constant, 240 from the sources' schedules). */
const DEFAULTS = { episodes: 120, eval_starts: 50, similarity_samples: 16, scan_starts: 16 };

function newJobForm(objects, sources, rates, onCreated) {
  const target = h("select", { id: "job-target", name: "target_object_id" }, objects.map((o, i) => h("option", { value: o.id, selected: i === objects.length - 1 }, `${o.name} (#${o.id})`)));
  const same = namesakes(objects);
  const objectsById = Object.fromEntries(objects.map((o) => [o.id, o]));
  const sourceBoxes = sources.map((c) => h("label", { class: "check" },
    h("input", { type: "checkbox", name: "source", value: c.id }), ` #${c.id} ${c.name || ""} (${objectsById[c.object_id] ? objectName(objectsById[c.object_id], same) : `object #${c.object_id}`})`));
  const rule = h("p", { class: "hint", id: "job-sources-rule" });
  const number = (id, name, value, min, max, title) => h("input", { id, name, type: "number", value, min, max, step: 1, title });
  const episodes = number("job-episodes", "episodes", DEFAULTS.episodes, 1, 100000, "training episodes of the learner (transfer)");
  const seed = number("job-seed", "seed", 0, 0);
  const law = h("select", { id: "job-law", name: "law" }, ["theorem", "paper"].map((l) => h("option", { value: l }, l)));
  const method = h("select", { id: "job-method", name: "method" }, Object.entries(METHODS).map(([m, label]) => h("option", { value: m }, label)));
  const evalStarts = number("job-eval-starts", "eval_starts", DEFAULTS.eval_starts, 1, 1000, "seeded starts on which every controller is evaluated and the champion chosen");
  const simStarts = number("job-similarity-samples", "similarity_samples", DEFAULTS.similarity_samples, SIMILARITY_MIN, 256,
    "Algorithm 1's start states in contact (wdpd, most, least); more starts narrow the weights' intervals and cost about 1.7 s each per source");
  const schedEpisodes = number("job-schedule-episodes", "schedule_episodes", "", 0, 20000, "episodes of the gain-schedule search (CMA-ES); 0: no search; empty: 240 when it starts from the sources' schedules, 960 from the best constant");
  schedEpisodes.placeholder = "auto: 240 warm, 960 cold";
  const select = (id, name, options, title) => h("select", { id, name, title }, options.map(([v, label]) => h("option", { value: v }, label)));
  const schedStart = select("job-schedule-start", "schedule_start", [["auto", "auto (sources' schedules if they beat their constant)"], ["sources", "every source's schedule"], ["cold", "cold (the best constant)"]],
    "where the schedule search starts");
  const reading = select("job-source-reading", "source_reading", [["", "default: transfer (measured better)"], ["similarity", "similarity: Algorithm 1's W"], ["transfer", "transfer: each source tried on the scan's starts"]],
    "how the sources' schedules start the search: the paper's similarity weights, or the source whose schedule did best on the target's scan starts");
  const scanStarts = number("job-scan-starts", "scan_starts", DEFAULTS.scan_starts, 1, 256, "seeded starts per scale of the best-constant scan");
  const simWarn = h("p", { class: "field-error", id: "job-similarity-warning", role: "status" });
  const direct = h("input", { type: "checkbox", id: "job-direct", name: "with_direct_baseline" });
  const budget = h("p", { class: "hint", id: "job-budget" });
  const out = h("div", { id: "job-form-result" });
  const cell = (id, label, input) => h("div", {}, h("label", { for: id }, label), input);
  // novalidate: the checks below and the API's answer say why a value is refused, next to the form
  const form = h("form", { class: "job", id: "job-form", novalidate: true },
    h("label", { for: "job-target" }, "Target object"), target,
    h("label", {}, "Source controllers"), rule,
    h("div", { class: "sources" }, sourceBoxes.length ? sourceBoxes.map((b) => h("div", {}, b)) : h("span", { class: "muted" }, "none registered")),
    cell("job-method", "Method", method),
    h("div", { class: "row" }, cell("job-episodes", "Episodes", episodes), cell("job-seed", "Seed", seed), cell("job-law", "ETCL law", law)),
    h("div", { class: "row" }, cell("job-eval-starts", "Evaluation starts", evalStarts), cell("job-similarity-samples", "Similarity starts", simStarts)),
    simWarn,
    h("div", { class: "row" }, cell("job-schedule-episodes", "Schedule episodes", schedEpisodes), cell("job-scan-starts", "Scan starts", scanStarts)),
    h("div", { class: "row" }, cell("job-schedule-start", "Schedule start", schedStart), cell("job-source-reading", "Source reading", reading)),
    h("label", { class: "check" }, direct, " also train directly on the target (the learning curve's baseline; doubles the training time)"),
    budget, out, h("p", {}, h("button", { type: "submit", id: "job-submit" }, "Start")));
  const preselectSources = () => {
    const t = objectsById[Number(target.value)];
    if (!t) return;
    const pick = preselect(t, sources, objects);
    form.querySelectorAll("input[name=source]").forEach((b) => { b.checked = pick.ids.includes(Number(b.value)); });
    rule.textContent = `Preselected: ${pick.rule}. Change the ticks as you like.`;
  };
  const body = () => {
    const ids = [...form.querySelectorAll("input[name=source]:checked")].map((i) => Number(i.value));
    const b = { target_object_id: Number(target.value), episodes: Number(episodes.value), seed: Number(seed.value), law: law.value, method: method.value,
      eval_starts: Number(evalStarts.value), similarity_samples: Number(simStarts.value), scan_starts: Number(scanStarts.value), schedule_start: schedStart.value };
    if (schedEpisodes.value !== "") b.schedule_episodes = Number(schedEpisodes.value);
    if (reading.value) b.source_reading = reading.value;
    if (direct.checked) b.with_direct_baseline = true;
    if (ids.length) b.source_controller_ids = ids;
    return b;
  };
  /** The reason the similarity starts are refused (null: accepted); a warning is shown below the warning level. */
  const checkSimilarity = () => {
    const n = Number(simStarts.value);
    const used = ["wdpd", "most", "least"].includes(method.value);
    simWarn.textContent = "";
    if (!used) return null;
    if (!(n >= SIMILARITY_MIN)) {
      const reason = `At least ${SIMILARITY_MIN} similarity starts: with fewer, the bootstrap intervals have zero width and the weights fall to 0 or 1.`;
      simWarn.textContent = reason;
      return reason;
    }
    if (n < SIMILARITY_WARN) simWarn.textContent = `${n} starts give wide intervals on the weights (they narrow as 1/√starts); ${SIMILARITY_WARN} or more are advised.`;
    return null;
  };
  const estimate = () => {
    const b = body();
    const text = timeLeftText({ state: "queued", params: { ...b, source_controller_ids: b.source_controller_ids || sources.map((c) => c.id) }, result: {} }, rates());
    budget.textContent = `Estimated run time: ${text}, from the stage timings of earlier jobs on this server (the demo's job takes about 2.5 min).`;
  };
  target.addEventListener("change", () => { preselectSources(); estimate(); });
  form.addEventListener("input", () => { checkSimilarity(); estimate(); });
  form.addEventListener("change", () => { checkSimilarity(); estimate(); });
  preselectSources();
  estimate();
  // an error answer is about the values that were sent: it goes once any of them changes
  form.addEventListener("input", () => { if (out.querySelector(".notice.error")) out.replaceChildren(); });
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const refused = checkSimilarity();
    if (refused) { out.replaceChildren(notice("error", `similarity_samples: ${refused}`)); return; }
    try {
      const job = await api("/api/v1/reconfigurations", { method: "POST", body: body(), headers: { "Idempotency-Key": idempotencyKey() } });
      out.replaceChildren(h("div", { class: "notice ok", role: "status" }, "Queued ", h("a", { href: `#/jobs/${job.id}`, id: "job-queued-link", "data-job-id": job.id }, `job #${job.id}`), "."));
      onCreated(job);
    } catch (e) {
      const detail = e instanceof ApiError && e.errors.length ? e.errors.map((x) => `${x.field}: ${x.reason}`).join("; ") : e.message;
      out.replaceChildren(notice("error", detail));
    }
  });
  return form;
}
