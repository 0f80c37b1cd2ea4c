// Unit tests of the dashboard's pure logic (no browser): node --test web/test
// The ring buffer, the wire-format parser, error messages, and the incremental decimation.
import test from "node:test";
import assert from "node:assert/strict";
import { SampleRing, lowerBound } from "../js/ring.js";
import { parseFrame } from "../js/stream.js";
import { errorMessage, fieldErrors } from "../js/api.js";
import { formatGain } from "../js/controls.js";
import { execFileSync } from "node:child_process";
import { fileURLToPath } from "node:url";
import { Dashboard, chartChannels, NIS_BOUNDS, BREAK_PERIODS } from "../js/charts.js";

// the hello's channel table, from the one table of the server (server/channels.py)
const ROOT = fileURLToPath(new URL("../..", import.meta.url));
const TABLE = JSON.parse(execFileSync("python3", ["-c", "import json; from server.channels import channel_table; print(json.dumps(channel_table(['off', 'paper', 'damping', 'paper+damping'])))"], { cwd: ROOT, encoding: "utf8" }));
const SETS = chartChannels(TABLE);
const STORED_CHANNELS = SETS.stored;

test("ring keeps the newest samples contiguous across wrap-around", () => {
  const r = new SampleRing(["t", "x"], 16);
  for (let k = 0; k < 50; k++) r.push({ t: [k], x: [2 * k] }, 1);
  assert.equal(r.size, 16);
  assert.deepEqual(Array.from(r.view("t", 5)), [45, 46, 47, 48, 49]);
  assert.deepEqual(Array.from(r.view("x", 16)), Array.from({ length: 16 }, (_, i) => 2 * (34 + i)));
  assert.equal(r.last("t"), 49);
  // a frame longer than the ring keeps its newest part; missing channels are NaN
  r.push({ t: Array.from({ length: 40 }, (_, i) => 100 + i) }, 40);
  assert.deepEqual(Array.from(r.view("t", 3)), [137, 138, 139]);
  assert.ok(Number.isNaN(r.last("x")));
  const e = r.epoch;
  r.clear();
  assert.equal(r.size, 0);
  assert.equal(r.epoch, e + 1);
});

test("lowerBound", () => {
  const a = Float64Array.from([1, 2, 2, 3, 5]);
  assert.equal(lowerBound(a, 2), 1);
  assert.equal(lowerBound(a, 4), 4);
  assert.equal(lowerBound(a, 9), 5);
  assert.equal(lowerBound(a, 0), 0);
});

test("parseFrame: frame, gap, hello, error, garbage", () => {
  const f = parseFrame(JSON.stringify({
    type: "frame", seq: 7, k0: 8600, k1: 8720, gap: 0, n: 3, step: 4,
    data: { t: [2.15025, 2.15125, 2.15225], nis: [0.5, null, 2] }, events: [{ seq: 1, k: 8604, type: "stop" }],
    stats: { rtf_last: 1.0, overruns: 0 },
  }));
  assert.equal(f.kind, "data");
  assert.equal(f.n, 3);
  assert.equal(f.seq, 7);
  assert.equal(f.kLast, 8716); // the newest multiple of step below k1
  assert.ok(Number.isNaN(f.columns.nis[1]));
  assert.equal(f.events.length, 1);
  assert.equal(f.stats.rtf_last, 1.0);
  const g = parseFrame('{"type":"gap","skipped_samples":9840,"skipped_frames":82,"events":[]}');
  assert.deepEqual([g.kind, g.missed], ["gap", 9840]);
  const h = parseFrame(JSON.stringify({ type: "hello", rate_hz: 1000, controller_modes: ["off", "paper"], recent_events: [] }));
  assert.deepEqual([h.kind, h.hello, h.rate, h.modes], ["meta", true, 1000, ["off", "paper"]]);
  assert.deepEqual(parseFrame('{"type":"error","message":"bad fps"}'), { kind: "error", message: "bad fps" });
  assert.equal(parseFrame("not json").kind, "ignore");
  assert.equal(parseFrame('{"type":"nope"}').kind, "ignore");
});

