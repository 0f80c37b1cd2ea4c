"""The telemetry WebSocket (server.ws) against a real uvicorn server and a real loop process.

The app is built here (FastAPI + TelemetryHub + add_telemetry_route), not by server.app, so the
WebSocket is tested on its own. One loop process per module; the first run may compile the
numba kernels in it (a minute or two). No timed assertions: rates are checked loosely (at
least half of what is asked for) and waits poll with generous timeouts.
"""

from __future__ import annotations

import math
import re
import socket
import threading
import time
from contextlib import asynccontextmanager
from pathlib import Path

import numpy as np
import orjson
import pytest
import uvicorn
from _support import wait_for as _wait_for
from fastapi import FastAPI
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from server.loop import LoopProcess
from server.ws import (
    DEFAULT_CHANNELS,
    FRAME_STATS,
    WS_CHANNELS,
    TelemetryHub,
    add_telemetry_route,
    same_origin,
    tune_listen_socket,
)
from server.ws_client import RawClient

START_TIMEOUT = 900.0
TOKEN = "s3cret-token"
DOC = Path(__file__).resolve().parents[1] / "docs" / "telemetry.md"
FRAME_KEYS = {"type", "seq", "k0", "k1", "gap", "n", "step", "data", "events", "stats"}
HELLO_KEYS = {"type", "client_id", "fps", "ack", "subscribed", "fields", "schema", "path",
              "fps_default", "fps_min", "fps_max", "channels", "default_channels",
              "sample_rate_hz", "step", "rate_hz", "max_lag_s", "max_unacked",
              "controller_modes", "loop_modes", "protocol", "channel_table",
              "recent_events"}
GAP_KEYS = {"type", "skipped_samples", "skipped_frames", "from_k", "to_k", "gaps",
            "total_skipped_samples", "events"}


# ----------------------------------------------------------------------------- servers


class Server:
    """uvicorn in a thread on a free port, serving a small app around one TelemetryHub."""

    def __init__(self, client, token: str | None = None, **hub_kw):
        self.hub = TelemetryHub(client, **hub_kw)

        @asynccontextmanager
        async def lifespan(app):
            await self.hub.start()
            yield
            await self.hub.stop()

        app = FastAPI(lifespan=lifespan)
        add_telemetry_route(app, self.hub, token=token)
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        assert tune_listen_socket(self.sock)  # as the serve code does
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        config = uvicorn.Config(app, lifespan="on", ws_per_message_deflate=False,
                                log_level="warning")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]},
                                       daemon=True)
        self.thread.start()
        wait_for(lambda: self.server.started or not self.thread.is_alive(), 30.0, "uvicorn")
        assert self.server.started, "uvicorn did not start"

    def url(self, query: str = "") -> str:
        return f"ws://127.0.0.1:{self.port}/ws/telemetry" + (f"?{query}" if query else "")

    def close(self) -> None:
        self.server.should_exit = True
        self.thread.join(15.0)
        self.sock.close()


@pytest.fixture(scope="module")
def loop():
    lp = LoopProcess()
    client = lp.start(timeout=START_TIMEOUT)
    yield lp, client
    lp.stop()


@pytest.fixture(scope="module")
def server(loop):
    s = Server(loop[1], max_unacked=4)
    yield s
    s.close()


@pytest.fixture(scope="module")
def token_server(loop):
    s = Server(loop[1], token=TOKEN)
    yield s
    s.close()



def wait_for(predicate, timeout: float = 30.0, what: str = "condition"):
    return _wait_for(predicate, what, timeout)


def recv(ws, timeout: float = 10.0) -> dict:
    return orjson.loads(ws.recv(timeout=timeout))


def recv_type(ws, kind: str, timeout: float = 10.0, limit: int = 1000) -> dict:
    for _ in range(limit):
        msg = recv(ws, timeout)
        if msg["type"] == kind:
            return msg
    raise AssertionError(f"no {kind!r} message in {limit} messages")


def frames(ws, n: int) -> list[dict]:
    return [recv_type(ws, "frame") for _ in range(n)]


def closed_with(ws, timeout: float = 10.0) -> tuple[int, str, list[dict]]:
    """Read until the server closes; (code, reason, messages received before)."""
    got = []
    with pytest.raises(ConnectionClosed) as info:
        for _ in range(100):
            got.append(recv(ws, timeout))
    rcvd = info.value.rcvd
    assert rcvd is not None, "closed without a close frame"
    return rcvd.code, rcvd.reason, got


