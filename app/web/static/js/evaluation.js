// The evaluation of a reconfiguration (steps 8 and 14): the learned policy, the constant ETCL gains, the
// best constant gains and the searched gain schedule on the same seeded starts, and the champion: the
// controller the bundle packages. Every page that says what ships says it with `shipsPanel`.
import { badge, fmt, h, percent, scrollBox, withUnit } from "./dom.js";
import { plot, scanPlot, schedulePlot, searchCurve, SCHEDULE_GROUPS } from "./charts.js";

export const NOT_RECORDED = "not recorded";
/** The controller's period (app/sim/env.py EnvConfig.control_period_s): a step is 10 ms. */
export const CONTROL_PERIOD_S = 0.01;
/** The rule of app/learning/evaluation.py CHAMPION_RULE, for results that do not carry it. */
const CHAMPION_RULE = "the highest mean return on the evaluation's seeded starts (never the search's), ties broken by the lower mean peak contact force";

/** Seconds of `steps` control periods. */
export const duration = (steps) => (typeof steps === "number" ? withUnit(steps * CONTROL_PERIOD_S, "s") : "–");

/** The rows of the comparison: key, label, formatter, what it means. */
export const METRICS = [
  ["success_rate", "success", (v) => percent(v), "starts that reached full depth (within 0.2 mm) and held it to the end, within the force limits"],
  ["mean_return", "mean return", (v) => fmt(v, 4), "a penalty summed over the episode (force, error and time): higher is better (closer to 0)"],
  ["mean_force_n", "mean contact force", (v) => withUnit(v, "N"), "mean |F| over every control period"],
  ["peak_force_n", "peak contact force", (v) => withUnit(v, "N"), "mean over the starts of each episode's largest |F|"],
  ["end_force_rms_n", "force RMS in the final hold", (v) => withUnit(v, "N"), "how quiet the peg is once inserted"],
  ["mean_moment_nm", "mean contact moment", (v) => withUnit(v, "N m"), "mean |M| over every control period"],
  ["mean_steps", "mean duration", duration, "episode length; one control period is 10 ms"],
  ["starts", "seeded starts", (v) => fmt(v), "the same starts for every controller"],
];
const METRIC_KEYS = new Set(METRICS.map(([k]) => k));

export const CONTROLLERS = { policy: "learned policy", constant_etcl: "constant ETCL gains", best_constant: "best constant gains", schedule: "gain schedule" };

/**
 * The evaluations of a result's `evaluation` as {policy, constant_etcl, best_constant, schedule} (null
 * where not recorded), the champion and its rule. The policy's metrics are the top-level numbers (a
 * schedule-only job has none). Jobs from before step 8 stored the constant ETCL gains' evaluation as
 * `constant_gain` (on fewer starts): it is shown as such.
 */
export function evaluations(ev) {
  if (!ev || typeof ev !== "object") return { policy: null, constant_etcl: null, best_constant: null, schedule: null, champion: null, rule: null, vs: null };
  const policy = Object.fromEntries(Object.entries(ev).filter(([k, v]) => METRIC_KEYS.has(k) && typeof v === "number"));
  const b = ev.baselines || {};
  return {
    policy: typeof policy.mean_return === "number" ? policy : null,
    constant_etcl: b.constant_etcl || ev.constant_gain || null,
    best_constant: b.best_constant || null,
    schedule: b.schedule || null,
    champion: typeof ev.champion === "string" ? ev.champion : null,
    rule: typeof ev.champion_rule === "string" ? ev.champion_rule : (ev.champion ? CHAMPION_RULE : null),
    vs: ev.vs_best_constant || null,
  };
}

/** What ships, in a few words: "best constant gains (ETCL × 0.5)", "gain schedule", "learned policy". */
export function shippedLabel(ev) {
  const e = evaluations(ev);
  if (!e.champion) return null;
  const c = e[e.champion];
  const label = CONTROLLERS[e.champion] || e.champion;
  return c && typeof c.gain_scale === "number" && e.champion === "best_constant" ? `${label} (ETCL × ${fmt(c.gain_scale, 3)})` : label;
}

