// The technician's UI: log in with a token, then a hash router over the pages.
// It speaks only the service's public REST API (js/api.js).

import { ApiError, get, getToken, onUnauthorized, setToken } from "./api.js";
import { button, clear, h, messageBox } from "./dom.js";

const ROLES = ["viewer", "technician", "scheduler", "admin"];
export const session = { name: null, role: null, stations: [] };

/** May the logged-in token do what needs `role`? (The server decides; this only hides buttons.) */
export function may(role) {
  return ROLES.indexOf(session.role) >= ROLES.indexOf(role);
}

const main = document.getElementById("main");
let cleanup = [];
let routing = 0;
/** Register a function to call when the page is left (close a stream, stop a timer). ``el``, the
 * page's element: a page left while it was still loading (``el`` no longer on the screen) has it
 * called at once, so the streams and timers it started late do not run on behind the next page. */
export function onLeave(fn, el) {
  if (el && !el.isConnected) { try { fn(); } catch (e) { console.error(e); } return; }
  cleanup.push(fn);
}

function leave() {
  for (const fn of cleanup.splice(0)) { try { fn(); } catch (e) { console.error(e); } }
}

export function go(hash) {
  if (location.hash === hash) route(); else location.hash = hash;
}

function loginPage(message) {
  routing++;  // a page still loading leaves the login form alone
  leave();
  document.getElementById("nav").hidden = true;
  document.getElementById("who").hidden = true;
  const box = messageBox();
  const input = h("input", { id: "token", type: "password", name: "token", autocomplete: "current-password",
    required: true, spellcheck: "false", "aria-describedby": "token-help" });
  const form = h("form", { class: "card login", "aria-labelledby": "login-title" },
    h("h2", { id: "login-title" }, "Log in"),
    h("p", { id: "token-help" }, "Paste your token. The service prints the technician and admin tokens when it ",
      "starts; an admin can give you one. It is kept in this browser tab only."),
    h("label", { for: "token" }, "Token"), input,
    h("div", { class: "actions" }, button("Log in", null, { kind: "primary", type: "submit", id: "login" })),
    box);
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const t = input.value.trim();
    if (!t) return;
    try {
      const who = await get("/whoami", { token: t });
      setToken(t);
      await start(who);
    } catch (e) {
      box.error(e);
      input.select();
    }
  });
  clear(main, form);
  if (message) box.error(message);
  input.focus();
}

async function start(who) {
  session.name = who.name;
  session.role = who.role;
  session.stations = await get("/stations");
  document.getElementById("who-name").textContent = `${who.name} (${who.role})`;
  document.getElementById("who").hidden = false;
  const nav = document.getElementById("nav");
  nav.hidden = false;
  for (const a of nav.querySelectorAll("[data-role]")) a.hidden = !may(a.dataset.role);
  if (!location.hash || location.hash === "#/" || location.hash === "#/login") location.hash = "#/runs";
  else route();
}

const pages = {
  runs: () => import("./runs.js").then((m) => m.runsPage),
  new: () => import("./runs.js").then((m) => m.newRunPage),
  run: () => import("./run.js").then((m) => m.runPage),
  results: () => import("./results.js").then((m) => m.resultsPage),
  schedule: () => import("./schedule.js").then((m) => m.schedulePage),
  devices: () => import("./devices.js").then((m) => m.devicesPage),
  commission: () => import("./commission.js").then((m) => m.commissionPage),
};

/** Show the page the address names. A click that comes while an earlier page is still loading
 * wins: the earlier one, when its module or data arrive, leaves the screen alone. */
export async function route() {
  if (!session.role) return;
  const mine = ++routing;
  leave();
  const [, name = "runs", ...args] = (location.hash || "#/runs").split("/");
  for (const a of document.querySelectorAll("#nav a")) {
    if (a.dataset.nav === name) a.setAttribute("aria-current", "page"); else a.removeAttribute("aria-current");
  }
  const load = pages[name] || pages.runs;
  const box = messageBox();
  try {
    const page = await load();
    if (mine !== routing) return;
    const el = h("div", { class: "page" });
    clear(main, el);
    await page(el, ...args.map(decodeURIComponent));
    if (mine === routing) main.focus({ preventScroll: true });
  } catch (e) {
    if (mine !== routing || (e instanceof ApiError && e.status === 401)) return;
    clear(main, h("div", { class: "page" }, h("h2", {}, "This page could not be shown"), box));
    box.error(e);
  }
}

onUnauthorized((err) => {
  setToken(null);
  session.role = null;
  loginPage(err.message);
});

window.addEventListener("hashchange", route);
document.getElementById("logout").addEventListener("click", () => {
  setToken(null);
  session.role = null;
  location.hash = "#/login";
  loginPage();
});

(async function boot() {
  const t = getToken();
  if (!t) { loginPage(); return; }
  try {
    await start(await get("/whoami"));
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 401)) loginPage(e.message);
  }
})();