# ----------------------------------------------------------------------------- tests


def test_same_origin_rules():
    assert same_origin(None, "127.0.0.1:8000")  # not a browser
    assert same_origin("http://127.0.0.1:8000", "127.0.0.1:8000")
    assert same_origin("http://example.org:8000", "example.org:8000")
    assert same_origin("http://Example.org", "example.org")  # default port 80 on both
    assert same_origin("https://example.org", "example.org:443")
    assert same_origin("http://localhost:8000", "127.0.0.1:8000")
    assert same_origin("http://[::1]:8000", "192.168.1.5:8000")
    assert not same_origin("http://localhost:9000", "127.0.0.1:8000")
    assert not same_origin("http://evil.example", "127.0.0.1:8000")
    assert not same_origin("http://evil.example:8000", "example.org:8000")
    assert not same_origin("null", "127.0.0.1:8000")
    assert not same_origin("file://", "127.0.0.1:8000")
    assert not same_origin("http://127.0.0.1:99999", "127.0.0.1:8000")
    assert not same_origin("http://127.0.0.1:8000", "")


def test_hub_rejects_bad_settings(loop):
    client = loop[1]
    for kw in ({"default_fps": 5}, {"default_fps": 30.0}, {"max_lag_s": 0}, {"max_unacked": 0},
               {"decimate_hz": float("nan")}):
        with pytest.raises(ValueError):
            TelemetryHub(client, **kw)


def test_hello_and_frames_follow_the_documented_schema(server):
    doc = DOC.read_text()
    documented = set(re.findall(r"`([A-Za-z_][A-Za-z0-9_]*)`", doc))
    with connect(server.url()) as ws:
        hello = recv(ws)
        assert hello["type"] == "hello" and set(hello) == HELLO_KEYS
        assert hello["fps"] == 30 and hello["subscribed"] == list(DEFAULT_CHANNELS)
        assert hello["rate_hz"] <= 1000.0 and hello["step"] == 4
        assert hello["fields"] == ["t", *(f for c in DEFAULT_CHANNELS for f in WS_CHANNELS[c])]
        got = frames(ws, 20)
    fields = {f for fs in WS_CHANNELS.values() for f in fs} | set(hello["fields"])
    for key in HELLO_KEYS | FRAME_KEYS | GAP_KEYS | set(FRAME_STATS) | set(WS_CHANNELS):
        assert key in documented, f"{key!r} is not documented in {DOC.name}"
    for f in fields:  # numbered fields are documented as name_N
        assert f in documented or re.sub(r"_\d+$", "_N", f) in documented, f
    prev = None
    for f in got:
        assert set(f) == FRAME_KEYS and f["type"] == "frame"
        assert list(f["data"]) == hello["fields"]
        assert set(f["stats"]) == set(FRAME_STATS) and f["stats"]["state"] == "running"
        assert f["k1"] >= f["k0"] and f["step"] == 4
        lengths = {len(v) for v in f["data"].values()}
        assert lengths == {f["n"]}, lengths
        t = np.array(f["data"]["t"])
        k = np.rint(t * 4000.0) - 1  # t = (k + 1) T
        assert np.all(np.diff(t) > 0)
        assert np.all(np.diff(t) >= 1e-3 - 1e-9)  # decimated to <= 1 kHz
        assert np.all(k % 4 == 0) and np.all((k >= f["k0"]) & (k < f["k1"]))
        if f["n"]:
            assert k[-1] >= f["k1"] - 4  # nothing held back inside the range
        if prev is not None:
            assert f["seq"] == prev["seq"] + 1
            if f["gap"] == 0:
                assert f["k0"] == prev["k1"]  # contiguous
            if prev["n"] and f["n"]:
                assert t[0] > prev["data"]["t"][-1]
        d = {key: np.array(v, dtype=float) for key, v in f["data"].items()}
        np.testing.assert_allclose(
            d["err_est_true"], np.hypot(d["ee_est_x"] - d["ee_true_x"],
                                        d["ee_est_y"] - d["ee_true_y"]), atol=2e-7)
        np.testing.assert_allclose(
            d["err_des_true"], np.hypot(d["ee_des_x"] - d["ee_true_x"],
                                        d["ee_des_y"] - d["ee_true_y"]), atol=2e-7)
        assert set(np.unique(d["controller_enabled"])) <= {0.0, 1.0}
        prev = f
    assert sum(f["n"] for f in got) > 0


