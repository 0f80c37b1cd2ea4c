// The live charts (uPlot). The Dashboard owns the sample ring, the preallocated draw buffers
// and the charts; render() is called once per animation frame by main.js.
//
// Data flow: frames -> SampleRing (all samples of the longest window) -> on new data, the newest
// window is copied (every s-th sample, s a power of two aligned to the absolute ring index, so
// the picked samples do not shimmer as the window slides) into fixed draw buffers -> uPlot.
// Pausing stops the copy: the charts keep drawing the frozen draw buffers (zoom works on them)
// while the ring keeps buffering.
//
// Missing data is drawn as a hole, never as a line across it: ingest() stores a break row in
// the ring wherever the time between consecutive samples jumps by more than BREAK_PERIODS
// sample periods (the server skipped this client ahead, a reconnect, a hole inside a frame;
// SIGNALLED_BREAK_PERIODS after a gap notice or a frame with gap > 0), the decimation never
// lets a bucket span a break row, and the break becomes null in the arrays uPlot draws
// (its linear paths leave a gap only at null: a NaN is merely skipped by the canvas' lineTo,
// which joins its neighbours) and NaN in the x-y path (xyPath breaks at non-finite points).

import uPlot from "../node_modules/uplot/dist/uPlot.esm.js";
import { SampleRing, lowerBound } from "./ring.js";

export const MAX_DRAW_POINTS = 4096; // per series and chart
export const MAX_WINDOW_S = 60;
const WINDOW_MARGIN_S = 0.5; // extra history copied so the smooth clock never shows a ragged edge
const MAX_RING_SAMPLES = 125000; // per channel; caps memory at ~2 MB per channel
export const NIS_BOUNDS = [0.00098, 5.02]; // 95 % of chi^2(1): one scalar (1-gauge) innovation
const NIS_FLOOR = 1e-6;
export const BREAK_PERIODS = 2.5; // a time step longer than this many sample periods is a hole
const SIGNALLED_BREAK_PERIODS = 1.5; // ... after a gap notice / a frame with gap > 0
const XY_POINTS = 2048; // points per x-y path

// Which channels the charts draw, their legend labels, units, display scaling and types come
// from the channel table of the WebSocket hello (server/channels.py, docs/telemetry.md), never
// from a list here; what stays here is the look (colours, dashes) by series role and the layout.
// One series is the dashboard's own: nis_fmean, the per-frame mean NIS.
const NIS_FMEAN = "nis_fmean";

/**
 * The channel sets of a hello's channel table: `stored` (what the sample ring keeps: t, the
 * charted channels, the int/code channels), `state` (decimated by first/last value: ints and
 * codes), `charts` (chart -> its rows in legend order) and `byName`.
 */
export function chartChannels(table) {
  const rows = Array.isArray(table) ? table.filter((r) => r && typeof r.name === "string") : [];
  const byName = Object.fromEntries(rows.map((r) => [r.name, r]));
  const charts = Object.create(null);
  for (const r of rows) if (r.chart) (charts[r.chart] ||= []).push(r);
  const isState = (r) => r.type === "int" || r.type === "code";
  const stored = ["t", ...new Set([...rows.filter((r) => r.chart || isState(r)).map((r) => r.name).filter((n) => n !== "t"), NIS_FMEAN])];
  const state = new Set(rows.filter(isState).map((r) => r.name));
  return { stored, state, charts, byName };
}

const C = {
  des: "#6b7280", est: "#2563eb", tru: "#ea580c",
  g1: "#2563eb", g2: "#059669", g3: "#9333ea",
  s1: "#0f766e", s2: "#b45309",
  grid: "rgba(0,0,0,0.07)", axis: "#4b5563",
};
// shading of the tracking-error chart by controller mode code (CONTROLLER_MODES order)
const MODE_SHADE = ["rgba(107,114,128,0.10)", "rgba(37,99,235,0.12)", "rgba(5,150,105,0.13)", "rgba(147,51,234,0.12)"];
const FAULT_SHADE = "rgba(220,38,38,0.16)";

const fmt = (digits, mult = 1) => (u, v) => (v == null || !Number.isFinite(v) ? "–" : (v * mult).toFixed(digits));
const ticks = (mult, digits) => (u, splits) => splits.map((v) => (v == null ? "" : trimNum(v * mult, digits)));

function trimNum(v, digits) {
  const s = v.toFixed(digits);
  return s.includes(".") ? s.replace(/\.?0+$/, "") : s;
}

// auto y range that survives all-NaN data and flat lines
function yRange(minSpan, { zero = false } = {}) {
  return (u, min, max) => {
    if (min == null || max == null || !Number.isFinite(min) || !Number.isFinite(max)) return zero ? [0, minSpan] : [-minSpan / 2, minSpan / 2];
    if (zero) min = Math.min(0, min);
    const span = Math.max(max - min, minSpan);
    const mid = (max + min) / 2;
    let lo = max - min < minSpan ? mid - span / 2 : min - 0.06 * span;
    let hi = max - min < minSpan ? mid + span / 2 : max + 0.06 * span;
    if (zero) lo = Math.max(lo, 0) === 0 && min >= 0 ? 0 : lo;
    return [lo, hi];
  };
}

const passRange = (u, min, max) => (min == null || max == null ? [0, 1] : [min, max]);

