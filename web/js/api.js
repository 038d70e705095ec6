// The service's REST API over HTTP: every call sends `Authorization: Bearer <token>`;
// every error becomes an ApiError whose `message` is the server's own (shown to the person).
// Server-Sent Events are read with fetch() + ReadableStream, because EventSource cannot send
// the Authorization header and the token must never go into a URL.

const KEY = "mfns.token";
const listeners = new Set();

export function getToken() { return sessionStorage.getItem(KEY); }
export function setToken(t) { if (t) sessionStorage.setItem(KEY, t); else sessionStorage.removeItem(KEY); }
/** Called with the ApiError whenever the server answers 401 (the token is gone or unknown). */
export function onUnauthorized(fn) { listeners.add(fn); }

export class ApiError extends Error {
  constructor(status, code, message) {
    super(message);
    this.status = status;
    this.code = code;
  }
}

async function errorOf(r) {
  let code = "http", message = `the service answered HTTP ${r.status} ${r.statusText}`;
  try {
    const j = await r.json();
    if (j && typeof j.message === "string") message = j.message;
    else if (j && typeof j.detail === "string") message = j.detail;
    else if (j && Array.isArray(j.detail)) message = j.detail.map((d) => `${(d.loc || []).join(".")}: ${d.msg}`).join("; ");
    if (j && j.error) code = j.error;
  } catch { /* not JSON: keep the status line */ }
  return new ApiError(r.status, code, message);
}

function headers(json) {
  const h = {};
  const t = getToken();
  if (t) h.Authorization = `Bearer ${t}`;
  if (json) h["Content-Type"] = "application/json";
  return h;
}

/** fetch `/api${path}`; resolves to the JSON (or text, or the Response with raw:true). */
export async function api(path, { method = "GET", body, raw = false, signal, token } = {}) {
  const h = headers(body !== undefined);
  if (token !== undefined) h.Authorization = `Bearer ${token}`;
  let r;
  try {
    r = await fetch(`/api${path}`, { method, headers: h, signal, cache: "no-store",
      body: body === undefined ? undefined : JSON.stringify(body) });
  } catch (e) {
    if (e.name === "AbortError") throw e;
    throw new ApiError(0, "network", `the service did not answer (${e.message}); check that it is running`);
  }
  if (!r.ok) {
    const err = await errorOf(r);
    if (r.status === 401 && token === undefined) listeners.forEach((fn) => fn(err));
    throw err;
  }
  if (raw) return r;
  const type = r.headers.get("content-type") || "";
  return type.includes("json") ? r.json() : r.text();
}

export const get = (path, opts) => api(path, opts);
export const post = (path, body = {}, opts = {}) => api(path, { ...opts, method: "POST", body });
export const put = (path, body = {}, opts = {}) => api(path, { ...opts, method: "PUT", body });

/** A binary resource (a JPEG preview, a zip) as a Blob, plus its response headers. */
export async function blob(path, opts = {}) {
  const r = await api(path, { ...opts, raw: true });
  return { blob: await r.blob(), headers: r.headers };
}

/** Save a binary resource to a file through an object URL (the download needs the header too). */
export async function download(path, filename) {
  const { blob: b } = await blob(path);
  const url = URL.createObjectURL(b);
  const a = document.createElement("a");
  a.href = url;
  a.download = filename;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
}

/**
 * Follow a Server-Sent Events stream. `path(lastId)` gives the path to (re)open, so a run's
 * stream resumes with ?after=<last seq>. onEvent(type, data, id) for each event; the stream
 * is reopened after a drop (every `retryMs`) until close() or until onEvent returns "stop".
 */
export function stream(path, { onEvent, onState = () => {}, retryMs = 2000 } = {}) {
  let closed = false, lastId = null, controller = null, timer = null;

  async function once() {
    controller = new AbortController();
    const r = await fetch(`/api${path(lastId)}`, { headers: { ...headers(false), Accept: "text/event-stream" },
      signal: controller.signal, cache: "no-store" });
    if (!r.ok) {
      const err = await errorOf(r);
      if (r.status === 401) listeners.forEach((fn) => fn(err));
      throw err;
    }
    onState("open");
    const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
    let buffer = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return "ended";
      buffer += value.replace(/\r\n?/g, "\n");
      let cut;
      while ((cut = buffer.indexOf("\n\n")) >= 0) {
        const block = buffer.slice(0, cut);
        buffer = buffer.slice(cut + 2);
        let type = "message", id = null;
        const data = [];
        for (const line of block.split("\n")) {
          if (!line || line.startsWith(":")) continue;
          const i = line.indexOf(":");
          const field = i < 0 ? line : line.slice(0, i);
          const val = i < 0 ? "" : line.slice(i + 1).replace(/^ /, "");
          if (field === "event") type = val;
          else if (field === "data") data.push(val);
          else if (field === "id") id = val;
          else if (field === "retry" && /^\d+$/.test(val)) retryMs = Math.min(60000, Math.max(1000, Number(val)));
        }
        if (id !== null) lastId = id;
        if (!data.length) continue;
        let parsed;
        try { parsed = JSON.parse(data.join("\n")); } catch { parsed = data.join("\n"); }
        if (onEvent(type, parsed, id) === "stop") { closed = true; controller.abort(); return "stopped"; }
      }
    }
  }

  async function loop() {
    let failures = 0;  // consecutive: the wait doubles with each, up to a minute
    while (!closed) {
      try {
        const how = await once();
        if (how === "stopped") break;
        failures = 0;
        onState("reconnecting");
      } catch (e) {
        if (closed) break;
        failures += 1;
        onState("error", e);
        if (e instanceof ApiError && (e.status === 401 || e.status === 403 || e.status === 404)) break;
      }
      if (closed) break;
      const wait = Math.min(60000, retryMs * 2 ** Math.min(failures, 5));
      await new Promise((res) => { timer = setTimeout(res, failures ? wait : retryMs); });
    }
    onState("closed");
  }

  loop();
  return {
    close() { closed = true; clearTimeout(timer); if (controller) controller.abort(); },
    get lastId() { return lastId; },
  };
}