def test_fps_parameter_is_honoured(server):
    counts = {}
    rows = {}
    for fps in (10, 60):
        with connect(server.url(f"fps={fps}")) as ws:
            assert recv(ws)["fps"] == fps
            recv_type(ws, "frame")
            t_end = time.monotonic() + 2.0
            got = []
            while time.monotonic() < t_end:
                got.append(recv_type(ws, "frame"))
            counts[fps] = len(got)
            rows[fps] = float(np.median([f["k1"] - f["k0"] for f in got]))
    assert counts[10] >= 0.5 * 2 * 10 and counts[60] >= 0.5 * 2 * 60
    assert counts[60] > 2 * counts[10]
    assert rows[10] > 2 * rows[60]  # ~400 vs ~67 samples per frame


@pytest.mark.parametrize("query, needle", [
    ("fps=5", "fps must be an integer from 10 to 60"),
    ("fps=61", "fps must be an integer from 10 to 60"),
    ("fps=abc", "fps must be an integer from 10 to 60"),
    ("fps=30.5", "fps must be an integer from 10 to 60"),
    ("channels=ee,bogus", "unknown channel(s) 'bogus'"),
    ("ack=maybe", "ack must be 1 or 0"),
    ("colour=red", "unknown query parameter(s)"),
])
def test_bad_parameters_are_rejected_with_a_reason(server, query, needle):
    with connect(server.url(query)) as ws:
        code, reason, got = closed_with(ws)
    assert code == 1008 and needle in reason, (code, reason)
    assert [m["type"] for m in got] == ["error"] and needle in got[0]["message"]
    if "channel" in needle:
        assert got[0]["allowed"] == list(WS_CHANNELS)


def test_channel_subscription_by_query_and_message(server):
    with connect(server.url("channels=ee,error")) as ws:
        hello = recv(ws)
        assert hello["subscribed"] == ["ee", "error"]
        f = recv_type(ws, "frame")
        assert list(f["data"]) == ["t", *WS_CHANNELS["ee"], *WS_CHANNELS["error"]]
        ws.send(orjson.dumps({"subscribe": ["kappa", "shape"]}).decode())
        sub = recv_type(ws, "subscribed")
        assert sub["channels"] == ["kappa", "shape"]
        f = recv(ws)
        assert f["type"] == "frame"  # the first message after "subscribed" is a new frame
        assert list(f["data"]) == ["t", *WS_CHANNELS["kappa"], *WS_CHANNELS["shape"]]
        # bad requests: an error listing what is allowed, nothing changes
        for bad, needle, allowed in (
                ({"subscribe": ["kappa", "nope"]}, "unknown channel(s) 'nope'", WS_CHANNELS),
                ({"subscribe": "kappa"}, "subscribe takes a list", WS_CHANNELS),
                ({"subscribe": ["ee"], "ack": "x"}, "ack takes a frame seq", None),
                ({"unsubscribe": []}, "unknown message key(s)", ["subscribe", "ack"]),
                ([1, 2], "messages must be JSON objects", ["subscribe", "ack"]),
                ({"ack": -1}, "ack takes a frame seq", None)):
            ws.send(orjson.dumps(bad).decode())
            err = recv_type(ws, "error")
            assert needle in err["message"], (bad, err)
            if allowed is not None:
                assert err["allowed"] == list(allowed), err
        ws.send("not json")
        assert "JSON" in recv_type(ws, "error")["message"]
        f = recv_type(ws, "frame")
        assert list(f["data"]) == ["t", *WS_CHANNELS["kappa"], *WS_CHANNELS["shape"]]
    with connect(server.url("channels=")) as ws:  # stats and events only
        assert recv(ws)["fields"] == ["t"]
        f = recv_type(ws, "frame")
        assert list(f["data"]) == ["t"] and "stats" in f