function axis(opts = {}) {
  return {
    stroke: C.axis,
    grid: { stroke: C.grid, width: 1 },
    ticks: { stroke: C.grid, width: 1, size: 4 },
    font: "11px system-ui, sans-serif",
    labelFont: "11px system-ui, sans-serif",
    size: 44,
    gap: 3,
    ...opts,
  };
}

// ------------------------------------------------------------------------------- chart specs

/** Value formatter of a table row: SI value x display.scale with display.digits decimals. */
function rowFmt(r) {
  const d = r.display || {};
  return fmt(Number.isInteger(d.digits) ? d.digits : 4, typeof d.scale === "number" ? d.scale : 1);
}

/** Axis label of the rows' display unit ("mm", "1/m", ...), behind a name. */
function unitOf(rows, fallback = "") {
  const r = rows.find((x) => x.display);
  return r ? r.display.unit : fallback;
}

function scaleOf(rows) {
  const r = rows.find((x) => x.display);
  return r && typeof r.display.scale === "number" ? r.display.scale : 1;
}

/** Time-chart definitions from the channel table (chartChannels): series read draw buffers by channel name. */
function timeSpecs(sets) {
  // width 1 everywhere: hairlines are several times cheaper to rasterise than wider strokes
  // (software canvas), which is what keeps 5 charts at the display rate
  const line = (r, stroke, extra = {}) => ({ label: r.label, ch: r.name, stroke, width: 1, value: rowFmt(r), ...extra });
  const rows = (chart) => sets.charts[chart] || [];
  // the look of a series by its role (and gauge / drive number)
  const errLook = { est: [C.est], true: [C.tru], est_error: ["#6b7280", { dash: [3, 3] }] };
  const gaugeLook = (r) => {
    const col = C[`g${r.index}`] || C.g1;
    return r.role === "meas" ? [col + "55"] : r.role === "true" ? [col, { dash: [4, 3] }] : [col];
  };
  const driveLook = (r) => {
    const col = C[`s${r.index}`] || C.s1;
    if (r.role === "est") return [col, { dash: [4, 3], show: false }];
    if (r.role === "corr") return [col, { scale: "corr", dash: [2, 2] }];
    return [col];
  };
  const look = (r, f) => {
    const [stroke, extra] = f(r);
    return line(r, stroke, extra);
  };
  const err = rows("error"), drv = rows("drives");
  const pos = drv.filter((r) => r.role !== "corr"), corr = drv.filter((r) => r.role === "corr");
  const nis = rows("nis");
  const errScale = scaleOf(err), corrScale = scaleOf(corr);
  return [
    {
      id: "chart-error",
      series: err.map((r) => look(r, (x) => errLook[x.role] || [C.des])),
      scales: { y: { range: yRange(1e-4, { zero: true }) } },
      axes: [axis({ label: unitOf(err), labelSize: 12, values: ticks(errScale, 3) })],
      shadeController: true,
    },
    {
      id: "chart-curvature",
      series: rows("curvature").map((r) => look(r, gaugeLook)),
      scales: { y: { range: yRange(1e-3) } },
      axes: [axis({ label: `κ  ${unitOf(rows("curvature"))}`, labelSize: 12, values: ticks(scaleOf(rows("curvature")), 4) })],
    },
    {
      id: "chart-drives",
      series: drv.map((r) => look(r, driveLook)),
      scales: { y: { range: yRange(1e-3) }, corr: { range: yRange(2e-5) } },
      axes: [
        axis({ label: `position  ${unitOf(pos)}`, labelSize: 12, values: ticks(scaleOf(pos), 3) }),
        axis({ scale: "corr", side: 1, grid: { show: false }, label: `correction  ${unitOf(corr)}`, labelSize: 12, values: ticks(corrScale, 3) }),
      ],
    },
    {
      id: "chart-nis",
      series: [
        ...nis.map((r) => line(r, "rgba(37,99,235,0.3)")),
        // the dashboard's own series: the mean of each frame's finite NIS values
        { label: `${nis.length ? nis[0].label : "NIS"} frame mean`, ch: NIS_FMEAN, stroke: "#1e3a8a", width: 1, value: fmt(4) },
      ],
      scales: {
        y: {
          distr: 3,
          log: 10,
          // uPlot draws values <= 0 (and NaN, which fails "> 0") at a tenth of the axis
          // minimum; NaN (no gauge accepted in that frame) must leave a hole, not a spike
          clamp: (u, val, min) => (Number.isNaN(val) ? NaN : min / 10),
          range: (u, min, max) => {
            let lo = Math.min(1e-4, min ?? 1e-4), hi = Math.max(20, max ?? 20);
            lo = 10 ** Math.floor(Math.log10(Math.max(lo, NIS_FLOOR)));
            hi = 10 ** Math.ceil(Math.log10(hi));
            return [lo, hi];
          },
        },
      },
      axes: [axis({ label: nis.length ? nis[0].label : "NIS", labelSize: 12, values: (u, s) => s.map((v) => (v == null ? "" : logTick(v))) })],
      nisBounds: true,
    },
  ];
}

function logTick(v) {
  const e = Math.round(Math.log10(v));
  if (Math.abs(Math.log10(v) - e) > 1e-6) return "";
  return e >= 0 && e <= 2 ? String(10 ** e) : `1e${e}`;
}

// ----------------------------------------------------------------------------------- Dashboard

