// The shell: key dialog, navigation by URL fragment, one view at a time.
import { api, ApiError, getKey, onUnauthorized, setKey } from "./api.js";
import { h, notice } from "./dom.js";
import { renderObjects } from "./objects.js";
import { renderObject } from "./object.js";
import { renderControllers } from "./controllers.js";
import { renderJobs } from "./jobs.js";
import { renderJob } from "./job.js";
import { renderController } from "./controller.js";
import { renderCompare } from "./compare.js";

const view = document.getElementById("view");
const dialog = document.getElementById("key-dialog");
let cleanup = () => {};

const routes = [
  [/^#\/objects$/, () => renderObjects(view)],
  [/^#\/objects\/(\d+)$/, (m) => renderObject(view, Number(m[1]))],
  [/^#\/controllers$/, () => renderControllers(view)],
  [/^#\/controllers\/(\d+)$/, (m) => renderController(view, Number(m[1]))],
  [/^#\/compare(?:\/([\d,]*))?$/, (m) => renderCompare(view, m[1] || "")],
  [/^#\/jobs$/, () => renderJobs(view)],
  [/^#\/jobs\/(\d+)$/, (m) => renderJob(view, Number(m[1]))],
];

async function route() {
  cleanup();
  cleanup = () => {};
  const hash = location.hash || "#/objects";
  document.querySelectorAll("[data-nav]").forEach((a) => a.classList.toggle("active", hash.startsWith(`#/${a.dataset.nav}`)));
  if (!getKey()) { askKey(); return; }
  for (const [re, render] of routes) {
    const m = hash.match(re);
    if (m) {
      view.replaceChildren(h("p", { class: "muted" }, "Loading…"));
      try {
        cleanup = (await render(m)) || (() => {});
      } catch (e) {
        if (e instanceof ApiError && e.status === 401) return;
        view.replaceChildren(h("div", { class: "panel empty", id: "page-error" }, notice("error", e.message || String(e)),
          h("p", {}, "The API did not answer as expected: check that ", h("code", {}, "refit serve"), " is running (the header shows its health), then ",
            h("a", { href: location.hash }, "reload this page"), ".")));
        if (!(e instanceof ApiError)) console.warn(e);
      }
      return;
    }
  }
  if (hash === "#/" || hash === "#") { location.hash = "#/objects"; return; }
  view.replaceChildren(h("h1", {}, "Page not found"), h("div", { class: "panel empty", id: "not-found" },
    notice("error", `The dashboard has no page ${hash}.`),
    h("p", {}, "Go to the ", h("a", { href: "#/objects" }, "objects"), ", ", h("a", { href: "#/controllers" }, "controllers"), ", ",
      h("a", { href: "#/jobs" }, "jobs"), " or ", h("a", { href: "#/compare" }, "comparison"), ".")));
}

function askKey(message = "") {
  document.getElementById("key-error").textContent = message;
  if (!dialog.open) dialog.showModal();
}

document.getElementById("key-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const key = document.getElementById("key-input").value.trim();
  if (!key) return;
  const previous = getKey();
  setKey(key);
  try {
    await api("/api/v1/objects?limit=1");
    dialog.close();
    document.getElementById("key-input").value = "";
    route();
  } catch (e) {
    if (previous) setKey(previous); else localStorage.removeItem("refit.apiKey");
    document.getElementById("key-error").textContent = e.message;
  }
});
document.getElementById("change-key").addEventListener("click", () => askKey());
onUnauthorized.add((e) => askKey(e.message));

async function health() {
  const el = document.getElementById("health");
  try {
    const r = await fetch("/api/v1/health");
    const body = await r.json();
    el.textContent = `API ${body.status} · database ${body.database}`;
  } catch { el.textContent = "API unreachable"; }
}

window.addEventListener("hashchange", route);
health();
route();
