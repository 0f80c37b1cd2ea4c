"""The real-time loop in its own process (server.loop) and its shared-memory
telemetry (server.telemetry).

No timed assertions: the loop's pacing is only checked for loose properties (the sample index
grows, the heartbeat is recent, a stalled reader does not add overruns beyond noise). Waits
poll with generous timeouts. The first run compiles the numba kernels in the loop process
(a minute or two on a fresh cache).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import time
from multiprocessing import shared_memory

import numpy as np
import pytest
from _support import wait_for as _wait_for

from estimator_core.params import HOME_POSE
from server.loop import GAIN_NAMES, LoopCore, LoopProcess
from server.planning import TrajectoryPlanner
from server.protocol import (
    STATS_FIELDS,
    STATS_LAYOUT_HASH,
    ClearFault,
    FaultCleared,
    GetState,
    LoopStats,
    Ready,
    SetController,
    command_from,
)
from server.telemetry import (
    CHANNEL_INDEX,
    TELEMETRY_CHANNELS,
    LayoutMismatch,
    SharedRecord,
    TelemetryRing,
)

C = len(TELEMETRY_CHANNELS)
CI = CHANNEL_INDEX
T = 0.25e-3
START_TIMEOUT = 900.0  # s, a fresh numba cache compiles in the child


def rows_for(k0: int, n: int) -> np.ndarray:
    """Test rows: channel j of row k holds k * 1000 + j (exact in float64)."""
    k = np.arange(k0, k0 + n, dtype=np.float64)[:, None]
    return k * 1000.0 + np.arange(C, dtype=np.float64)[None, :]


def assert_rows_of(read) -> None:
    np.testing.assert_array_equal(read.rows, read.k[:, None] * 1000.0 + np.arange(C))


def wait_for(predicate, timeout: float = 60.0, what: str = "condition"):
    return _wait_for(predicate, what, timeout)


# ----------------------------------------------------------------------------- ring


def test_ring_roundtrip_in_one_process(ring):
    w = ring.writer()
    rd = ring.reader()  # "now": nothing yet
    assert rd.read_new(decimate_to_hz=None).rows.shape == (0, C)
    for b in range(3):
        assert w.append(rows_for(40 * b, 40)) == 40 * (b + 1)
    got = rd.read_new(decimate_to_hz=None)
    assert (got.k0, got.k1, got.gap) == (0, 120, 0)
    np.testing.assert_array_equal(got.k, np.arange(120))
    assert_rows_of(got)
    np.testing.assert_array_equal(got.column("t"), got.k * 1000.0 + CI["t"])
    assert rd.read_new(decimate_to_hz=None).rows.shape[0] == 0
    # a second process-local handle attached by name sees the same rows and names
    other = TelemetryRing.attach(ring.name)
    assert other.channels == TELEMETRY_CHANNELS and other.write_count == 120
    assert_rows_of(other.read(10, 50))
    other.close()
    with pytest.raises(ValueError):
        w.append(np.zeros((3, C + 1)))


def test_ring_wraparound_and_absolute_reads():
    ring = TelemetryRing.create(capacity=100)
    try:
        w = ring.writer()
        for b in range(7):
            w.append(rows_for(30 * b, 30))  # 210 rows through 100 slots
        assert ring.write_count == 210 and ring.oldest == 110
        tail = ring.read(150, 210)
        assert tail.gap == 0
        np.testing.assert_array_equal(tail.k, np.arange(150, 210))
        assert_rows_of(tail)
        old = ring.read(50, 210)  # 50..109 are overwritten
        assert old.gap == 60 and old.k0 == 110
        np.testing.assert_array_equal(old.k, np.arange(110, 210))
        assert_rows_of(old)
        assert ring.read(0, 50).rows.shape[0] == 0 and ring.read(0, 50).gap == 50
        assert ring.read(200, 500).k[-1] == 209  # clipped to what is published
        with pytest.raises(ValueError):
            w.append(rows_for(0, 101))  # more than the capacity at once
    finally:
        ring.close()
        ring.unlink()


def test_reader_skips_ahead_and_reports_the_gap(ring):
    rd = ring.reader(start=0)  # 1 s at 4 kHz = 4000 samples of allowed lag
    w = ring.writer()
    for b in range(250):
        w.append(rows_for(40 * b, 40))  # 10000 samples = 2.5 s
    got = rd.read_new(decimate_to_hz=None)
    assert got.gap == 6000 and got.k0 == 6000 and got.k1 == 10000
    np.testing.assert_array_equal(got.k, np.arange(6000, 10000))
    assert_rows_of(got)
    again = rd.read_new(decimate_to_hz=None)
    assert again.gap == 0 and again.rows.shape[0] == 0
    assert rd.total_gap == 6000
    w.append(rows_for(10000, 40))
    nxt = rd.read_new(decimate_to_hz=None)
    assert nxt.gap == 0 and nxt.k[0] == 10000


def test_decimation_is_phase_locked_and_max_rows_loses_nothing(ring):
    w = ring.writer()
    rd4, rd8 = ring.reader(), ring.reader()
    got4, got8 = [], []
    k = 0
    for n in (37, 41, 3, 1, 64, 13, 40, 801):  # 1000 samples in odd chunks
        w.append(rows_for(k, n))
        k += n
        r4 = rd4.read_new(decimate_to_hz=1000)
        r8 = rd8.read_new(decimate_to_hz=500)
        assert r4.gap == 0 and r8.gap == 0
        assert_rows_of(r4)
        got4.append(r4.k)
        got8.append(r8.k)
    np.testing.assert_array_equal(np.concatenate(got4), np.arange(0, 1000, 4))
    np.testing.assert_array_equal(np.concatenate(got8), np.arange(0, 1000, 8))
    rd = ring.reader(start=0)
    parts = []
    while True:
        r = rd.read_new(max_rows=7, decimate_to_hz=1000)
        if r.rows.shape[0] == 0:
            break
        assert r.rows.shape[0] <= 7
        parts.append(r.k)
    np.testing.assert_array_equal(np.concatenate(parts), np.arange(0, 1000, 4))
    with pytest.raises(ValueError):
        rd.read_new(decimate_to_hz=0)


def test_attach_rejects_a_foreign_segment():
    shm = shared_memory.SharedMemory(create=True, size=4096)
    try:
        with pytest.raises(ValueError):
            TelemetryRing.attach(shm.name)
    finally:
        shm.close()
        shm.unlink()


def _writer_process(ring_name: str, record_name: str, n_rows: int, batch: int) -> None:
    ring = TelemetryRing.attach(ring_name)
    rec = SharedRecord.attach(record_name, ("a", "b", "c", "d"))
    w = ring.writer()
    for b in range(n_rows // batch):
        w.append(rows_for(b * batch, batch))
        rec.publish(np.full(4, float(b)))
        if b % 8 == 0:
            time.sleep(0.0005)
    ring.close()
    rec.close()


def test_ring_and_record_across_processes():
    """A spawned writer fills a small ring much faster than real time while this process
    reads: every row returned is intact (no torn rows), indices increase, and rows + gaps
    account for every sample; the record's snapshots are never mixed."""
    n_rows, batch = 120000, 40
    ring = TelemetryRing.create(capacity=4000)
    rec = SharedRecord.create(("a", "b", "c", "d"))
    ctx = mp.get_context("spawn")
    proc = ctx.Process(target=_writer_process, args=(ring.name, rec.name, n_rows, batch))
    try:
        rd = ring.reader(start=0, max_lag_s=0.5)  # 2000 samples
        proc.start()
        seen, gaps, last, snaps = 0, 0, -1, 0
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:
            alive = proc.is_alive()
            r = rd.read_new(max_rows=1500, decimate_to_hz=None)
            if r.rows.shape[0]:
                assert_rows_of(r)
                assert r.k[0] > last and np.all(np.diff(r.k) == 1)
                last = int(r.k[-1])
            seen += r.rows.shape[0]
            gaps += r.gap
            snap = rec.snapshot()
            if not math.isnan(snap["a"]):
                assert snap["a"] == snap["b"] == snap["c"] == snap["d"]
                snaps += 1
            if not alive and rd.cursor == ring.write_count:
                break
        proc.join(10)
        assert proc.exitcode == 0
        assert ring.write_count == n_rows
        assert seen + gaps == n_rows and last == n_rows - 1
        assert snaps > 0
    finally:
        if proc.is_alive():
            proc.kill()
        ring.close()
        ring.unlink()
        rec.close()
        rec.unlink()


