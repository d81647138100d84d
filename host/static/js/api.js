// The host's REST API, and the token kept in sessionStorage. Every call throws an
// ApiError carrying the host's {type, message, field}; callers show it (ui.showError).

const TOKEN_KEY = "lsctl.token";
const listeners = new Set();

export class ApiError extends Error {
  constructor(status, detail, method, path) {
    const d = detail && typeof detail === "object" ? detail : { message: String(detail) };
    super(d.message || `HTTP ${status}`);
    this.status = status;
    this.type = d.type || "HTTPError";
    this.field = d.field || null;
    this.detail = d;
    this.method = method;
    this.path = path;
  }
}

export function token() {
  return sessionStorage.getItem(TOKEN_KEY);
}

export function setToken(value) {
  if (value) sessionStorage.setItem(TOKEN_KEY, value);
  else sessionStorage.removeItem(TOKEN_KEY);
  for (const fn of listeners) fn(token());
}

// fn(token or null) is called whenever the token is set, forgotten or refused.
export function onToken(fn) {
  listeners.add(fn);
  fn(token());
}

// One request; JSON in and out unless opts.raw (a Response) or opts.body is a string.
export async function api(method, path, opts = {}) {
  const headers = { Accept: "application/json", ...(opts.headers || {}) };
  const auth = opts.auth !== false && token();
  if (auth) headers.Authorization = `Bearer ${auth}`;
  let body;
  if (opts.json !== undefined) {
    headers["Content-Type"] = "application/json";
    body = JSON.stringify(opts.json);
  } else if (opts.body !== undefined) {
    body = opts.body;
    headers["Content-Type"] = opts.contentType || "application/yaml";
  }
  let reply;
  try {
    reply = await fetch(path, { method, headers, body, cache: "no-store" });
  } catch (err) {
    throw new ApiError(0, { type: "NetworkError", message: `cannot reach the host: ${err.message}` },
      method, path);
  }
  if (!reply.ok) {
    let detail;
    try {
      detail = (await reply.json()).detail;
    } catch (_) {
      detail = { type: "HTTPError", message: `HTTP ${reply.status} ${reply.statusText}` };
    }
    if (reply.status === 403 && detail && detail.field === "Authorization") {
      setToken(null); // refused: ask for it again rather than send it with every click
    }
    throw new ApiError(reply.status, detail, method, path);
  }
  if (opts.raw) return reply;
  if (reply.status === 204) return null;
  return reply.json();
}

export const get = (path) => api("GET", path);
export const post = (path, json) => api("POST", path, json === undefined ? {} : { json });