export class Dashboard {
  /**
   * @param {object} els {xy, error, curvature, drives, nis} chart containers (".chart-body")
   * @param {object} hooks {onUserZoom()} called when a drag-zoom asks to freeze the view
   */
  constructor(els, hooks = {}) {
    this.els = els;
    this.hooks = hooks;
    this.ring = null;
    this.rate = null; // samples per second in the ring
    this.windowS = 10;
    this.paused = false;
    this.dirty = false; // new samples since the last copy into the draw buffers
    this.forceDraw = true;
    this.lastT = NaN;
    this.lastK1 = null; // k1 of the previous data frame
    this.pendingGap = false; // a gap notice or a reconnect came since the last data frame
    this.lastArrive = 0;
    this.simRate = 1; // sim seconds per wall second, smoothed
    this.frameGap = 50; // ms between data frames, smoothed
    this.tp = NaN; // the smooth display clock (sim time at the right edge)
    this.prevNow = 0;
    this.drawN = 0;
    this.sets = null; // chartChannels(the hello's channel table); the charts are built from it
    this.tableKey = null;
    this.buf = Object.create(null);
    this.nisIn = new Float64Array(MAX_DRAW_POINTS >> 1); // per bucket: NIS samples inside the bounds
    this.nisCnt = new Float64Array(MAX_DRAW_POINTS >> 1); // per bucket: finite NIS samples
    this.dec = null; // what the draw buffers hold (see copyWindow)
    this.breakSlots = []; // draw-buffer indices of the breaks (null in plotData)
    this.drawVersion = 0; // +1 per copy into the draw buffers
    this.plotCache = Object.create(null); // channel -> {v, a}: plotData's arrays with nulls
    this.stats = { nisInside: NaN, nisCount: 0, stride: 1, points: 0, breaks: 0 };
    this.charts = [];
    this.timeCharts = [];
    this.xy = null;
  }

  /**
   * The hello's channel table (server/channels.py): builds the charts and legends from it on
   * the first hello (later hellos with the same table change nothing; a different table
   * rebuilds the charts and starts the ring over).
   */
  setChannelTable(table) {
    const key = JSON.stringify(table);
    if (key === this.tableKey) return;
    this.tableKey = key;
    this.sets = chartChannels(table);
    this.buf = Object.create(null);
    for (const ch of this.sets.stored) this.buf[ch] = new Float64Array(MAX_DRAW_POINTS);
    for (const u of this.charts) u.destroy();
    this.charts = [];
    this.timeCharts = [];
    this.xyBuf = null;
    this.xyIdx = null;
    this.dec = null;
    this.plotCache = Object.create(null);
    if (this.ring) {
      const rate = this.rate;
      this.ring = null;
      this.ensureRing(rate);
    }
    this.build();
  }

  // -- data in ---------------------------------------------------------------------------------

  /** Allocate the ring for a sample rate (idempotent for the same rate). */
  ensureRing(rate) {
    if (!this.sets) return; // no channel table yet (the hello brings it)
    if (this.ring && this.rate && Math.abs(rate - this.rate) / this.rate < 0.01) return;
    this.rate = rate;
    const cap = Math.min(MAX_RING_SAMPLES, Math.ceil(rate * (MAX_WINDOW_S + 2 * WINDOW_MARGIN_S)) + 64);
    this.ring = new SampleRing(this.sets.stored, cap);
    this.tp = NaN;
  }

  /** Longest window the ring can hold at the current rate. */
  get maxWindowS() {
    return this.ring ? Math.min(MAX_WINDOW_S, this.ring.cap / this.rate - 2 * WINDOW_MARGIN_S) : MAX_WINDOW_S;
  }

  /**
   * The stream skipped ahead (a gap notice) or reconnected: the next frame does not continue
   * the stored samples, so a hole before it is a break even if the time jump is short.
   */
  noteGap() {
    this.pendingGap = true;
  }

  /** Append one parsed data frame; returns the number of samples stored. */
  ingest(frame) {
    const cols = frame.columns;
    const n = frame.n;
    const t = cols.t;
    if (!n || !t) return 0;
    if (!this.sets) return 0; // no channel table yet
    if (!this.ring) {
      let rate = frame.rate;
      if (!rate && n > 1 && t[n - 1] > t[0]) rate = (n - 1) / (t[n - 1] - t[0]);
      if (!rate) return 0; // wait for a frame that tells the rate
      this.ensureRing(rate);
    }
    // the loop restarted (time went backwards): start over
    if (Number.isFinite(this.lastT) && t[0] < this.lastT - 1e-9) {
      this.ring.clear();
      this.tp = NaN;
    }
    // per-frame mean NIS (finite values only)
    let s = 0, m = 0;
    const nis = cols.nis;
    if (nis) for (let i = 0; i < n; i++) { const v = nis[i]; if (v === v) { s += v; m++; } }
    const derived = { nis_fmean: m ? s / m : NaN };
    // holes: wherever consecutive samples (the newest stored one, then the frame's) are more
    // than BREAK_PERIODS sample periods apart, a break row goes in between; whatever the
    // server said, or did not say, about the skip
    const signalled = this.pendingGap || frame.gap > 0 ||
      (frame.k0 != null && this.lastK1 != null && frame.k0 !== this.lastK1);
    this.pendingGap = false;
    if (frame.k1 != null) this.lastK1 = frame.k1;
    const period = 1 / this.rate;
    const maxStep = (signalled ? SIGNALLED_BREAK_PERIODS : BREAK_PERIODS) * period;
    let prev = this.ring.size ? this.ring.last("t") : NaN;
    let from = 0, broke = false;
    for (let i = 0; i < n; i++) {
      const ti = t[i];
      if (ti - prev > maxStep) { // false for NaN
        this.ring.push(cols, i - from, derived, from);
        this.ring.pushBreak({ t: prev + Math.min(period, (ti - prev) / 2) });
        this.stats.breaks++;
        from = i;
        broke = true;
      }
      prev = ti;
    }
    this.ring.push(cols, n - from, derived, from);

    const now = performance.now();
    const tNew = t[n - 1];
    if (this.lastArrive && Number.isFinite(this.lastT) && !broke) {
      const dw = now - this.lastArrive;
      if (dw > 1 && dw < 2000) {
        this.frameGap += 0.1 * (dw - this.frameGap);
        const r = (tNew - this.lastT) / (dw / 1000);
        if (Number.isFinite(r) && r >= 0) this.simRate += 0.1 * (Math.min(r, 20) - this.simRate);
      }
    }
    this.lastT = tNew;
    this.lastArrive = now;
    this.dirty = true;
    return n;
  }

