// Jobs: the list with live progress (server-sent events), stage, return so far, cancel; a new job.
import { api, ApiError, followJob, idempotencyKey, listAll, TERMINAL } from "./api.js";
import { badge, fmt, h, notice, table } from "./dom.js";

/** The latest return of a job: the live figure while training, else the last of the curve. */
export function returnSoFar(job) {
  const r = job.result || {};
  if (r.live && r.live.last_return !== undefined && r.live.last_return !== null) return r.live.last_return;
  const returns = r.training && r.training.returns;
  return returns && returns.length ? returns[returns.length - 1] : null;
}

export function eta(job) {
  const s = job.result && job.result.live && job.result.live.eta_s;
  if (s === undefined || s === null || TERMINAL.has(job.state)) return "–";
  return s >= 90 ? `${Math.round(s / 60)} min` : `${Math.round(s)} s`;
}

export function progressCell(job) {
  const pct = Math.round((job.progress || 0) * 100);
  return h("span", {}, h("progress", { max: 100, value: pct }), ` ${pct}%`);
}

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
  const drawRow = (job) => {
    const live = job.result && job.result.live;
    const tr = h("tr", { "data-job-id": job.id, "data-state": job.state },
      h("td", {}, h("a", { href: `#/jobs/${job.id}` }, `#${job.id}`)),
      h("td", { class: "nowrap" }, objName[job.target_object_id] || `#${job.target_object_id}`),
      h("td", { class: "method" }, (job.params || {}).method || "wdpd"),
      h("td", { class: "state" }, badge(job.state)),
      h("td", { class: "stage" }, job.stage || "–"),
      h("td", { class: "progress" }, progressCell(job)),
      h("td", { class: "num episode" }, live && live.episodes ? `${live.episode}/${live.episodes}` : "–"),
      h("td", { class: "num return" }, fmt(returnSoFar(job), 4)),
      h("td", { class: "num eta" }, eta(job)),
      h("td", { class: "message" }, job.error ? h("span", { class: "field-error" }, job.error) : (job.message || "")),
      h("td", {}, TERMINAL.has(job.state) ? "" : cancelButton(job)));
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
    h("thead", {}, h("tr", {}, ["job", "target", "method", "state", "stage", "progress", "episode", "return so far", "time left", "message", ""].map((c) => h("th", {}, c)))),
    tbody);
  view.replaceChildren(
    h("h1", {}, "Reconfiguration jobs"),
    panel,
    h("div", { class: "cols" },
      h("div", { class: "panel" }, h("h2", {}, "New reconfiguration"), newJobForm(objects, controllers, objName, (job) => { drawRow(job); follow(job); })),
      h("div", { class: "panel" }, h("p", { class: "hint" }, h("a", { href: "#/compare", id: "compare-link" }, "Compare runs"), ": overlay the learning curves and the evaluations of several jobs."),
        h("div", { class: "scroll" }, list),
        jobs.length ? null : h("p", { class: "muted", id: "no-jobs" }, "No jobs yet: start one with the form (the target object and its sources must be registered first, e.g. with `refit seed load`)."))),
  );
  return () => stops.forEach((s) => s());
}

function cancelButton(job) {
  const b = h("button", { type: "button", class: "secondary cancel", "data-cancel": job.id }, "Cancel");
  b.addEventListener("click", async () => {
    b.disabled = true;
    try {
      await api(`/api/v1/reconfigurations/${job.id}/cancel`, { method: "POST" });
      b.textContent = "cancelling…";
    } catch (e) {
      b.disabled = false;
      b.replaceWith(notice("error", e.message));
    }
  });
  return b;
}

export const METHODS = { wdpd: "WDPD (paper)", equal: "equal weights", most: "most similar source", least: "least similar source", direct: "direct training" };

function newJobForm(objects, sources, objName, onCreated) {
  const target = h("select", { id: "job-target", name: "target_object_id" }, objects.map((o, i) => h("option", { value: o.id, selected: i === objects.length - 1 }, `${o.name} (#${o.id})`)));
  const sourceBoxes = sources.map((c) => h("label", { class: "check" },
    h("input", { type: "checkbox", name: "source", value: c.id, checked: true }), ` #${c.id} ${c.name || ""} (${objName[c.object_id] || c.object_id})`));
  const episodes = h("input", { id: "job-episodes", name: "episodes", type: "number", value: 200, min: 1, step: 1 });
  const seed = h("input", { id: "job-seed", name: "seed", type: "number", value: 0, min: 0, step: 1 });
  const law = h("select", { id: "job-law", name: "law" }, ["theorem", "paper"].map((l) => h("option", { value: l }, l)));
  const method = h("select", { id: "job-method", name: "method" }, Object.entries(METHODS).map(([m, label]) => h("option", { value: m }, label)));
  const evalStarts = h("input", { id: "job-eval-starts", name: "eval_starts", type: "number", value: 100, min: 1, step: 1 });
  const simStarts = h("input", { id: "job-similarity-samples", name: "similarity_samples", type: "number", value: 16, min: 1, max: 256, step: 1,
    title: "Algorithm 1's start states in contact (wdpd, most, least); more starts narrow the weights' intervals and cost about 1.7 s each per source" });
  const direct = h("input", { type: "checkbox", id: "job-direct", name: "with_direct_baseline" });
  const out = h("div", { id: "job-form-result" });
  const form = h("form", { class: "job", id: "job-form" },
    h("label", { for: "job-target" }, "Target object"), target,
    h("label", {}, "Source controllers"), h("div", { class: "sources" }, sourceBoxes.length ? sourceBoxes.map((b) => h("div", {}, b)) : h("span", { class: "muted" }, "none registered")),
    h("div", { class: "row" },
      h("div", {}, h("label", { for: "job-episodes" }, "Episodes"), episodes),
      h("div", {}, h("label", { for: "job-seed" }, "Seed"), seed),
      h("div", {}, h("label", { for: "job-law" }, "ETCL law"), law)),
    h("div", { class: "row" },
      h("div", {}, h("label", { for: "job-method" }, "Method"), method),
      h("div", {}, h("label", { for: "job-eval-starts" }, "Evaluation starts"), evalStarts),
      h("div", {}, h("label", { for: "job-similarity-samples" }, "Similarity starts"), simStarts)),
    h("label", { class: "check" }, direct, " also train directly on the target (the learning curve's baseline; doubles the training time)"),
    out, h("p", {}, h("button", { type: "submit", id: "job-submit" }, "Start")));
  // an error answer is about the values that were sent: it goes once any of them changes
  form.addEventListener("input", () => { if (out.querySelector(".notice.error")) out.replaceChildren(); });
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const ids = [...form.querySelectorAll("input[name=source]:checked")].map((i) => Number(i.value));
    const body = { target_object_id: Number(target.value), episodes: Number(episodes.value), seed: Number(seed.value), law: law.value, method: method.value, eval_starts: Number(evalStarts.value), similarity_samples: Number(simStarts.value) };
    if (direct.checked) body.with_direct_baseline = true;
    if (ids.length) body.source_controller_ids = ids;
    try {
      const job = await api("/api/v1/reconfigurations", { method: "POST", body, headers: { "Idempotency-Key": idempotencyKey() } });
      out.replaceChildren(notice("ok", `Queued job #${job.id}.`));
      onCreated(job);
    } catch (e) {
      const detail = e instanceof ApiError && e.errors.length ? e.errors.map((x) => `${x.field}: ${x.reason}`).join("; ") : e.message;
      out.replaceChildren(notice("error", detail));
    }
  });
  return form;
}