# ----------------------------------------------------------------------------- loop process


@pytest.fixture(scope="module")
def loop():
    lp = LoopProcess()
    client = lp.start(timeout=START_TIMEOUT)
    yield lp, client
    assert lp.stop() == 0


def test_the_statistics_record_checks_its_layout_and_is_normalised_once():
    """The record stores the layout hash of LoopStats; a reader with another layout (or a
    record of another size) refuses to attach; a snapshot is normalised in one place."""
    rec = SharedRecord.create(STATS_FIELDS, STATS_LAYOUT_HASH)
    try:
        with pytest.raises(LayoutMismatch, match="layout hash"):
            SharedRecord.attach(rec.name, STATS_FIELDS, STATS_LAYOUT_HASH ^ 1)
        with pytest.raises(LayoutMismatch, match="layout hash"):
            SharedRecord.attach(rec.name, STATS_FIELDS)  # the names' hash, not the layout's
        with pytest.raises(LayoutMismatch, match="fewer values"):
            SharedRecord.attach(rec.name, (*STATS_FIELDS, "extra"), STATS_LAYOUT_HASH)
        reader = SharedRecord.attach(rec.name, STATS_FIELDS, STATS_LAYOUT_HASH)
        fresh = LoopStats.from_record(reader.snapshot(), time.monotonic())
        assert fresh.state == "starting" and fresh.overruns == 0 and fresh.fault is False
        assert fresh.rtf_last is None and fresh.heartbeat_age_s is None
        ix = rec.index
        rec.local[:] = np.nan
        for name, v in (("state", 2), ("overruns", 3), ("fault", 1), ("heartbeat", 5.0),
                        ("controller_mode_code", 0), ("scheduling_code", 1)):
            rec.local[ix[name]] = v
        rec.publish()
        s = LoopStats.from_record(reader.snapshot(), 6.5)
        assert s.state == "running" and s.overruns == 3 and type(s.overruns) is int
        assert s.fault is True and s.rtf_min is None and s.heartbeat_age_s == 1.5
        assert s.controller_mode == "off" and s.scheduling == "nice"
        assert list(s.as_dict())[:len(STATS_FIELDS)] == list(STATS_FIELDS)
        reader.close()
    finally:
        rec.close()
        rec.unlink()


