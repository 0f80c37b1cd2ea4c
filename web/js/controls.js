// Side-panel controls: trajectory launcher, gains, controller switch/mode, actions.
// Every request shows the server's own error message (409/422/500 ...) next to the control.

import { api, fieldErrors } from "./api.js";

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

/** A gain as shown in its box (and so in its slider): at most 4 decimals. */
export function formatGain(v) {
  return String(+Number(v).toFixed(4));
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
  // Bounds and units are the server's (/api/config gain_bounds, from estimator_core.tunables;
  // none here): the dashboard only checks that a field holds a number and shows the server's
  // 422 errors, one per field. A slider always shows its box's value (its range widens to show
  // a value outside the validated box, e.g. one accepted with allow_unstable); until the
  // config has arrived it spans the value alone.
  wireGains() {
    const field = (num, slider) => ({ num, slider, lo: null, hi: null, unit: "", step: slider ? 0.1 : undefined });
    this.gainFields = {
      P: field("gain-p", "gain-p-slider"),
      D: field("gain-d", "gain-d-slider"),
      K: field("gain-k", "gain-k-slider"),
      velocity_error_hz: field("gain-velocity-error-hz"),
      acceleration_hz: field("gain-acceleration-hz"),
      gauge_hz: field("gain-gauge-hz"),
      return_frequency_hz: field("gain-return-frequency-hz"),
    };
    this.gainsInEffect = null; // the last gains the server reported
    for (const [key, f] of Object.entries(this.gainFields)) {
      const num = $(f.num);
      const slider = f.slider ? $(f.slider) : null;
      num.addEventListener("input", () => {
        this.gainsDirty.add(key);
        this.clearFieldError(key);
        this.syncSlider(key);
        this.gainsNote();
      });
      num.addEventListener("keydown", (ev) => {
        if (ev.key === "Enter") this.applyGains();
      });
      if (slider) {
        slider.addEventListener("input", () => {
          const v = Math.round(Number(slider.value) / f.step) * f.step;
          num.value = formatGain(v);
          this.gainsDirty.add(key);
          this.clearFieldError(key);
          this.syncSlider(key);
          this.gainsNote();
        });
        slider.addEventListener("change", () => this.applyGains()); // release of the slider applies
      }
    }
    $("gains-apply").addEventListener("click", () => this.applyGains());
  }

  /** The validated ranges from /api/config gain_bounds ({key: {range: [lo, hi], unit}} or
   * {key: [lo, hi]}): the sliders' ranges and the hints. */
  setGainBounds(bounds) {
    if (!bounds || typeof bounds !== "object") return;
    for (const [key, f] of Object.entries(this.gainFields)) {
      const b = bounds[key];
      const r = Array.isArray(b) ? b : b && Array.isArray(b.range) ? b.range : null;
      if (!r || r.length !== 2 || !r.every((v) => typeof v === "number" && Number.isFinite(v)) || !(r[0] < r[1])) continue;
      [f.lo, f.hi] = r;
      if (b && typeof b.unit === "string") f.unit = b.unit;
      const num = $(f.num);
      num.title = `allowed: [${f.lo}, ${f.hi}] ${f.unit}`.trim();
      const label = document.querySelector(`label[for="${f.num}"]`);
      if (label && f.unit && !label.title) label.title = f.unit; // the unit, from the server
      this.syncSlider(key);
    }
  }

  /** The slider shows exactly its box's value (range widened when the value lies outside). */
  syncSlider(key) {
    const f = this.gainFields[key];
    if (!f || !f.slider) return;
    const num = $(f.num);
    const sl = $(f.slider);
    const raw = (num.value ?? "").trim();
    const v = raw === "" ? NaN : Number(raw);
    const known = f.lo != null && f.hi != null; // the server's range has arrived
    if (!Number.isFinite(v)) {
      if (known) {
        sl.min = String(f.lo);
        sl.max = String(f.hi);
      }
      sl.disabled = true; // nothing to show: the box holds no number
      return;
    }
    sl.disabled = false;
    sl.min = String(known ? Math.min(f.lo, v) : v);
    sl.max = String(known ? Math.max(f.hi, v) : v);
    sl.value = String(v);
    const outside = known && (v < f.lo || v > f.hi);
    sl.classList.toggle("outside", outside);
    sl.title = outside ? `${key} = ${v} lies outside the validated range [${f.lo}, ${f.hi}] ${f.unit}` : "";
  }

  gainsNote() {
    setNote("gains-note", this.gainsDirty.size ? `edited: ${[...this.gainsDirty].join(", ")}` : "");
  }

  showFieldError(key, msg) {
    const f = this.gainFields[key];
    if (!f) return;
    const el = $(`${f.num}-error`);
    if (el) {
      el.textContent = msg || "";
      el.hidden = !msg;
    }
    if (msg && !f.slider) {
      const box = $("gain-corners");
      if (box) box.open = true; // a corner's error must be seen
    }
  }

  /** An edit ends the field's error and its rejection mark. */
  clearFieldError(key) {
    const f = this.gainFields[key];
    if (!f) return;
    $(f.num).classList.remove("rejected", "invalid");
    this.showFieldError(key, "");
  }

  /** Server gains into the form (fields being edited are left alone, unless force). */
  showGains(g, { force = false } = {}) {
    if (!g) return;
    this.gainsInEffect = { ...(this.gainsInEffect || {}), ...g };
    for (const [key, f] of Object.entries(this.gainFields)) {
      if (!(key in g) || g[key] == null || !Number.isFinite(+g[key])) continue;
      if (!force && (this.gainsDirty.has(key) || document.activeElement === $(f.num) || (f.slider && document.activeElement === $(f.slider)))) continue;
      const num = $(f.num);
      num.value = formatGain(+g[key]);
      num.classList.remove("invalid"); // a "rejected" mark stays until the field is edited
      this.syncSlider(key);
    }
    if ("warning" in g) this.showGainsWarning(g.warning);
  }

  /** controller.warning of GET /api/state (gains outside the validated box accepted with
   * allow_unstable); absent or null: nothing shown. */
  showGainsWarning(w) {
    const el = $("gains-warning");
    if (!el) return;
    const text = typeof w === "string" && w.trim() ? w.trim() : "";
    el.textContent = text ? `⚠ ${text}` : "";
    el.hidden = !text;
  }

  allowedText(key) {
    const f = this.gainFields[key];
    return f && f.lo != null && f.hi != null ? ` (allowed: [${f.lo}, ${f.hi}] ${f.unit})` : "";
  }

  async applyGains() {
    showError("gains-error", "");
    const body = {};
    const bad = [];
    for (const key of this.gainsDirty) {
      const f = this.gainFields[key];
      try {
        body[key] = readNum(f.num, key); // a finite number; the bounds are the server's
      } catch (e) {
        if (!(e instanceof InputError)) throw e;
        bad.push(key);
        this.showFieldError(key, `${e.message}${this.allowedText(key)}`);
      }
    }
    if (bad.length) {
      showError("gains-error", `not sent: ${bad.join(", ")} ${bad.length === 1 ? "needs" : "need"} a number (marked below); nothing changed`);
      return;
    }
    if (!Object.keys(body).length) {
      setNote("gains-note", "nothing edited");
      return;
    }
    const btn = $("gains-apply");
    btn.disabled = true;
    let res;
    try {
      res = await api("PUT", "/api/gains", body);
    } catch (e) {
      await this.gainsRejected(body, e);
      return;
    } finally {
      btn.disabled = false;
    }
    for (const key of Object.keys(body)) {
      this.gainsDirty.delete(key);
      this.clearFieldError(key);
    }
    this.showGains(res.gains || res, { force: true });
    setNote("gains-note", "applied", true);
    this.onChange && this.onChange();
  }

  /** A refused PUT /api/gains: each error at its field; a 422 changed nothing, so every field
   * of the request shows the gain in effect again, a rejected one marked until edited. */
  async gainsRejected(body, e) {
    const status = e && e.status ? ` (HTTP ${e.status})` : "";
    if (!e || e.status !== 422) {
      showError("gains-error", `${e && e.message ? e.message : e}${status}`); // input kept
      return;
    }
    const errors = fieldErrors(e.body);
    const byField = {};
    const other = [];
    for (const er of errors) {
      if (er.field in this.gainFields) byField[er.field] = byField[er.field] ? `${byField[er.field]}; ${er.message}` : er.message;
      else other.push(er.field ? `${er.field}: ${er.message}` : er.message);
    }
    const keys = Object.keys(body);
    if (!Object.keys(byField).length && keys.length === 1) byField[keys[0]] = e.message; // the loop's own refusal
    for (const key of keys) this.gainsDirty.delete(key);
    let inEffect = null;
    try {
      inEffect = await api("GET", "/api/gains");
    } catch {
      inEffect = this.gainsInEffect;
    }
    this.showGains(inEffect, { force: true });
    for (const [key, msg] of Object.entries(byField)) {
      $(this.gainFields[key].num).classList.add("rejected");
      this.showFieldError(key, `${key} = ${body[key]} rejected: ${msg}`);
    }
    const n = Object.keys(byField).length;
    let summary = n ? `nothing changed: ${n === 1 ? "1 value was" : `${n} values were`} rejected (marked below); the fields show the gains in effect` : e.message;
    if (other.length && n) summary += `; ${other.join("; ")}`;
    showError("gains-error", `${summary}${status}`);
    this.gainsNote();
  }

  // -- controller ---------------------------------------------------------------------------
  /** The select lists the server's modes and shows the server's mode (nothing before the
   * server's state is known: no stale default). */
  setModes(modes) {
    if (!Array.isArray(modes) || !modes.length) return;
    this.modes = modes.filter((m) => typeof m === "string" && m);
    const sel = $("controller-mode");
    sel.innerHTML = "";
    if (!this.server.mode) {
      const o = document.createElement("option");
      o.value = "";
      o.textContent = "…";
      sel.appendChild(o);
    }
    for (const m of this.modes) {
      const o = document.createElement("option");
      o.value = o.textContent = m;
      sel.appendChild(o);
    }
    this.showSelectedMode();
  }

  /** The select at the server's mode (an unknown mode is added, the placeholder removed). */
  showSelectedMode() {
    const sel = $("controller-mode");
    const mode = this.server.mode;
    if (!mode) {
      sel.disabled = true;
      return;
    }
    for (const o of [...sel.options]) if (o.value === "") o.remove();
    if (![...sel.options].some((o) => o.value === mode)) {
      const o = document.createElement("option");
      o.value = o.textContent = mode;
      sel.appendChild(o);
    }
    if (sel.value !== mode) sel.value = mode;
    sel.disabled = this.controllerPending;
  }

  wireController() {
    const tog = $("controller-toggle");
    const sel = $("controller-mode");
    const send = async (body) => {
      this.controllerPending = true;
      tog.disabled = true;
      sel.disabled = true;
      const res = await guarded(null, "controller-error", () => api("POST", "/api/controller", body));
      this.controllerPending = false;
      tog.disabled = false;
      if (res) {
        this.showController({ enabled: !!res.enabled, mode: res.mode ?? body.mode }, "reply");
      } else {
        // rejected: show the server's state again
        this.showController(this.server, "revert");
      }
      this.onChange && this.onChange();
    };
    // the switch keeps the server's mode (a toggle without a mode uses the current one)
    tog.addEventListener("change", () => send({ enabled: tog.checked }));
    // a mode change is sent at once; "off" switches off
    sel.addEventListener("change", () => {
      if (!sel.value) return;
      send({ enabled: !!this.server.enabled && sel.value !== "off", mode: sel.value });
    });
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
      this.showSelectedMode();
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