/** The shipped controller's own evaluation (the champion's column), or null. */
export const shippedEvaluation = (ev) => { const e = evaluations(ev); return e.champion ? e[e.champion] : null; };

const championBadge = () => badge("champion", "champion");

/** Every controller evaluated side by side, the champion's column marked (the schedule's column only
 *  where one was searched). */
export function evaluationTable(ev, attrs = {}) {
  const e = evaluations(ev);
  // the schedule's column where one was searched; the policy's but for a step-14 job that trained none
  const cols = Object.keys(CONTROLLERS).filter((c) => (c !== "schedule" || e.schedule) && (c !== "policy" || e.policy || !e.champion));
  const head = [{ label: "", class: null }, ...cols.map((c) => {
    let label = CONTROLLERS[c];
    if (c === "best_constant" && e.best_constant && typeof e.best_constant.gain_scale === "number") label += ` (ETCL × ${fmt(e.best_constant.gain_scale, 3)})`;
    return { label: [label, e.champion === c ? [" ", championBadge()] : null], class: `num${e.champion === c ? " is-champion" : ""}` };
  })];
  const rows = METRICS.map(([key, label, f, meaning]) => h("tr", { "data-metric": key },
    h("td", { title: meaning }, label, h("div", { class: "hint" }, meaning)),
    cols.map((c) => {
      const v = e[c] ? e[c][key] : undefined;
      return h("td", { class: `num${e.champion === c ? " is-champion" : ""}`, "data-controller": c }, v === undefined || v === null ? h("span", { class: "muted" }, NOT_RECORDED) : f(v));
    })));
  const t = h("table", { class: "evaluation", ...attrs },
    h("thead", {}, h("tr", {}, head.map((c) => h("th", { class: c.class }, c.label)))), h("tbody", {}, rows));
  return scrollBox(t, { id: attrs.id ? `${attrs.id}-scroll` : null, cue: "More controllers to the right: scroll sideways →" });
}

/** One line that names the champion, or says it was not recorded. */
export function championLine(ev) {
  const c = evaluations(ev).champion;
  return h("p", { class: "champion-line", "data-champion": c || "" },
    "Champion (the controller the bundle packages): ",
    c ? h("strong", {}, shippedLabel(ev)) : h("span", { class: "muted" }, `${NOT_RECORDED} (this job ran before the baselines of step 8)`));
}

const DIM_UNITS = [["x", "m/N"], ["y", "m/N"], ["z", "m/N"], ["alpha", "rad/(N m)"], ["beta", "rad/(N m)"], ["gamma", "rad/(N m)"]];
const signed = (v, d = 4) => (typeof v === "number" ? `${v > 0 ? "+" : ""}${fmt(v, d)}` : "–");

/** What the shipped controller does, in words: its gains, its schedule or its policy. */
function shippedWhat(e, etclGains) {
  const c = e[e.champion] || {};
  if (e.champion === "schedule" && c.schedule) {
    const p = c.schedule.parameters;
    return h("p", { id: "ships-what" }, "A gain schedule of the ETCL gains that moves with the filtered contact force |F|: ",
      SCHEDULE_GROUPS.map(([g, name], i) => [i ? "; " : "", `${name} × ${fmt(p[`free_${g}`], 3)} in free motion → × ${fmt(p[`contact_${g}`], 3)} in contact`]),
      `; the switch is centred at ${withUnit(p.threshold_n, "N")} and ${withUnit(p.width_n, "N")} wide. K_γ keeps its ETCL value.`);
  }
  if (e.champion === "policy") {
    return h("p", { id: "ships-what" }, "The learned policy (an ONNX network): every 10 ms control period it revises the ETCL gains from the measured wrench and pose.");
  }
  const scale = typeof c.gain_scale === "number" ? c.gain_scale : 1;
  const gains = c.gains || (etclGains && Object.fromEntries(Object.entries(etclGains).map(([d, v]) => [d, d === "gamma" ? v : v * scale])));
  return h("div", { id: "ships-what" },
    h("p", {}, `Constant gains: the ETCL gains × ${fmt(scale, 3)} on x, y, z, α and β (K_γ keeps its ETCL value), the same at every control period.`),
    gains ? h("p", { class: "mono", id: "ships-gains" }, DIM_UNITS.filter(([d]) => d in gains).map(([d, u], i) => `${i ? " · " : ""}K_${d} ${fmt(gains[d], 4)} ${u}`)) : null);
}