test("errorMessage reads the server's error bodies", () => {
  assert.equal(errorMessage({ error: { status: 409, kind: "conflict", message: "a trajectory is running" } }, 409), "a trajectory is running");
  assert.equal(errorMessage({ detail: [{ loc: ["body", "duration"], msg: "must be > 0" }] }, 422), "duration: must be > 0");
  assert.equal(errorMessage({ detail: "Not Found" }, 404), "Not Found");
  assert.equal(errorMessage(null, 502, "Bad Gateway"), "HTTP 502 Bad Gateway");
});

// a Dashboard without charts: only the data path
function bare(ring, windowS) {
  const d = Object.create(Dashboard.prototype);
  d.sets = SETS;
  d.buf = Object.fromEntries(STORED_CHANNELS.map((c) => [c, new Float64Array(4096)]));
  d.nisIn = new Float64Array(2048);
  d.nisCnt = new Float64Array(2048);
  d.dec = null;
  d.stats = {};
  d.windowS = windowS;
  d.timeCharts = [];
  d.plotWidth = () => 300;
  d.ring = ring;
  return d;
}

test("incremental min/max decimation equals a fresh one, through wrap-around and a clear", () => {
  let seed = 7;
  const rnd = () => (seed = (seed * 16807) % 2147483647) / 2147483647;
  const ring = new SampleRing(STORED_CHANNELS, 6000);
  const inc = bare(ring, 10);
  let k = 0, checks = 0, broken = 0;
  for (let f = 0; f < 900; f++) {
    const n = 1 + Math.floor(rnd() * 60);
    const cols = {};
    for (const c of STORED_CHANNELS) cols[c] = new Float64Array(n);
    for (let i = 0; i < n; i++) {
      cols.t[i] = (k + i) / 1000;
      for (const c of STORED_CHANNELS) if (c !== "t") cols[c][i] = rnd() < 0.02 ? NaN : rnd() * 6;
      cols.controller_enabled[i] = ((k + i) >> 9) & 1;
    }
    k += n;
    ring.push(cols, n, {});
    if (f === 500) { ring.clear(); k = 0; continue; }
    if (rnd() < 0.04) { ring.pushBreak({ t: (k - 0.5) / 1000 }); k += 200; } // a hole
    if (f % 97 === 0) inc.windowS = [2, 5, 10][Math.floor(rnd() * 3)];
    inc.lastT = ring.last("t");
    inc.copyWindow();
    if (f % 3) continue; // compare every third frame (the incremental path runs on all)
    const ref = bare(ring, inc.windowS);
    ref.lastT = inc.lastT;
    ref.copyWindow();
    checks++;
    assert.equal(inc.drawN, ref.drawN, `frame ${f}`);
    for (const c of STORED_CHANNELS) {
      for (let j = 0; j < ref.drawN; j++) {
        const a = ref.buf[c][j], b = inc.buf[c][j];
        assert.ok(a === b || (Number.isNaN(a) && Number.isNaN(b)), `frame ${f} ${c}[${j}]: ${a} vs ${b}`);
      }
    }
    assert.ok(Object.is(inc.stats.nisInside, ref.stats.nisInside), `frame ${f} nis`);
    assert.deepEqual(inc.breakSlots, ref.breakSlots, `frame ${f} break slots`);
    if (inc.breakSlots.length && inc.stats.stride > 1) broken++;
  }
  assert.ok(checks > 250);
  assert.ok(broken > 50, `decimated windows with breaks: ${broken}`);
  assert.ok(inc.stats.stride > 1, "the window was decimated");
});

