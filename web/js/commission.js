// The admin's Commission page: run the doctor's checks on a station (POST /stations/{name}/commission),
// watch each device's checks arrive with pass / warn / fail and what to do, the overall verdict, and the
// last report's date (GET /stations/{name}/commission, polled while the check runs).

import { ApiError, get, post } from "./api.js";
import { may, onLeave, session } from "./app.js";
import { act, button, clear, fmtTime, h, messageBox } from "./dom.js";

const POLL_MS = 1000;
const VERDICT_TEXT = {
  pass: "Every check passed: the station is ready for a calibration.",
  warn: "No check failed; read the warnings and what to do about them.",
  fail: "At least one check failed: the station is not ready. Do what each failed check says, then check again.",
};

export async function commissionPage(el, name) {
  const stations = session.stations;
  const station = stations.find((s) => s.name === name) || stations[0];
  const S = `/stations/${encodeURIComponent(station.name)}/commission`;
  const head = h("div", { class: "page-head" }, h("h2", {}, `Commission ${station.name}`),
    stations.length > 1 ? h("select", { id: "commission-station", "aria-label": "Station",
      onchange: (ev) => { location.hash = `#/commission/${encodeURIComponent(ev.target.value)}`; } },
    stations.map((s) => h("option", { value: s.name, selected: s.name === station.name }, s.name))) : null);
  if (!may("admin")) {
    clear(el, head, h("p", { class: "card muted", id: "commission-refused" },
      `${session.name} (${session.role}) may not commission a station: it needs the admin role.`));
    return;
  }
  const box = messageBox();
  const frames = h("input", { id: "commission-frames", type: "number", min: 2, max: 30, step: 1, value: 10, required: true });
  const move = h("input", { id: "commission-move", type: "checkbox", checked: true });
  const setup = h("input", { id: "commission-setup", type: "checkbox" });
  const write = h("input", { id: "commission-write", type: "checkbox", disabled: true });
  setup.addEventListener("change", () => { write.disabled = !setup.checked; if (!setup.checked) write.checked = false; });
  const start = button("Check the station", null, { type: "submit", kind: "primary", id: "commission-start" });
  const form = h("form", { class: "card", id: "commission-form", "aria-labelledby": "commission-form-title" },
    h("h3", { id: "commission-form-title" }, "Check every device"),
    h("p", { class: "hint" }, "Each device is reached, identified and exercised without risk: the turntable reads its ",
      "position and makes a 1° move on each axis inside its limits and back (seen in the encoder and, where a camera ",
      "sees the board, in the image); the accelerometer's noise against its datasheet; each camera's frames, packet ",
      "size and, with the board in view, exposure and focus; the three cameras' bandwidth on one gigabit link. ",
      "Refused while a run is active on the station; while it checks, jog, home and previews are refused and a run that is due stays queued."),
    h("div", { class: "field" }, h("label", { for: "commission-frames" }, "Frames per camera"), frames),
    h("label", { class: "check" }, move, " make the turntable's small move"),
    h("label", { class: "check" }, setup, " propose each camera's exposure and gain from the board's histogram"),
    h("label", { class: "check" }, write, " and write them to the station file (the old one is kept as .bak)"),
    h("div", { class: "actions" }, start));
  const last = h("p", { id: "commission-last", class: "muted" }, "Looking for the last report…");
  const verdict = h("div", { id: "commission-verdict", class: "card", hidden: true, "aria-live": "polite" });
  const devices = h("div", { id: "commission-devices" });
  const cameraSetup = h("div", { id: "commission-setup-result" });
  clear(el, head, box, h("div", { class: "two" }, form, h("div", {}, last, verdict)), devices, cameraSetup);

  let timer = null;
  const stopPolling = () => { if (timer) { clearTimeout(timer); timer = null; } };
  onLeave(stopPolling, el);

  function show(report) {
    const running = report.state === "running";
    start.disabled = running;
    last.textContent = running
      ? `Checking since ${fmtTime(report.started)} (asked by ${report.requested_by}): ${report.checks.length} checks so far…`
      : `Last report: ${fmtTime(report.finished || report.started)}, asked by ${report.requested_by}.`;
    last.className = running ? "warn-text" : "muted";
    verdict.hidden = running && !report.checks.length;
    const counts = ["pass", "warn", "fail"].map((s) => `${report.checks.filter((c) => c.status === s).length} ${s}`).join(", ");
    if (report.state === "done") {
      clear(verdict, h("p", {}, h("span", { class: `badge verdict-${report.verdict}`, id: "commission-verdict-badge" },
        report.verdict.toUpperCase()), " ", VERDICT_TEXT[report.verdict]), h("p", { class: "hint" }, counts));
    } else if (report.state === "running") {
      clear(verdict, h("p", {}, h("span", { class: "badge", id: "commission-verdict-badge" }, "CHECKING"), " ", counts));
    } else {
      clear(verdict, h("p", { class: "bad" }, `The check ${report.state === "failed" ? "could not run" : "was interrupted"}: ${report.error || ""}`));
    }
    const groups = new Map();
    for (const c of report.checks) {
      if (!groups.has(c.device)) groups.set(c.device, []);
      groups.get(c.device).push(c);
    }
    clear(devices, [...groups].map(([device, checks]) => {
      const worst = checks.some((c) => c.status === "fail") ? "fail" : checks.some((c) => c.status === "warn") ? "warn" : "pass";
      return h("section", { class: "card commission-device", dataset: { device } },
        h("h3", {}, device, " ", h("span", { class: `badge verdict-${worst}` }, worst)),
        h("table", { class: "table compact" },
          h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Check"), h("th", { scope: "col" }, "Result"),
            h("th", { scope: "col" }, "Measured"), h("th", { scope: "col" }, "What to do"))),
          h("tbody", {}, checks.map((c) => h("tr", { class: `check-${c.status}`, dataset: { check: c.check, status: c.status } },
            h("td", {}, c.check), h("td", {}, h("span", { class: `badge verdict-${c.status}` }, c.status)),
            h("td", {}, c.detail), h("td", { class: "advice" }, c.advice || "–"))))));
    }));
    const cs = report.camera_setup;
    clear(cameraSetup, cs ? h("section", { class: "card" }, h("h3", {}, "Camera set-up"),
      h("ul", {}, cs.lines.map((line) => h("li", {}, line))),
      h("p", { class: "hint" }, cs.written ? "Written to the station file; runs use it from now on."
        : "Proposed only: not written to the station file.")) : null);
  }

  async function poll() {
    timer = null;
    try {
      const report = await get(S);
      show(report);
      if (report.state === "running") timer = setTimeout(poll, POLL_MS);
    } catch (e) {
      if (e instanceof ApiError && e.status === 404) {
        last.textContent = `${station.name} has not been commissioned yet.`;
        return;
      }
      box.error(e);
      timer = setTimeout(poll, POLL_MS * 3);
    }
  }

  form.addEventListener("submit", (ev) => {
    ev.preventDefault();
    const body = { frames: Number(frames.value), move: move.checked, setup_cameras: setup.checked,
      write_station_file: write.checked };
    act(start, box, async () => {
      const report = await post(S, body);
      stopPolling();
      show(report);
      timer = setTimeout(poll, POLL_MS);
    });
  });
  await poll();
}
