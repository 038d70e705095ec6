// Small DOM helpers: elements are built with h(), never from HTML strings (no inline styles,
// no injected markup: server text is always set as text).

export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") el.className = Array.isArray(v) ? v.filter(Boolean).join(" ") : v;
    else if (k === "text") el.textContent = v;
    else if (k.startsWith("on") && typeof v === "function") el.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(el.dataset, v);
    else if (k === "value") el.value = v;
    else if (k === "checked" || k === "disabled" || k === "hidden" || k === "selected") el[k] = Boolean(v);
    else el.setAttribute(k, v === true ? "" : String(v));
  }
  append(el, children);
  return el;
}

export function append(el, children) {
  for (const c of children.flat(Infinity)) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

export function clear(el, ...children) {
  el.replaceChildren();
  return append(el, children);
}

export function fmt(x, digits = 3) {
  if (x === null || x === undefined || Number.isNaN(x)) return "–";
  if (typeof x !== "number") return String(x);
  return x.toFixed(digits);
}

export function fmtTime(iso) {
  if (!iso) return "–";
  const d = new Date(iso);
  return d.toLocaleString(undefined, { year: "numeric", month: "2-digit", day: "2-digit", hour: "2-digit",
    minute: "2-digit", second: "2-digit" });
}

export function fmtDuration(s) {
  if (!Number.isFinite(s) || s < 0) return "–";
  s = Math.round(s);
  if (s < 60) return `${s} s`;
  const m = Math.floor(s / 60);
  return `${m} min ${String(s % 60).padStart(2, "0")} s`;
}

/** A message box (role=alert for errors, status for the rest) that shows the server's message. */
export function messageBox() {
  const el = h("div", { class: "message", role: "status", "aria-live": "polite", hidden: true });
  el.show = (text, kind = "error") => {
    el.hidden = !text;
    el.className = `message ${kind}`;
    el.setAttribute("role", kind === "error" ? "alert" : "status");
    el.textContent = text || "";
  };
  el.error = (e) => el.show(e && e.message ? e.message : String(e), "error");
  el.info = (text) => el.show(text, "info");
  el.hide = () => el.show("");
  return el;
}

/** Run an async action from a button: disable it meanwhile, show a failure in `box`. */
export async function act(button, box, fn) {
  if (button) button.disabled = true;
  try {
    const out = await fn();
    if (box) box.hide();
    return out;
  } catch (e) {
    if (box) box.error(e); else console.error(e);
    return undefined;
  } finally {
    if (button && button.isConnected) button.disabled = false;
  }
}

export function button(label, onclick, { kind = "", title, id, type = "button" } = {}) {
  return h("button", { type, class: ["btn", kind], onclick, title, id }, label);
}
