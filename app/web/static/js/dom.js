// Small DOM helpers: element construction (text is always set as text, never parsed as HTML).
import { api, ApiError } from "./api.js";

export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k.startsWith("on") && typeof v === "function") el.addEventListener(k.slice(2), v);
    else if (k === "class") el.className = v;
    else if (k === "dataset") Object.assign(el.dataset, v);
    else if (k === "value") el.value = v;
    else el.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children.flat(Infinity)) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : String(c));
  }
  return el;
}

/** A number for a table: 4 significant digits, exponent notation for very small or large values. */
export function fmt(v, digits = 4) {
  if (v === null || v === undefined || Number.isNaN(v)) return "–";
  if (typeof v !== "number") return String(v);
  if (v === 0) return "0";
  const a = Math.abs(v);
  if (a < 1e-3 || a >= 1e5) return v.toExponential(digits - 1);
  return String(Number(v.toPrecision(digits)));
}

/** A number with its unit (a thin space between), e.g. "0.123 N". */
export const withUnit = (v, unit, digits = 3) => (v === null || v === undefined || Number.isNaN(v) ? "–" : `${fmt(v, digits)} ${unit}`);

/** A fraction as a percentage with at most `decimals` decimals: 0.9 -> "90 %", 1.53e-16 -> "0 %". */
export function percent(v, decimals = 1) {
  if (v === null || v === undefined || Number.isNaN(v) || typeof v !== "number") return "–";
  return `${Number((v * 100).toFixed(decimals))} %`;
}

/** A byte count in B, KiB or MiB. */
export function bytes(n) {
  if (typeof n !== "number") return "–";
  if (n < 1024) return `${n} B`;
  return n < 1 << 20 ? `${(n / 1024).toFixed(1)} KiB` : `${(n / (1 << 20)).toFixed(2)} MiB`;
}

export const badge = (text, cls = text) => h("span", { class: `badge ${cls}` }, text);

export function table(headers, rows, attrs = {}) {
  return h("table", attrs,
    h("thead", {}, h("tr", {}, headers.map((c) => h("th", { class: typeof c === "object" ? c.class : null }, typeof c === "object" ? c.label : c)))),
    h("tbody", {}, rows));
}

export const kv = (pairs) => h("table", { class: "kv" }, h("tbody", {}, pairs.map(([k, v]) => h("tr", {}, h("td", {}, k), h("td", { class: "num" }, v)))));

export function notice(kind, text) { return h("div", { class: `notice ${kind}`, role: kind === "error" ? "alert" : "status" }, text); }

export function shortSha(d) { return d ? `${d.slice(0, 12)}…` : "–"; }

/**
 * GET one resource for a page; when it is unknown (404) or unreadable, fill `view` with a page that
 * says so and links to the list it belongs to, and return null. A 401 goes on to the key dialog.
 */
export async function loadOrExplain(view, path, { title, what, id, list }) {
  try {
    return await api(path);
  } catch (e) {
    if (e instanceof ApiError && e.status === 401) throw e;
    const text = e instanceof ApiError && e.status === 404 ? `There is no ${what}.` : `The ${what} could not be loaded: ${e.message}`;
    view.replaceChildren(h("h1", {}, title), h("div", { class: "panel empty", id }, notice("error", text),
      h("p", {}, "Open one from the ", h("a", { href: list[0] }, list[1]), ".")));
    return null;
  }
}

/**
 * `child` in a box that scrolls sideways when it is wider than the page, with a visible cue (a shade on
 * the right edge and a line of text) while there is more to the right.
 */
export function scrollBox(child, { id = null, cue = "More to the right: scroll sideways →" } = {}) {
  const box = h("div", { class: "scroll cue", id }, child);
  const line = h("p", { class: "hint scroll-cue", hidden: true, "data-cue-for": id || "" }, cue);
  const update = () => {
    const more = box.scrollWidth - box.clientWidth - box.scrollLeft > 2;
    line.hidden = !more;
    box.classList.toggle("has-more", more);
  };
  box.addEventListener("scroll", update);
  box.addEventListener("chart-drawn", update);  // a chart inside may have been drawn wider than the box
  new ResizeObserver(update).observe(box);
  return h("div", { class: "scroll-wrap" }, box, line);
}