def stats_index(client) -> int:
    return client.stats()["sample_index"]


def test_loop_starts_runs_and_publishes(loop):
    lp, client = loop
    assert isinstance(lp.ready_info, Ready) and lp.ready_info.sample_index == 40
    s = client.stats()
    assert s["state"] == "running" and s["pid"] == lp.pid and lp.is_alive()
    assert s["heartbeat_age_s"] < 5.0
    assert s["halted"] is False and s["fault"] is False and s["controller_mode"] == "off"
    assert s["scheduling"] in ("normal", "nice", "fifo")
    if os.geteuid() == 0:  # root may always raise its scheduling class
        assert s["scheduling"] == "fifo"
    k0 = s["sample_index"]
    wait_for(lambda: stats_index(client) > k0 + 400, what="the sample index to grow")
    s2 = client.stats()
    assert s2["heartbeat"] >= s["heartbeat"] and s2["batches"] > s["batches"]
    assert s2["compute_us_per_sample"] > 0 and s2["lateness_max_ms"] >= 0
    # telemetry of the rig resting at home
    rd = client.reader(start=max(0, s2["sample_index"] - 400))
    r = rd.read_new(decimate_to_hz=1000)
    assert r.rows.shape[0] > 0 and np.all(r.k % 4 == 0)
    np.testing.assert_array_equal(r.column("k"), r.k)
    np.testing.assert_allclose(r.column("t"), (r.k + 1) * T, rtol=1e-12)
    np.testing.assert_allclose(r.rows[:, CI["ee_des_x"]:CI["ee_des_x"] + 2],
                               np.broadcast_to(HOME_POSE, (r.k.size, 2)))
    err = np.hypot(r.column("ee_est_x") - r.column("ee_des_x"),
                   r.column("ee_est_y") - r.column("ee_des_y"))
    np.testing.assert_allclose(r.column("err_est"), err, rtol=1e-12)
    assert np.all(np.isfinite(r.rows[:, :CI["nis"]]))
    assert np.all(np.abs(r.column("err_true")) < 0.01)  # at rest, within 10 mm of home


