// The device panel: live status of the station's devices (its status stream), jog within the
// limits, home, stop, reset fault, and the cameras' live views.

import { post, stream } from "./api.js";
import { may, onLeave, session } from "./app.js";
import { act, button, clear, fmt, h, messageBox } from "./dom.js";
import { dial } from "./plot.js";
import { cameraView } from "./run.js";

export async function devicesPage(el, name) {
  const stations = session.stations;
  const station = stations.find((s) => s.name === name) || stations[0];
  const box = messageBox();
  const S = `/stations/${encodeURIComponent(station.name)}`;
  const pick = stations.length > 1 ? h("select", { id: "station-pick", onchange: (ev) => { location.hash = `#/devices/${encodeURIComponent(ev.target.value)}`; } },
    stations.map((s) => h("option", { value: s.name, selected: s.name === station.name }, s.name))) : null;
  const status = h("div", { class: "card", id: "device-status", "aria-live": "off" }, h("p", { class: "muted" }, "Waiting for the station's status…"));
  const dials = h("div", { class: "dial-row", id: "device-dials" });
  const lim = station.limits || {};
  const mainIn = h("input", { id: "jog-main", type: "number", step: "any", min: lim.main_deg?.[0], max: lim.main_deg?.[1], value: 0, required: true });
  const auxIn = h("input", { id: "jog-aux", type: "number", step: "any", min: lim.aux_deg?.[0], max: lim.aux_deg?.[1], value: 0, required: true });
  const speedIn = h("input", { id: "jog-speed", type: "number", step: "any", min: 0.1, max: lim.max_speed_deg_s, placeholder: `default (max ${lim.max_speed_deg_s ?? "?"})` });
  let controls = null;
  if (may("technician")) {
    const jog = h("form", { class: "jog", id: "jog-form", "aria-labelledby": "jog-title" },
      h("h3", { id: "jog-title" }, "Jog the turntable"),
      h("p", { class: "hint" }, `Limits: main ${lim.main_deg?.join(" to ")}°, aux ${lim.aux_deg?.join(" to ")}°, at most ${lim.max_speed_deg_s} °/s. Refused during a run.`),
      h("div", { class: "field" }, h("label", { for: "jog-main" }, "Main axis (°)"), mainIn),
      h("div", { class: "field" }, h("label", { for: "jog-aux" }, "Auxiliary axis (°)"), auxIn),
      h("div", { class: "field" }, h("label", { for: "jog-speed" }, "Speed (°/s)"), speedIn),
      h("div", { class: "actions" }, button("Move", null, { type: "submit", kind: "primary", id: "jog" })));
    // A move's request lasts until the table is there; Stop ends the wait at once (the table's
    // own stop is what the server is told), so Move is free again right after Stop.
    let moving = null;  // {controller, what} of the move or home under way
    const moveBtn = jog.querySelector("#jog");
    async function motion(what, path, body, reached) {
      const controller = new AbortController();
      moving = { controller, what };
      moveBtn.disabled = true;
      home.disabled = true;
      box.info(`${what}…`);
      try {
        const out = await post(path, body, { signal: controller.signal });
        if (moving?.controller === controller) box.info(reached(out));
      } catch (e) {
        if (e.name !== "AbortError") box.error(e);
      } finally {
        if (moving?.controller === controller) { moving = null; moveBtn.disabled = false; home.disabled = false; }
      }
    }
    const at = (r) => `main ${fmt(r?.main_deg, 4)}°, aux ${fmt(r?.aux_deg, 4)}°`;
    jog.addEventListener("submit", (ev) => {
      ev.preventDefault();
      const body = { main_deg: Number(mainIn.value), aux_deg: Number(auxIn.value) };
      if (speedIn.value) body.speed_deg_s = Number(speedIn.value);
      motion(`Moving to main ${fmt(body.main_deg, 3)}°, aux ${fmt(body.aux_deg, 3)}°`, `${S}/jog`, body, (out) => `Reached ${at(out.reached)}.`);
    });
    const home = button("Home both axes", () => motion("Homing both axes", `${S}/home`, {}, (out) => `Homed: ${at(out.reached)}.`), { id: "home" });
    const stop = button("Stop the table", async () => {
      const was = moving;
      if (was) { moving = null; was.controller.abort(); moveBtn.disabled = false; home.disabled = false; }
      box.info(was ? `Stopping (${was.what.toLowerCase()} is stopped)…` : "Stopping the table…");
      try {
        await post(`${S}/stop`);
        box.info(`Stopped.${lastStatus?.turntable ? ` The table is at ${at(lastStatus.turntable)}.` : ""}`);
      } catch (e) { box.error(e); }
    }, { id: "stop", kind: "danger" });
    controls = h("div", { class: "card" }, jog,
      h("div", { class: "actions wrap" }, home, stop,
        button("Reset fault", (ev) => act(ev.currentTarget, box, async () => { await post(`${S}/reset-fault`); }).then((ok) => { if (ok !== undefined) box.info("Fault reset."); }), { id: "reset-fault" })));
  } else {
    controls = h("div", { class: "card" }, h("p", { class: "muted", id: "no-controls" }, `${session.name} (${session.role}) may watch the devices; jog, home, stop and reset need the technician role.`));
  }
  const cams = h("div", { class: "camera-grid", id: "device-cameras" });
  let views = [];
  const corners = h("input", { type: "checkbox", id: "show-corners", checked: true });
  const startViews = () => {
    views.forEach((v) => v.stop());
    views = station.cameras.map((c) => cameraView(station, c, { width: 400, intervalMs: 2000, corners: corners.checked }));
    clear(cams, views.map((v) => v.el));
  };
  corners.addEventListener("change", startViews);
  clear(el, h("div", { class: "page-head" }, h("h2", {}, `Devices of ${station.name}`), pick),
    box, h("div", { class: "two" }, h("div", {}, status, dials), controls),
    h("h3", {}, "Cameras"), h("label", { class: "check" }, corners, " draw the detected corners"), cams);
  startViews();

  let idsOpen = false, lastStatus = null;
  const devStream = stream(() => `${S}/events/stream`, {
    onEvent: (type, d) => {
      if (type !== "status") return;
      lastStatus = d;
      const t = d.turntable, a = d.accelerometer;
      const row = (k, v, cls) => h("tr", {}, h("th", { scope: "row" }, k), h("td", { class: cls }, v));
      clear(status, h("h3", {}, "Status"), h("table", { class: "table compact", id: "status-table" }, h("tbody", {},
        row("Session", `${d.session}${d.run ? ` (run ${d.run})` : ""}`),
        d.error ? row("Error", d.error, "bad") : null,
        t ? [row("Main axis", `${fmt(t.main_deg, 4)}°`), row("Auxiliary axis", `${fmt(t.aux_deg, 4)}°`),
          row("Moving", t.moving ? "yes" : "no"), row("Homed", t.homed ? "yes" : "no", t.homed ? "" : "bad"),
          row("In position", t.in_position ? "yes" : "no"),
          row("Fault", t.fault ? `${t.fault_code}: ${t.fault_text || ""}` : "none", t.fault ? "bad" : "good"),
          row("Emergency stop", t.estop_latched ? "latched" : "clear", t.estop_latched ? "bad" : "good"),
          row("Laser", t.laser_on ? "on" : "off")] : row("Turntable", "no reading"),
        a ? [row("Accelerometer (m/s²)", `${fmt(a.ax, 4)}, ${fmt(a.ay, 4)}, ${fmt(a.az, 4)}`),
          row("Tilt about X / Y", `${fmt(a.tilt_x_deg, 4)}° / ${fmt(a.tilt_y_deg, 4)}°`)] : row("Accelerometer", "no reading"),
)),
        d.identities ? h("details", { class: "identities", open: idsOpen || null, ontoggle: (ev) => { idsOpen = ev.target.open; } },
          h("summary", {}, "Device identities"), h("table", { class: "table compact" }, h("tbody", {},
            Object.entries(d.identities).map(([k, v]) => row(k, Object.entries(v || {}).map(([x, y]) => `${x} ${Array.isArray(y) ? y.join(",") || "none" : y}`).join(" · ")))))) : null);
      clear(dials, t ? [h("figure", {}, dial("main", t.main_deg, Number(mainIn.value)), h("figcaption", {}, "main: needle actual, circle jog target")),
        h("figure", {}, dial("aux", t.aux_deg, Number(auxIn.value)), h("figcaption", {}, "aux"))] : null);
    },
    onState: (s, e) => { if (s === "error" && e) box.error(e); },
  });
  onLeave(() => { devStream.close(); views.forEach((v) => v.stop()); }, el);
}
