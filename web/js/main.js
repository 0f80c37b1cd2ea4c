// Entry point: wires the telemetry stream, the charts, the state poll and the controls.

import { api, wsUrl, TOKEN } from "./api.js";
import { TelemetryStream } from "./stream.js";
import { Dashboard } from "./charts.js";
import { Controls } from "./controls.js";

const $ = (id) => document.getElementById(id);

// ---- test hook (kept to exactly the documented keys) ----
const stats = { fps: 0, frames: 0, gaps: 0, samples: 0, connected: false, lastK: null };
window.__stats = stats;

const controls = new Controls();
const dash = new Dashboard(
  {
    xy: $("chart-xy"),
    error: $("chart-error"),
    curvature: $("chart-curvature"),
    drives: $("chart-drives"),
    nis: $("chart-nis"),
  },
  { onUserZoom: () => setPaused(true) },
);
// for debugging in the console (not part of the test contract)
window.__dash = { dash, controls, info: { ignored: 0, gapSamples: 0, lastStats: null, lastState: null } };
const info = window.__dash.info;

let modes = []; // the controller modes, from the hello / config (the selector shows "…" until then)

/** The names of a coded channel (controller and loop modes), from the hello's channel table. */
function codesOf(name) {
  const row = dash.sets && dash.sets.byName ? dash.sets.byName[name] : null;
  return (row && row.codes) || [];
}
let lastStreamCtl = "";

// ---------------------------------------------------------------------------------- stream

const stream = new TelemetryStream(() => wsUrl("/ws/telemetry", { ack: "1" }), {
  onStatus(state, detail) {
    stats.connected = state === "open";
    const el = $("connection-status");
    el.dataset.state = state;
    el.textContent = {
      connecting: "connecting…",
      open: "connected",
      closed: "disconnected",
      waiting: "reconnecting",
    }[state] || state;
    el.title = detail || "";
    if (state === "waiting" && detail) el.textContent = `disconnected (${detail})`;
  },
  onMessage(f) {
    switch (f.kind) {
      case "data": {
        stats.frames++;
        if (f.gap) info.gapSamples += f.gap;
        const n = dash.ingest(f);
        stats.samples += n;
        if (f.kLast != null) stats.lastK = f.kLast;
        if (f.stats) showLoopStats(f.stats);
        if (f.events.length) showEvents(f.events);
        if (n) streamController(f.columns, f.n);
        break;
      }
      case "gap":
        stats.gaps++;
        info.gapSamples += f.missed || 0;
        dash.noteGap(); // the next frame does not continue the stored samples: a hole
        if (f.events.length) showEvents(f.events);
        break;
      case "meta":
        if (f.channelTable) dash.setChannelTable(f.channelTable);
        if (f.rate) dash.ensureRing(f.rate);
        if (f.modes && f.modes.length) setModes(f.modes);
        limitWindowOptions();
        // a (re)connection: the hello carries the recent history, start the log from it
        if (f.hello) {
          dash.noteGap(); // a (re)connection resumes wherever the loop is now
          eventLines.length = 0;
          lastEventSeq = -1;
          showEvents(f.events);
        }
        break;
      case "error":
        info.streamError = f.message;
        $("connection-status").title = f.message;
        break;
      default:
        info.ignored++;
    }
  },
});

function setModes(list) {
  modes = list;
  controls.setModes(list);
}

// the loop's event log (trajectory started/finished, commands, stop, fault, estimator reset)
const eventLines = [];
let lastEventSeq = -1;
function showEvents(events) {
  for (const ev of events) {
    if (!ev || typeof ev !== "object") continue;
    if (typeof ev.seq === "number") {
      if (ev.seq <= lastEventSeq) continue;
      lastEventSeq = ev.seq;
    }
    eventLines.push(formatEvent(ev));
  }
  while (eventLines.length > 40) eventLines.shift();
  const el = $("event-log");
  el.textContent = eventLines.slice().reverse().join("\n");
}

const pt = (p) => (Array.isArray(p) ? `(${p.map((v) => (+v).toFixed(3)).join(", ")})` : "");
function short(v) {
  const s = typeof v === "object" ? JSON.stringify(v) : String(v);
  return s.length > 60 ? s.slice(0, 57) + "…" : s;
}