def test_command_is_applied_at_a_sample_boundary(loop):
    _, client = loop
    k_before = stats_index(client)
    reply = client.command("set_controller", enabled=True, mode="paper")
    assert reply["ok"], reply
    k = reply["k"]
    assert k >= k_before and k % 40 == 0
    assert reply["result"] == {"enabled": True, "mode": "paper"}
    wait_for(lambda: client.ring.write_count > k + 4, what="telemetry past the command")
    r = client.ring.read(k - 2, k + 2)
    np.testing.assert_array_equal(r.column("controller_enabled"), [0, 0, 1, 1])
    np.testing.assert_array_equal(r.column("controller_mode_code"), [0, 0, 1, 1])
    st = client.command("get_state")["result"]["controller"]
    assert st["enabled"] is True and st["mode"] == "paper"
    assert client.stats()["controller_enabled"] is True
    off = client.command("set_controller", enabled=False)
    assert off["ok"] and off["k"] >= k


@pytest.fixture(scope="module")
def planner():
    return TrajectoryPlanner()


STATE_KEYS = ("mode", "trajectory", "queue", "commanded_pose", "tail_pose", "controller",
              "gains", "fault")


def test_invalid_commands_return_errors_and_change_nothing(loop, planner):
    _, client = loop
    before = client.command("get_state")["result"]
    rejected = client.stats()["commands_rejected"]
    elsewhere = planner.plan({"type": "line", "start": [0.42, 0.80], "end": [0.45, 0.78],
                              "duration": 0.3}, (0.42, 0.80))
    bad = [
        ("set_gains", {"P": -1}, "invalid", "P"),
        ("set_gains", {"D": "fast"}, "invalid", "D"),
        ("set_gains", {"P": 10.0, "D": 500.0}, "invalid", "D"),  # P valid, D not: P unchanged
        ("set_gains", {"Q": 1.0}, "invalid", "allowed"),
        ("set_gains", {"velocity_error_hz": 9.0}, "invalid", "velocity_error_hz"),
        ("set_controller", {"enabled": "yes"}, "invalid", "enabled"),
        ("set_controller", {"enabled": True, "mode": "turbo"}, "invalid", "mode"),
        ("set_controller", {"enabled": True, "mode": "off"}, "invalid", "give a mode"),
        ("start_trajectory", {"plan": {"type": "line"}}, "invalid", "PlannedMotion"),
        ("start_trajectory", {"plan": elsewhere}, "conflict", "moved"),
        ("stop", {"duration": -1.0}, "invalid", "duration"),
        ("set_estimator", {"sigma_kappa": 0.0}, "invalid", "sigma_kappa"),
        ("set_estimator", {"R": 1.0}, "invalid", "allowed"),
        ("teleport", {}, "invalid", "unknown command"),
    ]
    for name, kw, kind, needle in bad:
        reply = client.command(name, **kw)
        assert reply["ok"] is False and reply["k"] is None, (name, kw, reply)
        assert reply["kind"] == kind and needle in reply["error"], (name, kw, reply)
    after = client.command("get_state")["result"]
    for key in STATE_KEYS:
        assert after[key] == before[key], key
    assert after["estimator"]["tuning"] == before["estimator"]["tuning"]
    # the statistics are published after each batch, so they may trail the replies by one
    wait_for(lambda: client.stats()["commands_rejected"] == rejected + len(bad),
             what="the rejected-command counter")
    good = client.command("set_gains", P=10.0, velocity_error_hz=0.1)
    assert good["ok"] and good["result"] == {**before["gains"], "P": 10.0,
                                             "velocity_error_hz": 0.1}
    assert client.command("get_gains")["result"]["P"] == 10.0
    gains = {k: v for k, v in before["gains"].items() if k in GAIN_NAMES}  # not the warning
    assert client.command("set_gains", **gains)["result"] == before["gains"]
    tuned = client.command("set_estimator", sigma_kappa=2e-3)
    assert tuned["ok"] and tuned["result"]["sigma_kappa"] == 2e-3
    assert client.command("set_estimator", **before["estimator"]["tuning"])["ok"]


