// Side-panel controls: trajectory launcher, gains, controller switch/mode, actions.
// Every request shows the server's own error message (409/422/500 ...) next to the control.

import { api } from "./api.js";

const $ = (id) => document.getElementById(id);

export function showError(id, msg) {
  const el = $(id);
  if (!el) return;
  if (msg) {
    el.textContent = msg;
    el.hidden = false;
  } else {
    el.textContent = "";
    el.hidden = true;
  }
}

function setNote(id, msg, ok = false) {
  const el = $(id);
  if (!el) return;
  el.textContent = msg || "";
  el.classList.toggle("ok", !!ok && !!msg);
}

/** Run a request with the button disabled; errors go to errId (and are re-thrown as null). */
async function guarded(btn, errId, fn) {
  if (btn) btn.disabled = true;
  showError(errId, "");
  try {
    return await fn();
  } catch (e) {
    const status = e && e.status ? ` (HTTP ${e.status})` : "";
    showError(errId, `${e && e.message ? e.message : e}${status}`);
    return null;
  } finally {
    if (btn) btn.disabled = false;
  }
}

// ------------------------------------------------------------------------------- validation

class InputError extends Error {}

/** Read a number input: required (or optional -> null when blank), finite, within [lo, hi]. */
function readNum(id, label, { lo = -Infinity, hi = Infinity, loOpen = false, optional = false } = {}) {
  const el = $(id);
  const raw = (el.value ?? "").trim();
  el.classList.remove("invalid");
  const fail = (msg) => {
    el.classList.add("invalid");
    throw new InputError(`${label}: ${msg}`);
  };
  if (raw === "") {
    if (optional) return null;
    fail("a number is required");
  }
  const v = Number(raw);
  if (!Number.isFinite(v)) fail(`expected a finite number, got "${raw}"`);
  if (loOpen ? v <= lo : v < lo) fail(`must be ${loOpen ? ">" : ">="} ${lo}, got ${v}`);
  if (v > hi) fail(`must be <= ${hi}, got ${v}`);
  return v;
}

const COORD = { lo: -5, hi: 5 }; // metres; anything outside is an obvious typo (the rig is ~1 m)

function readPoint(idx, idy, label, optional = false) {
  const x = readNum(idx, `${label} x`, { ...COORD, optional });
  const y = readNum(idy, `${label} y`, { ...COORD, optional });
  if (x === null && y === null) return null;
  if (x === null || y === null) throw new InputError(`${label}: give both x and y, or leave both blank`);
  return [x, y];
}

function parseWaypoints(text) {
  const el = $("p2p-waypoints");
  el.classList.remove("invalid");
  const parts = text.split(/[;\n]+/).map((s) => s.trim()).filter(Boolean);
  const pts = [];
  for (const p of parts) {
    const xy = p.split(/[,\s]+/).filter(Boolean).map(Number);
    if (xy.length !== 2 || !xy.every(Number.isFinite)) {
      el.classList.add("invalid");
      throw new InputError(`waypoints: "${p}" is not "x,y" with two finite numbers`);
    }
    if (xy.some((v) => v < COORD.lo || v > COORD.hi)) {
      el.classList.add("invalid");
      throw new InputError(`waypoints: "${p}" lies outside ±${COORD.hi} m`);
    }
    pts.push(xy);
  }
  if (pts.length < 2) {
    el.classList.add("invalid");
    throw new InputError('waypoints: give at least two "x,y" points (the first is where the motion starts)');
  }
  if (pts.length > 100) {
    el.classList.add("invalid");
    throw new InputError(`waypoints: at most 100 points, got ${pts.length}`);
  }
  return pts;
}

/** The trajectory spec of the form (throws InputError on obviously bad numbers). */
export function readTrajectorySpec() {
  const type = $("traj-type").value;
  const shaper = $("traj-shaper").value;
  const dur = (id) => readNum(id, "duration", { lo: 0, loOpen: true, hi: 300 });
  let spec;
  if (type === "line") {
    spec = { type, end: readPoint("line-end-x", "line-end-y", "end"), duration: dur("line-duration") };
    const start = readPoint("line-start-x", "line-start-y", "start", true);
    if (start) spec.start = start;
  } else if (type === "circle") {
    spec = {
      type,
      center: readPoint("circle-center-x", "circle-center-y", "center"),
      radius: readNum("circle-radius", "radius", { lo: 0, loOpen: true, hi: 2 }),
      duration: dur("circle-duration"),
    };
    const turns = readNum("circle-turns", "turns", { lo: 0, loOpen: true, hi: 100, optional: true });
    if (turns !== null) spec.turns = turns;
  } else if (type === "p2p") {
    spec = { type, waypoints: parseWaypoints($("p2p-waypoints").value), duration: dur("p2p-duration") };
  } else {
    throw new InputError(`unknown trajectory type "${type}"`);
  }
  const hold = readNum(`${type}-hold`, "hold", { lo: 0, hi: 300, optional: true });
  if (hold !== null) spec.hold = hold;
  spec.shaper = shaper;
  return spec;
}