  setWindow(seconds) {
    this.windowS = Math.max(0.5, Math.min(seconds, this.maxWindowS));
    this.dirty = true;
    this.forceDraw = true;
  }

  setPaused(p) {
    if (this.paused === p) return;
    this.paused = p;
    if (!p) {
      this.dirty = true;
      this.forceDraw = true;
    }
  }

  // -- rendering -------------------------------------------------------------------------------

  /** Advance the display clock; returns true when something was drawn. */
  render(now) {
    const dtw = this.prevNow ? Math.min(100, now - this.prevNow) : 0;
    this.prevNow = now;
    if (this.paused || !this.ring || !this.xy || this.ring.size === 0) return false;

    // smooth clock: runs at the measured sim rate, trails the newest sample by ~1.5 frame
    // intervals, never passes it; snaps when far off (start, reconnect, window change)
    const lag = Math.min(0.3, (1.5 * this.frameGap) / 1000) * this.simRate;
    const target = this.lastT - lag;
    if (!Number.isFinite(this.tp) || Math.abs(this.tp - target) > 0.5 + lag) this.tp = target;
    else this.tp += this.simRate * (dtw / 1000) + 0.05 * (target - this.tp);
    if (this.tp > this.lastT) this.tp = this.lastT;
    const moved = this.tp !== this.drawnTp;
    if (!moved && !this.dirty && !this.forceDraw) return false;

    if (this.dirty) this.copyWindow();
    const xMin = this.tp - this.windowS, xMax = this.tp;
    for (const u of this.timeCharts) {
      u.batch(() => {
        if (this.dirty || this.forceDraw) u.setData(u._flexData(), false);
        u.setScale("x", { min: xMin, max: xMax });
      });
    }
    if (this.dirty || this.forceDraw) this.drawXY(xMin, xMax);
    this.dirty = false;
    this.forceDraw = false;
    this.drawnTp = this.tp;
    return true;
  }