def test_motions_queue_stop_and_home(loop, planner):
    _, client = loop
    end = (0.45, 0.78)
    st = client.command("get_state")["result"]
    assert st["mode"] == "idle" and st["tail_pose"] == list(HOME_POSE)
    first = planner.plan({"type": "line", "end": list(end), "duration": 0.3}, st["tail_pose"])
    reply = client.command("start_trajectory", plan=first)
    assert reply["ok"], reply
    res = reply["result"]
    assert res["queued"] is False and res["start_k"] == reply["k"]
    assert res["end_k"] == reply["k"] + first.n_samples
    busy = client.command("start_trajectory", plan=first)
    assert busy["ok"] is False and busy["kind"] == "conflict" and "running" in busy["error"]
    # queued: a p2p from the line's end, committed at the exact sample the line ends
    second = planner.plan({"type": "p2p", "waypoints": [list(end), [0.43, 0.76]],
                           "duration": 0.3}, client.command("get_state")["result"]["tail_pose"])
    q = client.command("start_trajectory", plan=second, queue=True)
    assert q["ok"] and q["result"]["queued"] is True and q["result"]["start_k"] == res["end_k"]
    wait_for(lambda: client.ring.write_count > q["result"]["end_k"], what="both motions")
    wait_for(lambda: client.command("get_state")["result"]["mode"] == "idle", what="idle")
    r = client.ring.read(reply["k"] - 1, q["result"]["end_k"])
    des = r.rows[:, CI["ee_des_x"]:CI["ee_des_x"] + 2]
    np.testing.assert_allclose(des[0], HOME_POSE)
    np.testing.assert_allclose(des[res["end_k"] - reply["k"]], end, atol=1e-12)
    np.testing.assert_allclose(des[-1], (0.43, 0.76), atol=1e-12)
    assert np.abs(np.diff(des, axis=0)).max() < 1e-3  # no step anywhere
    assert set(r.column("loop_mode_code")) <= {0.0, 1.0}
    st = client.command("get_state")["result"]
    assert st["commanded_pose"] == [0.43, 0.76] and st["trajectory"] is None
    events, _ = client.events_since(0)
    kinds = [e.type for e in events]
    assert "trajectory_started" in kinds and "trajectory_finished" in kinds
    started = [e for e in events if e.type == "trajectory_started"]
    assert started[-1].k == res["end_k"]
    # a smooth stop in the middle of a motion: at rest on the path, no step
    home = planner.plan_home(st["tail_pose"])
    go = client.command("start_trajectory", plan=home)
    assert go["ok"], go
    wait_for(lambda: client.stats()["sample_index"] > go["k"] + 800, what="half the motion")
    stop = client.command("stop", duration=0.3)
    assert stop["ok"] and stop["result"]["stopping"] is True
    wait_for(lambda: client.ring.write_count > stop["result"]["end_k"] + 40, what="the stop")
    r = client.ring.read(go["k"], stop["result"]["end_k"] + 40)
    des = r.rows[:, CI["ee_des_x"]:CI["ee_des_x"] + 2]
    vel = np.diff(des, axis=0) / T
    assert np.abs(np.diff(vel, axis=0)).max() / T < 50.0  # bounded acceleration: no jump
    np.testing.assert_allclose(des[-40:], np.broadcast_to(des[-1], (40, 2)), atol=1e-12)
    stopped_at = client.command("get_state")["result"]["commanded_pose"]
    assert stopped_at != list(HOME_POSE) and stopped_at == list(des[-1])
    back = client.command("start_trajectory", plan=planner.plan_home(stopped_at))
    assert back["ok"]
    wait_for(lambda: client.command("get_state")["result"]["mode"] == "idle", what="home")
    assert planner.plan_home(client.command("get_state")["result"]["tail_pose"]) is None
    assert client.command("stop")["result"]["stopping"] is False


