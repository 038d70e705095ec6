// The guided wizard of one run: a screen per CPC step saying what to do and why, the live
// views each step needs, the operator prompt, the Simulator panel (simulated stations), and
// pause / resume / abort always at hand. Everything comes from the run's event stream.

import { blob, download, get, post, stream } from "./api.js";
import { go, may, onLeave, session } from "./app.js";
import { act, button, clear, fmt, fmtDuration, fmtTime, h, messageBox } from "./dom.js";
import { bubbleLevel, coverageMap, dial, laserTrace, sparkline } from "./plot.js";
import { STEPS, stateBadge } from "./runs.js";
import { nearGimbalLock } from "./results.js";
import { ActiveClock, STATUS_BADGE, STATUS_TEXT, TERMINAL, humanize, overall, stepDurations, stepStatus, stepTitle, wasAborted } from "./runclock.js";

const OPERATOR_STEPS = new Set(["preparation", "levelling", "laser_alignment", "free_frames", "navigation"]);

/** What each step asks of the person, and why (shown on its screen). */
export const GUIDE = {
  preparation: {
    what: "Fix the calibration board where the cameras see it as the body turns, and mount the body on the " +
      "turntable with its locating pins. Check below that the camera facing the board sees it with its corners " +
      "found (the others see it once the turntable turns them), then confirm.",
    why: "The CPC method needs one fixed board that each camera sees at several turntable poses; the body must " +
      "sit exactly as it will be used, since what is calibrated is each camera relative to the body.",
  },
  levelling: {
    what: "Place the accelerometer where the prompt says (first on the turntable's mounting surface, then on the " +
      "back of the board); then tilt the board as the guidance says until the bubble is inside the circle.",
    why: "The paper's method assumes the board's Z axis is parallel to the turntable's (f_tz = f_wz). A level " +
      "board makes the closed-form start of the solve well conditioned and the turntable sweeps keep the board in view.",
  },
  laser_alignment: {
    what: "The station sweeps the auxiliary axis with the laser on and fits the spot's trace on the board. Turn " +
      "the board about its Z axis as the guidance says until the trace runs along the board's Y grid lines.",
    why: "This aligns the board's heading with the turntable's axes, so the board's X and Y match the turntable's " +
      "(the paper's laser step); the solve then starts close to the truth.",
  },
  free_frames: {
    what: "For each camera in turn, hold a board in front of it at varied distances, positions and tilts and hold " +
      "it still at each pose: the station takes a frame when the board is still and in a new pose. When the " +
      "coverage is good (or the count is reached), put the board down and confirm.",
    why: "Zhang's method needs varied views of a board to determine each camera's focal lengths, principal point " +
      "and distortion; the turntable frames alone span too few tilts.",
  },
  turntable_capture: {
    what: "Nothing to do: keep clear of the turntable. It turns the body so that each camera sees the fixed board " +
      "at the planned poses, and records the encoder reading with every frame.",
    why: "The turntable's known rotations tie the cameras' views of the one board together: this is what gives " +
      "each camera's rotation and position in the body frame (paper, Section 2).",
  },
  solve: {
    what: "Nothing to do: the station detects the board in every frame and solves (method=joint, and method=paper " +
      "for the record).",
    why: "One least-squares problem over all corner pixels gives every camera's intrinsics and its pose in the body, " +
      "each with its 1σ from the covariance.",
  },
  verify: {
    what: "Nothing to do: the turntable moves to poses not used in the solve and the station checks how well the " +
      "result predicts the board there.",
    why: "Held-back poses show whether the result generalises: their reprojection error should be close to the fit's.",
  },
  navigation: {
    what: "Take the calibration board down and light the beacons when asked; then keep clear: the turntable turns " +
      "the body through a full turn and the station navigates from the LED beacons at each heading.",
    why: "The paper's Section 5 check: with the calibration, the body's pose from the beacons should match the " +
      "turntable's heading (position 0, attitude (0, 0, heading)); the table gives the mean error and SD per axis.",
  },
  report: {
    what: "The run folder holds the capture, the result and the exports. Open the results page to review them.",
    why: "The result (with 1σ), OpenCV YAML and Kalibr camchain files are what the navigation software loads.",
  },
};

