// The runs list and the form that starts (queues or schedules) a run.

import { get, post } from "./api.js";
import { go, may, onLeave, session } from "./app.js";
import { act, button, clear, fmtTime, h, messageBox } from "./dom.js";

export const STEPS = [
  ["preparation", "Preparation"], ["levelling", "Levelling"], ["laser_alignment", "Laser alignment"],
  ["free_frames", "Free frames"], ["turntable_capture", "Turntable capture"], ["solve", "Solve"],
  ["verify", "Verify"], ["report", "Report"], ["navigation", "Navigation check"],
];
const STATES = ["", "queued", "running", "paused", "waiting_for_operator", "aborting", "aborted", "failed", "done", "interrupted"];

export function stateBadge(state) {
  return h("span", { class: `badge state-${state}` }, (state || "").replaceAll("_", " "));
}

export async function runsPage(el) {
  const box = messageBox();
  const filter = h("select", { id: "filter-state" }, STATES.map((s) => h("option", { value: s }, s ? s.replaceAll("_", " ") : "any state")));
  const body = h("tbody");
  const table = h("table", { class: "table runs" },
    h("caption", { class: "sr-only" }, "Runs, newest first"),
    h("thead", {}, h("tr", {}, ["Run", "State", "Station", "By", "Created", "Note / message", ""].map((t) => h("th", { scope: "col" }, t)))),
    body);
  async function load() {
    const q = filter.value ? `&state=${encodeURIComponent(filter.value)}` : "";
    const runs = await get(`/runs?limit=100${q}`);
    clear(body, runs.length ? runs.map(row) : h("tr", {}, h("td", { colspan: 7 }, "No runs yet.")));
  }
  function row(r) {
    return h("tr", { dataset: { run: r.id } },
      h("td", {}, h("a", { href: `#/run/${encodeURIComponent(r.id)}` }, r.id)),
      h("td", {}, stateBadge(r.state)),
      h("td", {}, r.station), h("td", {}, r.requested_by), h("td", {}, fmtTime(r.created)),
      h("td", { class: "wrap" }, r.config?.note || r.message || ""),
      h("td", {}, r.state === "done" ? h("a", { href: `#/results/${encodeURIComponent(r.id)}` }, "Results") : ""));
  }
  filter.addEventListener("change", () => load().catch((e) => box.error(e)));
  clear(el,
    h("div", { class: "page-head" }, h("h2", {}, "Runs"),
      may("technician") ? h("a", { class: "btn primary", href: "#/new", id: "new-run-link" }, "Start a run") : null),
    h("div", { class: "toolbar" }, h("label", { for: "filter-state" }, "Show"), filter,
      button("Refresh", (ev) => act(ev.currentTarget, box, load))),
    box, table);
  await load();
  const timer = setInterval(() => { if (!table.contains(document.activeElement)) load().catch(() => {}); }, 5000);
  onLeave(() => clearInterval(timer), el);
}

export async function newRunPage(el) {
  const box = messageBox();
  if (!may("technician")) {
    clear(el, h("h2", {}, "Start a run"), h("p", {}, `${session.name} (${session.role}) may look but not start runs: that needs the technician role.`));
    return;
  }
  const stations = session.stations = await get("/stations");
  const station = h("select", { id: "station", name: "station" },
    stations.map((s) => h("option", { value: s.name }, `${s.name}${s.simulated ? " (simulated)" : ""}`)));
  const skips = STEPS.map(([name, title]) => h("label", { class: "check" },
    h("input", { type: "checkbox", name: "skip", value: name, id: `skip-${name}` }), ` ${title}`));
  const frames = h("input", { id: "frames", type: "number", min: 6, max: 60, step: 1, placeholder: "default (11)", inputmode: "numeric" });
  const note = h("textarea", { id: "note", rows: 2, maxlength: 2000 });
  const when = h("input", { id: "when", type: "datetime-local" });
  const form = h("form", { class: "card form", "aria-labelledby": "new-title" },
    h("h2", { id: "new-title" }, "Start a run"),
    h("p", {}, "The run is queued on the station and starts as soon as the station is free; one run owns the ",
      "hardware at a time. The wizard then takes you through each step."),
    h("div", { class: "field" }, h("label", { for: "station" }, "Station"), station),
    h("fieldset", {}, h("legend", {}, "Steps to skip (e.g. levelling and laser alignment on a re-capture with the board untouched)"),
      h("div", { class: "checks" }, skips)),
    h("div", { class: "field" }, h("label", { for: "frames" }, "Turntable frames per camera"), frames,
      h("span", { class: "hint" }, "6 to 60; fewer is quicker, more gives smaller σ")),
    h("div", { class: "field" }, h("label", { for: "note" }, "Note"), note),
    may("scheduler") ? h("div", { class: "field" }, h("label", { for: "when" }, "Not before (your local time; empty: now)"), when) : null,
    h("div", { class: "actions" }, button("Start the run", null, { kind: "primary", type: "submit", id: "start-run" }),
      h("a", { href: "#/runs", class: "btn" }, "Cancel")),
    box);
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const config = { skip: skips.map((l) => l.querySelector("input")).filter((i) => i.checked).map((i) => i.value) };
    if (frames.value) config.turntable_frames_per_camera = Number(frames.value);
    if (note.value.trim()) config.note = note.value.trim();
    const body = { station: station.value, config };
    if (may("scheduler") && when.value) body.scheduled_for = new Date(when.value).toISOString();
    const run = await act(form.querySelector("#start-run"), box, () => post("/runs", body));
    if (run) go(`#/run/${encodeURIComponent(run.id)}`);
  });
  clear(el, form);
  station.focus();
}
