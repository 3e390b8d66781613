// Controllers: sources and reconfigured ones, lineage, and artefact downloads checked by sha256.
import { api, listAll } from "./api.js";
import { badge, fmt, h, notice, scrollBox, shortSha, table } from "./dom.js";
import { objectLink } from "./jobs.js";

const DIMS = ["x", "y", "z", "alpha", "beta", "gamma"];

export async function renderControllers(view) {
  const [controllers, objects] = await Promise.all([listAll("/api/v1/controllers"), listAll("/api/v1/objects")]);
  const objName = Object.fromEntries(objects.map((o) => [o.id, o.name]));
  const byId = Object.fromEntries(controllers.map((c) => [c.id, c]));
  const filter = h("select", { id: "kind-filter" }, ["all", "source", "reconfigured"].map((k) => h("option", { value: k }, k)));
  const body = h("div", {});
  const draw = () => {
    const shown = controllers.filter((c) => filter.value === "all" || c.kind === filter.value);
    body.replaceChildren(shown.length ? table(
      ["id", "name", "kind", "object", ...DIMS.map((d) => ({ label: `K_${d}`, class: "num" })), "lineage", "artefacts"],
      shown.map((c) => row(c, objName, byId)), { id: "controller-table" },
    ) : h("p", { class: "muted", id: "no-controllers" }, controllers.length ? `No ${filter.value} controllers.` : "No controllers yet: run `refit seed load` for the paper's source controllers, or register one through the API."));
  };
  filter.addEventListener("change", draw);
  draw();
  view.replaceChildren(
    h("h1", {}, "Controllers"),
    h("div", { class: "panel" },
      h("label", {}, "Kind ", filter),
      h("p", { class: "hint" }, "Gains K: m/N for x, y, z; rad/(N m) for alpha, beta, gamma. Downloads are checked against their sha256 in the browser."),
      scrollBox(body, { id: "controller-table-scroll", cue: "More columns to the right (gains, lineage, artefacts): scroll sideways →" })),
  );
}

function row(c, objName, byId) {
  const lineage = c.kind === "reconfigured"
    ? h("div", { class: "lineage" },
      "from ", c.source_controller_ids.length
        ? c.source_controller_ids.map((id, i) => [i ? ", " : "", h("a", { href: `#/controllers/${id}`, title: byId[id] ? byId[id].name : "" }, `#${id}`)])
        : "–",
      c.parent_job_id ? [" by job ", h("a", { href: `#/jobs/${c.parent_job_id}` }, `#${c.parent_job_id}`)] : null)
    : h("span", { class: "muted" }, "source");
  const parts = [];
  if (c.agent) parts.push(["actor", c.agent.actor.digest, c.agent.actor.size_bytes], ["critic", c.agent.critic.digest, c.agent.critic.size_bytes]);
  if (c.bundle_digest) parts.push(["bundle", c.bundle_digest, null]);
  const artefacts = parts.length
    ? parts.map(([part, digest, size]) => downloadItem(c.id, part, digest, size))
    : h("span", { class: "muted" }, "gains only");
  return h("tr", { "data-controller-id": c.id },
    h("td", {}, h("a", { href: `#/controllers/${c.id}` }, `#${c.id}`)), h("td", {}, h("a", { href: `#/controllers/${c.id}` }, c.name || "–")), h("td", {}, badge(c.kind)),
    h("td", {}, objectLink(c.object_id, objName[c.object_id])),
    DIMS.map((d) => h("td", { class: "num" }, fmt(c.gains[d], 3))),
    h("td", {}, lineage), h("td", {}, artefacts));
}

export function downloadItem(id, part, digest, size, showSha = true) {
  const status = h("span", { class: "download-status" });
  const button = h("button", { type: "button", class: "secondary", "data-part": part }, `${part}`);
  button.addEventListener("click", async () => {
    button.disabled = true;
    status.replaceChildren("…");
    try {
      const r = await api(`/api/v1/controllers/${id}/agent?part=${part}`, { raw: true, headers: { Accept: "application/octet-stream" } });
      const bytes = await r.arrayBuffer();
      let check = "sha256 not checked (needs a secure context)";
      if (globalThis.crypto && crypto.subtle) {
        const got = [...new Uint8Array(await crypto.subtle.digest("SHA-256", bytes))].map((b) => b.toString(16).padStart(2, "0")).join("");
        if (got !== digest) { status.replaceChildren(notice("error", `sha256 mismatch: got ${got}`)); return; }
        check = "sha256 verified";
      }
      const a = h("a", { href: URL.createObjectURL(new Blob([bytes])), download: `controller-${id}-${part}.${part === "bundle" ? "zip" : "safetensors"}` });
      document.body.append(a);
      a.click();
      a.remove();
      status.replaceChildren(h("span", { class: "verified" }, `✓ ${check}`));
    } catch (e) {
      status.replaceChildren(notice("error", e.message));
    } finally {
      button.disabled = false;
    }
  });
  return h("div", { class: "artefact" }, button, " ",
    showSha ? h("code", { class: "sha", title: digest, "data-sha256": digest }, shortSha(digest)) : null,
    size ? h("span", { class: "muted" }, ` ${(size / 1024).toFixed(1)} KiB `) : " ", status);
}
