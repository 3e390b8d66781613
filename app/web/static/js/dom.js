// Small DOM helpers: element construction (text is always set as text, never parsed as HTML).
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

export const badge = (text, cls = text) => h("span", { class: `badge ${cls}` }, text);

export function table(headers, rows, attrs = {}) {
  return h("table", attrs,
    h("thead", {}, h("tr", {}, headers.map((c) => h("th", { class: typeof c === "object" ? c.class : null }, typeof c === "object" ? c.label : c)))),
    h("tbody", {}, rows));
}

export const kv = (pairs) => h("table", { class: "kv" }, h("tbody", {}, pairs.map(([k, v]) => h("tr", {}, h("td", {}, k), h("td", { class: "num" }, v)))));

export function notice(kind, text) { return h("div", { class: `notice ${kind}`, role: kind === "error" ? "alert" : "status" }, text); }

export function shortSha(d) { return d ? `${d.slice(0, 12)}…` : "–"; }
