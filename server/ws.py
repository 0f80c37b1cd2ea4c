"""Telemetry WebSocket ``/ws/telemetry``: frames of the loop's samples at 10-60 frames/s.

Schema: ``docs/telemetry.md``. Structure:

* :class:`TelemetryHub` owns one *group* per distinct (fps, channel set). A group has one
  :class:`~server.telemetry.RingReader` and one producer task that, every 1/fps s, reads the
  samples since its last frame (decimated to <= 1 kHz), builds the frame and encodes it once
  (orjson, one ``str`` shared by all the group's clients) into a short buffer of recent frames
  (a little more than ``max_lag_s``).
* Each client has its own cursor (the sequence number of the next frame to send) and its own
  sender task. The producer never waits for a client: it appends the frame and wakes the
  senders. A sender whose next frame is older than ``max_lag_s`` (it was blocked in a send, or
  in ack mode it did not acknowledge) skips to the newest frame and first sends a ``gap``
  message with the number of skipped samples (and the events of the skipped frames).
* In flight per client: one frame awaited by the sender (uvicorn's send waits while the
  transport buffer is above its high-water mark) plus what the kernel buffers hold; with
  ``?ack=1`` additionally at most ``max_unacked`` frames not yet acknowledged by
  ``{"ack": seq}`` (browsers read sockets eagerly into an unbounded queue, so TCP back
  pressure alone does not bound their backlog). :func:`tune_listen_socket` keeps the
  kernel's unsent queue small (otherwise it autotunes to megabytes, ~100 frames).

Nothing here blocks the event loop for long: a ring read and an encode take tens of
microseconds per frame; :meth:`LoopClient.events_since` runs in a worker thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
import math
import socket
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import orjson
from starlette.websockets import WebSocket

from estimator_core.tunables import CONTROLLER_MODES
from server.channels import (
    CHANNELS,
    INT_CHANNELS,
    PROTOCOL_VERSION,
    SCHEMA_VERSION,
    WS_GROUP_FIELDS,
    channel_table,
)
from server.protocol import Event
from server.telemetry import LOOP_MODES, SAMPLE_RATE_HZ, TELEMETRY_CHANNELS

log = logging.getLogger("flexrig.ws")

PATH = "/ws/telemetry"
FPS_MIN, FPS_MAX, FPS_DEFAULT = 10, 60, 30
DECIMATE_HZ = 1000.0
CLOSE_POLICY = 1008  # rejected: origin, token, bad parameters
CLOSE_GOING_AWAY = 1001  # the server shuts down
CLOSE_TRY_AGAIN = 1013  # the hub is not running
MAX_CLIENT_MESSAGE = 4096  # characters
QUERY_PARAMETERS = ("fps", "channels", "ack", "token")
CLIENT_MESSAGE_KEYS = ("subscribe", "ack")


#: Subscribable channels -> the frame's ``data`` fields they carry (``t`` always comes along);
#: the ``group`` column of the channel table (server.channels).
WS_CHANNELS: dict[str, tuple[str, ...]] = dict(WS_GROUP_FIELDS)
#: Channels a client gets without asking (``shape`` is for drawing the link: opt-in).
DEFAULT_CHANNELS: tuple[str, ...] = tuple(c for c in WS_CHANNELS if c != "shape")
#: Fields sent as integers (null only if the loop wrote NaN): the table's int and code types.
INT_FIELDS = INT_CHANNELS
#: Ring column of a field whose name differs from it; ``err_est_true`` is computed.
_SOURCE = {c.name: c.source for c in CHANNELS if not c.ring and not c.derived}
#: The per-frame ``stats`` object (fields of LoopClient.read_stats(), normalised there).
FRAME_STATS = ("state", "sample_index", "rtf_last", "rtf_min", "overruns", "lateness_p99_ms",
               "compute_us_per_sample", "heartbeat_age_s")
_JSON_OPTS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def _dumps(obj: Any) -> str:
    return orjson.dumps(obj, option=_JSON_OPTS, default=str).decode()


def _controller_modes() -> list[str]:
    return list(CONTROLLER_MODES)


def hello_message(facts: dict[str, Any], *, client_id: int, fps: int, ack: bool,
                  subscribed: list[str], fields: list[str],
                  recent_events: list[dict]) -> dict[str, Any]:
    """The first message to a client (``docs/telemetry.md``): its connection, the hub's
    static ``facts`` (:meth:`TelemetryHub.describe`) and the newest events."""
    return {"type": "hello", "client_id": client_id, "fps": fps, "ack": ack,
            "subscribed": subscribed, "fields": fields, **facts,
            "recent_events": recent_events}


# ----------------------------------------------------------------------------- parameters


class TelemetryRequestError(ValueError):
    """A bad query parameter or client message; the message says what and what is allowed."""

    def __init__(self, message: str, **detail: Any):
        super().__init__(message)
        self.message = message
        self.detail = detail


def parse_fps(value: str | None) -> int:
    """``fps`` query value -> int in [FPS_MIN, FPS_MAX] (None: the default)."""
    if value is None:
        return FPS_DEFAULT
    text = value.strip()
    if not (text.isdigit() and FPS_MIN <= int(text) <= FPS_MAX):
        raise TelemetryRequestError(
            f"fps must be an integer from {FPS_MIN} to {FPS_MAX}, got {value!r}",
            allowed={"min": FPS_MIN, "max": FPS_MAX})
    return int(text)


def parse_channels(value: Iterable[str] | str | None) -> frozenset[str]:
    """Channel names (a list or a comma-separated string; None: the default set)."""
    if value is None:
        return frozenset(DEFAULT_CHANNELS)
    if isinstance(value, str):
        names = [v.strip() for v in value.split(",") if v.strip()]
    elif isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
        names = [v.strip() for v in value]
    else:
        raise TelemetryRequestError(
            f"channels must be a list of channel names, got {value!r}; allowed: "
            f"{', '.join(WS_CHANNELS)}", allowed=list(WS_CHANNELS))
    unknown = [n for n in names if n not in WS_CHANNELS]
    if unknown:
        raise TelemetryRequestError(
            f"unknown channel(s) {', '.join(map(repr, unknown))}; allowed: "
            f"{', '.join(WS_CHANNELS)}", allowed=list(WS_CHANNELS), unknown=unknown)
    return frozenset(names)


def parse_ack(value: str | None) -> bool:
    if value is None:
        return False
    v = value.strip().lower()
    if v in ("1", "true", "yes"):
        return True
    if v in ("0", "false", "no"):
        return False
    raise TelemetryRequestError(f"ack must be 1 or 0, got {value!r}", allowed=["0", "1"])


def ordered_channels(channels: Iterable[str]) -> list[str]:
    s = set(channels)
    return [c for c in WS_CHANNELS if c in s]


# ----------------------------------------------------------------------------- origin


_LOOPBACK = frozenset({"localhost", "127.0.0.1", "::1"})


def _host_port(netloc: str, default_port: int) -> tuple[str, int] | None:
    try:
        u = urlsplit("//" + netloc.strip())
        host, port = u.hostname, u.port
    except ValueError:
        return None
    if not host:
        return None
    return host.lower(), (default_port if port is None else port)


def same_origin(origin: str | None, host_header: str) -> bool:
    """Default Origin check of the handshake. Allowed: no Origin (not a browser); an Origin
    whose host:port is the Host header's; a localhost / 127.0.0.1 / [::1] Origin on the same
    port. Everything else (other sites, ``null``, malformed) is refused."""
    if origin is None:
        return True
    try:
        u = urlsplit(origin.strip())
        o_host, o_port = u.hostname, u.port
    except ValueError:
        return False
    if u.scheme not in ("http", "https") or not o_host:
        return False
    default = 443 if u.scheme == "https" else 80
    o = (o_host.lower(), default if o_port is None else o_port)
    h = _host_port(host_header or "", default)
    if h is None:
        return False
    return o == h or (o[0] in _LOOPBACK and o[1] == h[1])


def _allow_all(origin: str | None, host_header: str) -> bool:
    return True


# ----------------------------------------------------------------------------- sockets


NOTSENT_LOWAT = 16384  # bytes


def tune_listen_socket(sock, notsent_lowat: int = NOTSENT_LOWAT) -> bool:
    """Limit the bytes the kernel queues unsent per connection (TCP_NOTSENT_LOWAT on the
    listening socket; accepted sockets inherit it). Without it the send buffer autotunes to
    megabytes (~100 frames): a client that stops reading would not block its sender for
    seconds and would get a stale backlog instead of a gap notice. False: not supported."""
    opt = getattr(socket, "TCP_NOTSENT_LOWAT",
                  25 if sys.platform.startswith("linux") else
                  0x201 if sys.platform == "darwin" else None)
    if opt is None:
        return False
    try:
        sock.setsockopt(socket.IPPROTO_TCP, opt, int(notsent_lowat))
    except OSError:
        return False
    return True


# ----------------------------------------------------------------------------- frames


class FrameEncoder:
    """Builds and encodes the frames of one channel set (JSON text, NaN -> null)."""

    def __init__(self, channels: Iterable[str], ring_channels: tuple[str, ...]):
        self.channels = ordered_channels(channels)
        col = {name: i for i, name in enumerate(ring_channels)}
        need = ["t", "ee_est_x", "ee_est_y", "ee_true_x", "ee_true_y"]
        fields = [f for ch in self.channels for f in WS_CHANNELS[ch]]
        missing = sorted({_SOURCE.get(f, f) for f in fields if f != "err_est_true"}
                         .union(need) - set(col))
        if missing:
            raise ValueError(f"the telemetry ring lacks the channel(s) {missing}")
        self.fields = fields
        self._t = col["t"]
        self._float = [(f, col[_SOURCE.get(f, f)]) for f in fields
                       if f not in INT_FIELDS and f != "err_est_true"]
        self._float_idx = np.array([i for _, i in self._float], dtype=np.intp)
        self._int = [(f, col[f]) for f in fields if f in INT_FIELDS]
        self._err = "err_est_true" in fields
        self._ee = (col["ee_est_x"], col["ee_est_y"], col["ee_true_x"], col["ee_true_y"])

    def data(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """The frame's ``data`` object of rows (n, n_channels): t as float64 rounded to 1 us,
        everything else float32 (NaN -> null) or int."""
        out: dict[str, np.ndarray] = {"t": np.round(rows[:, self._t], 6)}
        floats = np.ascontiguousarray(rows[:, self._float_idx].T, dtype=np.float32)
        for j, (name, _) in enumerate(self._float):
            out[name] = floats[j]
        if self._err:
            ex, ey, tx, ty = self._ee
            out["err_est_true"] = np.hypot(rows[:, ex] - rows[:, tx],
                                           rows[:, ey] - rows[:, ty]).astype(np.float32)
        for name, i in self._int:
            c = rows[:, i]
            out[name] = c.astype(np.int64) if np.all(np.isfinite(c)) else c.astype(np.float32)
        return {"t": out["t"], **{f: out[f] for f in self.fields}}

    def encode(self, *, seq: int, read, step: int, events: list, stats: dict) -> str:
        frame = {"type": "frame", "seq": seq, "k0": int(read.k0), "k1": int(read.k1),
                 "gap": int(read.gap), "n": int(read.rows.shape[0]), "step": step,
                 "data": self.data(read.rows), "events": events, "stats": stats}
        return _dumps(frame)


@dataclass(eq=False)
class _Frame:
    seq: int
    k0: int
    k1: int
    wall: float  # loop.time() when produced
    ev_lo: int  # hub event positions [ev_lo, ev_hi) carried by this frame
    ev_hi: int
    text: str


@dataclass(eq=False)
class _Group:
    fps: int
    channels: frozenset[str]
    encoder: FrameEncoder
    reader: Any
    frames: deque
    event_pos: int
    clients: set = field(default_factory=set)
    next_seq: int = 0
    task: asyncio.Task | None = None
    encode_s: float = 0.0
    encode_max_s: float = 0.0
    bytes_total: int = 0
    reader_gap: int = 0
    late_ticks: int = 0


@dataclass(eq=False)
class _Client:
    id: int
    ws: Any
    fps: int
    channels: frozenset[str]
    ack: bool
    group: _Group | None = None
    next_seq: int = 0
    last_k1: int | None = None
    last_ev: int | None = None
    inflight: deque = field(default_factory=deque)
    control: deque = field(default_factory=lambda: deque(maxlen=64))
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    connected: float = field(default_factory=time.monotonic)
    frames_sent: int = 0
    bytes_sent: int = 0
    gaps: int = 0
    skipped_samples: int = 0
    skipped_frames: int = 0
    sending_since: float | None = None


# ----------------------------------------------------------------------------- hub


class TelemetryHub:
    """Frames of the loop's telemetry for any number of WebSocket clients.

    ``client``: a :class:`server.loop.LoopClient` (``reader``, ``read_stats``, optionally
    ``events_since``). ``max_lag_s``: a client whose next frame is older than this skips
    ahead (and the group readers skip samples older than this). ``max_unacked``: frames in
    flight per client in ack mode. ``stall_close_s``: a client whose send stays blocked this
    long is dropped. Call :meth:`start` / :meth:`stop` from the app's lifespan."""

    def __init__(self, client, *, default_fps: int = FPS_DEFAULT, max_lag_s: float = 1.0,
                 decimate_hz: float = DECIMATE_HZ, max_unacked: int = 10,
                 event_poll_s: float = 0.05, stall_close_s: float = 30.0):
        if isinstance(default_fps, bool) or not isinstance(default_fps, int) \
                or not FPS_MIN <= default_fps <= FPS_MAX:
            raise ValueError(f"default_fps must be an integer from {FPS_MIN} to {FPS_MAX}, "
                             f"got {default_fps!r}")
        for name, v in (("max_lag_s", max_lag_s), ("decimate_hz", decimate_hz),
                        ("event_poll_s", event_poll_s), ("stall_close_s", stall_close_s)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a number > 0, got {v!r}")
        if isinstance(max_unacked, bool) or not isinstance(max_unacked, int) or max_unacked < 1:
            raise ValueError(f"max_unacked must be an integer >= 1, got {max_unacked!r}")
        self.client = client
        self.default_fps = default_fps
        self.max_lag_s = float(max_lag_s)
        self.decimate_hz = float(decimate_hz)
        self.max_unacked = max_unacked
        self.event_poll_s = float(event_poll_s)
        self.stall_close_s = float(stall_close_s)
        ring = getattr(client, "ring", None)
        self.ring_channels: tuple[str, ...] = tuple(getattr(ring, "channels", TELEMETRY_CHANNELS))
        self.sample_rate_hz = float(getattr(ring, "sample_rate_hz", SAMPLE_RATE_HZ))
        self.step = max(1, int(round(self.sample_rate_hz / self.decimate_hz)))
        FrameEncoder(DEFAULT_CHANNELS, self.ring_channels)  # fail now if the ring lacks columns
        self._groups: dict[tuple[int, frozenset[str]], _Group] = {}
        self._clients: dict[int, _Client] = {}
        self._next_client = 1
        self._events: deque[tuple[int, dict]] = deque(maxlen=1000)
        self._event_count = 0  # hub positions of the events received so far
        self._event_seq = 0  # the loop's next event seq to ask for
        self._events_fn = getattr(client, "events_since", None)
        self._stats_cache: tuple[float, dict] = (-math.inf, {})
        self._poller: asyncio.Task | None = None
        self._running = False
        self._stopping: asyncio.Event | None = None
        self._endpoints: set[asyncio.Task] = set()
        self._errors = 0
        self._last_error_log = -math.inf
        self.counters = {"connections": 0, "rejected_origin": 0, "rejected_token": 0,
                         "rejected_parameters": 0, "frames_encoded": 0, "frames_sent": 0,
                         "bytes_sent": 0, "gap_notices": 0, "skipped_samples": 0,
                         "skipped_frames": 0, "stalled_closed": 0, "replies_dropped": 0}

    # -- life cycle --------------------------------------------------------------------------
    async def start(self) -> None:
        """Start (idempotent): the event poller; groups start with their first client."""
        if self._running:
            return
        self._running = True
        self._stopping = asyncio.Event()
        if self._events_fn is not None:
            await self._poll_events_once()  # history first: new groups start after it
            self._poller = asyncio.create_task(self._poll_events(), name="ws-events")

    async def stop(self) -> None:
        """Close every client (1001), stop the groups and the poller (idempotent)."""
        if not self._running:
            return
        self._running = False
        assert self._stopping is not None
        self._stopping.set()
        if self._endpoints:
            await asyncio.wait(set(self._endpoints), timeout=3.0)
        tasks = [g.task for g in self._groups.values() if g.task is not None]
        if self._poller is not None:
            tasks.append(self._poller)
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._groups.clear()
        self._poller = None

    @property
    def running(self) -> bool:
        return self._running

    # -- statistics --------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Hub counters, one entry per group and per client (for /api/state or a report)."""
        now = time.monotonic()
        groups = []
        for g in self._groups.values():
            n = max(1, g.next_seq)
            groups.append({"fps": g.fps, "channels": ordered_channels(g.channels),
                           "clients": len(g.clients), "frames": g.next_seq,
                           "encode_us_mean": 1e6 * g.encode_s / n,
                           "encode_us_max": 1e6 * g.encode_max_s,
                           "bytes_per_frame": g.bytes_total / n, "reader_gap": g.reader_gap,
                           "late_ticks": g.late_ticks})
        clients = [{"id": c.id, "fps": c.fps, "channels": ordered_channels(c.channels),
                    "ack": c.ack, "connected_s": now - c.connected,
                    "frames_sent": c.frames_sent, "bytes_sent": c.bytes_sent, "gaps": c.gaps,
                    "skipped_samples": c.skipped_samples, "skipped_frames": c.skipped_frames,
                    "inflight": len(c.inflight),
                    "blocked_s": 0.0 if c.sending_since is None else now - c.sending_since}
                   for c in self._clients.values()]
        return {"running": self._running, "clients": len(self._clients),
                "errors": self._errors, **self.counters, "groups": groups,
                "client_list": clients}

    def describe(self) -> dict[str, Any]:
        """Static facts for a client (also in the hello message)."""
        return {"schema": SCHEMA_VERSION, "path": PATH, "fps_default": self.default_fps,
                "fps_min": FPS_MIN, "fps_max": FPS_MAX,
                "channels": {c: list(f) for c, f in WS_CHANNELS.items()},
                "default_channels": list(DEFAULT_CHANNELS),
                "sample_rate_hz": self.sample_rate_hz, "step": self.step,
                "rate_hz": self.sample_rate_hz / self.step, "max_lag_s": self.max_lag_s,
                "max_unacked": self.max_unacked, "controller_modes": _controller_modes(),
                "loop_modes": list(LOOP_MODES), "protocol": PROTOCOL_VERSION,
                "channel_table": channel_table(_controller_modes())}

    def _loop_stats(self, now: float) -> dict[str, Any]:
        t, cached = self._stats_cache
        if now - t < 0.005:
            return cached
        try:
            s = self.client.read_stats()
        except Exception as err:  # the loop is gone or its record is stuck
            out: dict[str, Any] = {k: None for k in FRAME_STATS}
            out["state"] = f"unavailable: {type(err).__name__}"
        else:
            out = {k: getattr(s, k) for k in FRAME_STATS}
        self._stats_cache = (now, out)
        return out

    # -- events ------------------------------------------------------------------------------
    async def _poll_events_once(self) -> None:
        try:
            events, nxt = await asyncio.to_thread(self._events_fn, self._event_seq)
        except Exception as err:
            self._log_error("events_since failed", err)
            return
        for ev in events or ():
            self._events.append((self._event_count, _safe_event(ev)))
            self._event_count += 1
        if isinstance(nxt, int):
            self._event_seq = nxt

    async def _poll_events(self) -> None:
        while True:
            await asyncio.sleep(self.event_poll_s)
            await self._poll_events_once()

    def _events_between(self, lo: int, hi: int) -> list[dict]:
        """Events at hub positions [lo, hi) still held."""
        if hi <= lo or not self._events:
            return []
        first = self._events[0][0]
        return [ev for pos, ev in list(self._events)[max(0, lo - first):] if pos < hi]

    # -- groups ------------------------------------------------------------------------------
    def _join(self, c: _Client, fps: int, channels: frozenset[str]) -> None:
        self._leave(c)
        key = (fps, channels)
        g = self._groups.get(key)
        if g is None:
            nbuf = int(math.ceil(fps * self.max_lag_s)) + 8
            g = _Group(fps=fps, channels=channels,
                       encoder=FrameEncoder(channels, self.ring_channels),
                       reader=self.client.reader(start="now", max_lag_s=self.max_lag_s),
                       frames=deque(maxlen=nbuf), event_pos=self._event_count)
            g.task = asyncio.create_task(self._produce(g), name=f"ws-group-{fps}")
            self._groups[key] = g
        g.clients.add(c)
        c.group, c.fps, c.channels = g, fps, channels
        c.next_seq, c.last_k1, c.last_ev = g.next_seq, None, None
        c.inflight.clear()
        c.wake.set()

    def _leave(self, c: _Client) -> None:
        g = c.group
        if g is None:
            return
        g.clients.discard(c)
        c.group = None
        if not g.clients:
            self._groups.pop((g.fps, g.channels), None)
            if g.task is not None:
                g.task.cancel()

    async def _produce(self, g: _Group) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / g.fps
        t_next = loop.time() + period
        while True:
            delay = t_next - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            now = loop.time()
            if now - t_next > period:  # the event loop was busy: slip, do not burst
                g.late_ticks += 1
                t_next = now
            t_next += period
            try:
                self._produce_one(g, now)
            except Exception as err:
                self._log_error("telemetry frame failed", err)

    def _produce_one(self, g: _Group, now: float) -> None:
        read = g.reader.read_new(decimate_to_hz=self.decimate_hz)
        ev_lo, ev_hi = g.event_pos, self._event_count
        events = self._events_between(ev_lo, ev_hi)
        g.event_pos = ev_hi
        stats = self._loop_stats(now)
        c0 = time.perf_counter()
        text = g.encoder.encode(seq=g.next_seq, read=read, step=self.step, events=events,
                                stats=stats)
        dt = time.perf_counter() - c0
        g.encode_s += dt
        g.encode_max_s = max(g.encode_max_s, dt)
        g.bytes_total += len(text)
        g.reader_gap += int(read.gap)
        g.frames.append(_Frame(g.next_seq, int(read.k0), int(read.k1), now, ev_lo, ev_hi, text))
        g.next_seq += 1
        self.counters["frames_encoded"] += 1
        for c in g.clients:
            c.wake.set()

    # -- per client --------------------------------------------------------------------------
    def _take(self, c: _Client, now: float) -> str | None:
        """The next message for c, or None (nothing new, or the ack window is full)."""
        if c.control:
            return c.control.popleft()
        g = c.group
        if g is None or not g.frames or c.next_seq > g.frames[-1].seq:
            return None
        if c.ack and len(c.inflight) >= self.max_unacked:
            return None
        newest = g.frames[-1]
        i = c.next_seq - g.frames[0].seq
        if i >= 0 and (now - g.frames[i].wall <= self.max_lag_s or i == len(g.frames) - 1):
            return self._sent(c, g.frames[i])
        # more than max_lag_s behind: skip to the newest frame, tell the client first
        base = c.last_k1 if c.last_k1 is not None else g.frames[max(i, 0)].k0
        ev_lo = c.last_ev if c.last_ev is not None else g.frames[max(i, 0)].ev_lo
        skipped = max(0, newest.k0 - base)
        frames = newest.seq - c.next_seq
        c.gaps += 1
        c.skipped_samples += skipped
        c.skipped_frames += frames
        self.counters["gap_notices"] += 1
        self.counters["skipped_samples"] += skipped
        self.counters["skipped_frames"] += frames
        c.control.append(self._sent(c, newest))
        return _dumps({"type": "gap", "skipped_samples": skipped, "skipped_frames": frames,
                       "from_k": base, "to_k": newest.k0, "gaps": c.gaps,
                       "total_skipped_samples": c.skipped_samples,
                       "events": self._events_between(ev_lo, newest.ev_lo)})

    def _sent(self, c: _Client, f: _Frame) -> str:
        c.next_seq, c.last_k1, c.last_ev = f.seq + 1, f.k1, f.ev_hi
        if c.ack:
            c.inflight.append(f.seq)
        c.frames_sent += 1
        self.counters["frames_sent"] += 1
        return f.text

    async def _sender(self, c: _Client) -> None:
        loop = asyncio.get_running_loop()
        while True:
            text = self._take(c, loop.time())
            if text is None:
                c.wake.clear()
                await c.wake.wait()
                continue
            c.sending_since = time.monotonic()
            try:
                async with asyncio.timeout(self.stall_close_s):
                    await c.ws.send({"type": "websocket.send", "text": text})
            except TimeoutError:
                self.counters["stalled_closed"] += 1
                raise
            finally:
                c.sending_since = None
            c.bytes_sent += len(text)
            self.counters["bytes_sent"] += len(text)

    def _reply(self, c: _Client, obj: dict) -> None:
        if len(c.control) == c.control.maxlen:
            self.counters["replies_dropped"] += 1
            return
        c.control.append(_dumps(obj))
        c.wake.set()

    def _on_message(self, c: _Client, msg: dict) -> None:
        text = msg.get("text")
        if text is None and msg.get("bytes") is not None:
            try:
                text = msg["bytes"].decode()
            except UnicodeDecodeError:
                text = ""
        try:
            if text is None or len(text) > MAX_CLIENT_MESSAGE:
                raise TelemetryRequestError(
                    f"messages must be JSON text of at most {MAX_CLIENT_MESSAGE} characters")
            try:
                body = orjson.loads(text)
            except orjson.JSONDecodeError:
                body = None
            if not isinstance(body, dict) or not body:
                raise TelemetryRequestError(
                    'messages must be JSON objects such as {"subscribe": ["ee", "error"]} or '
                    '{"ack": 12}', allowed=list(CLIENT_MESSAGE_KEYS))
            unknown = [k for k in body if k not in CLIENT_MESSAGE_KEYS]
            if unknown:
                raise TelemetryRequestError(
                    f"unknown message key(s) {unknown}; allowed: "
                    f"{', '.join(CLIENT_MESSAGE_KEYS)}", allowed=list(CLIENT_MESSAGE_KEYS))
            channels = None
            if "subscribe" in body:  # validate everything before changing anything
                if not isinstance(body["subscribe"], list):
                    raise TelemetryRequestError(
                        f"subscribe takes a list of channel names, got {body['subscribe']!r}; "
                        f"allowed: {', '.join(WS_CHANNELS)}", allowed=list(WS_CHANNELS))
                channels = parse_channels(body["subscribe"])
            ack = body.get("ack")
            if "ack" in body and (isinstance(ack, bool) or not isinstance(ack, int) or ack < 0):
                raise TelemetryRequestError(f"ack takes a frame seq (integer >= 0), got {ack!r}")
        except TelemetryRequestError as err:
            self._reply(c, {"type": "error", "message": err.message, **err.detail})
            return
        if ack is not None:
            while c.inflight and c.inflight[0] <= ack:
                c.inflight.popleft()
            c.wake.set()
        if channels is not None:
            self._join(c, c.fps, channels)
            self._reply(c, {"type": "subscribed", "fps": c.fps,
                            "channels": ordered_channels(channels),
                            "fields": ["t", *c.group.encoder.fields]})

    async def _receiver(self, c: _Client) -> None:
        while True:
            msg = await c.ws.receive()
            if msg["type"] == "websocket.disconnect":
                return
            if msg["type"] == "websocket.receive":
                self._on_message(c, msg)

    # -- the endpoint ------------------------------------------------------------------------
    async def serve(self, websocket, *, token: str | None = None,
                    check_origin: Callable[[str | None, str], bool] = same_origin) -> None:
        """Run one WebSocket connection (a Starlette WebSocket) until it ends."""
        headers = websocket.headers
        origin, host = headers.get("origin"), headers.get("host", "")
        if not check_origin(origin, host):
            self.counters["rejected_origin"] += 1
            await _deny(websocket, f"origin {origin!r} is not allowed for host {host!r}")
            return
        await websocket.accept()
        if not self._running:
            await _close(websocket, CLOSE_TRY_AGAIN, "telemetry is not running yet")
            return
        q = websocket.query_params
        if token is not None:
            given = q.get("token")
            if given is None or not hmac.compare_digest(given.encode(), token.encode()):
                self.counters["rejected_token"] += 1
                await _close(websocket, CLOSE_POLICY,
                             "token required: add ?token=<token>" if given is None
                             else "invalid token")
                return
        try:
            unknown = [k for k in q.keys() if k not in QUERY_PARAMETERS]
            if unknown:
                raise TelemetryRequestError(
                    f"unknown query parameter(s) {unknown}; allowed: "
                    f"{', '.join(QUERY_PARAMETERS)}", allowed=list(QUERY_PARAMETERS))
            fps = parse_fps(q.get("fps")) if "fps" in q else self.default_fps
            channels = parse_channels(q.get("channels"))
            ack = parse_ack(q.get("ack"))
        except TelemetryRequestError as err:
            self.counters["rejected_parameters"] += 1
            with contextlib.suppress(Exception):
                await websocket.send({"type": "websocket.send",
                                      "text": _dumps({"type": "error", "message": err.message,
                                                      **err.detail})})
            await _close(websocket, CLOSE_POLICY, err.message)
            return
        await self._run_client(websocket, fps, channels, ack)

    async def _run_client(self, websocket, fps: int, channels: frozenset[str],
                          ack: bool) -> None:
        c = _Client(id=self._next_client, ws=websocket, fps=fps, channels=channels, ack=ack)
        self._next_client += 1
        self.counters["connections"] += 1
        me = asyncio.current_task()
        if me is not None:
            self._endpoints.add(me)
        self._clients[c.id] = c
        tasks: list[asyncio.Task] = []
        try:
            self._join(c, fps, channels)
            hello = hello_message(self.describe(), client_id=c.id, fps=fps, ack=ack,
                                  subscribed=ordered_channels(channels),
                                  fields=["t", *c.group.encoder.fields],
                                  recent_events=[ev for _, ev in list(self._events)[-100:]])
            c.control.append(_dumps(hello))
            assert self._stopping is not None
            tasks = [asyncio.create_task(self._sender(c), name=f"ws-send-{c.id}"),
                     asyncio.create_task(self._receiver(c), name=f"ws-recv-{c.id}"),
                     asyncio.create_task(self._stopping.wait(), name=f"ws-stop-{c.id}")]
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for t in tasks:
                if t not in done:
                    t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
            if tasks[2] in done:
                await _close(websocket, CLOSE_GOING_AWAY, "server shutting down")
            elif tasks[0] in done and isinstance(tasks[0].exception(), TimeoutError):
                await _close(websocket, CLOSE_POLICY, "client too slow: a send was blocked "
                                                      f"for {self.stall_close_s:g} s")
        finally:
            for t in tasks:
                t.cancel()
            self._leave(c)
            self._clients.pop(c.id, None)
            if me is not None:
                self._endpoints.discard(me)

    def _log_error(self, what: str, err: BaseException) -> None:
        self._errors += 1
        now = time.monotonic()
        if now - self._last_error_log > 5.0:
            self._last_error_log = now
            log.error("%s: %s: %s", what, type(err).__name__, err)


def _safe_event(ev: Any) -> dict:
    """An event as a dict that encodes: a :class:`server.protocol.Event` (JSON-safe since the
    loop made it) as it is; anything else with odd values as strings, once, on arrival."""
    if isinstance(ev, Event):
        return ev.to_json()
    if not isinstance(ev, dict):
        ev = {"type": "unknown", "value": ev}
    try:
        return orjson.loads(orjson.dumps(ev, option=_JSON_OPTS, default=str))
    except (TypeError, orjson.JSONEncodeError):
        return {"type": str(ev.get("type", "unknown")), "repr": repr(ev)[:200]}


def _reason(text: str) -> str:
    """A close reason within the protocol's 123 bytes."""
    b = text.encode()
    if len(b) <= 123:
        return text
    return b[:120].decode(errors="ignore") + "..."


async def _close(websocket, code: int, reason: str) -> None:
    with contextlib.suppress(Exception):
        await asyncio.wait_for(websocket.close(code, _reason(reason)), 2.0)


async def _deny(websocket, message: str) -> None:
    """Refuse the handshake: HTTP 403 with the message (close 1008 where the server lacks
    the denial-response extension)."""
    if "websocket.http.response" in websocket.scope.get("extensions", {}):
        from starlette.responses import PlainTextResponse

        await websocket.send_denial_response(PlainTextResponse(message + "\n", 403))
    else:
        await websocket.close(CLOSE_POLICY, _reason(message))


# ----------------------------------------------------------------------------- route


def add_telemetry_route(app, hub: TelemetryHub, *, token: str | None,
                        check_origin: Callable[[str | None, str], bool] | bool | None = None,
                        path: str = PATH) -> None:
    """Register the telemetry WebSocket on a FastAPI/Starlette app. ``token``: required as
    ``?token=`` when not None. ``check_origin(origin, host_header) -> bool``: None or True ->
    :func:`same_origin`; False -> no check."""
    if check_origin is None or check_origin is True:
        check = same_origin
    elif check_origin is False:
        check = _allow_all
    elif callable(check_origin):
        check = check_origin
    else:
        raise TypeError(f"check_origin must be a callable, None or a bool, got {check_origin!r}")
    if token is not None and (not isinstance(token, str) or not token):
        raise ValueError("token must be a non-empty string or None")

    async def telemetry_ws(websocket: WebSocket) -> None:
        await hub.serve(websocket, token=token, check_origin=check)

    if hasattr(app, "add_api_websocket_route"):
        app.add_api_websocket_route(path, telemetry_ws, name="telemetry_ws")
    else:
        from starlette.routing import WebSocketRoute

        app.router.routes.append(WebSocketRoute(path, telemetry_ws, name="telemetry_ws"))
