// One source of truth for what the run page says about steps and time: the state of each step
// (from the API's step records and the run's events), its number (its place in the CPC sequence,
// the same whether steps are skipped or not), the run's active clock (time that counts only while
// the run is running or waiting for the operator, so a pause freezes every "time left"), and the
// overall progress and time left of the whole run.

import { STEPS } from "./runs.js";

export const TITLES = Object.fromEntries(STEPS);
export const TERMINAL = new Set(["done", "failed", "aborted"]);
const ACTIVE = new Set(["running", "waiting_for_operator"]);

/** The step's human title ("Turntable capture"), never its internal name. */
export function stepTitle(name) { return TITLES[name] || String(name || "").replaceAll("_", " "); }

/** A server message with the steps' internal names (turntable_capture) put as their titles. */
export function humanize(message) {
  if (!message) return message;
  let out = String(message);
  for (const [name, title] of STEPS) {
    if (name.includes("_")) out = out.replace(new RegExp(`\\b${name}\\b`, "g"), title);
    else out = out.replace(new RegExp(`\\b(during|before|after|step|redo|in) ${name}\\b`, "g"), `$1 ${title}`);
  }
  return out;
}

/** Was this failed step record an abort (the engine writes "aborted…" as the step's message)? */
export function wasAborted(rec) { return Boolean(rec && rec.state === "failed" && /^aborted\b/.test(rec.message || "")); }

/**
 * What a step is, for every place that shows it (the list, the step's own screen, the badges):
 * pending, running, waiting (for the operator), paused, interrupted, done, skipped, failed, aborted,
 * not_run (never started in a run that has ended).
 * A step record still "running" in a run that ended takes the run's end: never "running" after it.
 */
export function stepStatus(name, { steps, skip, runState, prompt }) {
  if (skip.has(name)) return "skipped";
  const rec = steps[name];
  if (!rec || !rec.state) return TERMINAL.has(runState) ? "not_run" : "pending";
  if (rec.state === "failed") return wasAborted(rec) || runState === "aborted" ? "aborted" : "failed";
  if (rec.state === "running") {
    if (runState === "aborted" || runState === "aborting") return "aborted";
    if (runState === "failed") return "failed";
    if (runState === "done") return "done";
    if (runState === "interrupted") return "interrupted";
    if (runState === "paused") return "paused";
    if (runState === "waiting_for_operator" && prompt?.step === name) return "waiting";
    return "running";
  }
  return rec.state;  // done, skipped (restored from an earlier attempt)
}

export const STATUS_TEXT = {
  pending: "pending", not_run: "not run", running: "running", waiting: "waiting for you", paused: "paused", interrupted: "interrupted",
  done: "done", skipped: "skipped", failed: "failed", aborted: "aborted",
};
/** The badge class of a step status (the run states' colours). */
export const STATUS_BADGE = {
  pending: "queued", not_run: "skipped", running: "running", waiting: "waiting_for_operator", paused: "paused", interrupted: "interrupted",
  done: "done", skipped: "skipped", failed: "failed", aborted: "aborted",
};

/**
 * The run's active clock on the server's time line (ms): it runs while the run is running or
 * waiting for the operator and stands still while it is paused, queued, interrupted or ended.
 */
export class ActiveClock {
  constructor() { this.total = 0; this.since = null; this.skew = Infinity; this.last = 0; }

  /** The run's state changed at server time `at` (ms). */
  state(state, at) {
    this.last = Math.max(this.last, at);
    if (ACTIVE.has(state)) { if (this.since === null) this.since = at; }
    else if (this.since !== null) { this.total += Math.max(0, at - this.since); this.since = null; }
  }

  /** An event came at server time `at`: keeps the browser-server clock offset (the least seen). */
  seen(at) { this.skew = Math.min(this.skew, Date.now() - at); this.last = Math.max(this.last, at); }

  /** Server time now (ms). */
  now() { return Number.isFinite(this.skew) ? Date.now() - this.skew : this.last; }

  /** Active ms elapsed from the start to server time `at` (default now). */
  at(at = this.now()) {
    return this.total + (this.since !== null ? Math.max(0, at - this.since) : 0);
  }

  get running() { return this.since !== null; }
}

/** The median of finite numbers, or null. */
export function median(xs) {
  const v = xs.filter(Number.isFinite).sort((a, b) => a - b);
  if (!v.length) return null;
  const m = Math.floor(v.length / 2);
  return v.length % 2 ? v[m] : (v[m - 1] + v[m]) / 2;
}

/** Seconds each step took in finished runs (step records with started and finished): {step: median s}. */
export function stepDurations(runsSteps) {
  const by = {};
  for (const steps of runsSteps) {
    for (const s of steps) {
      if (s.state !== "done" || !s.started || !s.finished) continue;
      (by[s.name] = by[s.name] || []).push((Date.parse(s.finished) - Date.parse(s.started)) / 1000);
    }
  }
  return Object.fromEntries(Object.entries(by).map(([k, v]) => [k, median(v)]));
}

/**
 * The whole run's progress (0..1) and seconds left, from the steps' states, the live step's own
 * progress and, for the time, each step's typical duration on this station (`typical`, s).
 * `current`: {name, fraction (0..1 or null), leftS (s, from its own progress rate, or null),
 * elapsedS (active s in it)}. `leftS` is null when it cannot be said.
 */
export function overall(order, status, typical, current) {
  const counted = order.filter((n) => status(n) !== "skipped");
  const finished = (n) => ["done", "skipped"].includes(status(n));
  const nDone = counted.filter(finished).length;
  const known = counted.every((n) => Number.isFinite(typical[n]));
  let fraction, leftS = 0;
  const cur = current && counted.includes(current.name) && !finished(current.name) ? current : null;
  let curLeft = null;
  if (cur) {
    if (Number.isFinite(cur.leftS)) curLeft = cur.leftS;
    else if (Number.isFinite(typical[cur.name])) curLeft = Math.max(0, typical[cur.name] - (cur.elapsedS || 0));
  }
  if (known) {
    const total = counted.reduce((a, n) => a + typical[n], 0) || 1;
    let doneS = counted.filter(finished).reduce((a, n) => a + typical[n], 0);
    if (cur) doneS += Number.isFinite(cur.fraction) ? cur.fraction * typical[cur.name] : Math.max(0, typical[cur.name] - curLeft);
    fraction = Math.min(1, doneS / total);
  } else {
    fraction = (nDone + (cur && Number.isFinite(cur.fraction) ? cur.fraction : 0)) / (counted.length || 1);
  }
  for (const n of counted) {
    if (finished(n)) continue;
    if (cur && n === cur.name) { if (curLeft === null) { leftS = null; break; } leftS += curLeft; continue; }
    if (!Number.isFinite(typical[n])) { leftS = null; break; }
    leftS += typical[n];
  }
  return { fraction, leftS, done: nDone, total: counted.length };
}
