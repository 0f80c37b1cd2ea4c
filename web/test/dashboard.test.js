// Unit tests of the dashboard's pure logic (no browser): node --test web/test
// The ring buffer, the wire-format parser, error messages, and the incremental decimation.
import test from "node:test";
import assert from "node:assert/strict";
import { SampleRing, lowerBound } from "../js/ring.js";
import { parseFrame } from "../js/stream.js";
import { errorMessage } from "../js/api.js";
import { Dashboard, STORED_CHANNELS, NIS_BOUNDS } from "../js/charts.js";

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
  let k = 0, checks = 0;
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
  }
  assert.ok(checks > 250);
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