def test_stalled_reader_gets_a_gap_and_costs_the_loop_nothing(loop):
    _, client = loop
    rd = client.reader()
    o0 = client.stats()["overruns"]
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:  # a reader that keeps up
        r = rd.read_new()
        assert r.gap == 0
        time.sleep(0.02)
    o1 = client.stats()["overruns"]
    k1 = stats_index(client)
    time.sleep(2.0)  # the reader stalls
    o2 = client.stats()["overruns"]
    assert stats_index(client) > k1  # the loop went on
    r = rd.read_new()
    assert r.gap > 0  # more than 1 s behind: skipped ahead
    assert r.rows.shape[0] <= 1000 + 50  # the newest second at 1 kHz (+ what arrived meanwhile)
    assert r.k[-1] >= r.k1 - 4 and rd.total_gap == r.gap
    assert rd.read_new().gap == 0  # caught up again
    assert o2 - o1 <= (o1 - o0) + 2  # loose: the stall did not add overruns


# ----------------------------------------------------------------------------- replay, stop


def test_loop_process_matches_an_offline_replay_and_stops_cleanly():
    """Commands land exactly at the reported sample: replaying them at those samples in an
    in-process LoopCore (same seed, same 40-sample steps) reproduces the telemetry bit for
    bit. Then stop() ends the process with exit code 0 and removes the shared memory."""
    lp = LoopProcess(seed=3)
    client = lp.start(timeout=START_TIMEOUT)
    try:
        log = []
        for name, kw in (("set_controller", {"enabled": True, "mode": "paper+damping"}),
                         ("set_gains", {"P": 15.0, "K": 8.0}),
                         ("start_trajectory", {"plan": TrajectoryPlanner().plan(
                             {"type": "line", "end": [0.47, 0.76], "duration": 0.3},
                             HOME_POSE)})):
            reply = client.command(name, **kw)
            assert reply["ok"], reply
            log.append((reply["k"], name, kw))
        n = log[-1][0] + 1600
        wait_for(lambda: client.ring.write_count >= n, what="telemetry of the motion")
        live = client.ring.read(0, n)
        assert live.gap == 0 and live.k[0] == 0
        ring_name = client.ring.name
    finally:
        code = lp.stop()
    assert code == 0 and not lp.is_alive()
    with pytest.raises(FileNotFoundError):
        shared_memory.SharedMemory(name=ring_name)
    with pytest.raises(RuntimeError):
        lp.client  # noqa: B018
    assert lp.stop() == 0  # idempotent

    ring = TelemetryRing.create(capacity=n + 40)
    try:
        core = LoopCore(seed=3, writer=ring.writer())
        pending = list(log)
        while core.k < n:
            while pending and pending[0][0] == core.k:
                _, name, kw = pending.pop(0)
                assert core.command(command_from(name, kw)).ok
            core.step(40)
        assert not pending
        offline = ring.read(0, n)
        np.testing.assert_array_equal(offline.rows, live.rows)

        # fault handling, in process: a faulted sample switches the controller off and
        # latches; switching on waits for clear_fault
        if core.fault:  # the motion may have saturated (a latched fault, same live/offline)
            assert core.saturated_samples > 0 and live.column("loop_mode_code").max() == 2
            assert core.command(ClearFault()).ok
        if not core.loop.enabled:
            assert core.command(SetController(enabled=True)).ok
        assert core.loop.enabled
        n_faulted = core.fault_samples
        flags = np.array([0, 8, 0], dtype=np.int64)
        core._account(flags, np.zeros((3, 2)), np.zeros((3, 2)))
        assert core.fault and not core.loop.enabled and core.fault_samples == n_faulted + 1
        refused = core.command(SetController(enabled=True))
        assert refused.ok is False and "clear_fault" in refused.error
        assert core.command(ClearFault()).result == FaultCleared(cleared=True)
        assert core.command(SetController(enabled=True)).ok
        core._account(np.zeros(2, dtype=np.int64), np.full((2, 2), np.nan), np.zeros((2, 2)))
        assert core.fault and not core.loop.enabled and core.flags_latched & 4
        # a saturated (clamped) command latches a fault too, visible in state and stream
        assert core.command(ClearFault()).ok and core.mode == "idle"
        assert core.command(SetController(enabled=True)).ok
        core._account(np.array([0, 1], dtype=np.int64), np.zeros((2, 2)), np.zeros((2, 2)))
        assert core.fault and core.mode == "fault" and not core.loop.enabled
        assert core.saturated_samples >= 1 and core.fault_samples > n_faulted + 1
        assert core.command(GetState()).result.mode == "fault"
        core.step(40)
        assert set(ring.read(core.k - 40, core.k).column("loop_mode_code")) == {2.0}
        assert any(e.type == "fault" and "saturated" in e.payload["reason"]
                   for e in core.take_events())
    finally:
        ring.close()
        ring.unlink()