def test_loop_events_arrive_in_the_frames(loop, server):
    _, client = loop
    assert hasattr(client, "events_since"), "the loop client has lost events_since"
    with connect(server.url("channels=")) as ws:
        recv_type(ws, "frame")
        reply = client.command("set_controller", enabled=False)
        assert reply["ok"], reply
        for _ in range(300):
            f = recv_type(ws, "frame")
            hits = [e for e in f["events"]
                    if e["type"] == "command" and e.get("name") == "set_controller"]
            if hits:
                break
        else:
            raise AssertionError("the command's event did not arrive")
        assert hits[0]["k"] == reply["k"] and isinstance(hits[0]["seq"], int)
    with connect(server.url("channels=")) as ws:  # and it is in a newcomer's history
        assert any(e.get("name") == "set_controller" for e in recv(ws)["recent_events"])


def test_a_foreign_origin_is_refused_before_the_handshake(server):
    with pytest.raises(InvalidStatus) as info:
        with connect(server.url(), origin="http://evil.example"):
            pass
    assert info.value.response.status_code == 403
    assert b"not allowed" in info.value.response.body
    with pytest.raises(InvalidStatus):
        with connect(server.url(), origin="http://localhost:1"):
            pass
    for origin in (f"http://127.0.0.1:{server.port}", f"http://localhost:{server.port}"):
        with connect(server.url(), origin=origin) as ws:
            assert recv(ws)["type"] == "hello"
    assert server.hub.stats()["rejected_origin"] >= 2


def test_token_is_required_when_set(token_server):
    for query, needle in (("", "token required"), ("token=wrong", "invalid token")):
        with connect(token_server.url(query)) as ws:
            code, reason, got = closed_with(ws)
        assert code == 1008 and needle in reason and got == []
    with connect(token_server.url(f"token={TOKEN}&fps=20")) as ws:
        hello = recv(ws)
        assert hello["type"] == "hello" and hello["fps"] == 20
        assert recv_type(ws, "frame")["n"] >= 0


def test_ack_mode_bounds_the_frames_in_flight(server):
    with connect(server.url("ack=1&fps=30")) as ws:
        hello = recv(ws)
        assert hello["ack"] is True and hello["max_unacked"] == 4
        got = [recv(ws) for _ in range(4)]
        assert [f["type"] for f in got] == ["frame"] * 4
        with pytest.raises(TimeoutError):  # the window is full: nothing more comes
            ws.recv(timeout=0.4)  # (shorter than max_lag_s: the next frames stay fresh)
        ws.send(orjson.dumps({"ack": got[1]["seq"]}).decode())  # frees two slots
        more = [recv(ws) for _ in range(2)]
        assert [f["seq"] for f in more] == [got[-1]["seq"] + 1, got[-1]["seq"] + 2]
        with pytest.raises(TimeoutError):
            ws.recv(timeout=1.5)  # > max_lag_s: the next frame is stale now
        ws.send(orjson.dumps({"ack": more[-1]["seq"]}).decode())
        gap = recv(ws)
        assert gap["type"] == "gap" and set(gap) == GAP_KEYS
        assert gap["skipped_frames"] > 0 and gap["skipped_samples"] > 0
        assert gap["from_k"] == more[-1]["k1"]
        f = recv(ws)
        assert f["type"] == "frame" and f["k0"] == gap["to_k"]
        assert f["seq"] == more[-1]["seq"] + 1 + gap["skipped_frames"]


def stall_once(client, port: int, stall: float, counted: dict) -> tuple[int, int]:
    """A control window, then a raw client that stops reading for ``stall`` s and gets a gap
    notice on resuming; returns the overruns (control window, stall window)."""
    o0 = client.stats()["overruns"]
    time.sleep(stall)  # control window: no stalled client
    control = client.stats()["overruns"] - o0
    raw = RawClient(f"ws://127.0.0.1:{port}/ws/telemetry", timeout=10.0)
    try:
        assert raw.recv()["type"] == "hello"
        for _ in range(3):
            assert raw.recv()["type"] == "frame"
        o1 = client.stats()["overruns"]
        counted["window"], t0 = True, time.monotonic()
        time.sleep(stall)  # the raw client stops reading
        counted["window"] = False
        counted["elapsed"] += time.monotonic() - t0
        during = client.stats()["overruns"] - o1
        seen = []
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:  # resume: the stale backlog, then the notice
            m = raw.recv()
            seen.append(m["type"])
            if m["type"] == "gap":
                break
        assert seen[-1] == "gap", seen[-5:]
        assert m["skipped_samples"] > 0 and m["skipped_frames"] > 0
        assert raw.recv()["type"] == "frame"
    finally:
        raw.close()
    return control, during


