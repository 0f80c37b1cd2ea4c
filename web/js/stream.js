// WebSocket telemetry client: connection with exponential-backoff reconnects, and parseFrame,
// the ONE place that knows the wire format of /ws/telemetry (server/ws.py, docs/telemetry.md).

/**
 * Normalise one WebSocket message (schema 1 of server/ws.py, docs/telemetry.md) into
 *   {kind: "data", n, columns: {field: Array}, k0, k1, kLast, step, gap, seq, stats, events}
 *   {kind: "gap", missed, stats: null, events}          ({"type": "gap", "skipped_samples"})
 *   {kind: "meta", rate, modes, loopModes, fields, protocol, channelTable}
 *                                                        ({"type": "hello"} / "subscribed")
 *   {kind: "error", message}                             ({"type": "error"})
 *   {kind: "ignore"}
 * JSON nulls (NaN on the server) become NaN. Never throws.
 */
export function parseFrame(raw) {
  if (typeof raw !== "string") return { kind: "ignore" };
  let m;
  try {
    m = JSON.parse(raw);
  } catch {
    return { kind: "ignore" };
  }
  if (!m || typeof m !== "object") return { kind: "ignore" };
  const events = Array.isArray(m.events) ? m.events : [];
  switch (m.type) {
    case "frame": {
      const columns = m.data && typeof m.data === "object" ? m.data : {};
      const t = columns.t;
      const n = Array.isArray(t) ? t.length : 0;
      for (const name in columns) {
        const c = columns[name];
        if (Array.isArray(c)) for (let i = 0; i < c.length; i++) if (c[i] === null) c[i] = NaN;
      }
      const step = num(m.step) || 1;
      const k1 = num(m.k1);
      // samples are the multiples of step in [k0, k1); the newest is the last below k1
      const kLast = k1 != null && n ? Math.floor((k1 - 1) / step) * step : null;
      return {
        kind: "data", n, columns, k0: num(m.k0), k1, kLast, step, seq: num(m.seq),
        gap: num(m.gap) ?? 0, stats: obj(m.stats), events,
      };
    }
    case "gap":
      return { kind: "gap", missed: num(m.skipped_samples) ?? 0, stats: null, events };
    case "hello":
    case "subscribed":
      return {
        kind: "meta",
        hello: m.type === "hello",
        rate: num(m.rate_hz),
        modes: Array.isArray(m.controller_modes) ? m.controller_modes : null,
        loopModes: Array.isArray(m.loop_modes) ? m.loop_modes : null,
        fields: Array.isArray(m.fields) ? m.fields : null,
        protocol: num(m.protocol),
        // the channel table (server/channels.py): the charts and legends are built from it
        channelTable: Array.isArray(m.channel_table) ? m.channel_table : null,
        events: Array.isArray(m.recent_events) ? m.recent_events : [],
      };
    case "error":
      return { kind: "error", message: String(m.message ?? "telemetry error") };
    default:
      return { kind: "ignore" };
  }
}

function obj(v) {
  return v && typeof v === "object" ? v : null;
}

function num(v) {
  return typeof v === "number" && Number.isFinite(v) ? v : null;
}

/**
 * Keeps one WebSocket open to url(), reconnecting with backoff (0.5 s doubling to 8 s, reset
 * after a connection that stayed up). Callbacks: onMessage(parsed), onStatus(state, detail)
 * with state in "connecting" | "open" | "closed" | "waiting".
 */
export class TelemetryStream {
  constructor(url, { onMessage, onStatus }) {
    this.url = url;
    this.onMessage = onMessage;
    this.onStatus = onStatus;
    this.ws = null;
    this.delay = 500;
    this.timer = null;
    this.stopped = false;
    this.openedAt = 0;
  }

  start() {
    this.stopped = false;
    this.connect();
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    if (this.ws) this.ws.close();
  }

  connect() {
    clearTimeout(this.timer);
    const url = typeof this.url === "function" ? this.url() : this.url;
    this.onStatus("connecting", url.replace(/token=[^&]*/, "token=…"));
    let ws;
    try {
      ws = new WebSocket(url);
    } catch (e) {
      this.schedule(`cannot open: ${e.message}`);
      return;
    }
    this.ws = ws;
    ws.onopen = () => {
      this.openedAt = performance.now();
      this.onStatus("open", "");
    };
    ws.onmessage = (ev) => {
      const f = parseFrame(ev.data);
      this.onMessage(f);
      // ack mode (?ack=1): the server keeps at most a few unacknowledged frames in flight and
      // skips ahead (with a gap notice) for a client that falls behind
      if (f.kind === "data" && f.seq != null && ws.readyState === WebSocket.OPEN) ws.send(`{"ack":${f.seq}}`);
    };
    ws.onclose = (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      // a connection that stayed up for a while resets the backoff
      if (this.openedAt && performance.now() - this.openedAt > 5000) this.delay = 500;
      this.openedAt = 0;
      const why = ev.reason ? `${ev.code} ${ev.reason}` : `code ${ev.code}`;
      this.onStatus("closed", why);
      if (!this.stopped) this.schedule(why);
    };
    ws.onerror = () => {
      /* onclose follows and schedules the retry */
    };
  }

  schedule(why) {
    const d = this.delay;
    this.delay = Math.min(8000, this.delay * 2);
    this.onStatus("waiting", `${why}; retry in ${(d / 1000).toFixed(1)} s`);
    this.timer = setTimeout(() => this.connect(), d);
  }
}