export async function runPage(el, runId) {
  const box = messageBox();
  let detail = await get(`/runs/${encodeURIComponent(runId)}`);
  const station = session.stations.find((s) => s.name === detail.station) || await get(`/stations/${encodeURIComponent(detail.station)}`);
  const skip = new Set(detail.config?.skip || []);
  // the navigation check is a step only of runs configured for it: other runs do not show it at all
  const SHOWN = STEPS.filter(([n]) => n !== "navigation" || detail.config?.navigation);
  if (!detail.config?.navigation) skip.add("navigation");
  if (detail.config?.free_frames === false) skip.add("free_frames");  // hands-free: the sequence leaves it out (procedures/cpc.py)
  const steps = STEPS.filter(([n]) => !skip.has(n)).map(([n]) => n);
  const technician = may("technician");

  // --- what the events tell ---------------------------------------------------------------
  const st = {
    state: detail.state, message: detail.message, steps: {}, live: null, viewing: null, prompt: null,
    guidance: {}, progress: null, progressStart: null, frames: [], lastFrame: null, logs: [], warnings: [],
    free: {}, device: null, lastSeq: 0, stepStarted: {}, clock: new ActiveClock(), typical: {}, historyRuns: 0,
    laserSweep: 0, laserGuidanceSweep: 0, frozenLeft: null, redo: null,
    sigma: [],  // the predicted_sigma events, one per turntable frame: {seq, frame_id, worst_ratio, worst, target_met}
  };
  for (const s of detail.steps) {
    st.steps[s.name] = { state: s.state, outputs: s.outputs, message: s.message, attempts: s.attempts };
    if (s.state === "running") st.live = s.name;
  }
  /** The step's place in the CPC sequence (1-based): the same in the list and on its screen, skipped or not. */
  const stepNumber = (name) => SHOWN.findIndex(([n]) => n === name) + 1;
  const status = (name) => stepStatus(name, { steps: st.steps, skip, runState: st.state, prompt: st.prompt });
  if (detail.prompt) st.prompt = detail.prompt;
  if (detail.redo && detail.state === "paused") st.redo = detail.redo;

  // --- the page's frame -------------------------------------------------------------------
  const badge = h("span", { id: "run-state" });
  const stateMsg = h("p", { class: "state-message", id: "state-message", "aria-live": "polite" });
  const controls = h("div", { class: "controls", role: "group", "aria-label": "Run controls" });
  const stepper = h("ol", { class: "stepper", "aria-label": "Steps" });
  const screenHost = h("section", { class: "screen", id: "screen", "aria-live": "off" });
  const side = h("aside", { class: "side" });
  const strip = h("div", { class: "device-strip", id: "device-strip", "aria-label": "Station status" });
  const logList = h("ol", { class: "log", id: "event-log" });
  const runBar = h("progress", { id: "run-progress", max: 1, value: 0, "aria-label": "Progress of the whole run" });
  const runText = h("span", { id: "run-progress-text", class: "run-progress-text" });
  const overallEl = h("div", { class: "run-progress", id: "run-overall" }, runBar, runText);
  const sigmaChip = h("span", { id: "sigma-chip", class: "chip", hidden: true });
  const resultsLink = h("a", { class: "btn primary", id: "results-link", href: `#/results/${encodeURIComponent(runId)}`, hidden: true }, "Results");

  clear(el,
    h("div", { class: "run-head" },
      h("h2", {}, "Run ", h("span", { class: "mono" }, runId)), badge,
      h("span", { class: "muted" }, `station ${detail.station}${station.simulated ? " (simulated)" : ""} · by ${detail.requested_by} · ${fmtTime(detail.created)}`),
      resultsLink),
    h("div", { class: "run-bar" }, controls, stateMsg, strip, sigmaChip, overallEl),
    box,
    h("div", { class: "run-body" }, h("div", { class: "run-left" }, h("nav", { class: "steps-nav", "aria-label": "Steps of the run" }, stepper), side),
      screenHost));

  // --- controls: pause / resume / abort ---------------------------------------------------
  let confirmingAbort = false, controlsKey = null;
  function renderControls() {
    const s = st.state;
    const key = `${s}/${confirmingAbort}`;
    if (key === controlsKey) return;  // rebuilt only when it changes: the keyboard focus stays put
    controlsKey = key;
    const items = [];
    if (technician) {
      if (s === "running" || s === "waiting_for_operator") {
        items.push(button("Pause", (ev) => act(ev.currentTarget, box, async () => { await post(`/runs/${runId}/pause`); await refresh(); }), { id: "pause" }));
      }
      if (s === "paused" || s === "interrupted") {
        items.push(button("Resume", (ev) => act(ev.currentTarget, box, async () => { await post(`/runs/${runId}/resume`); await refresh(); }), { id: "resume", kind: "primary" }));
      }
      if (!TERMINAL.has(s) && s !== "aborting") {
        if (confirmingAbort) {
          items.push(h("span", { class: "warn-text" }, "Abort this run? The table stops and the laser goes off."),
            button("Abort the run", (ev) => act(ev.currentTarget, box, async () => { confirmingAbort = false; await post(`/runs/${runId}/abort`); await refresh(); }), { id: "abort-confirm", kind: "danger" }),
            button("Keep it", () => { confirmingAbort = false; renderControls(); controls.querySelector("#abort")?.focus(); }, { id: "abort-cancel" }));
        } else {
          items.push(button("Abort…", () => { confirmingAbort = true; renderControls(); controls.querySelector("#abort-confirm")?.focus(); }, { id: "abort", kind: "danger" }));
        }
      }
      {
        items.push(button("Stop the table", (ev) => act(ev.currentTarget, box, () => post(`/stations/${encodeURIComponent(detail.station)}/stop`)), { id: "stop-table", title: "Stop the turntable now (a safety action, also during a run)" }));
      }
    } else {
      items.push(h("span", { class: "muted" }, `${session.role}: watching only`));
    }
    const focused = document.activeElement && controls.contains(document.activeElement) ? document.activeElement.id : null;
    clear(controls, items);
    if (focused) controls.querySelector(`#${focused}`)?.focus();
  }

  function renderHead() {
    clear(badge, stateBadge(st.state));
    stateMsg.textContent = st.state === "waiting_for_operator" ? "Waiting for you: the station asks below." :
      humanize(st.message) || (st.state === "queued" ? "Queued: it starts when the station is free." : "");
    resultsLink.hidden = st.state !== "done";
    const last = st.sigma[st.sigma.length - 1];
    sigmaChip.hidden = !last;
    if (last) {
      sigmaChip.className = `chip ${last.target_met ? "sigma-met" : "sigma-not-met"}`;
      sigmaChip.textContent = `predicted σ: worst ${fmtRatio(last.worst_ratio)} × its target · target ${last.target_met ? "met" : "not met"}`;
      sigmaChip.dataset.met = String(last.target_met);
    }
    renderOverall();
  }

  // --- the whole run: progress and time left (frozen while paused) -----------------------------
  function currentProgress() {
    const name = st.live;
    if (!name || TERMINAL.has(st.state)) return null;
    const elapsedS = st.stepStarted[name] !== undefined ? (st.clock.at() - st.stepStarted[name]) / 1000 : 0;
    if (["failed", "aborted"].includes(status(name))) return { name, fraction: 0, leftS: null, elapsedS };  // to be redone
    const p = st.progress, s0 = st.progressStart;
    let leftS = null, fraction = null;
    if (p && p.total) {
      fraction = Math.min(1, p.done / p.total);
      if (s0 && p.done > s0.done) {
        const rate = (p.active - s0.active) / (p.done - s0.done);  // active ms per item
        leftS = Math.max(0, (rate * (p.total - p.done) - (st.clock.at() - p.active)) / 1000);
      }
    }
    return { name, fraction, leftS, elapsedS };
  }

  function renderOverall() {
    const o = overall(steps, status, st.typical, currentProgress());
    runBar.value = TERMINAL.has(st.state) && st.state === "done" ? 1 : o.fraction;
    const where = st.live && !TERMINAL.has(st.state) ? ` · now ${stepNumber(st.live)}. ${stepTitle(st.live)}` : "";
    let left = "";
    if (TERMINAL.has(st.state)) left = st.state === "done" ? " · complete" : ` · ${st.state}`;
    else if (st.state === "queued") left = " · not started";
    else if (!st.clock.running) {  // paused or interrupted: the time left stands still
      if (st.frozenLeft === null) st.frozenLeft = o.leftS;
      left = Number.isFinite(st.frozenLeft) ? ` · about ${fmtDuration(st.frozenLeft)} left once resumed (held while ${st.state})` : ` · ${st.state}`;
    } else {
      st.frozenLeft = null;
      left = Number.isFinite(o.leftS) ? ` · about ${fmtDuration(o.leftS)} left${st.historyRuns ? ` (from ${st.historyRuns} earlier run${st.historyRuns === 1 ? "" : "s"} of this station)` : ""}`
        : " · time left: known once a run of this station has finished";
    }
    runText.textContent = `${o.done} of ${o.total} steps done · ${fmt(100 * (st.state === "done" ? 1 : o.fraction), 0)} % of the run${where}${left}`;
    overallEl.dataset.leftS = Number.isFinite(o.leftS) ? String(Math.round(o.leftS)) : "";
  }

  let stepperKey = null;
  function renderStepper() {
    const key = JSON.stringify([st.viewing, st.live, SHOWN.map(([n]) => status(n))]);
    if (key === stepperKey) return;
    stepperKey = key;
    const focused = stepper.contains(document.activeElement) ? document.activeElement.dataset.step : null;
    clear(stepper, SHOWN.map(([n, title]) => {
      const skipped = skip.has(n);
      const s = status(n);
      const current = (st.viewing || st.live) === n;
      const b = h("button", { type: "button", class: ["step", `step-${s}`, current ? "current" : ""], disabled: skipped,
        "aria-current": current ? "step" : null, dataset: { step: n, state: s },
        onclick: () => { st.viewing = n === st.live ? null : n; rebuildScreen(); renderStepper(); } },
        h("span", { class: "step-n" }, String(stepNumber(n))), h("span", { class: "step-title" }, title),
        h("span", { class: "step-state" }, STATUS_TEXT[s] || s));
      return h("li", {}, b);
    }));
    if (focused) stepper.querySelector(`[data-step="${focused}"]`)?.focus();
  }

  // --- station status (the station's own stream) ------------------------------------------
  function renderStrip() {
    const d = st.device, t = d?.turntable;
    if (!t) { clear(strip, h("span", { class: "muted" }, d?.error ? `devices: ${d.error}` : "devices: no reading")); return; }
    clear(strip,
      h("span", {}, "main ", h("b", { id: "live-main" }, `${fmt(t.main_deg, 3)}°`)),
      h("span", {}, "aux ", h("b", { id: "live-aux" }, `${fmt(t.aux_deg, 3)}°`)),
      h("span", { class: t.moving ? "chip on" : "chip" }, t.moving ? "moving" : "at rest"),
      h("span", { class: t.laser_on ? "chip laser" : "chip" }, t.laser_on ? "laser on" : "laser off"),
      t.fault || t.estop_latched ? h("span", { class: "chip bad" }, t.estop_latched ? "E-STOP latched" : `fault ${t.fault_code}: ${t.fault_text || ""}`) : null);
  }

  // --- the screen of one step ---------------------------------------------------------------
  let screen = null;
  let screenFor = null;
  function rebuildScreen() {
    const name = st.viewing || st.live || steps.find((n) => !st.steps[n] || st.steps[n].state !== "done") || steps[steps.length - 1];
    if (screen && screen.stop) screen.stop();
    screenFor = name;
    screen = buildScreen(name);
    clear(screenHost, screen.el);
    screen.update();
    renderPrompt(true);
  }

  function buildScreen(name) {
    const g = GUIDE[name] || { what: "", why: "" };
    const rec = st.steps[name];
    const promptHost = h("div", { class: "prompt-host", id: "prompt-host" });
    const simHost = h("div", { class: "sim-host", id: "sim-host" });
    const live = h("div", { class: "live" });
    const badgeHost = h("span", { id: "screen-state" });
    const head = h("header", { class: "screen-head" },
      h("h3", { id: "screen-title" }, `${stepNumber(name)}. ${stepTitle(name)}`), badgeHost,
      st.viewing ? button("Follow the run", () => { st.viewing = null; rebuildScreen(); renderStepper(); }, { id: "follow", kind: "small" }) : null);
    const operator = OPERATOR_STEPS.has(name);
    const el = h("div", { class: "screen-inner", dataset: { step: name } }, head,
      h("div", { class: ["screen-grid", operator ? "operator" : "wide"] },
        h("div", { class: "screen-left" },
          h("div", { class: "explain" },
            h("div", {}, h("h4", {}, "What to do"), h("p", { class: "what" }, g.what)),
            h("details", { class: "why-box" }, h("summary", {}, "Why this step"), h("p", { class: "why" }, g.why))),
          promptHost, simHost),
        live));
    const view = VIEWS[name] ? VIEWS[name](live, name) : { update() {} };
    let shown = null;
    const badge = () => {  // the same status as the list's, from the same function
      const s = status(name);
      if (s === shown) return;
      shown = s;
      clear(badgeHost, h("span", { class: `badge state-${STATUS_BADGE[s] || s}`, dataset: { state: s } }, STATUS_TEXT[s] || s));
    };
    return { el, name, promptHost, simHost, update: () => { badge(); view.update(); }, stop: (why) => view.stop && view.stop(why) };
  }

  // --- the operator prompt --------------------------------------------------------------------
  let promptKey = null;
  function renderPrompt(force = false) {
    if (!screen) return;
    const p = st.prompt && st.prompt.step === screen.name && st.state === "waiting_for_operator" ? st.prompt : null;
    const key = p ? `${p.seq}` : `none/${st.prompt && st.state === "waiting_for_operator" ? st.prompt.seq : ""}/${st.redo && st.state === "paused" ? st.redo.step : ""}/${status(screen.name)}`;
    if (key === promptKey && !force) return;
    promptKey = key;
    renderSim(p);
    if (!p && st.prompt && st.state === "waiting_for_operator") {  // asked elsewhere: say so, with a way there
      const there = st.prompt.step;
      clear(screen.promptHost, h("div", { class: "message info", role: "status" }, `The station is waiting for you in step ${stepTitle(there)}. `,
        button(`Go to ${stepTitle(there)}`, () => { st.viewing = null; rebuildScreen(); renderStepper(); }, { id: "go-prompt", kind: "small" })));
      renderSim(null);
      return;
    }
    if (!p && st.redo && st.state === "paused") {
      renderRedo();
      return;
    }
    if (!p) {
      const rec = st.steps[screen.name];
      const s = status(screen.name);
      clear(screen.promptHost, s === "aborted" ? h("div", { class: "message error", role: "status", id: "step-ended" },
        wasAborted(rec) && rec.message !== "aborted" ? `This step was aborted: ${humanize(rec.message.replace(/^aborted\s*/, "")).replace(/^\((.*)\)$/, "$1")}` : "This step was aborted: the run was aborted while it ran.")
        : s === "failed" ? h("div", { class: "message error", role: "alert", id: "step-ended" }, `This step failed: ${humanize(rec?.message || st.message || "")}`) : null);
      return;
    }
    const pbox = messageBox();
    const confirmLabel = screen.name === "free_frames" ? "Coverage is good: confirm" : "Done: confirm";
    const items = [h("h4", {}, "The station asks"), h("p", { class: "prompt-text", id: "prompt-text" }, p.prompt)];
    const confirmBtn = button(confirmLabel, (ev) => act(ev.currentTarget, pbox, () => confirm({})), { id: "confirm", kind: "primary" });
    const why = h("p", { class: "hint gate", id: "confirm-why", "aria-live": "polite", hidden: true });
    items.push(technician ? h("div", { class: "actions" }, confirmBtn) : h("p", { class: "muted" }, "A technician answers this prompt."), why);
    const props = p.schema?.properties || {};
    if (technician && p.step === "free_frames") {
      const reason = h("textarea", { id: "override-reason", rows: 2, maxlength: 2000, "aria-describedby": "override-help" });
      const key = props.override ? "override" : props.accept ? "accept" : null;
      items.push(h("details", { class: "accept", id: "override", hidden: true }, h("summary", {}, "Confirm below the coverage target, with a reason"),
        h("p", { id: "override-help", class: "hint" }, "Fewer views than the target give wider 1σ on this camera's intrinsics; the reason is recorded with the run."),
        h("label", { for: "override-reason" }, "Reason"), reason,
        h("div", { class: "actions" }, button("Confirm with this reason", (ev) => act(ev.currentTarget, pbox, () => {
          if (!reason.value.trim()) throw new Error("give a reason for confirming below the coverage target");
          return confirm(key ? { [key]: true, reason: reason.value.trim() } : {});
        }), { id: "override-confirm" }))));
    }
    if (technician && props.accept && p.step !== "free_frames") {
      const reason = h("textarea", { id: "accept-reason", rows: 2, maxlength: 2000, "aria-describedby": "accept-help" });
      const placed = p.kind === "place_accelerometer_board";
      items.push(h("details", { class: "accept" }, h("summary", {}, placed ? "It is on the board already: accept with a reason" : "Accept it as it is, out of tolerance"),
        h("p", { id: "accept-help", class: "hint" }, placed ? "The station takes the reading as the board's; the reason is recorded with the run."
          : "The run goes on without this adjustment; the reason is recorded with the run."),
        h("label", { for: "accept-reason" }, "Reason"), reason,
        h("div", { class: "actions" }, button("Accept with this reason", (ev) => act(ev.currentTarget, pbox, () => {
          if (!reason.value.trim()) throw new Error("give a reason for accepting it out of tolerance");
          return confirm({ accept: true, reason: reason.value.trim() });
        }), { id: "accept" }))));
    }
    items.push(pbox);
    clear(screen.promptHost, h("div", { class: "card prompt", role: "region", "aria-label": "Operator prompt", dataset: { seq: String(p.seq), step: p.step, kind: p.kind || "" } }, items));
    gateConfirm();
  }

  /**
   * The free-frames goal of the camera asked for: the minimum the step accepts and the target it
   * calls enough, from the prompt (or its guidance); `minimum` stays null if the API says none.
   */
  function freeGoal() {
    const p = st.prompt, live = st.guidance.free_frames || {};
    // the live guidance, else what the API's prompt says it requires (a page opened while waiting)
    const g = live.camera && live.camera === (p?.camera || live.camera) && live.frames !== undefined ? live : { ...live, ...(p?.requirements || {}) };
    const num = (...xs) => xs.find((x) => Number.isFinite(x)) ?? null;
    return {
      camera: p?.camera || g.camera,
      frames: num(g.frames, 0),
      minimum: num(g.min_frames, p?.min_frames, g.minimum_frames, p?.minimum_frames),
      allowed: typeof g.confirm_allowed === "boolean" ? g.confirm_allowed : null,
      refusal: g.confirm_refusal || null,
      overridable: typeof g.override_allowed === "boolean" ? g.override_allowed : null,
      target: num(p?.target_frames, g.target_frames, p?.target, g.target),
      coverageTarget: num(p?.coverage_target, g.coverage_target),
      covered: num(g.covered_fraction),
      done: Boolean(g.done ?? g.target_met),
    };
  }

  /** Never offer a confirm the step would refuse: below the minimum it is off (and says why), below the target it needs a reason. */
  function gateConfirm() {
    if (!screen || screen.name !== "free_frames") return;
    const btn = screen.promptHost.querySelector("#confirm"), why = screen.promptHost.querySelector("#confirm-why");
    const over = screen.promptHost.querySelector("#override");
    if (!btn || !why) return;
    const f = freeGoal();
    if (!f.camera || (st.guidance.free_frames?.camera && st.guidance.free_frames.camera !== f.camera)) return;
    let text = "", overridable = false;
    if (f.allowed === true || (f.allowed === null && f.done)) {
      text = "";
    } else if (f.overridable === false || (f.minimum !== null && f.frames < f.minimum)) {
      text = f.minimum !== null && f.frames < f.minimum
        ? `Not yet: camera ${f.camera} has ${f.frames} free frame${f.frames === 1 ? "" : "s"}; the step needs at least ${f.minimum} (Zhang's method), so a confirm now would be refused. Hold the board at ${f.minimum - f.frames} more new pose${f.minimum - f.frames === 1 ? "" : "s"}.`
        : `Not yet: ${f.refusal || "the step would refuse a confirm now"}`;
    } else if (!f.done || f.allowed === false) {
      const targets = [f.target !== null ? `${f.target} frames` : null, f.coverageTarget !== null ? `${fmt(100 * f.coverageTarget, 0)} % of the image covered` : null].filter(Boolean);
      text = `Below the coverage target (${targets.join(" or ") || "every spread meter full"}): ${f.frames} frames, ${fmt(100 * (f.covered || 0), 0)} % covered. Keep going, or confirm below the target with a reason.`;
      overridable = true;
    }
    btn.disabled = Boolean(text);
    btn.title = text || "";
    why.hidden = !text;
    why.textContent = text;
    btn.setAttribute("aria-describedby", "confirm-why");
    if (over) over.hidden = !overridable;
  }

  /** The run paused because a step failed for want of data: the reason, and "Redo this step" (nothing taken before is lost). */
  function renderRedo() {
    const r = st.redo;
    if (screen.name !== r.step) {
      clear(screen.promptHost, h("div", { class: "message error", role: "status" }, `Step ${stepNumber(r.step)}. ${stepTitle(r.step)} failed: ${humanize(r.message)}. `,
        button(`Go to ${stepTitle(r.step)}`, () => { st.viewing = r.step; rebuildScreen(); renderStepper(); }, { id: "go-redo", kind: "small" })));
      return;
    }
    const rbox = messageBox();
    const redo = (step) => (ev) => act(ev.currentTarget, rbox, async () => {
      await post(`/runs/${runId}/redo`, step && step !== r.step ? { step } : {});
      st.viewing = null;
      await refresh();
    });
    const earlier = (r.redoable || []).filter((n) => n !== r.step && !skip.has(n));
    const pick = earlier.length ? h("select", { id: "redo-from" }, earlier.map((n) => h("option", { value: n }, `${stepNumber(n)}. ${stepTitle(n)}`))) : null;
    clear(screen.promptHost, h("div", { class: "card prompt redo", role: "region", "aria-label": "Recovery", dataset: { step: r.step } },
      h("h4", {}, "This step could not finish"),
      h("p", { class: "prompt-text", id: "redo-reason" }, `${humanize(r.message)}.`),
      h("p", { class: "hint" }, "The run is paused. Nothing taken before is lost: the step starts again from what it already has."),
      technician ? h("div", { class: "actions wrap" }, button("Redo this step", redo(null), { id: "redo", kind: "primary" }),
        pick ? [h("label", { for: "redo-from" }, "or go back to"), pick, button("Redo from there", (ev) => redo(pick.value)(ev), { id: "redo-from-button" })] : null)
        : h("p", { class: "muted" }, "A technician can redo it."),
      rbox));
  }

  async function confirm(inputs) {
    await post(`/runs/${runId}/confirm`, { step: st.prompt.step, inputs });
  }

  // --- the Simulator panel: the technician's hands on a simulated station ---------------------
  function renderSim(p) {
    if (!screen) return;
    if (!station.simulated || !technician || !p) { clear(screen.simHost); return; }
    const sbox = messageBox();
    const done = h("p", { class: "hint", id: "sim-done", "aria-live": "polite" });
    const S = `/stations/${encodeURIComponent(station.name)}/simulator`;
    const doSim = (body, what) => async (ev) => {
      const out = await act(ev.currentTarget, sbox, () => post(S, body));
      if (out) {
        if (body.action === "hold_board" && st.free[body.camera]) { st.free[body.camera].needsPose = false; updateSimHint(); }
        done.textContent = `Done: ${what}. ${p.step === "free_frames" ? "" : "Now confirm above."}`;
        if (p.step !== "free_frames") screen.promptHost.querySelector("#confirm")?.focus();
      }
    };
    const items = [];
    const kind = p.kind || "";  // what the prompt asks: the UI never parses its words
    if (kind === "remove_board") {
      items.push(button("Take the calibration board down", doSim({ action: "remove_board" }, "the board is down"), { id: "sim-remove-board" }));
    } else if (kind === "place_accelerometer_turntable") {
      items.push(button("Place the accelerometer on the turntable", doSim({ action: "place_accelerometer", on: "turntable" }, "the accelerometer rests on the turntable"), { id: "sim-accel-turntable" }));
    } else if (kind === "place_accelerometer_board") {
      items.push(button("Place the accelerometer on the board", doSim({ action: "place_accelerometer", on: "board" }, "the accelerometer rests on the board"), { id: "sim-accel-board" }));
    } else if (p.step === "levelling" || p.step === "laser_alignment") {
      const turn = st.guidance[p.step]?.turn_board_deg;
      if (turn) {
        const label = `Turn the board by (${turn.map((v) => fmt(v, 4)).join(", ")})° about its X, Y, Z axes`;
        items.push(button(label, doSim({ action: "turn_board", rotation_deg: turn }, "the board was turned"), { id: "sim-turn-board" }));
      } else items.push(h("p", { class: "muted" }, "Waiting for the guidance…"));
    } else if (p.step === "free_frames") {
      const cam = p.camera || st.guidance.free_frames?.camera;
      if (cam) {
        items.push(button(`Hold the board in front of camera ${cam} (a new pose)`, doSim({ action: "hold_board", camera: cam }, `the board is held at a new pose in front of camera ${cam}`), { id: "sim-hold" }),
          button(`Put the board down (camera ${cam})`, doSim({ action: "put_board_down", camera: cam }, `the board in front of camera ${cam} is put down; confirm above`), { id: "sim-put-down" }));
      }
      items.push(h("p", { class: "hint", id: "sim-free-hint" }));
    } else {
      items.push(h("p", { class: "muted" }, "Nothing for the hands to do here: confirm when ready."));
    }
    clear(screen.simHost, h("div", { class: "card simulator", role: "region", "aria-label": "Simulator" },
      h("h4", {}, h("span", { class: "sim-tag" }, "Simulator"), " the technician's hands"),
      h("p", { class: "hint" }, "This station is simulated: these buttons do what your hands would do at a real one."),
      h("div", { class: "actions wrap" }, items), done, sbox));
    updateSimHint();
  }

  function updateSimHint() {
    const hint = screen?.simHost.querySelector("#sim-free-hint");
    if (!hint) return;
    const g = st.guidance.free_frames;
    const f = st.free[g?.camera];
    if (g?.done) hint.textContent = `Coverage done for camera ${g.camera}: put the board down, then confirm above.`;
    else if (f && f.needsPose && f.frames.length) {
      const done = screen.simHost.querySelector("#sim-done");
      if (done) done.textContent = "";
      hint.textContent = `Frame ${g.frames} of ${g.target} taken: hold the board at a new pose.`;
    } else hint.textContent = "Hold the board still at a pose: a frame is taken when it is still and new. If none comes, try a new pose.";
  }

  // --- live views of the steps ------------------------------------------------------------------
  /** Live camera views belong to a run that has not ended (after it, the Devices page has them). */
  const liveAllowed = () => !TERMINAL.has(st.state);
  const endedNote = () => ({ el: h("p", { class: "muted live-ended" }, `The run has ended (${st.state}): no live view here; the Devices page shows the cameras.`), stop() {} });
  const VIEWS = {
    preparation(live) {
      const cams = liveAllowed() ? cameraGrid(station, station.cameras, { width: 400, intervalMs: 2500 }) : endedNote();
      const ids = h("div", { class: "identities" });
      live.append(h("h4", {}, "Live camera views, detected corners drawn"), cams.el, ids);
      return {
        update() {
          const out = st.steps.preparation?.outputs;
          if (out?.identities) {
            clear(ids, h("h4", {}, "Devices found"), h("table", { class: "table compact" }, h("tbody", {},
              Object.entries(out.identities).map(([k, v]) => h("tr", {}, h("th", { scope: "row" }, k),
                h("td", {}, Object.entries(v || {}).map(([a, b]) => `${a} ${Array.isArray(b) ? b.join(",") : b}`).join(" · ")))))));
          }
        },
        stop: cams.stop,
      };
    },
    levelling(live) {
      const level = h("div", { class: "level-view", id: "level-view" });
      const nums = h("div", { class: "numbers" });
      live.append(h("div", { class: "two" }, level, nums));
      return {
        update() {
          const g = st.guidance.levelling || (st.steps.levelling?.outputs?.about_x_arcsec !== undefined ? st.steps.levelling.outputs : null);
          if (!g) { clear(level, h("p", { class: "muted" }, "The bubble appears once the accelerometer rests on the board.")); clear(nums); return; }
          clear(level, bubbleLevel(g.about_x_arcsec, g.about_y_arcsec, g.tolerance_arcsec));
          clear(nums, h("table", { class: "table compact", id: "tilt-table" }, h("tbody", {},
            h("tr", {}, h("th", { scope: "row" }, "Tilt about X"), h("td", {}, `${fmt(g.about_x_deg, 4)}°`), h("td", {}, `${fmt(g.about_x_arcsec, 1)}″`)),
            h("tr", {}, h("th", { scope: "row" }, "Tilt about Y"), h("td", {}, `${fmt(g.about_y_deg, 4)}°`), h("td", {}, `${fmt(g.about_y_arcsec, 1)}″`)),
            h("tr", {}, h("th", { scope: "row" }, "Total"), h("td", { colspan: 2 }, `${fmt(g.tilt_arcsec, 1)}″ (tolerance ${fmt(g.tolerance_arcsec, 0)}″)`)),
            h("tr", {}, h("th", { scope: "row" }, "Level?"), h("td", { colspan: 2, class: g.within_tolerance ? "good" : "bad" }, g.within_tolerance ? "yes, within tolerance" : "not yet")),
            Array.isArray(g.pose_deg) ? h("tr", {}, h("th", { scope: "row" }, "Measured at"), h("td", { colspan: 2, id: "levelling-pose" }, `main ${fmt(g.pose_deg[0], 4)}°, aux ${fmt(g.pose_deg[1], 4)}° (read back)`)) : null)),
            h("h4", {}, "What to turn"), h("ul", { class: "instructions" }, (g.instructions || [g.instruction]).map((t) => h("li", {}, t))));
        },
      };
    },
    laser_alignment(live) {
      const trace = h("div", { class: "laser-view", id: "laser-view" });
      const nums = h("div", { class: "numbers" });
      const prog = progressView();
      const cam = liveAllowed() ? cameraPicker(station, { width: 480, intervalMs: 2000, initial: station.cameras[station.cameras.length - 1] }) : endedNote();
      live.append(prog.el, h("div", { class: "two" }, trace, nums), h("h4", {}, "Live camera view"), cam.el);
      return {
        update() {
          prog.update(st.live === "laser_alignment" && status("laser_alignment") !== "done" ? liveProgress() : null);
          const g = st.guidance.laser_alignment || (st.steps.laser_alignment?.outputs?.trace_mm ? st.steps.laser_alignment.outputs : null);
          if (!g) { clear(trace, h("p", { class: "muted" }, "The trace appears after the first sweep of the auxiliary axis.")); clear(nums); return; }
          const sweeping = status("laser_alignment") === "running" && st.laserSweep > st.laserGuidanceSweep;
          const squareMm = station.board?.square_mm || 15;
          clear(trace, h("figure", { class: ["laser-figure", sweeping ? "stale" : ""] },
            laserTrace(g.trace_mm || [], { angleDeg: g.trace_angle_deg, squareMm }),
            h("figcaption", { class: "hint", id: "laser-caption" }, `${sweeping ? `Sweep ${st.laserGuidanceSweep}, before your turn. ` : st.laserGuidanceSweep ? `Sweep ${st.laserGuidanceSweep}. ` : ""}`,
              `Grid ${squareMm} mm; red: the laser trace fitted to the spots; dashed green: the board's Y grid line it should follow.`)));
          if (sweeping) {
            clear(nums, h("p", { class: "message info", id: "laser-sweeping", role: "status" },
              `Sweep ${st.laserSweep} under way: the trace and the guidance are renewed when it ends. Keep clear of the board.`));
            return;
          }
          const dir = g.turn_about_z_deg > 0 ? "counter-clockwise seen from above" : "clockwise seen from above";
          clear(nums, h("table", { class: "table compact", id: "laser-table" }, h("tbody", {},
            h("tr", {}, h("th", { scope: "row" }, "Trace angle"), h("td", { id: "trace-angle" }, `${fmt(g.trace_angle_deg, 3)}°`)),
            h("tr", {}, h("th", { scope: "row" }, "Tolerance"), h("td", {}, `${fmt(g.tolerance_deg, 3)}°`)),
            h("tr", {}, h("th", { scope: "row" }, "Turn the board"), h("td", { id: "turn-direction" }, g.within_tolerance ? "no turn needed" : `${fmt(Math.abs(g.turn_about_z_deg), 3)}° about Z, ${dir}`)),
            h("tr", {}, h("th", { scope: "row" }, "Aligned?"), h("td", { class: g.within_tolerance ? "good" : "bad" }, g.within_tolerance ? "yes, within tolerance" : "not yet")))),
            h("ul", { class: "instructions" }, (g.instructions || [g.instruction]).map((t) => h("li", {}, t))));
        },
        stop: cam.stop,
      };
    },
    free_frames(live) {
      const camHost = h("div", { class: "free-cam" });
      const cov = h("div", { class: "coverage-view", id: "coverage-view" });
      const nums = h("div", { class: "numbers" });
      const quality = h("div", { class: "quality" });
      // the count and the coverage first: they are what says when to stop (above the fold at 1366 x 768)
      live.append(h("div", { class: "cov-row" }, cov, nums), camHost, quality);
      let camView = null, camFor = null;
      return {
        update() {
          const g = st.guidance.free_frames;
          const cid = g?.camera;
          if (cid && cid !== camFor && st.live === "free_frames" && liveAllowed()) {
            camView?.stop();
            camFor = cid;
            camView = cameraView(station, cid, { width: 480, intervalMs: 900 });
            clear(camHost, h("h4", {}, `Camera ${cid}, live, detected corners drawn`), camView.el);
          } else if (st.live !== "free_frames" && camView) { camView.stop(); camView = null; camFor = null; clear(camHost); }
          const goal = freeGoal();
          const countData = (x) => ({ camera: cid, frames: String(x.frames), target: String(x.target), done: String(Boolean(x.done)),
            minimum: goal.minimum === null ? "" : String(goal.minimum) });
          const targetText = () => h("p", { class: "hint", id: "free-target" }, `Target: ${goal.target ?? "?"} frames, or every spread meter full`,
            goal.coverageTarget !== null ? ` with ${fmt(100 * goal.coverageTarget, 0)} % of the image covered` : "",
            goal.minimum !== null ? `; at least ${goal.minimum} to confirm.` : ".");
          if (g?.coverage_map) {
            clear(cov, h("h4", {}, `Coverage of camera ${cid}'s image`), coverageMap(g.coverage_map),
              h("p", { class: "legend cov-legend", id: "coverage-legend" }, h("span", { class: "key key-covered" }, "corners of a taken frame fell here"),
                h("span", { class: "key key-empty" }, "not covered yet: move the board there")));
            const p = g.progress || {};
            clear(nums, h("p", { id: "free-count", class: "free-count", dataset: countData(g) },
              `Camera ${cid}: ${g.frames} of ${g.target} frames · ${fmt(100 * (g.covered_fraction || 0), 0)} % of the image covered${g.done ? " · target reached" : ""}`),
              targetText(),
              ...["x", "y", "size", "skew"].map((k) => meter(`spread in ${k}`, p[k] || 0)),
              h("p", { class: "hint" }, "Each meter is full when the board's views spread enough that way (across the image, near and far, tilted)."));
          } else if (g) {
            clear(nums, h("p", { id: "free-count", class: "free-count", dataset: countData(g) }, `Camera ${cid}: ${g.frames} of ${g.target} frames`), targetText());
          }
          gateConfirm();
          const rows = Object.entries(st.free).flatMap(([c, f]) => f.frames.map((fr) => [c, fr]));
          const outs = st.steps.free_frames?.outputs || {};
          clear(quality, h("h4", {}, "Frames taken (per-frame quality)"), rows.length ? h("table", { class: "table compact", id: "free-frames-table" },
            h("thead", {}, h("tr", {}, ["Frame", "Camera", "Coverage after it", "Gain", "Time"].map((t) => h("th", { scope: "col" }, t)))),
            h("tbody", {}, rows.slice(-12).reverse().map(([c, fr]) => h("tr", {}, h("td", {}, fr.id), h("td", {}, c),
              h("td", {}, fr.coverage === undefined ? "…" : `${fmt(100 * fr.coverage, 0)} %`),
              h("td", { class: fr.gain > 0 ? "good" : "" }, fr.gain === undefined ? "…" : `+${fmt(100 * fr.gain, 0)} %`),
              h("td", {}, fmtTime(fr.time)))))) : h("p", { class: "muted" }, "No frame yet."),
          Object.keys(outs).length ? h("p", {}, "Per camera: ", Object.entries(outs).map(([c, o]) => `${c}: ${o.frames} frames, ${fmt(100 * (o.covered_fraction || 0), 0)} % covered`).join(" · ")) : null);
          updateSimHint();
        },
        stop: (why) => camView?.stop(why),
      };
    },
    turntable_capture(live) {
      const prog = progressView();
      const dials = h("div", { class: "dials", id: "dials" });
      const camHost = h("div", { class: "tt-cam" });
      const sigma = predictedSigmaView();
      live.append(prog.el, sigma.el, h("div", { class: "two" }, dials, camHost));
      let camView = null, camFor = null;
      return {
        update() {
          sigma.update();
          const out = st.steps.turntable_capture?.outputs;
          prog.update(st.live === "turntable_capture" && st.steps.turntable_capture?.state !== "done" ? liveProgress()
            : status("turntable_capture") === "done" && Number.isFinite(out?.frames)
              ? { done: out.frames, total: out.frames, unit: "frames", final: true, message: `all ${out.frames} turntable frames taken${out.retaken?.length ? `, ${out.retaken.length} retaken once` : ""}` } : null);
          const t = st.device?.turntable;
          const target = st.movingTo || st.lastFrame?.planned || null;  // the move under way, else the last frame's
          clear(dials, h("h4", {}, "Turntable: needle actual, circle target"),
            h("div", { class: "dial-row" },
              h("figure", {}, dial("main", t?.main_deg, target?.[0]), h("figcaption", {}, `main: actual ${fmt(t?.main_deg, 3)}°, target ${fmt(target?.[0], 3)}°`)),
              h("figure", {}, dial("aux", t?.aux_deg, target?.[1]), h("figcaption", {}, `aux: actual ${fmt(t?.aux_deg, 3)}°, target ${fmt(target?.[1], 3)}°`))),
            st.lastFrame ? h("p", { class: "muted" }, `last frame ${st.lastFrame.id} (camera ${st.lastFrame.camera}): read main ${fmt(st.lastFrame.reading?.main, 4)}°, aux ${fmt(st.lastFrame.reading?.aux, 4)}°`) : null);
          const cid = st.lastFrame?.camera;
          if (cid && cid !== camFor && st.live === "turntable_capture" && liveAllowed()) {
            camView?.stop();
            camFor = cid;
            camView = cameraView(station, cid, { width: 400, intervalMs: 2500 });
            clear(camHost, h("h4", {}, `Camera ${cid}, live`), camView.el);
          } else if (st.live !== "turntable_capture" && camView) { camView.stop(); camView = null; camFor = null; }
        },
        stop: (why) => camView?.stop(why),
      };
    },
    solve(live) {
      const logs = h("ol", { class: "log", id: "solve-log" });
      const out = h("div", {});
      live.append(h("h4", {}, "Solver messages"), logs, out);
      return {
        update() {
          clear(logs, st.logs.filter((l) => l.step === "solve").slice(-15).map((l) => h("li", {}, l.message)));
          const o = st.steps.solve?.outputs;
          clear(out, o?.rms_px !== undefined ? h("p", { id: "solve-rms" }, `Solved: RMS reprojection error ${fmt(o.rms_px, 4)} px.`, o.paper && o.paper !== "result-paper.json" ? ` ${o.paper}` : "") : null,
            st.live === "solve" ? h("p", { class: "busy" }, "Solving…") : null);
        },
      };
    },
    verify(live) {
      const prog = progressView();
      const out = h("div", {});
      live.append(prog.el, out);
      return {
        update() {
          prog.update(st.live === "verify" && status("verify") !== "done" ? liveProgress() : null);
          const o = st.steps.verify?.outputs;
          clear(out, o?.held_back_rms_px ? h("table", { class: "table compact", id: "verify-table" },
            h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Held-back frame"), h("th", { scope: "col" }, "RMS (px)"))),
            h("tbody", {}, Object.entries(o.held_back_rms_px).map(([k, v]) => h("tr", {}, h("td", {}, k), h("td", {}, fmt(v, 4)))))) :
            h("p", { class: "muted" }, st.live === "verify" ? "Taking the held-back frames…" : "Not run yet."));
        },
      };
    },
    report(live) {
      const out = h("div", {});
      live.append(out);
      let key = null, reportResult = null, asked = false;
      return {
        update() {
          const o = st.steps.report?.outputs;
          if (!o) { clear(out, h("p", { class: "muted" }, "Not run yet.")); key = null; return; }
          if (!asked) {  // the result says what an export cannot hold (k3 in camchain.yaml)
            asked = true;
            get(`/runs/${encodeURIComponent(runId)}/result`).then((r) => { reportResult = r; screen?.update(); }).catch(() => {});
          }
          const k = JSON.stringify([detail.files, Boolean(reportResult), Object.keys(o.summary || {})]);
          if (k === key) return;  // rebuilt only when it changes: a click on a download stays a click
          key = k;
          clear(out, h("p", {}, "The run is complete. ", h("a", { href: `#/results/${encodeURIComponent(runId)}`, id: "report-results" }, "Open the results page"), "."),
            h("table", { class: "table compact", id: "report-table" }, h("thead", {}, h("tr", {}, ["Camera", "Rotation 1σ about body X, Y, Z (°)", "Euler 2-1-3 (°)", "Euler 1σ (°)", "Position in body (mm)", "1σ (mm)"].map((t) => h("th", { scope: "col" }, t)))),
              h("tbody", {}, Object.entries(o.summary || {}).map(([c, v]) => h("tr", { dataset: { camera: c, gimbal: nearGimbalLock(v) ? "near" : "" } }, h("th", { scope: "row" }, c),
                h("td", { class: "lead" }, (v.sigma.rotation_body_deg || []).map((x) => fmt(x, 4)).join(", ")),
                h("td", {}, v.euler_213_deg.map((x) => fmt(x, 3)).join(", ")),
                h("td", { class: nearGimbalLock(v) ? "ill" : null }, v.sigma.euler_213_deg.map((x) => fmt(x, 4)).join(", "), nearGimbalLock(v) ? h("span", { class: "ill-mark" }, " †") : null),
                h("td", {}, v.position_in_body_mm.map((x) => fmt(x, 2)).join(", ")), h("td", {}, v.sigma.position_in_body_mm.map((x) => fmt(x, 3)).join(", ")))))),
            Object.values(o.summary || {}).some(nearGimbalLock) ? h("p", { class: "note", id: "report-gimbal-note" }, `† ${Object.entries(o.summary).filter(([, v]) => nearGimbalLock(v)).map(([c, v]) => `camera ${c}: φ = ${fmt(v.euler_213_deg[0], 2)}°`).join(", ")}, within 5° of 90°: its 2-1-3 Euler angles are near gimbal lock (θ and ψ trade off, so their σ are large); the σ about the body axes is the measure to read.`) : null,
            predictedSummary(st.steps.turntable_capture?.outputs?.predicted),
            downloads(runId, box, detail.files?.length ? detail.files : undefined, reportResult));
        },
      };
    },
  };

  /** A hands-free capture's bound (the capture step's outputs.predicted), for the report screen. */
  function predictedSummary(pr) {
    if (!pr) return null;
    return h("div", { class: "predicted-summary", id: "report-predicted" },
      h("p", {}, h("span", { class: ["badge", pr.met ? "sigma-met" : "sigma-not-met"], dataset: { met: String(pr.met === true) } },
        pr.met ? "target met: yes" : "target met: no"),
      ` Predicted σ of the captured plan (information planner): worst σ / target ${fmtRatio(pr.worst_ratio)}.`),
      (pr.shortfall || []).length ? h("ul", { class: "hint" }, pr.shortfall.map((t) => h("li", {}, t))) : null);
  }

  /**
   * The predicted σ as the capture proceeds (hands-free runs): after each turntable frame the
   * information planner's bound on every target (each extrinsic's σ against today's plan's, each
   * camera's projection uncertainty against 1.5x today's), as the worst ratio σ / target and which
   * target it is; "met" is the last predicted_sigma event's own target_met. A sparkline of the worst
   * ratio over the frames so far (log scale; dashed: the target, 1).
   */
  function predictedSigmaView() {
    const el = h("div", { class: "card predicted-sigma", id: "predicted-sigma", role: "region", "aria-label": "Predicted σ" });
    let key = null;
    return {
      el,
      update() {
        const list = st.sigma, last = list[list.length - 1];
        const planned = st.steps.turntable_capture?.outputs?.predicted;  // the finished step's record, if no event came
        const k = JSON.stringify([list.length, last?.seq, Boolean(planned), st.progress?.total]);
        if (k === key) return;
        key = k;
        const head = h("h4", {}, "Predicted σ once each frame is in");
        if (!last && !planned) {
          clear(el, head, h("p", { class: "muted", id: "sigma-none" }, detail.config?.free_frames === false
            ? "The bound appears with the first turntable frame."
            : "Shown for hands-free runs (no hand-held frames), whose turntable poses the information planner chose by what each adds."));
          return;
        }
        const ratio = last ? last.worst_ratio : planned.worst_ratio;
        const met = last ? last.target_met : planned.met === true;
        const total = st.progress?.total;
        clear(el, head,
          h("p", { class: "sigma-line" },
            h("span", { class: ["badge", met ? "sigma-met" : "sigma-not-met"], id: "sigma-badge", dataset: { met: String(met), frame: last?.frame_id || "" } },
              met ? "target met: yes" : "target met: no"),
            " ",
            h("span", { id: "sigma-worst", dataset: { ratio: String(ratio), worst: last?.worst || "" } },
              `worst σ / target ${fmtRatio(ratio)}`, last ? ` (${targetName(last.worst)})` : "",
              last ? ` after frame ${last.frame_id}` : "", last ? ` · ${list.length}${Number.isFinite(total) ? ` of ${total}` : ""} frames` : "")),
          list.length ? h("figure", { class: "sigma-spark" }, sparkline(list.map((x) => x.worst_ratio), { label: "worst σ / target over the frames", w: 360, h: 84 }),
            h("figcaption", { class: "hint" }, "Worst σ / target after each frame (log scale when it spans decades); dashed: the target, 1.")) : null,
          h("p", { class: "hint" }, "σ here is the Cramér-Rao bound of the frames taken so far, before any solve; ",
            "targets: today's plan's σ on every extrinsic, 1.5 × its projection uncertainty per camera. At or below 1 on all of them, the target is met."),
          !last && planned ? h("p", { class: "hint" }, "From the capture step's record (no predicted_sigma event in this run).") : null);
      },
    };
  }

  /** The live step's progress event, marked live (its time left runs on the active clock). */
  function liveProgress() {
    const failed = st.live && ["failed", "aborted"].includes(status(st.live));  // its progress is no longer true
    return st.progress && !failed ? { ...st.progress, live: true } : null;
  }

  function progressView() {
    const bar = h("progress", { max: 1, value: 0, id: "progress-bar", "aria-label": "Progress" });
    const text = h("p", { class: "progress-text", id: "progress-text", "aria-live": "polite" });
    const el = h("div", { class: "progress-view" }, bar, text);
    return {
      el,
      update(p) {
        el.hidden = !p;
        if (!p) return;
        bar.max = p.total || 1;
        bar.value = p.done || 0;
        let left = "";
        const cur = p.live ? currentProgress() : null;  // the live step's: on the run's active clock
        if (p.final) left = " · complete";
        else if (cur && Number.isFinite(cur.leftS) && p.total > p.done) {
          left = st.clock.running ? ` · about ${fmtDuration(cur.leftS)} left in this step`
            : ` · about ${fmtDuration(cur.leftS)} left in this step once resumed (held while ${st.state})`;
        } else if (p.total && p.done >= p.total) left = " · complete";
        text.textContent = `${p.done} of ${p.total}${p.unit ? ` ${p.unit}` : ""}${left}${p.message ? ` · ${humanize(p.message)}` : ""}`;
      },
    };
  }

  // --- events ------------------------------------------------------------------------------------
  let pending = false;
  function schedule() {
    if (pending) return;
    pending = true;
    requestAnimationFrame(() => {
      pending = false;
      renderHead();
      renderControls();
      renderStepper();
      const want = st.viewing || st.live || screenFor;
      if (!screen || want !== screenFor) rebuildScreen();
      else { screen.update(); renderPrompt(); }
      const ps = st.prompt?.step;
      if (screen && station.simulated && technician && st.state === "waiting_for_operator" && (ps === "levelling" || ps === "laser_alignment") && st.guidance[ps] && screen.name === ps &&
          !screen.simHost.querySelector("#sim-turn-board, #sim-accel-turntable, #sim-accel-board")) renderPrompt(true);
      clear(logList, [...st.logs, ...st.warnings].sort((a, b) => b.seq - a.seq).slice(0, 30)
        .map((l) => h("li", { class: l.kind }, `${l.kind === "warning" ? "⚠ " : ""}${l.message}`)));
    });
  }

  function onEvent(type, ev) {
    const p = ev.payload || {};
    st.lastSeq = Math.max(st.lastSeq, ev.seq || 0);
    const at = Date.parse(ev.time) || Date.now();
    st.clock.seen(at);
    switch (type) {
      case "state":
        st.clock.state(p.state, at);
        st.state = p.state;
        st.message = p.message;
        if (p.state !== "waiting_for_operator") st.prompt = null;
        if (p.state !== "paused") st.redo = null;  // the offer stands only while the run is paused for it
        break;
      case "sweep_started":  // the laser step announces each sweep: the last one's trace no longer holds
        st.sweepEvents = true;
        st.laserSweep = Number.isFinite(p.sweep) ? p.sweep : st.laserSweep + 1;
        break;
      case "redo_offered":  // a step failed for want of data: the run pauses and offers to redo it
        st.redo = { step: p.step, message: p.message, redoable: p.redoable || [p.step] };
        break;
      case "step_started":
        st.live = p.step;
        st.steps[p.step] = { ...(st.steps[p.step] || {}), state: "running", message: null, attempts: p.attempt || (st.steps[p.step]?.attempts || 0) + 1 };
        st.progress = null;
        st.progressStart = null;
        st.stepStarted[p.step] = st.clock.at(at);
        if (p.step === "laser_alignment") { st.laserSweep = 0; st.laserGuidanceSweep = 0; delete st.guidance.laser_alignment; }
        break;
      case "step_finished":
        st.steps[p.step] = { ...(st.steps[p.step] || {}), state: "done", message: null, outputs: p.outputs || st.steps[p.step]?.outputs || {} };
        if (st.prompt?.step === p.step) st.prompt = null;
        break;
      case "step_restored":  // done (or skipped) in an earlier attempt of the run
        st.steps[p.step] = { ...(st.steps[p.step] || {}), state: p.state === "skipped" ? "skipped" : "done" };
        if (st.prompt?.step === p.step) st.prompt = null;
        break;
      case "step_failed":
        st.steps[p.step] = { ...(st.steps[p.step] || {}), state: "failed", message: p.message };
        if (st.prompt?.step === p.step) st.prompt = null;
        break;
      case "operator_prompt":
        st.prompt = { step: p.step, prompt: p.prompt, schema: p.schema, seq: ev.seq, kind: p.kind, camera: p.camera };
        if (p.step === "free_frames") {
          const cam = p.camera;
          if (cam) st.free[cam] = st.free[cam] || { frames: [] };
        }
        break;
      case "operator_confirmed":
        st.prompt = null;
        break;
      case "guidance": {
        st.guidance[p.step] = p;
        if (p.step === "laser_alignment") st.laserGuidanceSweep = Number.isFinite(p.sweep) ? p.sweep : st.laserSweep;
        if (p.step === "free_frames" && p.camera) {
          const f = st.free[p.camera] = st.free[p.camera] || { frames: [] };
          const last = f.frames[f.frames.length - 1];
          if (last && last.coverage === undefined && p.covered_fraction !== undefined && p.frames >= f.frames.length) {
            last.coverage = p.covered_fraction;
            last.gain = p.covered_fraction - (f.coverage || 0);
          }
          if (p.covered_fraction !== undefined) f.coverage = p.covered_fraction;
        }
        break;
      }
      case "progress": {
        const active = st.clock.at(at);
        if ((p.step || st.live) === "laser_alignment" && p.done === 1 && !st.sweepEvents) st.laserSweep += 1;  // a new sweep began (older services)
        if (!st.progressStart || p.done < st.progressStart.done || (st.progress && p.done <= st.progress.done && p.done === 1)) st.progressStart = { done: p.done, active };
        st.progress = { ...p, at, active };
        break;
      }
      case "moving_to":
        st.movingTo = [p.main_deg, p.aux_deg];
        schedule();
        break;
      case "predicted_sigma": {  // the planner's bound once this frame is in (hands-free runs)
        if (st.sigma.some((x) => x.seq === ev.seq)) break;  // replayed twice: once is enough
        const entry = { seq: ev.seq, frame_id: p.frame_id, worst_ratio: p.worst_ratio, worst: p.worst, target_met: p.target_met === true };
        const again = st.sigma.findIndex((x) => x.frame_id === p.frame_id);  // a frame taken again replaces its bound
        if (again >= 0) st.sigma.splice(again, 1);
        st.sigma.push(entry);
        break;
      }
      case "frame_captured":
        st.frames.push(p);
        if (p.kind === "free") {
          const f = st.free[p.camera] = st.free[p.camera] || { frames: [] };
          f.frames.push({ id: p.frame_id, time: ev.time });
          f.needsPose = true;
        } else if (p.kind === "turntable") {
          st.lastFrame = { id: p.frame_id, camera: p.camera, reading: p.reading_deg, planned: null };
          lookupPlanned(p.frame_id);
        }
        break;
      case "log":
        st.logs.push({ seq: ev.seq, step: p.step, message: p.message, kind: "log" });
        if (st.logs.length > 300) st.logs.shift();
        break;
      case "warning":
        st.warnings.push({ seq: ev.seq, step: p.step, message: p.message, kind: "warning" });
        if (st.warnings.length > 100) st.warnings.shift();
        break;
      default:
        break;
    }
    schedule();
    if (type === "state" && TERMINAL.has(p.state)) { screen?.stop?.(`the run is ${p.state}`); refresh(); return "stop"; }
    return undefined;
  }

  // the planned (target) angles of a turntable frame are in its record
  let plannedTimer = null;
  function lookupPlanned(frameId) {
    if (plannedTimer) return;
    plannedTimer = setTimeout(async () => {
      plannedTimer = null;
      try {
        const frames = await get(`/runs/${encodeURIComponent(runId)}/frames`);
        const last = st.lastFrame && frames.find((f) => f.frame_id === st.lastFrame.id);
        if (last?.extra?.planned_deg) { st.lastFrame.planned = last.extra.planned_deg; schedule(); }
      } catch { /* the dial shows the actual angle meanwhile */ }
    }, frameId ? 150 : 0);
  }

  // The run's record from the API. Events that came while it was asked for are as new or newer:
  // then only what the events do not carry (the files) is taken, never an older step state.
  async function refresh() {
    const seqBefore = st.lastSeq;
    try {
      const d = await get(`/runs/${encodeURIComponent(runId)}`);
      detail = d;
      if (st.lastSeq === seqBefore) {
        if (d.state !== st.state) st.clock.state(d.state, st.clock.now());
        st.state = d.state;
        st.message = d.message;
        for (const s of d.steps) st.steps[s.name] = { ...(st.steps[s.name] || {}), state: s.state, outputs: s.outputs, message: s.message, attempts: s.attempts };
        if (d.prompt && d.state === "waiting_for_operator") st.prompt = d.prompt;
        else if (d.state !== "waiting_for_operator") st.prompt = null;
        st.redo = d.state === "paused" ? d.redo || null : null;
      }
      schedule();
    } catch (e) { box.error(e); }
  }

  // the typical duration of each step on this station: its last finished runs' step records
  async function loadTypical() {
    try {
      const runs = (await get(`/runs?state=done&station=${encodeURIComponent(detail.station)}&limit=5`)).filter((r) => r.id !== runId);
      const all = await Promise.all(runs.map((r) => get(`/runs/${encodeURIComponent(r.id)}/steps`)));
      st.typical = stepDurations(all);
      st.historyRuns = runs.length;
      schedule();
    } catch { /* the time left is then said to be unknown */ }
  }

  side.append(h("h4", {}, "Messages"), logList);
  renderHead();
  renderControls();
  renderStepper();
  rebuildScreen();

  const runStream = stream((last) => `/runs/${encodeURIComponent(runId)}/events/stream?after=${last || 0}`, {
    onEvent: (type, data) => (data && typeof data === "object" ? onEvent(type, data) : undefined),
    onState: (s, e) => { if (s === "error" && e) box.error(e); else if (s === "open") box.hide(); },
  });
  const devStream = stream(() => `/stations/${encodeURIComponent(station.name)}/events/stream`, {
    onEvent: (type, data) => { if (type === "status") { st.device = data; renderStrip(); if (screenFor === "turntable_capture") schedule(); } },
  });
  const poll = setInterval(() => { if (!TERMINAL.has(st.state)) refresh(); }, 5000);
  const tick = setInterval(() => { if (st.clock.running) { renderOverall(); screen?.update(); } }, 1000);  // the time left counts down
  loadTypical();
  onLeave(() => { runStream.close(); devStream.close(); clearInterval(poll); clearInterval(tick); screen?.stop?.(); }, el);
}