  /**
   * Copy the newest window (plus margin) from the ring into the draw buffers. Up to about two
   * samples per pixel the samples are copied as they are; beyond, each bucket of s samples (s a
   * power of two; bucket b holds the absolute ring indices [b*s, (b+1)*s)) becomes two points,
   * its min and its max in their time order, so spikes and the noise envelope survive (state
   * channels keep the bucket's first and last value). Buckets are aligned to the absolute
   * index, so they do not shimmer as the window slides, and a full bucket never changes: the
   * next copy shifts the computed ones and only computes the new ones (cost per frame ~ the
   * new samples, not the window).
   *
   * A bucket that holds a break row (see ingest) is not min/max'ed across it: its two points
   * are the break (NaN; null in plotData) and the sample next to it on the side with more of
   * the bucket's samples, in time order, so no point or line joins the two sides.
   */
  copyWindow() {
    const ring = this.ring;
    const size = ring.size;
    const tv = ring.view("t", size);
    const brk = ring.breakIndices(size); // view indices of the break rows
    const slots = (this.breakSlots = []);
    const i0 = lowerBound(tv, this.lastT - this.windowS - WINDOW_MARGIN_S - 0.1);
    const n = size - i0;
    const maxBuckets = Math.min(MAX_DRAW_POINTS >> 1, Math.max(256, this.plotWidth()));
    let stride = 1;
    while (n / stride > (stride === 1 ? 2 * maxBuckets : maxBuckets)) stride *= 2;
    const tWin = this.lastT - this.windowS;
    if (stride === 1) {
      for (const ch of this.sets.stored) {
        const src = ring.view(ch, size);
        const dst = this.buf[ch];
        for (let i = i0, j = 0; i < size; i++, j++) dst[j] = src[i];
      }
      for (const r of brk) if (r >= i0) slots.push(r - i0);
      this.finishCopy(n, 1);
      const nis = ring.view("nis", size);
      let inside = 0, cnt = 0;
      for (let i = lowerBound(tv, tWin); i < size; i++) {
        const v = nis[i];
        if (v === v) {
          cnt++;
          if (v >= NIS_BOUNDS[0] && v <= NIS_BOUNDS[1]) inside++;
        }
      }
      this.setNisInside(inside, cnt);
      this.dec = null;
      return;
    }
    const abs0 = ring.count - size; // absolute index of view element 0
    const absEnd = ring.count;
    const lastB = Math.floor((absEnd - 1) / stride);
    let firstB = Math.floor((abs0 + i0) / stride);
    if (lastB - firstB + 1 > MAX_DRAW_POINTS >> 1) firstB = lastB - (MAX_DRAW_POINTS >> 1) + 1;
    const nb = lastB - firstB + 1;
    const full = (b, lo, hi) => b * stride >= lo && (b + 1) * stride <= hi;
    // buckets [q0, q1) can be taken over from the previous copy
    let q0 = 0, q1 = 0;
    const prev = this.dec;
    if (prev && prev.stride === stride && prev.ring === ring && prev.epoch === ring.epoch && firstB >= prev.firstB) {
      const off = firstB - prev.firstB;
      const keep = Math.max(0, prev.nb - off);
      if (keep > 0) {
        for (const ch of this.sets.stored) this.buf[ch].copyWithin(0, 2 * off, 2 * prev.nb);
        this.nisIn.copyWithin(0, off, prev.nb);
        this.nisCnt.copyWithin(0, off, prev.nb);
        q0 = 0;
        while (q0 < keep && !(full(firstB + q0, abs0, absEnd) && full(firstB + q0, prev.abs0, prev.absEnd))) q0++;
        q1 = q0;
        while (q1 < keep && full(firstB + q1, abs0, absEnd) && full(firstB + q1, prev.abs0, prev.absEnd)) q1++;
      }
    }
    // view index range [a, e) of bucket q
    const range = (q) => {
      const b = firstB + q;
      return [Math.max(b * stride, abs0) - abs0, Math.min((b + 1) * stride, absEnd) - abs0];
    };
    // a bucket with break rows: the view indices its two points are taken from (null when none)
    const split = (a, e) => {
      let k = lowerBound(brk, a);
      if (k >= brk.length || brk[k] >= e) return null;
      const r1 = brk[k];
      while (k + 1 < brk.length && brk[k + 1] < e) k++;
      const r2 = brk[k];
      const before = r1 - a, after = e - 1 - r2;
      if (before === 0 && after === 0) return [r1, r2]; // only break rows
      return before >= after ? [r1 - 1, r1] : [r2, r2 + 1];
    };
    const todo = [];
    const splits = [];
    for (let q = 0; q < nb; q++) {
      if (q < q0 || q >= q1) {
        todo.push(q);
        const [a, e] = range(q);
        splits.push(brk.length ? split(a, e) : null);
      }
    }
    // break slots of all buckets (kept or recomputed): the buckets that hold a break row
    for (let k = 0; k < brk.length; k++) {
      const q = Math.floor((abs0 + brk[k]) / stride) - firstB;
      if (q < 0 || q >= nb || (k > 0 && Math.floor((abs0 + brk[k - 1]) / stride) - firstB === q)) continue;
      const [a, e] = range(q);
      const [s0, s1] = split(a, e);
      if (brk.includes(s0)) slots.push(2 * q);
      if (brk.includes(s1)) slots.push(2 * q + 1);
    }
    const tb = this.buf.t;
    for (let w = 0; w < todo.length; w++) {
      const q = todo[w], sp = splits[w];
      const [a, e] = range(q);
      tb[2 * q] = tv[sp ? sp[0] : a];
      tb[2 * q + 1] = tv[sp ? sp[1] : (a + e - 1) >> 1];
    }
    for (const ch of this.sets.stored) {
      if (ch === "t") continue;
      const src = ring.view(ch, size);
      const dst = this.buf[ch];
      const state = this.sets.state.has(ch);
      for (let w = 0; w < todo.length; w++) {
        const q = todo[w], sp = splits[w];
        const [a, e] = range(q);
        if (sp) {
          // break rows are NaN in every channel but t
          dst[2 * q] = src[sp[0]];
          dst[2 * q + 1] = src[sp[1]];
          continue;
        }
        if (state) {
          dst[2 * q] = src[a];
          dst[2 * q + 1] = src[e - 1];
          continue;
        }
        let lo = Infinity, hi = -Infinity, ilo = -1, ihi = -1;
        for (let i = a; i < e; i++) {
          const v = src[i];
          if (v < lo) { lo = v; ilo = i; }
          if (v > hi) { hi = v; ihi = i; }
        }
        if (ilo < 0) {
          dst[2 * q] = dst[2 * q + 1] = NaN;
        } else if (ilo <= ihi) {
          dst[2 * q] = lo;
          dst[2 * q + 1] = hi;
        } else {
          dst[2 * q] = hi;
          dst[2 * q + 1] = lo;
        }
      }
    }
    // NIS inside the chi^2(1) bounds, per bucket
    const nis = ring.view("nis", size);
    for (const q of todo) {
      const [a, e] = range(q);
      let inside = 0, cnt = 0;
      for (let i = a; i < e; i++) {
        const v = nis[i];
        if (v === v) {
          cnt++;
          if (v >= NIS_BOUNDS[0] && v <= NIS_BOUNDS[1]) inside++;
        }
      }
      this.nisIn[q] = inside;
      this.nisCnt[q] = cnt;
    }
    let inside = 0, cnt = 0;
    for (let q = 0; q < nb; q++) {
      if (tb[2 * q] < tWin) continue; // buckets inside the window
      inside += this.nisIn[q];
      cnt += this.nisCnt[q];
    }
    this.setNisInside(inside, cnt);
    this.dec = { stride, ring, epoch: ring.epoch, firstB, nb, abs0, absEnd };
    this.stats.recomputed = todo.length;
    this.finishCopy(2 * nb, stride);
  }

