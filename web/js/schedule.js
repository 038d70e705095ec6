// The schedule: per station, the run executing, the queue in the order it will run (schedulers
// reorder it) and the interrupted runs, which a technician may resume or abort.

import { get, post, put } from "./api.js";
import { may, onLeave, session } from "./app.js";
import { act, button, clear, fmtTime, h, messageBox } from "./dom.js";
import { stateBadge } from "./runs.js";

export async function schedulePage(el) {
  const box = messageBox();
  const host = h("div", {});
  clear(el, h("div", { class: "page-head" }, h("h2", {}, "Schedule"),
    may("technician") ? h("a", { class: "btn primary", href: "#/new" }, "Start a run") : null), box, host);

  async function load() {
    const stations = session.stations = await get("/stations");
    const sections = [];
    for (const s of stations) {
      const S = encodeURIComponent(s.name);
      const queue = await get(`/stations/${S}/queue`);
      const move = (i, d) => async (ev) => {
        const order = queue.map((r) => r.id);
        [order[i], order[i + d]] = [order[i + d], order[i]];
        await act(ev.currentTarget, box, async () => { await put(`/stations/${S}/queue`, { order }); await load(); });
        host.querySelector(`[data-run="${order[i + d]}"] .${d < 0 ? "up" : "down"}`)?.focus();
      };
      const rows = queue.map((r, i) => h("tr", { dataset: { run: r.id } },
        h("td", {}, String(i + 1)), h("td", {}, h("a", { href: `#/run/${encodeURIComponent(r.id)}` }, r.id)),
        h("td", {}, r.requested_by), h("td", {}, r.scheduled_for ? fmtTime(r.scheduled_for) : "as soon as free"),
        h("td", { class: "wrap" }, r.config?.note || ""),
        h("td", {}, may("scheduler") ? [
          h("button", { type: "button", class: "btn small up", disabled: i === 0, "aria-label": `Move ${r.id} up`, onclick: move(i, -1) }, "↑ Up"),
          h("button", { type: "button", class: "btn small down", disabled: i === queue.length - 1, "aria-label": `Move ${r.id} down`, onclick: move(i, 1) }, "↓ Down")] : ""),
        h("td", {}, may("technician") ? button("Cancel", (ev) => act(ev.currentTarget, box, async () => { await post(`/runs/${encodeURIComponent(r.id)}/abort`); await load(); }), { kind: "small" }) : "")));
      sections.push(h("section", { class: "card", dataset: { station: s.name } },
        h("h3", {}, s.name, s.simulated ? " (simulated)" : ""),
        h("p", {}, s.running_run ? ["Executing now: ", h("a", { href: `#/run/${encodeURIComponent(s.running_run)}` }, s.running_run)] : "Free: nothing executing."),
        h("table", { class: "table", id: `queue-${s.name}` }, h("caption", {}, `Queue (${queue.length})${may("scheduler") ? "" : " · reordering needs the scheduler role"}`),
          h("thead", {}, h("tr", {}, ["#", "Run", "By", "Not before", "Note", "Order", ""].map((t) => h("th", { scope: "col" }, t)))),
          h("tbody", {}, rows.length ? rows : h("tr", {}, h("td", { colspan: 7 }, "The queue is empty.")))),
        s.interrupted.length ? h("div", {}, h("h4", {}, "Interrupted (the service stopped while they ran)"),
          h("ul", {}, s.interrupted.map((id) => h("li", {}, h("a", { href: `#/run/${encodeURIComponent(id)}` }, id), " ", stateBadge("interrupted"), " ",
            may("technician") ? [button("Resume", (ev) => act(ev.currentTarget, box, async () => { await post(`/runs/${encodeURIComponent(id)}/resume`); await load(); }), { kind: "small" }), " ",
              button("Abort", (ev) => act(ev.currentTarget, box, async () => { await post(`/runs/${encodeURIComponent(id)}/abort`); await load(); }), { kind: "small danger" })] : null)))) : null));
    }
    clear(host, sections);
  }
  await load();
  // refreshed while nobody is using the page's controls (a refresh would move the keyboard focus)
  const timer = setInterval(() => { if (!host.contains(document.activeElement)) load().catch((e) => box.error(e)); }, 5000);
  onLeave(() => clearInterval(timer), el);
}