/** A worst-σ / target ratio for the page: 3 significant figures (5.13, 27.1, 3933). */
export function fmtRatio(r) {
  if (!Number.isFinite(r)) return "–";
  return r >= 1000 ? r.toFixed(0) : r.toPrecision(3);
}

/** What a planner target name (solver/model.py's parameter names) means, for the page. */
export function targetName(name) {
  let m;
  if ((m = /^(.+)\.rotation_body_([xyz])$/.exec(name || ""))) return `camera ${m[1]}: rotation about ${m[2].toUpperCase()}_b`;
  if ((m = /^(.+)\.r_bk_b_([xyz])$/.exec(name || ""))) return `camera ${m[1]}: position ${m[2]} in the body`;
  if ((m = /^(.+)\.projection$/.exec(name || ""))) return `camera ${m[1]}: projection uncertainty`;
  if ((m = /^C_t_w\.rotation_([xyz])$/.exec(name || ""))) return `turntable C_t^w: rotation about ${m[1].toUpperCase()}_w`;
  if ((m = /^r_wt_w_([xyz])$/.exec(name || ""))) return `turntable origin r_wt^w ${m[1]}`;
  return name || "?";
}

function meter(label, value) {
  const id = `m-${label.replace(/\W+/g, "-")}`;
  return h("div", { class: "meter-row" }, h("label", { for: id }, label),
    h("meter", { id, min: 0, max: 1, value: Math.max(0, Math.min(1, value)) }), h("span", {}, `${fmt(100 * value, 0)} %`));
}

