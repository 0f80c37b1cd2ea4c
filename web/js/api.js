// REST helpers: token handling, JSON requests, and one place that turns any error body the
// server may send into a human message.

const params = new URLSearchParams(typeof window !== "undefined" ? window.location.search : "");
export const TOKEN = params.get("token") || null;

/** Absolute WebSocket URL for a path on this origin (with token= when the page has one). */
export function wsUrl(path, query = {}) {
  const proto = window.location.protocol === "https:" ? "wss:" : "ws:";
  const url = new URL(`${proto}//${window.location.host}${path}`);
  for (const [k, v] of Object.entries(query)) url.searchParams.set(k, v);
  if (TOKEN) url.searchParams.set("token", TOKEN);
  return url.toString();
}

export class ApiError extends Error {
  constructor(status, message, body) {
    super(message);
    this.status = status;
    this.body = body;
  }
}

/** The human message of an error body, whichever shape the server uses. */
export function errorMessage(body, status, statusText) {
  const fallback = `HTTP ${status}${statusText ? " " + statusText : ""}`;
  if (body == null) return fallback;
  if (typeof body === "string") return body.trim() || fallback;
  const pick = (v) => {
    if (v == null) return null;
    if (typeof v === "string") return v;
    if (Array.isArray(v)) {
      // FastAPI/pydantic validation errors: [{loc: [...], msg: "..."}]
      const parts = v.map((e) => {
        if (e && typeof e === "object" && e.msg) {
          const loc = Array.isArray(e.loc) ? e.loc.filter((p) => p !== "body").join(".") : "";
          return loc ? `${loc}: ${e.msg}` : e.msg;
        }
        return typeof e === "string" ? e : JSON.stringify(e);
      });
      return parts.join("; ");
    }
    if (typeof v === "object") return pick(v.message) || pick(v.detail) || pick(v.error) || pick(v.msg);
    return String(v);
  };
  return pick(body.error) || pick(body.detail) || pick(body.message) || fallback;
}

/** The per-field problems of an error body as [{field, message}]: the server's
 * error.errors (one per bad field), or FastAPI's detail list; [] when there are none. */
export function fieldErrors(body) {
  if (!body || typeof body !== "object") return [];
  const list = body.error && Array.isArray(body.error.errors) ? body.error.errors : Array.isArray(body.detail) ? body.detail : [];
  const out = [];
  for (const e of list) {
    if (!e || typeof e !== "object") continue;
    if (typeof e.message === "string") out.push({ field: typeof e.field === "string" ? e.field : "", message: e.message });
    else if (typeof e.msg === "string") {
      const loc = Array.isArray(e.loc) ? e.loc.filter((p) => p !== "body").join(".") : "";
      out.push({ field: loc, message: e.msg });
    }
  }
  return out;
}

/**
 * fetch JSON. Mutating methods (and GETs too, harmlessly) carry the bearer token when the page
 * URL has one. Resolves to the parsed body; rejects with ApiError(status, message) otherwise.
 */
export async function api(method, path, body, { timeoutMs = 8000 } = {}) {
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  if (TOKEN) headers["Authorization"] = `Bearer ${TOKEN}`;
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), timeoutMs);
  let resp;
  try {
    resp = await fetch(path, {
      method,
      headers,
      body: body === undefined ? undefined : JSON.stringify(body),
      signal: ctl.signal,
      cache: "no-store",
    });
  } catch (e) {
    const msg = e && e.name === "AbortError" ? `no answer from the server within ${timeoutMs / 1000} s` : `server unreachable (${e && e.message ? e.message : e})`;
    throw new ApiError(0, msg, null);
  } finally {
    clearTimeout(timer);
  }
  const text = await resp.text();
  let parsed = null;
  if (text) {
    try {
      parsed = JSON.parse(text);
    } catch {
      parsed = text;
    }
  }
  if (!resp.ok) throw new ApiError(resp.status, errorMessage(parsed, resp.status, resp.statusText), parsed);
  return parsed;
}