/** The POST /api/trajectories body: the spec's fields plus the queue/approach flags
 * (server/api_models.py LineRequest | CircleRequest | PointToPointRequest). */
export function trajectoryBody(spec, queue, approach) {
  return { ...spec, queue, approach };
}

function describeSummary(s) {
  if (!s) return "";
  const p = (v) => (Array.isArray(v) ? `(${v.map((x) => Number(x).toFixed(3)).join(", ")})` : "");
  const dur = typeof s.duration_s === "number" ? ` ${s.duration_s.toFixed(2)} s` : "";
  const shaper = s.shaper && s.shaper !== "none" ? ` ${s.shaper}` : "";
  return `${s.type}${s.approach ? " (approach)" : ""} ${p(s.start)} → ${p(s.end)}${dur}${shaper}`;
}

// ----------------------------------------------------------------------------------- wiring

export class Controls {
  constructor() {
    this.gainsDirty = new Set();
    this.controllerPending = false;
    this.server = { enabled: null, mode: null, fault: false };
    this.endpoints = null; // Set of "METHOD path" from OpenAPI, when available
    this.wireTrajectory();
    this.wireGains();
    this.wireController();
    this.wireActions();
  }

  // -- trajectory ---------------------------------------------------------------------------
  wireTrajectory() {
    const sel = $("traj-type");
    const sync = () => {
      for (const fs of document.querySelectorAll(".traj-fields")) fs.hidden = fs.dataset.type !== sel.value;
      showError("trajectory-error", "");
    };
    sel.addEventListener("change", sync);
    sync();
    const btn = $("traj-submit");
    btn.addEventListener("click", async () => {
      setNote("trajectory-result", "");
      let spec;
      try {
        spec = readTrajectorySpec();
      } catch (e) {
        if (e instanceof InputError) {
          showError("trajectory-error", e.message);
          return;
        }
        throw e;
      }
      const body = trajectoryBody(spec, $("traj-queue").checked, $("traj-approach").checked);
      const res = await guarded(btn, "trajectory-error", () => api("POST", "/api/trajectories", body));
      if (res) {
        const s = res.trajectory || res;
        const when = res.start_k != null ? ` k ${res.start_k}…${res.end_k}` : "";
        setNote("trajectory-result", `${res.queued ? "queued" : "started"}: ${describeSummary(s)}${when}`, true);
        this.onChange && this.onChange();
      }
    });
  }

  // -- gains --------------------------------------------------------------------------------
  wireGains() {
    this.gainFields = {
      P: { num: "gain-p", slider: "gain-p-slider", lo: 5, hi: 20 },
      D: { num: "gain-d", slider: "gain-d-slider", lo: 5, hi: 20 },
      K: { num: "gain-k", slider: "gain-k-slider", lo: 0, hi: 20 },
      velocity_error_hz: { num: "gain-velocity-error-hz", lo: 0, hi: 2 },
      acceleration_hz: { num: "gain-acceleration-hz", lo: 0, hi: 2 },
      gauge_hz: { num: "gain-gauge-hz", lo: 0, hi: 2 },
      return_frequency_hz: { num: "gain-return-frequency-hz", lo: 0.05, hi: 5 },
    };
    for (const [key, f] of Object.entries(this.gainFields)) {
      const num = $(f.num);
      const slider = f.slider ? $(f.slider) : null;
      num.addEventListener("input", () => {
        this.gainsDirty.add(key);
        if (slider && num.value !== "" && Number.isFinite(+num.value)) slider.value = num.value;
        this.gainsNote();
      });
      num.addEventListener("keydown", (ev) => {
        if (ev.key === "Enter") this.applyGains();
      });
      if (slider) {
        slider.addEventListener("input", () => {
          num.value = slider.value;
          this.gainsDirty.add(key);
          this.gainsNote();
        });
        slider.addEventListener("change", () => this.applyGains()); // release of the slider applies
      }
    }
    $("gains-apply").addEventListener("click", () => this.applyGains());
  }

  gainsNote() {
    setNote("gains-note", this.gainsDirty.size ? `edited: ${[...this.gainsDirty].join(", ")}` : "");
  }

  /** Server gains into the form (fields being edited are left alone). */
  showGains(g, { force = false } = {}) {
    if (!g) return;
    for (const [key, f] of Object.entries(this.gainFields)) {
      if (!(key in g) || g[key] == null) continue;
      if (!force && (this.gainsDirty.has(key) || document.activeElement === $(f.num) || (f.slider && document.activeElement === $(f.slider)))) continue;
      const v = +g[key];
      $(f.num).value = String(+v.toFixed(4));
      if (f.slider) $(f.slider).value = String(v);
      $(f.num).classList.remove("invalid");
    }
  }

  async applyGains() {
    showError("gains-error", "");
    const body = {};
    try {
      for (const key of this.gainsDirty) {
        const f = this.gainFields[key];
        body[key] = readNum(f.num, key, { lo: f.lo, hi: f.hi });
      }
    } catch (e) {
      if (e instanceof InputError) {
        showError("gains-error", `${e.message} (allowed: P, D in [5, 20]; K in [0, 20]; corners in [0, 2] Hz; return in [0.05, 5] Hz)`);
        return;
      }
      throw e;
    }
    if (!Object.keys(body).length) {
      setNote("gains-note", "nothing edited");
      return;
    }
    const res = await guarded($("gains-apply"), "gains-error", () => api("PUT", "/api/gains", body));
    if (res) {
      this.gainsDirty.clear();
      this.showGains(res.gains || res, { force: true });
      setNote("gains-note", "applied", true);
    }
  }