/** One line per loop event: "k 123456  type  detail". */
function formatEvent(ev) {
  const { seq, k, type, ...rest } = ev;
  let detail;
  const tr = rest.trajectory || rest.motion;
  if (tr && typeof tr === "object") {
    detail = `${tr.type ?? ""} ${pt(tr.start)} → ${pt(tr.end)}` + (typeof tr.duration_s === "number" ? ` ${tr.duration_s.toFixed(2)} s` : "") + (tr.shaper && tr.shaper !== "none" ? ` ${tr.shaper}` : "");
  } else if (type === "command") {
    const args = rest.args && typeof rest.args === "object" ? rest.args : {};
    const a = Object.entries(args).filter(([key]) => key !== "plan").map(([key, v]) => `${key}=${short(v)}`);
    if ("plan" in args) a.unshift("plan");
    detail = `${rest.name ?? "?"}(${a.join(", ")})`;
  } else {
    detail = Object.entries(rest).map(([key, v]) => `${key}=${short(v)}`).join(" ");
  }
  return `k ${k ?? "?"}  ${type ?? "?"}${detail ? "  " + detail : ""}`;
}

/** Controller state carried by the newest sample (between the 2 Hz polls). */
function streamController(cols, n) {
  const en = cols.controller_enabled, mc = cols.controller_mode_code, lm = cols.loop_mode_code;
  if (!en || !mc) return;
  const e = +en[n - 1], m = +mc[n - 1], l = lm ? +lm[n - 1] : NaN;
  if (!Number.isFinite(e)) return;
  const key = `${e}|${m}|${l}`;
  if (key === lastStreamCtl) return;
  lastStreamCtl = key;
  const mode = codesOf("controller_mode_code")[m] || modes[m] || null;
  const fault = codesOf("loop_mode_code")[l] === "fault";
  controls.showController({ enabled: e > 0.5, mode, fault: fault ? true : undefined }, "stream");
}

// ---------------------------------------------------------------------------- status panel

let loopStats = null;
function showLoopStats(s) {
  loopStats = s;
  info.lastStats = s;
}

function fmtNum(v, d) {
  return typeof v === "number" && Number.isFinite(v) ? v.toFixed(d) : "–";
}

function updateStatusText() {
  $("render-fps").textContent = String(stats.fps);
  const s = loopStats;
  if (s) {
    const rtf = $("rtf");
    rtf.textContent = `${fmtNum(s.rtf_last, 3)} / ${fmtNum(s.rtf_min, 3)}`;
    rtf.className = typeof s.rtf_min === "number" && s.rtf_min < 0.95 * (s.speed || 1) ? "warn" : "";
    const ov = $("overruns");
    ov.textContent = s.overruns != null ? String(s.overruns) : "–";
    ov.className = s.overruns > 0 ? "warn" : "";
    $("lateness").textContent = s.lateness_p99_ms != null ? `${fmtNum(s.lateness_p99_ms, 2)} ms` : "–";
  }
  const st = info.lastState;
  const lastLoop = dash.ring ? dash.ring.last("loop_mode_code") : NaN;
  const loopEl = $("loop-state");
  const mode = (st && st.mode) || codesOf("loop_mode_code")[lastLoop] || (s && s.state) || "–";
  loopEl.textContent = mode + (st && st.halted ? " (halted)" : "");
  loopEl.className = mode === "fault" || (st && st.halted) ? "bad" : "";
  $("sample-k").textContent = stats.lastK != null ? String(stats.lastK) : "–";
  $("sim-time").textContent = Number.isFinite(dash.lastT) ? `${dash.lastT.toFixed(2)} s` : "–";
  const inside = dash.stats.nisInside;
  $("nis-inside").textContent = Number.isFinite(inside) ? `${(inside * 100).toFixed(1)} % of ${dash.stats.nisCount}` : "–";
  showEstimatorHealth(st && st.estimator ? st.estimator.health : null);
}

/** The estimator's fault detectors (GET /api/state estimator.health): the flags set now, the
 *  latch (the controller is off until it is switched on again) and the detections so far. */
function showEstimatorHealth(h) {
  const el = $("estimator-faults");
  if (!h) { el.textContent = "–"; el.className = ""; return; }
  const counts = Object.entries(h.detections || {}).filter(([, n]) => n > 0)
    .map(([name, n]) => `${name.replace(/_/g, " ")} ${n}`);
  const now = (h.flag_names || []).filter((n) => n !== "latched");
  const parts = [];
  if (h.latched) parts.push("LATCHED: controller off until switched on");
  if (now.length) parts.push(`now: ${now.join(", ")}`);
  if (counts.length) parts.push(`detected: ${counts.join(", ")}`);
  el.textContent = parts.length ? parts.join(" · ") : "none";
  el.className = h.latched ? "bad" : (now.length ? "warn" : "");
}
setInterval(updateStatusText, 250);

// ------------------------------------------------------------------------------ state poll

