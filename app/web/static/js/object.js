// One object: its drawing, features (R_hat, area, shape scales, plant gains), its section as given, the
// report of the CAD file it was read from, and the jobs (as their target) and controllers that use it.
import { listAll } from "./api.js";
import { badge, fmt, h, kv, loadOrExplain, notice, percent, scrollBox, table } from "./dom.js";
import { shippedLabel } from "./evaluation.js";
import { jobReturn, METHODS } from "./jobs.js";
import { featureRows, gainsTable, namesakes, sectionDimensions, sectionDrawing } from "./objects.js";
import { jobDuration, seconds } from "./timing.js";

/** The rows of a CAD import report worth reading (app/cad: the mesh's or the drawing's), with units. */
const IMPORT_ROWS = [
  ["file", "file", String], ["format", "format", String], ["kind", "section found", String],
  ["axis", "insertion axis", (a) => `(${a.map((x) => fmt(x, 3)).join(", ")})`], ["axis_given", "axis", (g) => (g ? "given" : "found from the mesh")],
  ["extent_along_axis_mm", "length along the axis [mm]", fmt], ["faces", "faces", String], ["slices", "slices compared", String],
  ["max_section_deviation", "largest section deviation", (v) => `${percent(v, 2)} of the area`],
  ["holes_ignored", "holes ignored", String], ["outlines", "outlines", String], ["voids_ignored", "voids ignored", String],
  ["units_from_drawing", "units (the drawing's $INSUNITS)", (u) => u || "not set: mm or as given"],
];

export async function renderObject(view, id) {
  const o = await loadOrExplain(view, `/api/v1/objects/${id}`,
    { title: `Object #${id}`, what: `object #${id}`, id: "object-missing", list: ["#/objects", "list of objects"] });
  if (!o) return null;
  const [same, controllers, jobs] = await Promise.all([
    listAll("/api/v1/objects", { name: o.name }).then(namesakes),
    listAll("/api/v1/controllers", { object_id: id }), listAll("/api/v1/reconfigurations", { target_object_id: id }),
  ]);
  const others = (same.get(o.name) || []).filter((x) => x !== o.id);
  view.replaceChildren(...[
    h("h1", { id: "object-title" }, `Object #${o.id}: ${o.name} `, badge(o.geometry.section.kind, "kind")),
    others.length ? notice("warn", ["Another object has this name: ", others.map((x, i) => [i ? ", " : "", h("a", { href: `#/objects/${x}` }, `#${x}`)]),
      ". The dashboard shows each with its id beside the name."]) : null,
    h("div", { class: "row wrap object-page" },
      h("section", { class: "panel", id: "object-drawing" }, h("h2", {}, "Cross-section"), sectionDrawing(o),
        kv(sectionDimensions(o.geometry.section))),
      h("section", { class: "panel", id: "object-features" }, h("h2", {}, "Features"), kv(featureRows(o)),
        h("h3", {}, "Shape scales and plant gains"), scrollBox(gainsTable(o, controllers, { class: "compact", id: "object-gains" }), { id: "object-gains-scroll" }),
        h("p", { class: "hint" }, "Plant gains in N/m (x, y, z) and N m/rad (alpha, beta); K (one column per controller on this object) in m/N and rad/(N m).")),
      importPanel(o)),
    jobsPanel(jobs),
    controllersPanel(controllers),
  ].filter(Boolean));
  return null;
}

function importPanel(o) {
  const rep = o.cad_import;
  const body = rep
    ? kv(IMPORT_ROWS.filter(([k]) => k in rep).map(([k, label, f]) => [label, f(rep[k])]))
    : h("p", { class: "muted" }, "Entered as geometry (JSON or this form), not read from a CAD file.");
  return h("section", { class: "panel", id: "object-import" }, h("h2", {}, "CAD import"), body);
}

function jobsPanel(jobs) {
  const rows = [...jobs].reverse().map((j) => {
    const p = j.params || {};
    const ships = shippedLabel((j.result || {}).evaluation);
    return h("tr", { "data-job-id": j.id },
      h("td", {}, h("a", { href: `#/jobs/${j.id}`, "data-job-link": j.id }, `#${j.id}`)), h("td", {}, METHODS[p.method || "wdpd"] || p.method),
      h("td", {}, badge(j.state)), h("td", {}, ships || h("span", { class: "muted" }, "–")),
      h("td", { class: "num" }, fmt(jobReturn(j).value, 4)), h("td", { class: "num" }, seconds(jobDuration(j))),
      h("td", {}, new Date(j.created_at).toLocaleString()));
  });
  return h("section", { class: "panel", id: "object-jobs" }, h("h2", {}, `Jobs with this object as their target (${jobs.length})`),
    jobs.length
      ? scrollBox(table(["job", "method", "state", "ships", { label: "return", class: "num" }, { label: "duration", class: "num" }, "created"], rows, { id: "object-jobs-table" }), { id: "object-jobs-scroll" })
      : h("p", { class: "muted" }, "No reconfiguration has targeted this object: start one on the ", h("a", { href: "#/jobs" }, "Jobs page"), "."));
}

function controllersPanel(controllers) {
  const rows = controllers.map((c) => h("tr", { "data-controller-id": c.id },
    h("td", {}, h("a", { href: `#/controllers/${c.id}`, "data-controller-link": c.id }, `#${c.id}`)),
    h("td", {}, h("a", { href: `#/controllers/${c.id}` }, c.name || "–")), h("td", {}, badge(c.kind)),
    h("td", {}, c.parent_job_id ? h("a", { href: `#/jobs/${c.parent_job_id}` }, `job #${c.parent_job_id}`) : h("span", { class: "muted" }, "–"))));
  return h("section", { class: "panel", id: "object-controllers" }, h("h2", {}, `Controllers for this object (${controllers.length})`),
    controllers.length
      ? scrollBox(table(["id", "name", "kind", "made by"], rows, { id: "object-controllers-table" }), { id: "object-controllers-scroll" })
      : h("p", { class: "muted" }, "No controller is registered for this object."));
}