def test_loop_process_rejects_bad_settings():
    with pytest.raises(ValueError):
        LoopProcess(speed=0.0)
    with pytest.raises(ValueError):
        LoopProcess(start_method="fork")
    with pytest.raises(ValueError):
        LoopProcess(ring_seconds=0.5)


def test_bad_untyped_commands_are_rejected_with_a_clear_message_and_change_nothing():
    """None where None only means "not given", a missing required argument: rejected in the
    loop (counted), as before the typed protocol; nothing applied."""
    from server.protocol import Untyped

    core = LoopCore(seed=0)
    before = core.command(Untyped("get_gains", {})).result
    for name, kwargs, words in (("set_gains", {"P": None}, "P must be given a value"),
                                ("set_estimator", {"sigma_m": None}, "sigma_m must be given"),
                                ("stop", {"duration": None}, "duration must be given"),
                                ("set_controller", {}, "set_controller needs 'enabled'")):
        reply = core.command(Untyped(name, kwargs))
        assert not reply.ok and reply.kind == "invalid" and words in reply.error, reply
    assert core.commands_rejected == 4 and core.commands_applied == 0
    assert core.command(Untyped("get_gains", {})).result == before
    # None stays allowed where it has a meaning: keep the mode, keep the opt-in
    assert core.command(Untyped("set_gains", {"P": 6.0, "allow_unstable": None})).ok
    assert core.command(Untyped("set_controller", {"enabled": False, "mode": None})).ok


class _Undecodable:
    """Pickles fine, fails to unpickle (1 / 0 in the loop process)."""

    def __reduce__(self):
        import operator

        return operator.truediv, (1, 0)


def test_a_message_that_does_not_unpickle_is_rejected_and_the_loop_lives(loop):
    _, client = loop
    rejected = client.stats()["commands_rejected"]
    client._cmd_q.put(_Undecodable())
    wait_for(lambda: client.stats()["commands_rejected"] == rejected + 1, 10.0,
             "the undecodable message counted as rejected")
    assert client.command("get_state")["ok"]
    assert client.stats()["state"] == "running"
