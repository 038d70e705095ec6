// The guided wizard of one run: a screen per CPC step saying what to do and why, the live
// views each step needs, the operator prompt, the Simulator panel (simulated stations), and
// pause / resume / abort always at hand. Everything comes from the run's event stream.

import { blob, download, get, post, stream } from "./api.js";
import { go, may, onLeave, session } from "./app.js";
import { act, button, clear, fmt, fmtDuration, fmtTime, h, messageBox } from "./dom.js";
import { bubbleLevel, coverageMap, dial, laserTrace } from "./plot.js";
import { STEPS, stateBadge } from "./runs.js";

const TERMINAL = new Set(["done", "failed", "aborted"]);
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

function stepTitle(name) { return (STEPS.find(([n]) => n === name) || [name, name])[1]; }

export async function runPage(el, runId) {
  const box = messageBox();
  let detail = await get(`/runs/${encodeURIComponent(runId)}`);
  const station = session.stations.find((s) => s.name === detail.station) || await get(`/stations/${encodeURIComponent(detail.station)}`);
  const skip = new Set(detail.config?.skip || []);
  // the navigation check is a step only of runs configured for it: other runs do not show it at all
  const SHOWN = STEPS.filter(([n]) => n !== "navigation" || detail.config?.navigation);
  if (!detail.config?.navigation) skip.add("navigation");
  const steps = STEPS.filter(([n]) => !skip.has(n)).map(([n]) => n);
  const technician = may("technician");

  // --- what the events tell ---------------------------------------------------------------
  const st = {
    state: detail.state, message: detail.message, steps: {}, live: null, viewing: null, prompt: null,
    guidance: {}, progress: null, progressStart: null, frames: [], lastFrame: null, logs: [], warnings: [],
    free: {}, device: null, lastSeq: 0, stepStarted: {},
  };
  for (const s of detail.steps) {
    st.steps[s.name] = { state: s.state, outputs: s.outputs, message: s.message };
    if (s.state === "running") st.live = s.name;
  }
  if (detail.prompt) st.prompt = detail.prompt;

  // --- the page's frame -------------------------------------------------------------------
  const badge = h("span", { id: "run-state" });
  const stateMsg = h("p", { class: "state-message", id: "state-message", "aria-live": "polite" });
  const controls = h("div", { class: "controls", role: "group", "aria-label": "Run controls" });
  const stepper = h("ol", { class: "stepper", "aria-label": "Steps" });
  const screenHost = h("section", { class: "screen", id: "screen", "aria-live": "off" });
  const side = h("aside", { class: "side" });
  const strip = h("div", { class: "device-strip", id: "device-strip", "aria-label": "Station status" });
  const logList = h("ol", { class: "log", id: "event-log" });
  const resultsLink = h("a", { class: "btn primary", id: "results-link", href: `#/results/${encodeURIComponent(runId)}`, hidden: true }, "Results");

  clear(el,
    h("div", { class: "run-head" },
      h("h2", {}, "Run ", h("span", { class: "mono" }, runId)), badge,
      h("span", { class: "muted" }, `station ${detail.station}${station.simulated ? " (simulated)" : ""} · by ${detail.requested_by} · ${fmtTime(detail.created)}`),
      resultsLink),
    h("div", { class: "run-bar" }, controls, stateMsg, strip),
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
      st.message || (st.state === "queued" ? "Queued: it starts when the station is free." : "");
    resultsLink.hidden = st.state !== "done";
  }

  let stepperKey = null;
  function renderStepper() {
    const key = JSON.stringify([st.viewing, st.live, STEPS.map(([n]) => st.steps[n]?.state)]);
    if (key === stepperKey) return;
    stepperKey = key;
    const focused = stepper.contains(document.activeElement) ? document.activeElement.dataset.step : null;
    clear(stepper, SHOWN.map(([n, title], i) => {
      const skipped = skip.has(n);
      const s = skipped ? "skipped" : (st.steps[n]?.state || "pending");
      const current = (st.viewing || st.live) === n;
      const b = h("button", { type: "button", class: ["step", `step-${s}`, current ? "current" : ""], disabled: skipped,
        "aria-current": current ? "step" : null, dataset: { step: n },
        onclick: () => { st.viewing = n === st.live ? null : n; rebuildScreen(); renderStepper(); } },
        h("span", { class: "step-n" }, String(i + 1)), h("span", { class: "step-title" }, title),
        h("span", { class: "step-state" }, s === "waiting" ? "" : s.replaceAll("_", " ")));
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
    const head = h("header", { class: "screen-head" },
      h("h3", { id: "screen-title" }, `${steps.indexOf(name) + 1}. ${stepTitle(name)}`),
      rec?.state ? stateBadge(rec.state) : stateBadge("pending"),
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
    return { el, name, promptHost, simHost, update: () => view.update(), stop: () => view.stop && view.stop() };
  }

  // --- the operator prompt --------------------------------------------------------------------
  let promptKey = null;
  function renderPrompt(force = false) {
    if (!screen) return;
    const p = st.prompt && st.prompt.step === screen.name && st.state === "waiting_for_operator" ? st.prompt : null;
    const key = p ? `${p.seq}` : `none/${st.prompt && st.state === "waiting_for_operator" ? st.prompt.seq : ""}`;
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
    if (!p) {
      const rec = st.steps[screen.name];
      clear(screen.promptHost, rec?.state === "failed" ? h("div", { class: "message error", role: "alert" }, `This step failed: ${rec.message || ""}`) : null);
      return;
    }
    const pbox = messageBox();
    const confirmLabel = screen.name === "free_frames" ? "Coverage is good: confirm" : "Done: confirm";
    const items = [h("h4", {}, "The station asks"), h("p", { class: "prompt-text", id: "prompt-text" }, p.prompt)];
    const confirmBtn = button(confirmLabel, (ev) => act(ev.currentTarget, pbox, () => confirm({})), { id: "confirm", kind: "primary" });
    items.push(technician ? h("div", { class: "actions" }, confirmBtn) : h("p", { class: "muted" }, "A technician answers this prompt."));
    const props = p.schema?.properties || {};
    if (technician && props.accept) {
      const reason = h("textarea", { id: "accept-reason", rows: 2, maxlength: 2000, "aria-describedby": "accept-help" });
      items.push(h("details", { class: "accept" }, h("summary", {}, "Accept it as it is, out of tolerance"),
        h("p", { id: "accept-help", class: "hint" }, "The run goes on without this adjustment; the reason is recorded with the run."),
        h("label", { for: "accept-reason" }, "Reason"), reason,
        h("div", { class: "actions" }, button("Accept with this reason", (ev) => act(ev.currentTarget, pbox, () => {
          if (!reason.value.trim()) throw new Error("give a reason for accepting it out of tolerance");
          return confirm({ accept: true, reason: reason.value.trim() });
        }), { id: "accept" }))));
    }
    items.push(pbox);
    clear(screen.promptHost, h("div", { class: "card prompt", role: "region", "aria-label": "Operator prompt", dataset: { seq: String(p.seq), step: p.step } }, items));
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
  const VIEWS = {
    preparation(live) {
      const cams = cameraGrid(station, station.cameras, { width: 400, intervalMs: 2500 });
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
            h("tr", {}, h("th", { scope: "row" }, "Level?"), h("td", { colspan: 2, class: g.within_tolerance ? "good" : "bad" }, g.within_tolerance ? "yes, within tolerance" : "not yet")))),
            h("h4", {}, "What to turn"), h("ul", { class: "instructions" }, (g.instructions || [g.instruction]).map((t) => h("li", {}, t))));
        },
      };
    },
    laser_alignment(live) {
      const trace = h("div", { class: "laser-view", id: "laser-view" });
      const nums = h("div", { class: "numbers" });
      const prog = progressView();
      const cam = cameraPicker(station, { width: 480, intervalMs: 2000, initial: station.cameras[station.cameras.length - 1] });
      live.append(prog.el, h("div", { class: "two" }, trace, nums), h("h4", {}, "Live camera view"), cam.el);
      return {
        update() {
          prog.update(st.live === "laser_alignment" ? st.progress : null);
          const g = st.guidance.laser_alignment || (st.steps.laser_alignment?.outputs?.trace_mm ? st.steps.laser_alignment.outputs : null);
          if (!g) { clear(trace, h("p", { class: "muted" }, "The trace appears after the first sweep of the auxiliary axis.")); clear(nums); return; }
          clear(trace, laserTrace(g.trace_mm || [], { angleDeg: g.trace_angle_deg, squareMm: station.board?.square_mm || 15 }));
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
      live.append(camHost, h("div", { class: "cov-row" }, cov, nums), quality);
      let camView = null, camFor = null;
      return {
        update() {
          const g = st.guidance.free_frames;
          const cid = g?.camera;
          if (cid && cid !== camFor && st.live === "free_frames") {
            camView?.stop();
            camFor = cid;
            camView = cameraView(station, cid, { width: 480, intervalMs: 900 });
            clear(camHost, h("h4", {}, `Camera ${cid}, live, detected corners drawn`), camView.el);
          } else if (st.live !== "free_frames" && camView) { camView.stop(); camView = null; camFor = null; clear(camHost); }
          if (g?.coverage_map) {
            clear(cov, h("h4", {}, `Coverage of camera ${cid}'s image`), coverageMap(g.coverage_map));
            const p = g.progress || {};
            clear(nums, h("p", { id: "free-count", dataset: { camera: cid, frames: String(g.frames), target: String(g.target), done: String(Boolean(g.done)) } }, `Frames: ${g.frames} of ${g.target} · covered ${fmt(100 * (g.covered_fraction || 0), 0)} % of the image${g.done ? " · done" : ""}`),
              ...["x", "y", "size", "skew"].map((k) => meter(`spread in ${k}`, p[k] || 0)));
          } else if (g) {
            clear(nums, h("p", { id: "free-count", dataset: { camera: cid, frames: String(g.frames), target: String(g.target), done: String(Boolean(g.done)) } }, `Camera ${cid}: ${g.frames} of ${g.target} frames`));
          }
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
        stop: () => camView?.stop(),
      };
    },
    turntable_capture(live) {
      const prog = progressView();
      const dials = h("div", { class: "dials", id: "dials" });
      const camHost = h("div", { class: "tt-cam" });
      live.append(prog.el, h("div", { class: "two" }, dials, camHost));
      let camView = null, camFor = null;
      return {
        update() {
          prog.update(st.live === "turntable_capture" ? st.progress : (st.steps.turntable_capture?.state === "done" ? { done: 1, total: 1, message: "all frames taken" } : null));
          const t = st.device?.turntable;
          const target = st.movingTo || st.lastFrame?.planned || null;  // the move under way, else the last frame's
          clear(dials, h("h4", {}, "Turntable: needle actual, circle target"),
            h("div", { class: "dial-row" },
              h("figure", {}, dial("main", t?.main_deg, target?.[0]), h("figcaption", {}, `main: actual ${fmt(t?.main_deg, 3)}°, target ${fmt(target?.[0], 3)}°`)),
              h("figure", {}, dial("aux", t?.aux_deg, target?.[1]), h("figcaption", {}, `aux: actual ${fmt(t?.aux_deg, 3)}°, target ${fmt(target?.[1], 3)}°`))),
            st.lastFrame ? h("p", { class: "muted" }, `last frame ${st.lastFrame.id} (camera ${st.lastFrame.camera}): read main ${fmt(st.lastFrame.reading?.main, 4)}°, aux ${fmt(st.lastFrame.reading?.aux, 4)}°`) : null);
          const cid = st.lastFrame?.camera;
          if (cid && cid !== camFor && st.live === "turntable_capture") {
            camView?.stop();
            camFor = cid;
            camView = cameraView(station, cid, { width: 400, intervalMs: 2500 });
            clear(camHost, h("h4", {}, `Camera ${cid}, live`), camView.el);
          } else if (st.live !== "turntable_capture" && camView) { camView.stop(); camView = null; camFor = null; }
        },
        stop: () => camView?.stop(),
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
          prog.update(st.live === "verify" ? st.progress : null);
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
      return {
        update() {
          const o = st.steps.report?.outputs;
          if (!o) { clear(out, h("p", { class: "muted" }, "Not run yet.")); return; }
          clear(out, h("p", {}, "The run is complete. ", h("a", { href: `#/results/${encodeURIComponent(runId)}`, id: "report-results" }, "Open the results page"), "."),
            h("table", { class: "table compact", id: "report-table" }, h("thead", {}, h("tr", {}, ["Camera", "Euler 2-1-3 (°)", "1σ (°)", "Position in body (mm)", "1σ (mm)"].map((t) => h("th", { scope: "col" }, t)))),
              h("tbody", {}, Object.entries(o.summary || {}).map(([c, v]) => h("tr", {}, h("th", { scope: "row" }, c),
                h("td", {}, v.euler_213_deg.map((x) => fmt(x, 3)).join(", ")), h("td", {}, v.sigma.euler_213_deg.map((x) => fmt(x, 4)).join(", ")),
                h("td", {}, v.position_in_body_mm.map((x) => fmt(x, 2)).join(", ")), h("td", {}, v.sigma.position_in_body_mm.map((x) => fmt(x, 3)).join(", ")))))),
            downloads(runId, box));
        },
      };
    },
  };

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
        const s0 = st.progressStart;
        if (s0 && p.done > s0.done && p.total > p.done) {
          const rate = (p.at - s0.at) / (p.done - s0.done);
          left = ` · about ${fmtDuration((rate * (p.total - p.done)) / 1000)} left`;
        } else if (p.total && p.done >= p.total) left = " · complete";
        text.textContent = `${p.done} of ${p.total}${left}${p.message ? ` · ${p.message}` : ""}`;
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
    switch (type) {
      case "state":
        st.state = p.state;
        st.message = p.message;
        if (p.state !== "waiting_for_operator") st.prompt = null;
        break;
      case "step_started":
        st.live = p.step;
        st.steps[p.step] = { ...(st.steps[p.step] || {}), state: "running", message: null };
        st.progress = null;
        st.progressStart = null;
        st.stepStarted[p.step] = at;
        break;
      case "step_finished":
      case "step_restored":
        st.steps[p.step] = { state: "done", outputs: p.outputs || p.state?.outputs || st.steps[p.step]?.outputs || {} };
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
      case "progress":
        st.progress = { ...p, at };
        if (!st.progressStart || p.done < st.progressStart.done) st.progressStart = { done: p.done, at };
        break;
      case "moving_to":
        st.movingTo = [p.main_deg, p.aux_deg];
        schedule();
        break;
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
    if (type === "state" && TERMINAL.has(p.state)) { refresh(); return "stop"; }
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

  async function refresh() {
    try {
      detail = await get(`/runs/${encodeURIComponent(runId)}`);
      st.state = detail.state;
      st.message = detail.message;
      for (const s of detail.steps) st.steps[s.name] = { ...(st.steps[s.name] || {}), state: s.state, outputs: s.outputs, message: s.message };
      if (detail.prompt && detail.state === "waiting_for_operator") st.prompt = detail.prompt;
      else if (detail.state !== "waiting_for_operator") st.prompt = null;
      schedule();
    } catch (e) { box.error(e); }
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
  onLeave(() => { runStream.close(); devStream.close(); clearInterval(poll); screen?.stop?.(); });
}

function meter(label, value) {
  const id = `m-${label.replace(/\W+/g, "-")}`;
  return h("div", { class: "meter-row" }, h("label", { for: id }, label),
    h("meter", { id, min: 0, max: 1, value: Math.max(0, Math.min(1, value)) }), h("span", {}, `${fmt(100 * value, 0)} %`));
}

/** One camera's live preview: fetched with the token (never in a URL), shown through an object URL. */
export function cameraView(station, cid, { width = 480, intervalMs = 1000, corners = true } = {}) {
  const img = h("img", { class: "preview", alt: `camera ${cid}, live`, width, height: Math.round(width * 0.8) });
  const cap = h("figcaption", { class: "muted" }, `camera ${cid}: waiting for a frame…`);
  const el = h("figure", { class: "camera", dataset: { camera: cid } }, img, cap);
  if (!may("technician")) {
    cap.textContent = `camera ${cid}: the live view needs the technician role`;
    img.hidden = true;
    return { el, stop() {} };
  }
  let stopped = false, url = null, timer = null;
  async function tick() {
    if (stopped) return;
    const t0 = Date.now();
    try {
      const { blob: b, headers } = await blob(`/stations/${encodeURIComponent(station.name)}/cameras/${encodeURIComponent(cid)}/preview.jpg?corners=${corners}&width=${width}`);
      if (stopped) return;
      const next = URL.createObjectURL(b);
      img.src = next;
      if (url) URL.revokeObjectURL(url);
      url = next;
      const found = headers.get("X-Corners-Found");
      cap.textContent = `camera ${cid} · frame ${headers.get("X-Frame-Counter") || "?"}${found !== null ? ` · corners found: ${found}` : ""}`;
      el.dataset.loaded = "true";
      el.dataset.corners = found || "";
    } catch (e) {
      cap.textContent = `camera ${cid}: ${e.message}`;
    }
    if (!stopped) timer = setTimeout(tick, Math.max(200, intervalMs - (Date.now() - t0)));
  }
  tick();
  return { el, stop() { stopped = true; clearTimeout(timer); if (url) URL.revokeObjectURL(url); } };
}

export function cameraGrid(station, cams, opts) {
  const views = cams.map((c) => cameraView(station, c, opts));
  return { el: h("div", { class: "camera-grid" }, views.map((v) => v.el)), stop: () => views.forEach((v) => v.stop()) };
}

function cameraPicker(station, opts) {
  const host = h("div", {});
  let view = null;
  const select = h("select", { id: "camera-pick" }, station.cameras.map((c) => h("option", { value: c, selected: c === opts.initial }, `camera ${c}`)));
  const show = () => { view?.stop(); view = cameraView(station, select.value, opts); clear(host, view.el); };
  select.addEventListener("change", show);
  show();
  return { el: h("div", {}, h("label", { for: "camera-pick" }, "Camera "), select, host), stop: () => view?.stop() };
}

/** Download buttons for a run's files: ``files`` as the service lists them (GET /runs/{id} .files). */
export function downloads(runId, box, files = ["result.json", "result-paper.json", "camchain.yaml", "run.log"]) {
  const id = encodeURIComponent(runId);
  return h("div", { class: "downloads" }, h("h4", {}, "Downloads"),
    h("div", { class: "actions wrap" },
      files.map((f) => button(f, (ev) => act(ev.currentTarget, box, () => download(`/runs/${id}/files/${f}`, f)))),
      button("Run folder (.zip)", (ev) => act(ev.currentTarget, box, () => download(`/runs/${id}/folder.zip`, `mfns-run-${runId}.zip`)))));
}

export { go };