/** Why each candidate that was not shipped lost to the champion, with the numbers. */
function notShipped(e) {
  const champ = e[e.champion];
  return Object.keys(CONTROLLERS).filter((k) => k !== e.champion && e[k] && typeof e[k].mean_return === "number").map((k) => {
    const c = e[k];
    const tie = c.mean_return === champ.mean_return;
    const why = tie ? `the same mean return, but a higher mean peak force (${withUnit(c.peak_force_n, "N")} against ${withUnit(champ.peak_force_n, "N")})`
      : `mean return ${fmt(c.mean_return, 4)} against the champion's ${fmt(champ.mean_return, 4)} (${signed(c.mean_return - champ.mean_return)})`;
    const label = k === "best_constant" && typeof c.gain_scale === "number" ? `${CONTROLLERS[k]} (ETCL × ${fmt(c.gain_scale, 3)})` : CONTROLLERS[k];
    return h("li", { "data-not-shipped": k }, h("strong", {}, label), `: ${why}; success ${percent(c.success_rate)}.`);
  });
}

/**
 * "What ships": the champion's kind, gains or schedule and evaluation; the rule that chose it; what was
 * not shipped and why; its paired difference to the best constant. `etclGains` are the job's ETCL gains.
 */
export function shipsPanel(ev, { etclGains = null, id = "ships" } = {}) {
  const e = evaluations(ev);
  if (!e.champion) return null;
  const champ = e[e.champion] || {};
  const vs = e.vs;
  const vsLine = vs ? h("p", { id: "ships-vs-best" }, `Against the best constant on the same ${fmt(vs.starts)} starts: mean return ${signed(vs.mean_difference)} `,
    Array.isArray(vs.interval_90) ? `(90 % bootstrap interval [${fmt(vs.interval_90[0], 3)}, ${fmt(vs.interval_90[1], 3)}])` : "",
    typeof vs.relative === "number" ? `, ${signed(vs.relative * 100, 3)} % relative` : "",
    typeof vs.fraction_better === "number" ? `, better on ${percent(vs.fraction_better, 0)} of the starts.` : ".",
    Array.isArray(vs.interval_90) && vs.interval_90[0] <= 0 && vs.interval_90[1] >= 0 ? h("span", { class: "warn-text" }, " The interval contains 0: on these starts the champion is not clearly better than the best constant.") : null)
    : null;
  const lost = notShipped(e);
  return h("section", { class: "panel ships", id, "data-champion": e.champion },
    h("h2", {}, "What ships: ", h("span", { class: "ships-label" }, shippedLabel(ev)), " ", championBadge()),
    shippedWhat(e, etclGains),
    h("p", { class: "ships-metrics" }, `On ${fmt(champ.starts)} seeded starts in simulation: success ${percent(champ.success_rate)}, mean return ${fmt(champ.mean_return, 4)} (a penalty: higher is better), `,
      `mean contact force ${withUnit(champ.mean_force_n, "N")}, peak ${withUnit(champ.peak_force_n, "N")}, mean duration ${duration(champ.mean_steps)}.`),
    h("p", { class: "ships-rule" }, h("strong", {}, "Rule: "), `the bundle ships ${e.rule}.`),
    lost.length ? [h("p", {}, "Not shipped:"), h("ul", { class: "not-shipped" }, lost)] : null,
    vsLine);
}