/**
 * One camera's live preview: fetched with the token (never in a URL), shown through an object URL.
 * The image is shown only once a frame has come and decoded (never a broken image); a preview that
 * does not come within `timeoutMs` or is refused says so with the server's reason and is asked
 * again; `stop()` ends it and says why (`stop("the run has ended")`).
 */
export function cameraView(station, cid, { width = 480, intervalMs = 1000, corners = true, timeoutMs = 10000 } = {}) {
  const img = h("img", { class: "preview", alt: `camera ${cid}, live`, width, height: Math.round(width * 0.8), hidden: true });
  const placeholder = h("div", { class: "preview-placeholder", "aria-hidden": "true" });
  const cap = h("figcaption", { class: "muted" }, `camera ${cid}: waiting for a frame…`);
  const el = h("figure", { class: "camera", dataset: { camera: cid } }, img, placeholder, cap);
  if (!may("technician")) {
    cap.textContent = `camera ${cid}: the live view needs the technician role`;
    return { el, stop() {} };
  }
  let stopped = false, url = null, timer = null, controller = null;
  const showing = (yes) => { img.hidden = !yes; placeholder.hidden = yes; };
  img.addEventListener("error", () => {
    if (stopped || !img.getAttribute("src")) return;
    showing(false);
    el.dataset.loaded = "";
    cap.textContent = `camera ${cid}: the last frame could not be decoded; asking again`;
  });
  async function tick() {
    if (stopped) return;
    const t0 = Date.now();
    controller = new AbortController();
    const late = setTimeout(() => controller.abort(), timeoutMs);
    try {
      const { blob: b, headers } = await blob(`/stations/${encodeURIComponent(station.name)}/cameras/${encodeURIComponent(cid)}/preview.jpg?corners=${corners}&width=${width}`, { signal: controller.signal });
      if (stopped) return;
      const next = URL.createObjectURL(b);
      try {
        const probe = new Image();
        probe.src = next;
        await probe.decode();  // only a frame that decodes replaces the one shown
      } catch { URL.revokeObjectURL(next); throw new Error("the frame could not be decoded"); }
      if (stopped) { URL.revokeObjectURL(next); return; }
      img.src = next;
      showing(true);
      if (url) URL.revokeObjectURL(url);
      url = next;
      const found = headers.get("X-Corners-Found");
      cap.textContent = `camera ${cid} · frame ${headers.get("X-Frame-Counter") || "?"}${found !== null ? ` · corners found: ${found}` : ""}`;
      el.dataset.loaded = "true";
      el.dataset.corners = found || "";
    } catch (e) {
      if (stopped) return;
      const why = e.name === "AbortError" ? `no frame within ${timeoutMs / 1000} s` : e.message;
      cap.textContent = `camera ${cid}: ${why}; asking again`;
      el.dataset.error = why;
    } finally { clearTimeout(late); }
    if (!stopped) timer = setTimeout(tick, Math.max(200, intervalMs - (Date.now() - t0)));
  }
  tick();
  return {
    el,
    stop(why) {
      stopped = true;
      clearTimeout(timer);
      if (controller) controller.abort();
      if (why) { cap.textContent = `camera ${cid}: live view stopped: ${why}`; el.dataset.stopped = "true"; }
      // the URL goes once the image is gone from the page (revoking it under a shown image breaks it)
      if (url) { const u = url; setTimeout(() => URL.revokeObjectURL(u), why ? 600000 : 1000); }
    },
  };
}