let polling = false;
async function pollState() {
  if (polling) return;
  polling = true;
  try {
    const st = await api("GET", "/api/state", undefined, { timeoutMs: 2000 });
    info.lastState = st;
    const c = st.controller || {};
    controls.showController({ enabled: c.enabled, mode: c.mode, fault: !!st.fault, flags: c.flags_latched }, "state");
    if (st.gains) controls.showGains(st.gains);
    controls.showGainsWarning(c.warning ?? null); // absent (an older server): nothing to warn
    showViewFactor(st.view);
    controls.showTrajectoryState(st);
    // GET /api/state carries the loop statistics under "loop" (rtf, overruns, lateness, ...)
    const ls = st.loop || st.stats;
    if (ls && typeof ls === "object") showLoopStats({ ...(loopStats || {}), ...ls });
  } catch (e) {
    info.lastState = null;
    $("trajectory-state").textContent = `state unavailable: ${e.message}`;
  } finally {
    polling = false;
  }
}
setInterval(pollState, 500);
controls.onChange = pollState;

// ------------------------------------------------------------------------------ view controls

function setPaused(p) {
  dash.setPaused(p);
  const b = $("pause-toggle");
  b.setAttribute("aria-pressed", String(p));
  b.textContent = p ? "Resume" : "Pause";
}
$("pause-toggle").addEventListener("click", () => setPaused(!dash.paused));
$("zoom-reset").addEventListener("click", () => dash.resetZoom());
$("window-select").addEventListener("change", (ev) => dash.setWindow(+ev.target.value));
document.addEventListener("keydown", (ev) => {
  if (ev.key === " " && !/INPUT|TEXTAREA|SELECT|BUTTON/.test(document.activeElement.tagName)) {
    ev.preventDefault();
    setPaused(!dash.paused);
  }
});

function limitWindowOptions() {
  const max = dash.maxWindowS;
  for (const o of $("window-select").options) o.disabled = +o.value > max + 1e-9;
}

// -------------------------------------------------------------------------------- render loop

// optional ?fps=N caps the render rate (saves CPU on a machine shared with the loop); by
// default every animation frame in which the view moves is drawn
const FPS_CAP = (() => {
  const v = Number(new URLSearchParams(window.location.search).get("fps"));
  return Number.isFinite(v) && v >= 1 ? v : null;
})();
let lastRender = 0;
const frameTimes = new Float64Array(512).fill(-Infinity); // ring of render timestamps (ms)
let frameHead = 0;
const rafTimes = new Float64Array(512).fill(-Infinity); // animation frames offered by the browser (diagnostics)
let rafHead = 0;
info.rafFps = () => rafTimes.reduce((a, t) => a + (t > performance.now() - 1000 ? 1 : 0), 0);
function tick(now) {
  const t0 = performance.now();
  // fixed-rate schedule for a cap: due every 1000/cap ms on average (not "since the last
  // render", which would lose a frame to every bit of jitter)
  const period = FPS_CAP == null ? 0 : 1000 / FPS_CAP;
  const due = FPS_CAP == null || now - lastRender >= period - 1.5;
  if (due && dash.render(now)) {
    lastRender = FPS_CAP == null || now - lastRender > 2 * period ? now : lastRender + period;
    const ms = performance.now() - t0;
    info.renderMs = info.renderMs == null ? ms : info.renderMs + 0.05 * (ms - info.renderMs);
    frameTimes[frameHead] = now;
    frameHead = (frameHead + 1) % frameTimes.length;
  }
  let n = 0;
  for (let i = 0; i < frameTimes.length; i++) if (frameTimes[i] > now - 1000) n++;
  stats.fps = n;
  rafTimes[rafHead] = now;
  rafHead = (rafHead + 1) % rafTimes.length;
  requestAnimationFrame(tick);
}
requestAnimationFrame(tick);

// ----------------------------------------------------------------------------------- startup

async function loadConfig() {
  for (let attempt = 0; ; attempt++) {
    try {
      const cfg = await api("GET", "/api/config", undefined, { timeoutMs: 3000 });
      applyConfig(cfg);
      return;
    } catch (e) {
      $("trajectory-state").textContent = `config unavailable: ${e.message}`;
      await new Promise((r) => setTimeout(r, Math.min(5000, 500 * 2 ** attempt)));
    }
  }
}

