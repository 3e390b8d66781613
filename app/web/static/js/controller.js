// One controller: what it is (for a reconfigured one: what its bundle ships, and why), its gains, its
// lineage as links, its evaluation and its bundle (size, sha256, download).
import { api, listAll } from "./api.js";
import { badge, bytes, fmt, h, kv, loadOrExplain, scrollBox, table } from "./dom.js";
import { downloadItem } from "./controllers.js";
import { championLine, evaluations, evaluationTable, METRICS, searchPanel, shippedLabel, shipsPanel } from "./evaluation.js";
import { controllerLink } from "./job.js";
import { objectLink } from "./jobs.js";

/** What a reconfigured controller's stored gains K are, given what ships. */
function gainsNote(c, ev) {
  const e = evaluations(ev);
  const shipped = (c.metrics || {}).shipped || e.champion;
  const champ = shipped && e[shipped];
  if ((shipped === "best_constant" || shipped === "constant_etcl") && champ && typeof champ.gain_scale === "number") {
    return `K = the job's ETCL gains × ${fmt(champ.gain_scale, 3)} (γ unscaled): the constant gains the bundle ships.`;
  }
  if (shipped === "schedule") return "K = the job's ETCL gains; the bundle's gain schedule scales them with the contact force (see below).";
  if (shipped === "policy") return "K = the job's ETCL gains; the bundle's learned policy revises them every 10 ms control period.";
  return c.kind === "source" ? "The source controller's gains." : null;
}

const DIMS = ["x", "y", "z", "alpha", "beta", "gamma"];
const UNIT = { x: "m/N", y: "m/N", z: "m/N", alpha: "rad/(N m)", beta: "rad/(N m)", gamma: "rad/(N m)" };

export async function renderController(view, id) {
  const c = await loadOrExplain(view, `/api/v1/controllers/${id}`,
    { title: `Controller #${id}`, what: `controller #${id}`, id: "controller-missing", list: ["#/controllers", "list of controllers"] });
  if (!c) return null;
  const [controllers, objects, job] = await Promise.all([
    listAll("/api/v1/controllers"), listAll("/api/v1/objects"),
    c.parent_job_id ? api(`/api/v1/reconfigurations/${c.parent_job_id}`).catch(() => null) : null,
  ]);
  const byId = Object.fromEntries(controllers.map((x) => [x.id, x]));
  const obj = objects.find((o) => o.id === c.object_id);
  const children = controllers.filter((x) => (x.source_controller_ids || []).includes(c.id));
  const ev = (c.metrics || {}).evaluation;
  const ships = c.kind === "reconfigured" ? shippedLabel(ev) : null;
  const note = gainsNote(c, ev);
  view.replaceChildren(...[
    h("h1", { id: "controller-title" }, `Controller #${c.id}: ${c.name || "unnamed"} `, badge(c.kind)),
    ships ? h("p", { id: "controller-ships" }, "Its bundle ships: ", h("strong", {}, ships), ".") : null,
    h("div", { class: "row wrap" },
      h("section", { class: "panel", id: "controller-lineage" }, h("h2", {}, "Lineage"), kv([
        ["object", objectLink(c.object_id, obj && obj.name)],
        ["transferred from", c.source_controller_ids.length ? h("span", { class: "lineage" }, c.source_controller_ids.map((s, i) => [i ? ", " : "", controllerLink(s, byId[s])])) : h("span", { class: "muted" }, c.kind === "source" ? "– (a source controller)" : "–")],
        ["by job", c.parent_job_id ? h("a", { href: `#/jobs/${c.parent_job_id}`, id: "controller-job" }, `#${c.parent_job_id}`) : "–"],
        ["used as a source by", children.length ? h("span", { id: "controller-children" }, children.map((x, i) => [i ? ", " : "", controllerLink(x.id, x)])) : "–"],
        ["created", new Date(c.created_at).toLocaleString()],
      ])),
      h("section", { class: "panel", id: "controller-gains" }, h("h2", {}, "Compliance gains"),
        note ? h("p", { class: "hint", id: "controller-gains-note" }, note) : null,
        table(["dim", { label: "K", class: "num" }, "unit"], DIMS.map((d) => h("tr", { "data-dim": d }, h("td", {}, d), h("td", { class: "num" }, fmt(c.gains[d])), h("td", { class: "muted" }, UNIT[d]))), { class: "compact" }))),
    c.kind === "reconfigured" ? shipsPanel(ev, { etclGains: job && job.result && job.result.etcl && job.result.etcl.gains, id: "controller-ships-panel" }) : null,
    evaluationPanel(c, ev),
    c.kind === "reconfigured" ? searchPanel(ev, job && job.result && job.result.schedule, { id: "controller-search" }) : null,
    artefactPanel(c, job, ships),
  ].filter(Boolean));
  return null;
}

function evaluationPanel(c, ev) {
  if (!ev || !Object.keys(ev).length) {
    return h("section", { class: "panel", id: "controller-evaluation" }, h("h2", {}, "Evaluation"), h("p", { class: "muted" }, "No evaluation was recorded for this controller."));
  }
  if (c.kind === "reconfigured") {
    return h("section", { class: "panel", id: "controller-evaluation" }, h("h2", {}, "Evaluation against constant gains"), championLine(ev), evaluationTable(ev, { id: "evaluation-table" }));
  }
  const known = METRICS.filter(([k]) => typeof ev[k] === "number").map(([k, label, f]) => [label, f(ev[k])]);
  return h("section", { class: "panel", id: "controller-evaluation" }, h("h2", {}, "Evaluation"), kv(known.length ? known : Object.entries(ev).filter(([, v]) => typeof v === "number").map(([k, v]) => [k, fmt(v)])));
}

function artefactPanel(c, job, ships) {
  const art = job && job.result && job.result.artefact;
  const rows = [];
  if (c.bundle_digest) {
    rows.push(h("tr", { "data-part": "bundle" }, h("td", {}, `bundle (zip: ${ships ? `${ships} as an ONNX graph` : "ONNX graph"}, manifest, ROS 2 parameters)`),
      h("td", { class: "num", "data-size": "bundle" }, art && art.sha256 === c.bundle_digest ? bytes(art.size_bytes) : "–"),
      h("td", {}, h("code", { class: "sha", "data-sha256": c.bundle_digest }, c.bundle_digest)), h("td", {}, downloadItem(c.id, "bundle", c.bundle_digest, null, false))));
  }
  if (c.agent) {
    for (const part of ["actor", "critic"]) {
      const a = c.agent[part];
      rows.push(h("tr", { "data-part": part }, h("td", {}, `${part} network (safetensors)`), h("td", { class: "num", "data-size": part }, bytes(a.size_bytes)),
        h("td", {}, h("code", { class: "sha", "data-sha256": a.digest }, a.digest)), h("td", {}, downloadItem(c.id, part, a.digest, null, false))));
    }
  }
  return h("section", { class: "panel", id: "controller-artefacts" }, h("h2", {}, "Bundle and networks"),
    rows.length
      ? [h("p", { class: "hint" }, "Downloads are checked against their sha256 in the browser. Run a bundle without the service: ", h("code", {}, `refit artefact run controller-${c.id}-bundle.zip --episodes 10`), "."),
        scrollBox(table(["file", { label: "size", class: "num" }, "sha256", ""], rows, { id: "artefact-table" }), { id: "artefact-table-scroll" })]
      : h("p", { class: "muted" }, "Gains only: no agent or bundle is stored for this controller."));
}