export function cameraGrid(station, cams, opts) {
  const views = cams.map((c) => cameraView(station, c, opts));
  return { el: h("div", { class: "camera-grid" }, views.map((v) => v.el)), stop: (why) => views.forEach((v) => v.stop(why)) };
}

function cameraPicker(station, opts) {
  const host = h("div", {});
  let view = null;
  const select = h("select", { id: "camera-pick" }, station.cameras.map((c) => h("option", { value: c, selected: c === opts.initial }, `camera ${c}`)));
  const show = () => { view?.stop(); view = cameraView(station, select.value, opts); clear(host, view.el); };
  select.addEventListener("change", show);
  show();
  return { el: h("div", {}, h("label", { for: "camera-pick" }, "Camera "), select, host), stop: (why) => view?.stop(why) };
}

/** What each export holds, and what it cannot. */
const FILE_NOTES = {
  "result.json": "the full result with 1σ (DATASET.md)",
  "result-paper.json": "method=paper's result, for the record",
  "covariance.json": "the full covariance, projection uncertainty and uncertainty budget (docs/FORMATS.md)",
  "report.html": "the printable calibration certificate (open, then print to PDF)",
  "camchain.yaml": "Kalibr camchain (pinhole-radtan: k1, k2, p1, p2)",
  "run.log": "the run's log",
};