test("decimation keeps spikes and reports the NIS fraction inside the chi2(1) bounds", () => {
  const ring = new SampleRing(STORED_CHANNELS, 20000);
  const n = 10000;
  const cols = { t: new Float64Array(n), err_est: new Float64Array(n), nis: new Float64Array(n) };
  for (let i = 0; i < n; i++) {
    cols.t[i] = i / 1000;
    cols.err_est[i] = i === 4321 ? 5 : 0.001;
    cols.nis[i] = i % 10 === 0 ? 10 : 1; // 10 % outside the upper bound
  }
  ring.push(cols, n, {});
  const d = bare(ring, 10);
  d.lastT = ring.last("t");
  d.copyWindow();
  assert.ok(d.stats.stride > 1);
  assert.equal(Math.max(...d.buf.err_est.subarray(0, d.drawN)), 5, "the one-sample spike survives");
  assert.ok(Math.abs(d.stats.nisInside - 0.9) < 0.01, String(d.stats.nisInside));
  assert.ok(NIS_BOUNDS[1] < 10 && NIS_BOUNDS[0] < 1);
});

// a Dashboard without charts that ingests frames as main.js hands them over
function ingester(windowS, rate = 1000) {
  const d = bare(null, windowS);
  Object.assign(d, { ring: null, rate: null, lastT: NaN, lastK1: null, pendingGap: false, lastArrive: 0,
    frameGap: 50, simRate: 1, tp: NaN, breakSlots: [], drawVersion: 0, plotCache: Object.create(null) });
  d.ensureRing(rate);
  return d;
}

// one wire frame (JSON through parseFrame) of samples i in [i0, i1) at 1 kHz (t = i / 1000), with
// the value `side` in every plotted channel, k0/k1 continuing whatever came before (no gap said)
let kNext = 0;
function wireFrame(i0, i1, side, extra = {}) {
  const n = i1 - i0;
  const data = { t: Array.from({ length: n }, (_, j) => (i0 + j) / 1000) };
  const val = (v) => Array.from({ length: n }, () => v);
  for (const c of ["ee_des_x", "ee_true_x"]) data[c] = val(side === 1 ? 0.4 : 0.5);
  data.ee_est_x = val((side === 1 ? 0.4 : 0.5) + side / 1000);
  data.err_est = val(side / 1000); // |est - des|
  for (const c of ["ee_des_y", "ee_est_y", "ee_true_y"]) data[c] = val(side === 1 ? 0.8 : 0.7);
  for (const c of ["err_des_true", "err_est_true", "s1_meas", "s2_meas", "s1_corr", "kappa_meas_1", "kappa_est_1", "nis"]) data[c] = val(side);
  for (const c of ["controller_enabled", "controller_mode_code", "loop_mode_code"]) data[c] = val(1);
  const k0 = kNext;
  kNext += 4 * n;
  return parseFrame(JSON.stringify({ type: "frame", seq: 1, k0, k1: kNext, gap: 0, n, step: 4, data, events: [], ...extra }));
}

const PLOT_CHANNELS = ["err_est", "err_des_true", "err_est_true", "s1_meas", "s2_meas", "s1_corr", "kappa_meas_1", "kappa_est_1", "nis", "nis_fmean"];