function applyConfig(cfg) {
  info.config = cfg;
  // the emulated rig's truth model: fixed for the server's life (a restart changes it)
  $("truth-model").textContent = typeof cfg.truth === "string" && cfg.truth ? cfg.truth : "–";
  const cmodes = cfg.controller_modes;
  if (Array.isArray(cmodes) && cmodes.length) setModes(cmodes);
  controls.setGainBounds(cfg.gain_bounds);
  // viser 3-D view: same host as this page, its own port
  const port = cfg.viser_port;
  const panel = $("viser-panel");
  if (typeof port === "number" && port > 0) {
    const url = `${window.location.protocol}//${window.location.hostname}:${port}/`;
    const frame = $("viser-frame");
    if (frame.getAttribute("src") !== url) frame.src = url;
    $("viser-link").href = url;
    panel.hidden = false;
    $("chart-grid").classList.remove("no-viser");
    if (viserShown === null) {
      const want = new URLSearchParams(window.location.search).get("viser");
      const soft = softwareWebGL();
      info.softwareWebGL = soft;
      setViserShown(want === "on" ? true : want === "off" ? false : !soft);
    }
  } else {
    panel.hidden = true;
    $("chart-grid").classList.add("no-viser");
  }
  if (cfg.token_required && !TOKEN) {
    const el = $("connection-status");
    el.title = "this server requires ?token=… in the page URL for commands and the stream";
  }
}

// ---- 3-D view: shown, or paused (display:none: a hidden frame renders nothing) ----
let viserShown = null;
function setViserShown(on) {
  viserShown = on;
  $("viser-frame").classList.toggle("off", !on);
  $("viser-paused").hidden = on;
  const b = $("viser-toggle");
  b.textContent = on ? "pause 3-D" : "show 3-D";
  b.setAttribute("aria-pressed", String(on));
}
$("viser-toggle").addEventListener("click", () => setViserShown(!viserShown));
$("viser-start").addEventListener("click", () => setViserShown(true));

// ---- 3-D view: never narrower than viser's desktop layout ----
// Below 576 CSS px viser switches to its mobile layout, a bottom sheet that opens over the view;
// a narrower panel shows the page at VISER_MIN_WIDTH px, scaled down to fit.
const VISER_MIN_WIDTH = 600;
function fitViserFrame() {
  const frame = $("viser-frame");
  const body = frame.parentElement;
  const w = body.clientWidth, h = body.clientHeight;
  if (!w || !h) return;
  const s = Math.min(1, w / VISER_MIN_WIDTH);
  frame.style.width = `${w / s}px`;
  frame.style.height = `${h / s}px`;
  frame.style.transform = s < 1 ? `scale(${s})` : "";
  frame.dataset.scale = String(+s.toFixed(3));
}
if (typeof ResizeObserver === "function") new ResizeObserver(fitViserFrame).observe($("viser-frame").parentElement);

// ---- 3-D view: maximised over the chart area, or in its grid cell ----
function setViserMaximized(on) {
  $("viser-panel").classList.toggle("maximized", on);
  const b = $("viser-maximize");
  b.setAttribute("aria-pressed", String(on));
  b.textContent = on ? "restore" : "maximise";
}
$("viser-maximize").addEventListener("click", () => setViserMaximized(!$("viser-panel").classList.contains("maximized")));
document.addEventListener("keydown", (ev) => {
  if (ev.key === "Escape" && $("viser-panel").classList.contains("maximized")) setViserMaximized(false);
});

/** The drawn deflection factor of the 3-D view (GET /api/state view). */
function showViewFactor(v) {
  const el = $("viser-exaggeration");
  if (!v || typeof v.exaggeration !== "number" || !Number.isFinite(v.exaggeration)) {
    el.textContent = "–";
    delete el.dataset.auto;
    return;
  }
  const auto = !!v.exaggeration_auto;
  el.textContent = `deflection ×${+v.exaggeration.toFixed(1)} ${auto ? "auto" : "manual"}`;
  el.dataset.auto = String(auto);
  el.dataset.factor = String(v.exaggeration);
}

/** True when WebGL is rendered in software (SwiftShader, llvmpipe, ...): no GPU. */
function softwareWebGL() {
  try {
    const gl = document.createElement("canvas").getContext("webgl");
    if (!gl) return true;
    const ext = gl.getExtension("WEBGL_debug_renderer_info");
    const r = String(ext ? gl.getParameter(ext.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER));
    const lose = gl.getExtension("WEBGL_lose_context");
    if (lose) lose.loseContext();
    return /swiftshader|llvmpipe|softpipe|software|basic render/i.test(r);
  } catch {
    return true;
  }
}

async function loadEndpoints() {
  try {
    const spec = await api("GET", "/openapi.json", undefined, { timeoutMs: 3000 });
    const set = new Set();
    for (const [path, ops] of Object.entries(spec.paths || {})) for (const m of Object.keys(ops)) set.add(`${m.toUpperCase()} ${path}`);
    controls.endpoints = set;
  } catch {
    controls.endpoints = null;
  }
}

async function loadGains() {
  try {
    controls.showGains(await api("GET", "/api/gains"), { force: true });
  } catch {
    /* the state poll fills them in later */
  }
}

$("chart-grid").classList.add("no-viser");
loadConfig();
loadEndpoints();
loadGains();
pollState();
stream.start();