  finishCopy(m, stride) {
    // log axis: clamp non-positive NIS
    for (const ch of ["nis", "nis_fmean"]) {
      const b = this.buf[ch];
      for (let j = 0; j < m; j++) if (b[j] < NIS_FLOOR) b[j] = NIS_FLOOR;
    }
    this.drawN = m;
    this.drawVersion++;
    this.stats.stride = stride;
    this.stats.points = m;
  }

  /**
   * What uPlot draws for a channel: its draw buffer, with null at the break slots. uPlot's
   * line paths leave a hole (clip) only at null; a NaN point is skipped by the canvas' lineTo,
   * so its neighbours get joined (spanGaps is off, so a null is never bridged either). Without
   * breaks in view this is the typed buffer itself (no copy); with, a plain array rebuilt once
   * per copy.
   */
  plotData(ch) {
    const n = this.drawN;
    const b = this.buf[ch];
    if (ch === "t" || !this.breakSlots.length) return b.subarray(0, n);
    let c = this.plotCache[ch];
    if (!c) c = this.plotCache[ch] = { v: -1, a: [] };
    if (c.v !== this.drawVersion) {
      const a = c.a;
      a.length = n;
      for (let j = 0; j < n; j++) a[j] = b[j];
      for (const j of this.breakSlots) if (j < n) a[j] = null;
      c.v = this.drawVersion;
    }
    return c.a;
  }

  setNisInside(inside, cnt) {
    this.stats.nisInside = cnt ? inside / cnt : NaN;
    this.stats.nisCount = cnt;
  }

  /** Widest plot area of the time charts in CSS pixels. */
  plotWidth() {
    let w = 0;
    for (const u of this.timeCharts) w = Math.max(w, u.bbox.width / uPlot.pxRatio);
    return Math.ceil(w);
  }

  /**
   * The x-y path of the window into xyBuf: every s-th sample (pairs kept together, aligned
   * stride), with a NaN point wherever a break row lies between two picked samples (xyPath
   * lifts the pen there). Returns the number of points.
   */
  xyWindow(xMax) {
    const ring = this.ring;
    const size = ring.size;
    const tv = ring.view("t", size);
    const i0 = lowerBound(tv, xMax - this.windowS);
    const n = size - i0;
    let stride = 1;
    while (n / stride > XY_POINTS) stride *= 2;
    const abs0 = ring.count - size;
    const first = i0 + ((stride - ((abs0 + i0) % stride)) % stride);
    const brk = ring.breakIndices(size);
    const need = XY_POINTS + 2 + brk.length;
    if (!this.xyIdx || this.xyIdx.length < need) {
      const cap = Math.max(need, XY_POINTS + 64);
      this.xyIdx = new Int32Array(cap);
      this.xyBuf = Object.fromEntries((this.sets.charts.xy || []).map((r) => [r.name, new Float64Array(cap)]));
    }
    // view indices of the points, -1 = a break
    const idx = this.xyIdx;
    let m = 0, kb = lowerBound(brk, first), last = -1;
    const add = (i) => {
      let isBreak = false;
      if (kb < brk.length && brk[kb] <= i) {
        if (last >= 0) idx[m++] = -1; // one NaN point for the break(s) since the last point
        while (kb < brk.length && brk[kb] <= i) isBreak = brk[kb++] === i;
      }
      if (!isBreak) idx[m++] = i;
      last = i;
    };
    for (let i = first; i < size; i += stride) add(i);
    if (size > 0 && last !== size - 1) add(size - 1); // the newest point ends the path
    for (const { name: ch } of this.sets.charts.xy || []) {
      const src = ring.view(ch, size);
      const dst = this.xyBuf[ch];
      for (let j = 0; j < m; j++) dst[j] = idx[j] < 0 ? NaN : src[idx[j]];
    }
    return m;
  }

  /** Draw the x-y chart (xyWindow's points). */
  drawXY(xMin, xMax) {
    const u = this.xy;
    const m = this.xyWindow(xMax);
    const xyb = this.xyBuf;
    const sl = (ch) => xyb[ch].subarray(0, m);
    const data = [null, ...this.xyPairs.map(([x, y]) => [sl(x.name), sl(y.name)])];
    this.xyData = data;
    u.batch(() => {
      u.setData(data, false);
      this.fitXY();
    });
  }

  /** Equal-aspect x/y ranges around the path (at least 4 cm across). */
  fitXY() {
    const u = this.xy;
    const data = this.xyData;
    if (!u || !data) return;
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    for (let s = 1; s < data.length; s++) {
      if (!u.series[s].show) continue;
      const [xs, ys] = data[s];
      for (let i = 0; i < xs.length; i++) {
        const x = xs[i], y = ys[i];
        if (x === x && y === y) {
          if (x < x0) x0 = x; if (x > x1) x1 = x;
          if (y < y0) y0 = y; if (y > y1) y1 = y;
        }
      }
    }
    if (!(x1 >= x0)) { x0 = 0.35; x1 = 0.45; y0 = 0.75; y1 = 0.85; }
    const minSpan = 0.04;
    let cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
    let sx = Math.max(minSpan, (x1 - x0) * 1.15), sy = Math.max(minSpan, (y1 - y0) * 1.15);
    const w = u.bbox.width || 1, h = u.bbox.height || 1;
    // metres per pixel equal on both axes
    if (sx / w > sy / h) sy = (sx * h) / w;
    else sx = (sy * w) / h;
    u.setScale("x", { min: cx - sx / 2, max: cx + sx / 2 });
    u.setScale("y", { min: cy - sy / 2, max: cy + sy / 2 });
  }