/** The drawn window has a null between the two sides of the hole [tA, tB] and no point mixes them. */
function assertBroken(d, tA, tB, label) {
  const tb = d.buf.t, N = d.drawN;
  for (let j = 1; j < N; j++) assert.ok(tb[j] >= tb[j - 1], `${label}: t ascending at ${j}`);
  for (const ch of PLOT_CHANNELS) {
    const v = d.buf[ch];
    const want = (side) => (ch === "err_est" ? side / 1000 : side);
    // every point belongs to one side: its time and its value agree (no bucket spans the hole)
    for (let j = 0; j < N; j++) {
      if (!Number.isFinite(v[j])) continue;
      const side = tb[j] <= tA + 1e-9 ? 1 : tb[j] >= tB - 1e-9 ? 2 : 0;
      assert.notEqual(side, 0, `${label} ${ch}[${j}]: a point inside the hole at t=${tb[j]}`);
      assert.ok(Math.abs(v[j] - want(side)) < 1e-9, `${label} ${ch}[${j}] = ${v[j]} at t=${tb[j]}: the other side's value`);
    }
    for (let q = 0; 2 * q + 1 < N && d.stats.stride > 1; q++) {
      const a = tb[2 * q], b = tb[2 * q + 1];
      const ok = (x, y) => !Number.isFinite(v[2 * q]) || !Number.isFinite(v[2 * q + 1]) || (x <= tA + 1e-9) === (y <= tA + 1e-9);
      assert.ok(ok(a, b), `${label} ${ch}: bucket ${q} spans the hole (t ${a}, ${b})`);
    }
    // what uPlot gets: a null between the last point before and the first after the hole
    const p = d.plotData(ch);
    assert.equal(p.length, N);
    let jA = -1, jB = -1;
    for (let j = 0; j < N; j++) {
      if (p[j] == null || !Number.isFinite(p[j])) continue;
      if (tb[j] <= tA + 1e-9) jA = j;
      else if (jB < 0) jB = j;
    }
    assert.ok(jA >= 0 && jB > jA, `${label} ${ch}: both sides drawn (${jA}, ${jB})`);
    let nulls = 0;
    for (let j = jA + 1; j < jB; j++) if (p[j] === null) nulls++;
    assert.ok(nulls > 0, `${label} ${ch}: no null (break) between t=${tb[jA]} and t=${tb[jB]}`);
  }
}

test("a time jump between frames (no gap notice) is a break: null in the draw data, no bucket across it", () => {
  // decimated: 7 s, then (skipped ahead, nothing said) 15..17 s, 10 s window -> stride 16, and
  // the hole falls inside a bucket
  const d = ingester(10);
  assert.equal(d.ingest(wireFrame(1, 7001, 1)), 7000);
  assert.equal(d.ingest(wireFrame(15001, 17001, 2)), 2000);
  d.copyWindow();
  assert.ok(d.stats.stride > 1, `decimated (stride ${d.stats.stride})`);
  assertBroken(d, 7.0, 15.001, "decimated");
  // the next copy takes the old buckets over: still broken
  d.ingest(wireFrame(17001, 17034, 2));
  d.copyWindow();
  assertBroken(d, 7.0, 15.001, "incremental");

  // raw samples (stride 1)
  const r = ingester(10);
  r.ingest(wireFrame(1, 201, 1));
  r.ingest(wireFrame(500, 700, 2));
  r.copyWindow();
  assert.equal(r.stats.stride, 1);
  assertBroken(r, 0.2, 0.5, "raw");

  // the x-y path lifts the pen across the hole (xyPath breaks at NaN), decimated and raw
  for (const [dd, w] of [[d, 20], [r, 10]]) {
    dd.windowS = w;
    const m = dd.xyWindow(dd.lastT);
    const xs = dd.xyBuf.ee_true_x;
    const first2 = Array.from(xs.subarray(0, m)).findIndex((x) => x === 0.5);
    assert.ok(first2 > 0 && xs[0] === 0.4, "both sides in the x-y path");
    assert.ok(Number.isNaN(xs[first2 - 1]), `x-y path: ${xs[first2 - 1]} joins the two sides (no break)`);
    for (let j = 0; j < first2 - 1; j++) assert.equal(xs[j], 0.4);
  }
});