/** The cameras whose k3 (OpenCV's 5th distortion term) Kalibr's radtan model cannot hold: [[camera, k3], ...]. */
export function k3Lost(result) {
  return Object.entries(result?.cameras || {}).map(([c, k]) => [c, k.intrinsics?.dist?.[4]])
    .filter(([, k3]) => Number.isFinite(k3) && k3 !== 0);
}

/**
 * Download buttons for every file of a run (`files` as GET /runs/{id} lists them: camera-<id>.yml
 * included), each saying what it holds; with the `result`, what an export cannot hold is said.
 */
export function downloads(runId, box, files = ["result.json", "result-paper.json", "camchain.yaml", "run.log"], result = null) {
  const id = encodeURIComponent(runId);
  const lost = k3Lost(result);
  const note = (f) => {
    const cam = /^camera-(.+)\.yml$/.exec(f);
    if (cam) return `camera ${cam[1]} for OpenCV (FileStorage): K and all 5 distortion terms`;
    return FILE_NOTES[f] || "";
  };
  return h("div", { class: "downloads", id: "downloads" }, h("h4", {}, "Downloads"),
    h("ul", { class: "file-list" }, files.map((f) => h("li", { dataset: { file: f } },
      button(f, (ev) => act(ev.currentTarget, box, () => download(`/runs/${id}/files/${f}`, f)), { kind: "small" }),
      h("span", { class: "hint" }, ` ${note(f)}`),
      f === "camchain.yaml" && lost.length ? h("p", { class: "message warn", id: "camchain-k3", role: "note" },
        `camchain.yaml cannot hold k3: Kalibr's radtan model has k1, k2, p1, p2 only, so ${lost.map(([c, k3]) => `camera ${c}'s k3 = ${fmt(k3, 4)}`).join(", ")} ${lost.length === 1 ? "is" : "are"} left out there. `,
          `Use camera-<id>.yml (OpenCV), which keeps it, or recalibrate in Kalibr.`) : null))),
    h("div", { class: "actions wrap" },
      button("Run folder (.zip)", (ev) => act(ev.currentTarget, box, () => download(`/runs/${id}/folder.zip`, `mfns-run-${runId}.zip`)), { id: "download-zip" })));
}

export { go };