  /** Back to the full (frozen or live) view of every chart. */
  resetZoom() {
    if (this.paused) {
      const xMax = this.drawnTp, xMin = xMax - this.windowS;
      for (const u of this.timeCharts) u.setScale("x", { min: xMin, max: xMax });
      this.fitXY();
    } else {
      this.forceDraw = true;
    }
  }

  // -- construction ----------------------------------------------------------------------------

  build() {
    const specs = timeSpecs(this.sets);
    const keys = { "chart-error": "error", "chart-curvature": "curvature", "chart-drives": "drives", "chart-nis": "nis" };
    for (const spec of specs) {
      const el = this.els[keys[spec.id]];
      if (!el) continue;
      const u = this.makeTimeChart(spec, el);
      this.timeCharts.push(u);
      this.charts.push(u);
    }
    this.xy = this.makeXYChart(this.els.xy);
    this.charts.push(this.xy);
    this.observeSizes();
  }

  cursorOpts(u0Ref, { xy = false } = {}) {
    return {
      drag: { x: true, y: xy, setScale: false },
      points: { show: !xy, size: 5 },
      bind: {
        dblclick: () => () => {
          this.resetZoom();
          return null;
        },
      },
      ...(xy ? {} : { sync: { key: "flexrig-t", setSeries: false } }),
    };
  }

  makeTimeChart(spec, el) {
    const names = spec.series.map((s) => s.ch);
    const self = this;
    const series = [
      { label: "t", value: fmt(3) },
      ...spec.series.map((s) => ({
        label: s.label,
        stroke: s.stroke,
        width: s.width,
        dash: s.dash,
        scale: s.scale || "y",
        show: s.show !== false,
        value: s.value,
        points: { show: false },
        spanGaps: false, // null = a break in the data (see plotData)
      })),
    ];
    const hooks = {
      setSelect: [(u) => this.onTimeSelect(u)],
      drawClear: [],
      draw: [],
    };
    const loopCodes = (this.sets.byName.loop_mode_code || {}).codes || [];
    const fault = loopCodes.indexOf("fault");
    if (spec.shadeController) hooks.drawClear.push((u) => shadeController(u, self.buf, self.drawN, fault));
    if (spec.nisBounds) hooks.draw.push((u) => drawNisBounds(u));
    const opts = {
      class: "tchart",
      width: 400,
      height: 200,
      pxAlign: 0,
      series,
      scales: { x: { time: false, auto: false, range: passRange }, ...spec.scales },
      axes: [axis({ values: ticks(1, 2), size: 26 }), ...spec.axes],
      legend: { show: true, live: true },
      cursor: this.cursorOpts(),
      hooks,
    };
    const u = new uPlot(opts, [new Float64Array(0), ...names.map(() => new Float64Array(0))], el);
    u._flexData = () => [self.plotData("t"), ...names.map((ch) => self.plotData(ch))];
    return u;
  }

  makeXYChart(el) {
    // the x-y chart: the xy rows of the channel table, an x and a y row per role
    const rows = this.sets.charts.xy || [];
    const byRole = Object.create(null);
    for (const r of rows) (byRole[r.role] ||= []).push(r);
    const look = { des: [C.des, [5, 4]], est: [C.est], true: [C.tru] };
    this.xyPairs = Object.values(byRole).filter((p) => p.length === 2);
    const path = xyPath;
    const mk = (label, stroke, width, dash) => ({
      label,
      stroke,
      width,
      dash,
      facets: [{ scale: "x", auto: false }, { scale: "y", auto: false }],
      paths: path,
      points: { show: false },
    });
    const opts = {
      mode: 2,
      width: 400,
      height: 300,
      pxAlign: 0,
      series: [{}, ...this.xyPairs.map(([x]) => mk(x.label.replace(/ x$/, ""), ...(look[x.role] ? [look[x.role][0], 1, look[x.role][1]] : [C.des, 1])))],
      scales: { x: { time: false, auto: false, range: passRange }, y: { auto: false, range: passRange } },
      axes: [axis({ values: ticks(1, 3), size: 26, label: `x  ${unitOf(rows, "m")}`, labelSize: 12 }), axis({ values: ticks(1, 3), label: `y  ${unitOf(rows, "m")}`, labelSize: 12, size: 48 })],
      legend: { show: true, live: false },
      cursor: this.cursorOpts(null, { xy: true }),
      hooks: {
        setSelect: [(u) => this.onXYSelect(u)],
        draw: [(u) => drawXYHeads(u)],
      },
    };
    const empty = new Float64Array(0);
    return new uPlot(opts, [null, ...this.xyPairs.map(() => [empty, empty])], el);
  }

  onTimeSelect(u) {
    const sel = u.select;
    if (sel.width < 4) return;
    const min = u.posToVal(sel.left, "x");
    const max = u.posToVal(sel.left + sel.width, "x");
    u.setSelect({ left: 0, top: 0, width: 0, height: 0 }, false);
    if (!this.paused && this.hooks.onUserZoom) this.hooks.onUserZoom(); // zooming freezes the view
    for (const c of this.timeCharts) c.setScale("x", { min, max });
  }