/** The best-constant search's points [[scale, mean return]] and whether the winner is at an edge. */
export function scanPoints(best) {
  const search = best && best.search;
  if (!search || !search.mean_return) return null;
  const points = Object.entries(search.mean_return).map(([s, r]) => [Number(s), r]).filter(([s, r]) => Number.isFinite(s) && typeof r === "number");
  if (!points.length) return null;
  const scales = points.map((p) => p[0]);
  const lo = Math.min(...scales), hi = Math.max(...scales);
  const w = best.gain_scale;
  const near = (a, b) => Math.abs(a - b) <= 1e-3 * Math.max(Math.abs(a), Math.abs(b));
  const edge = typeof w === "number" && points.length > 2 ? (near(w, lo) ? "lower" : near(w, hi) ? "upper" : null) : null;
  return { points, lo, hi, edge, winner: w, starts: search.starts, stableLimit: search.stable_limit };
}

function chartDiv(id, figure) {
  const div = h("div", { class: "chart small", id });
  queueMicrotask(() => plot(div, figure));
  return div;
}

/**
 * The constant scan (mean return per scale, the winner, a note when it is at the edge of the range), the
 * shipped or searched schedule against contact force beside the best constant, and the search's curve.
 * `search` is the job's `result.schedule` (generations), when known.
 */
export function searchPanel(ev, search = null, { id = "search" } = {}) {
  const e = evaluations(ev);
  const scan = scanPoints(e.best_constant);
  const sched = (e.schedule && e.schedule.schedule) || (search && search.schedule) || null;
  const gens = search && Array.isArray(search.generations) ? search.generations : [];
  if (!scan && !sched && !gens.length) return null;
  const boxes = [];
  if (scan) {
    const edgeNote = scan.edge ? h("p", { class: "notice warn", id: "scan-edge" },
      `The best constant (× ${fmt(scan.winner, 3)}) is at the ${scan.edge} edge of the scanned range (× ${fmt(scan.lo, 3)} to × ${fmt(scan.hi, 3)}): a better constant may lie ${scan.edge === "lower" ? "below" : "above"} it.`) : null;
    boxes.push(h("div", { id: `${id}-scan` }, h("h3", {}, "Best-constant scan"),
      h("p", { class: "hint" }, `Mean return per scale of the ETCL gains on ${fmt(scan.starts)} starts of the search's own (not the evaluation's); the star is the winner${typeof scan.stableLimit === "number" ? ", the dotted line the stable limit" : ""}.`),
      edgeNote, chartDiv("scan-chart", scanPlot(scan.points, { winner: scan.winner, stableLimit: scan.stableLimit }))));
  }
  if (sched) {
    const bc = e.best_constant && typeof e.best_constant.gain_scale === "number" ? e.best_constant.gain_scale : null;
    boxes.push(h("div", { id: `${id}-schedule` }, h("h3", {}, e.champion === "schedule" ? "The shipped gain schedule" : "The searched gain schedule (not shipped)"),
      h("p", { class: "hint" }, "Scale of the ETCL gains per group against the filtered contact force: s = free + (contact − free) · sigmoid((|F| − threshold) / width)."),
      chartDiv("schedule-chart", schedulePlot(sched, { bestConstant: bc }))));
  }
  if (gens.length) {
    boxes.push(h("div", { id: `${id}-curve` }, h("h3", {}, "Schedule search (CMA-ES)"),
      h("p", { class: "hint" }, `Best objective of each of ${gens.length} generations (mean and worst-quarter return of a candidate on common starts).`),
      chartDiv("search-chart", searchCurve(gens))));
  }
  return h("section", { class: "panel", id }, h("h2", {}, "Constant scan and gain schedule"), h("div", { class: "cols3" }, boxes));
}