test("breaks: short jumps only when the server said so, holes inside a frame, continuity otherwise", () => {
  const count = (d) => d.ring.breaks.length;
  const d = ingester(10);
  d.ingest(wireFrame(1, 101, 1));
  d.ingest(wireFrame(101, 201, 1)); // continuous
  assert.equal(count(d), 0);
  d.ingest(wireFrame(202, 301, 1)); // 2 sample periods (one sample missing), nothing said: joined
  assert.equal(count(d), 0);
  assert.ok(BREAK_PERIODS > 2 && BREAK_PERIODS < 3);
  d.ingest(wireFrame(304, 401, 1)); // 3 periods: a break
  assert.equal(count(d), 1);
  d.ingest(wireFrame(402, 501, 1, { gap: 4 })); // 2 periods with gap > 0: a break
  assert.equal(count(d), 2);
  d.noteGap(); // a gap notice (or a reconnect) before the frame
  d.ingest(wireFrame(502, 601, 1));
  assert.equal(count(d), 3);
  d.ingest(wireFrame(601, 701, 1)); // the notice is used up
  assert.equal(count(d), 3);
  // a hole inside one frame
  const f = wireFrame(701, 801, 1);
  for (let j = 50; j < 100; j++) f.columns.t[j] += 0.5;
  d.ingest(f);
  assert.equal(count(d), 4);
  const tv = d.ring.view("t", d.ring.size), sv = d.ring.view("s1_meas", d.ring.size);
  for (let i = 1; i < tv.length; i++) assert.ok(tv[i] > tv[i - 1], "ring t ascending");
  for (const b of d.ring.breakIndices(d.ring.size)) {
    assert.ok(Number.isNaN(sv[b]), "a break row is NaN");
    assert.ok(tv[b + 1] - tv[b - 1] > 1.5e-3, "between the two sides of a hole");
  }
  // time going backwards (loop restart) starts over, without breaks
  d.ingest(wireFrame(1, 101, 1));
  assert.equal(count(d), 0);
  assert.equal(d.ring.size, 100);
});

test("fieldErrors lists every bad field of an error body (issue 10)", () => {
  const body = { error: { status: 422, kind: "validation", message: "invalid request: ...", errors: [
    { field: "K", message: "Input should be less than or equal to 20, got 25 (K: modal damping gain, in [0, 20] 1/s)" },
    { field: "gauge_hz", message: "Input should be less than or equal to 2, got 3" },
    { field: "", message: "a JSON body is required" },
  ] } };
  assert.deepEqual(fieldErrors(body).map((e) => e.field), ["K", "gauge_hz", ""]);
  assert.match(fieldErrors(body)[0].message, /\[0, 20\]/);
  assert.deepEqual(fieldErrors({ detail: [{ loc: ["body", "P"], msg: "too big" }] }), [{ field: "P", message: "too big" }]);
  assert.deepEqual(fieldErrors({ error: { status: 409, message: "running" } }), []);
  assert.deepEqual(fieldErrors(null), []);
  assert.deepEqual(fieldErrors("text"), []);
});

test("formatGain: what the box shows is what the slider gets", () => {
  assert.equal(formatGain(10), "10");
  assert.equal(formatGain(12.345678), "12.3457");
  assert.equal(formatGain(0.05), "0.05");
  assert.equal(Number(formatGain(5.5)), 5.5);
});

test("the charts' series come from the channel table", () => {
  const names = (chart) => (SETS.charts[chart] || []).map((r) => r.name);
  assert.deepEqual(names("error"), ["err_est", "err_des_true", "err_est_true"]);
  assert.deepEqual(names("curvature").slice(0, 3), ["kappa_meas_1", "kappa_est_1", "kappa_true_1"]);
  assert.deepEqual(names("drives"), ["s1_meas", "s2_meas", "s1_est", "s2_est", "s1_corr", "s2_corr"]);
  assert.deepEqual(names("nis"), ["nis"]);
  assert.equal(names("xy").length, 6);
  for (const c of ["controller_enabled", "controller_mode_code", "loop_mode_code"]) {
    assert.ok(SETS.stored.includes(c) && SETS.state.has(c), c);
  }
  assert.deepEqual(SETS.byName.loop_mode_code.codes, ["idle", "running", "fault"]);
  assert.equal(SETS.byName.err_est.display.unit, "mm");
  const h = parseFrame(JSON.stringify({ type: "hello", protocol: 2, channel_table: TABLE, recent_events: [] }));
  assert.equal(h.protocol, 2);
  assert.equal(h.channelTable.length, TABLE.length);
});