  // -- controller ---------------------------------------------------------------------------
  /** The select lists the active modes; "off" is the switch's job (the loop treats enabled
   * with mode "off" as switched off). */
  setModes(modes) {
    if (!Array.isArray(modes) || !modes.length) return;
    const active = modes.filter((m) => m !== "off");
    if (!active.length) return;
    const sel = $("controller-mode");
    const cur = sel.value;
    sel.innerHTML = "";
    for (const m of active) {
      const o = document.createElement("option");
      o.value = o.textContent = m;
      sel.appendChild(o);
    }
    if (active.includes(cur)) sel.value = cur;
  }

  wireController() {
    const tog = $("controller-toggle");
    const sel = $("controller-mode");
    const send = async (enabled, mode) => {
      this.controllerPending = true;
      tog.disabled = true;
      sel.disabled = true;
      const body = mode === undefined ? { enabled } : { enabled, mode };
      const res = await guarded(null, "controller-error", () => api("POST", "/api/controller", body));
      this.controllerPending = false;
      tog.disabled = false;
      sel.disabled = false;
      if (res) {
        this.showController({ enabled: !!res.enabled, mode: res.mode ?? mode }, "reply");
      } else {
        // rejected: show the server's state again
        this.showController(this.server, "revert");
      }
      this.onChange && this.onChange();
    };
    // on: with the selected mode; off: the mode stays as it is
    tog.addEventListener("change", () => send(tog.checked, tog.checked ? sel.value : undefined));
    sel.addEventListener("change", () => send(!!this.server.enabled, sel.value));
  }

  /** Controller state from /api/state, the stream or a reply. */
  showController({ enabled, mode, fault, flags }, source) {
    if (enabled !== undefined && enabled !== null) this.server.enabled = !!enabled;
    if (mode) this.server.mode = mode;
    if (fault !== undefined) this.server.fault = !!fault;
    const s = this.server;
    const el = $("controller-state");
    const parts = [s.enabled ? "ON" : "OFF"];
    if (s.mode) parts.push(s.mode);
    if (s.fault) parts.push("FAULT latched");
    if (flags) parts.push(`flags ${flags}`);
    el.textContent = parts.join(" · ");
    el.dataset.enabled = String(!!s.enabled);
    el.dataset.mode = s.mode || "";
    el.dataset.fault = String(!!s.fault);
    el.dataset.source = source || "";
    if (!this.controllerPending) {
      $("controller-toggle").checked = !!s.enabled;
      const sel = $("controller-mode");
      // an "off" mode leaves the select at the mode the switch will use
      if (s.mode && s.mode !== "off" && document.activeElement !== sel && [...sel.options].some((o) => o.value === s.mode)) sel.value = s.mode;
    }
    $("clear-fault").hidden = !(s.fault && this.hasEndpoint("POST", "/api/fault/clear"));
  }

  hasEndpoint(method, path) {
    return !!this.endpoints && this.endpoints.has(`${method} ${path}`);
  }

  // -- actions ------------------------------------------------------------------------------
  wireActions() {
    const act = (id, path, label, body = {}) => {
      const btn = $(id);
      btn.addEventListener("click", async () => {
        setNote("action-result", "");
        const res = await guarded(btn, "action-error", () => api("POST", path, body));
        if (res !== null) {
          setNote("action-result", `${label}: ${summarise(res)}`, true);
          this.onChange && this.onChange();
        }
      });
    };
    act("stop-button", "/api/stop", "stop");
    act("home-button", "/api/home", "home");
    act("estimator-reset", "/api/estimator/reset", "estimator reset");
    act("clear-fault", "/api/fault/clear", "clear fault");
  }

  /** Running trajectory and queue from /api/state. */
  showTrajectoryState(st) {
    const lines = [];
    if (st.trajectory) lines.push(`running: ${describeSummary(st.trajectory)}`);
    if (Array.isArray(st.queue) && st.queue.length) st.queue.forEach((q, i) => lines.push(`queued ${i + 1}: ${describeSummary(q)}`));
    if (!lines.length && Array.isArray(st.commanded_pose)) lines.push(`at rest, commanded (${st.commanded_pose.map((v) => (+v).toFixed(3)).join(", ")})`);
    $("trajectory-state").textContent = lines.join("\n");
  }
}

function summarise(res) {
  if (res == null || typeof res !== "object") return "ok";
  const r = res.result && typeof res.result === "object" ? res.result : res;
  const bits = [];
  for (const [k, v] of Object.entries(r)) {
    if (v == null || typeof v === "object") continue;
    bits.push(`${k} ${v}`);
    if (bits.length >= 4) break;
  }
  return bits.join(", ") || "ok";
}