  onXYSelect(u) {
    const sel = u.select;
    if (sel.width < 4 || sel.height < 4) return;
    const x0 = u.posToVal(sel.left, "x"), x1 = u.posToVal(sel.left + sel.width, "x");
    const y1 = u.posToVal(sel.top, "y"), y0 = u.posToVal(sel.top + sel.height, "y");
    u.setSelect({ left: 0, top: 0, width: 0, height: 0 }, false);
    if (!this.paused && this.hooks.onUserZoom) this.hooks.onUserZoom();
    u.batch(() => {
      u.setScale("x", { min: x0, max: x1 });
      u.setScale("y", { min: y0, max: y1 });
    });
  }

  observeSizes() {
    if (this.ro) this.ro.disconnect();
    const ro = (this.ro = new ResizeObserver(() => this.resize()));
    for (const u of this.charts) ro.observe(u.root.parentElement);
    this.resize();
  }

  resize() {
    for (const u of this.charts) {
      const host = u.root.parentElement;
      const legend = u.root.querySelector(".u-legend");
      const lh = legend ? legend.offsetHeight : 0;
      const w = Math.max(120, Math.floor(host.clientWidth));
      const h = Math.max(80, Math.floor(host.clientHeight - lh - 2));
      if (u.width !== w || u.height !== h) u.setSize({ width: w, height: h });
    }
    this.fitXY();
    this.forceDraw = true;
  }
}

// ---------------------------------------------------------------------------- drawing helpers

/** Mode-2 path: the points in order, broken at non-finite coordinates. */
function xyPath(u, sidx) {
  const [xs, ys] = u.data[sidx];
  const p = new Path2D();
  let pen = false;
  for (let i = 0; i < xs.length; i++) {
    const x = xs[i], y = ys[i];
    if (!(x === x && y === y) || x == null || y == null) {
      pen = false;
      continue;
    }
    const px = u.valToPos(x, "x", true), py = u.valToPos(y, "y", true);
    if (pen) p.lineTo(px, py);
    else p.moveTo(px, py);
    pen = true;
  }
  return { stroke: p, fill: null, clip: null, band: null, gaps: null, flags: 0 };
}

/** A dot at the newest point of each x-y series. */
function drawXYHeads(u) {
  const ctx = u.ctx;
  ctx.save();
  for (let s = 1; s < u.series.length; s++) {
    if (!u.series[s].show) continue;
    const [xs, ys] = u.data[s];
    for (let i = xs.length - 1; i >= 0; i--) {
      if (xs[i] === xs[i] && ys[i] === ys[i]) {
        ctx.beginPath();
        ctx.fillStyle = u.series[s]._stroke || "#000";
        ctx.arc(u.valToPos(xs[i], "x", true), u.valToPos(ys[i], "y", true), 3.5 * uPlot.pxRatio, 0, 2 * Math.PI);
        ctx.fill();
        break;
      }
    }
  }
  ctx.restore();
}

/** Shade the intervals where the controller was on (colour by mode) or the loop faulted. */
function shadeController(u, buf, n, faultCode) {
  const xs = u.data[0];
  n = Math.min(n, xs.length);
  if (n < 2) return;
  const en = buf.controller_enabled, mode = buf.controller_mode_code, loop = buf.loop_mode_code;
  if (!en || !mode || !loop) return;
  const { top, height } = u.bbox;
  const ctx = u.ctx;
  ctx.save();
  ctx.beginPath();
  ctx.rect(u.bbox.left, top, u.bbox.width, height);
  ctx.clip();
  const keyAt = (i) => (loop[i] === faultCode ? -2 : en[i] > 0.5 ? mode[i] | 0 : -1);
  let i0 = 0, key = keyAt(0);
  const flush = (iEnd) => {
    if (key === -1) return;
    const xa = u.valToPos(xs[i0], "x", true), xb = u.valToPos(xs[Math.min(iEnd, n - 1)], "x", true);
    ctx.fillStyle = key === -2 ? FAULT_SHADE : MODE_SHADE[key] || MODE_SHADE[1];
    ctx.fillRect(xa, top, Math.max(1, xb - xa), height);
  };
  for (let i = 1; i < n; i++) {
    const k = keyAt(i);
    if (k !== key) {
      flush(i);
      i0 = i;
      key = k;
    }
  }
  flush(n - 1);
  ctx.restore();
}

function drawNisBounds(u) {
  const ctx = u.ctx;
  const { left, width } = u.bbox;
  ctx.save();
  ctx.strokeStyle = "#dc2626";
  ctx.fillStyle = "#dc2626";
  ctx.lineWidth = uPlot.pxRatio;
  ctx.setLineDash([6 * uPlot.pxRatio, 4 * uPlot.pxRatio]);
  ctx.font = `${10 * uPlot.pxRatio}px system-ui, sans-serif`;
  ctx.textAlign = "right";
  for (const b of NIS_BOUNDS) {
    const y = u.valToPos(b, "y", true);
    ctx.beginPath();
    ctx.moveTo(left, y);
    ctx.lineTo(left + width, y);
    ctx.stroke();
    const label = `χ²(1) ${b === NIS_BOUNDS[0] ? "2.5 %" : "97.5 %"}: ${b}`;
    const tw = ctx.measureText(label).width, pad = 2 * uPlot.pxRatio, fh = 11 * uPlot.pxRatio;
    const x = left + width - 4, yb = y - 3 * uPlot.pxRatio;
    ctx.fillStyle = "rgba(255,255,255,0.85)";
    ctx.fillRect(x - tw - pad, yb - fh + pad, tw + 2 * pad, fh);
    ctx.fillStyle = "#dc2626";
    ctx.fillText(label, x, yb);
  }
  ctx.restore();
}