def test_a_stalled_client_costs_the_loop_and_the_others_nothing(loop, server):
    """A raw client with a tiny receive buffer stops reading for 3 s: the loop's overrun
    counter does not move, a normal client keeps receiving frames at ~fps, the stalled one
    gets a gap notice when it resumes. Overruns on a machine busy with other work are not
    ours: a stall window passes with no more overruns than its control window just before,
    and up to 3 attempts are made (a stall that really cost the loop fails all of them)."""
    _, client = loop
    fps, stall = 30, 3.0
    counted = {"frames": 0, "gaps": 0, "window": False, "elapsed": 0.0}
    stop = threading.Event()

    def normal_client():
        with connect(server.url(f"fps={fps}")) as ws:
            recv(ws)
            counted["ready"] = True
            while not stop.is_set():
                m = recv(ws)
                if counted["window"]:
                    counted["frames"] += m["type"] == "frame"
                counted["gaps"] += m["type"] == "gap"

    t = threading.Thread(target=normal_client, daemon=True)
    t.start()
    try:
        wait_for(lambda: counted.get("ready"), 20.0, "the normal client")
        attempts = []
        for _ in range(3):
            control, during = stall_once(client, server.port, stall, counted)
            attempts.append((control, during))
            if during == 0 or during <= control:
                break
        else:
            raise AssertionError(f"overruns while a client stalled (control, stall): "
                                 f"{attempts}")
    finally:
        stop.set()
        t.join(15.0)
    assert counted["frames"] >= 0.5 * fps * counted["elapsed"], counted
    assert counted["gaps"] == 0
    hub = server.hub.stats()
    assert hub["gap_notices"] >= 1 and hub["skipped_samples"] > 0


def test_hub_statistics_and_stop(loop):
    s = Server(loop[1])
    try:
        with connect(s.url("fps=10")) as ws1, connect(s.url("fps=10")) as ws2:
            recv(ws1)
            recv(ws2)
            frames(ws1, 3)
            frames(ws2, 3)
            st = s.hub.stats()
            assert st["clients"] == 2 and len(st["groups"]) == 1  # one group, one encode
            g = st["groups"][0]
            assert g["clients"] == 2 and g["encode_us_mean"] > 0 and g["bytes_per_frame"] > 0
            assert st["frames_sent"] >= 6 and st["frames_encoded"] < st["frames_sent"]
            assert math.isfinite(g["encode_us_max"])
            s.close()  # uvicorn shuts down: the clients are closed
            with pytest.raises(ConnectionClosed):
                for _ in range(100):
                    ws1.recv(timeout=10.0)
        assert s.hub.stats()["clients"] == 0 and not s.hub.running
    finally:
        s.close()


def test_channel_table_is_the_one_source_of_the_channel_lists():
    from server import channels as chmod
    from server.telemetry import CHANNEL_INDEX, TELEMETRY_CHANNELS
    from server.ws import INT_FIELDS

    assert TELEMETRY_CHANNELS == tuple(c.name for c in chmod.CHANNELS if c.ring)
    assert list(CHANNEL_INDEX) == list(TELEMETRY_CHANNELS)
    assert list(WS_CHANNELS) == list(chmod.WS_GROUPS)
    for group, fields in WS_CHANNELS.items():
        assert set(fields) == {c.name for c in chmod.CHANNELS if c.group == group}
    assert INT_FIELDS == {c.name for c in chmod.CHANNELS if c.group and c.kind != "float"}
    table = chmod.channel_table(["off", "paper"])
    rows = {r["name"]: r for r in table}
    sent = {f for fs in WS_CHANNELS.values() for f in fs} | {"t"}
    assert set(rows) == sent
    for r in table:  # a WebSocket field is a ring column or says where it comes from
        assert r["ring"] or r["source"], r
        assert r["type"] in chmod.KINDS and (r["codes"] is not None) == (r["type"] == "code")
    assert rows["err_est_true"]["derived"] and rows["err_des_true"]["source"] == "err_true"
    assert rows["controller_mode_code"]["codes"] == ["off", "paper"]
    assert rows["err_est"]["display"] == {"unit": "mm", "scale": 1000.0, "digits": 3}
