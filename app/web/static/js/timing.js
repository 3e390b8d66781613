// How long jobs take: the stages a job runs (app/pipeline/stages.py stages_of), a time-left estimate
// over every stage still to run (from the stage timings, `result.timings`, of earlier jobs), durations.
import { TERMINAL } from "./api.js";

const NEEDS_SIMILARITY = new Set(["wdpd", "most", "least"]);

/** The stages of a reconfiguration, in order (the pipeline's `stages_of`). */
export function stagesOf(job) {
  const p = job.params || {};
  const method = p.method || "wdpd";
  if (job.kind === "train") return ["train", "evaluate", "store_agent"];
  const out = ["etcl", "similarity", "transfer", "schedule", "evaluate", "package"]
    .filter((s) => (s !== "similarity" || NEEDS_SIMILARITY.has(method)) && (s !== "transfer" || method !== "schedule"));
  if (p.with_direct_baseline && method !== "direct") out.splice(out.indexOf("evaluate"), 0, "baseline");
  return out;
}

/** What a stage's time grows with, for a job's settings (1 for the stages of a fixed cost). */
function units(stage, p, r = {}) {
  const sources = (p.source_controller_ids || []).length || 8;
  switch (stage) {
    case "similarity": return sources * (p.similarity_samples ?? 16);
    case "transfer": case "baseline": case "train": return p.episodes ?? 200;
    case "schedule": {  // the budget the search ran (or the service's default: 240 from sources, 960 cold) + the scan's 9 scales
      return (p.schedule_episodes ?? r.schedule?.config?.episodes ?? (p.schedule_start === "cold" ? 960 : 240)) + 9 * (p.scan_starts ?? 16);
    }
    case "evaluate": return p.eval_starts ?? 100;
    default: return 1;
  }
}

const median = (xs) => { const s = [...xs].sort((a, b) => a - b); const m = s.length >> 1; return s.length % 2 ? s[m] : (s[m - 1] + s[m]) / 2; };

/** Seconds per unit of each stage (the median over the finished jobs that timed it). */
export function stageRates(jobs) {
  const seen = {};
  for (const j of jobs) {
    const t = (j.result || {}).timings;
    if (j.state !== "succeeded" || !t) continue;
    for (const [stage, s] of Object.entries(t)) {
      if (typeof s !== "number" || stage.endsWith("_at")) continue;
      (seen[stage] ||= []).push(s / units(stage, j.params || {}, j.result || {}));
    }
  }
  return Object.fromEntries(Object.entries(seen).map(([k, v]) => [k, median(v)]));
}

/**
 * Seconds left for a running or queued job: the current stage's own estimate (`result.live.eta_s`) or
 * its rate, plus every later stage from `rates`. {seconds, untimed: stages with no history}; null when
 * the job is finished.
 */
export function timeLeft(job, rates) {
  if (TERMINAL.has(job.state)) return null;
  const r = job.result || {};
  const timings = r.timings || {};
  const p = job.params || {};
  const stages = stagesOf(job);
  const current = job.state === "running" ? job.stage : null;
  let seconds = 0;
  const untimed = [];
  for (const s of stages) {
    if (typeof timings[s] === "number") continue;  // done
    const full = rates[s] !== undefined ? rates[s] * units(s, p, r) : null;
    if (s === current) {
      const live = r.live && typeof r.live.eta_s === "number" ? r.live.eta_s : null;
      if (live !== null) { seconds += live; continue; }
    }
    if (full === null) untimed.push(s); else seconds += full;
  }
  return { seconds, untimed };
}

/** "2 min", "45 s". */
export function seconds(s) {
  if (typeof s !== "number" || !Number.isFinite(s)) return "–";
  return s >= 90 ? `${Math.round(s / 60)} min` : `${Math.round(s)} s`;
}

/** The time-left cell's text: "about 2 min" (+ "stages not timed yet: …"), "–" when finished. */
export function timeLeftText(job, rates) {
  const t = timeLeft(job, rates);
  if (!t) return "–";
  const known = t.seconds > 0 ? `about ${seconds(t.seconds)}` : "";
  if (!t.untimed.length) return known || "a moment";
  return `${known ? `${known} + ` : ""}${t.untimed.join(", ")} (no earlier job timed ${t.untimed.length > 1 ? "them" : "it"})`;
}

/** Wall time of a job so far or in all (started to finished, or to now while it runs). */
export function jobDuration(job) {
  if (!job.started_at) return null;
  const end = job.finished_at ? new Date(job.finished_at) : TERMINAL.has(job.state) ? new Date(job.updated_at) : new Date();
  return Math.max(0, (end - new Date(job.started_at)) / 1000);
}
