"""The parent's handle on a running loop process: commands and their replies, the event log,
the statistics, telemetry readers."""

from __future__ import annotations

import collections
import itertools
import math
import queue
import threading
import time
from typing import Any

from estimator_core.controller import CONTROLLER_MODES
from server.loop.stats import BOOL_STATS, INT_STATS, LOOP_STATES, SCHEDULING, STATS_FIELDS
from server.telemetry import RingReader, SharedRecord, TelemetryRing

EVENT_HISTORY = 1000  # events the client keeps


class LoopClient:
    """The parent's handle on a running loop: commands, statistics, telemetry readers.
    Thread-safe (replies are routed by request id by one background thread)."""

    def __init__(self, cmd_q, reply_q, stats_name: str, ring_name: str, is_alive):
        self._cmd_q, self._reply_q = cmd_q, reply_q
        self._stats = SharedRecord.attach(stats_name, STATS_FIELDS)
        self.ring = TelemetryRing.attach(ring_name)
        self._is_alive = is_alive
        self._ids = itertools.count(1)
        self._cond = threading.Condition()
        self._replies: dict[int, dict] = {}
        self._waiting: set[int] = set()
        self.events: list[dict] = []  # unsolicited messages (e.g. an error report)
        self._log: collections.deque = collections.deque(maxlen=EVENT_HISTORY)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._dispatch, name="loop-replies", daemon=True)
        self._thread.start()

    def _dispatch(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._reply_q.get(timeout=0.1)
            except queue.Empty:
                continue
            except (EOFError, OSError, ValueError):
                return
            with self._cond:
                rid = msg.get("id")
                if rid in self._waiting:
                    self._replies[rid] = msg
                    self._cond.notify_all()
                elif rid is None and msg.get("event") == "log":
                    self._log.extend(msg.get("entries", ()))
                    self._cond.notify_all()
                elif rid is None:
                    self.events.append(msg)
                # else: the caller timed out; drop the late reply

    def command(self, name: str, timeout: float = 5.0, **kwargs) -> dict:
        """Send one command and wait for its reply: {"ok", "k", "result" | "error", "id"}.
        Raises TimeoutError without a reply in ``timeout`` s, RuntimeError if the loop
        process is not running."""
        if not self._is_alive():
            raise RuntimeError("the loop process is not running")
        rid = next(self._ids)
        with self._cond:
            self._waiting.add(rid)
        try:
            self._cmd_q.put({"id": rid, "name": name, "kwargs": kwargs})
            deadline = time.monotonic() + timeout
            with self._cond:
                while rid not in self._replies:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise TimeoutError(f"no reply to {name!r} within {timeout:g} s")
                    self._cond.wait(min(left, 0.2))
                    if rid not in self._replies and not self._is_alive():
                        raise RuntimeError(f"the loop process ended before replying to "
                                           f"{name!r}")
                return self._replies.pop(rid)
        finally:
            with self._cond:
                self._waiting.discard(rid)
                self._replies.pop(rid, None)

    def events_since(self, seq: int) -> tuple[list[dict], int]:
        """Events the loop logged with ``seq`` >= the given one (each ``{"seq", "k", "type",
        ...}``; the newest :data:`EVENT_HISTORY` are kept) and the next seq to ask for."""
        with self._cond:
            out = [e for e in self._log if e["seq"] >= seq]
            nxt = self._log[-1]["seq"] + 1 if self._log else seq
        return out, max(nxt, seq)

    def stats(self) -> dict:
        """A consistent snapshot of the loop statistics (see :data:`STATS_FIELDS`; ``state``
        as a name, counters as ints, ``heartbeat_age_s`` against this process's monotonic
        clock)."""
        raw = self._stats.snapshot()
        out: dict[str, Any] = {}
        for k, v in raw.items():
            if k == "state":
                out[k] = LOOP_STATES[int(v)] if math.isfinite(v) else "starting"
            elif k in INT_STATS:
                out[k] = int(v) if math.isfinite(v) else 0
            elif k in BOOL_STATS:
                out[k] = bool(v) if math.isfinite(v) else False
            else:
                out[k] = v
        hb = raw["heartbeat"]
        out["heartbeat_age_s"] = time.monotonic() - hb if math.isfinite(hb) else math.inf
        if math.isfinite(raw["controller_mode_code"]):
            out["controller_mode"] = CONTROLLER_MODES[int(raw["controller_mode_code"])]
        code = raw.get("scheduling_code", math.nan)
        out["scheduling"] = SCHEDULING[int(code)] if math.isfinite(code) else "normal"
        return out

    def reader(self, start: str | int = "now", max_lag_s: float = 1.0) -> RingReader:
        """A telemetry reader with its own cursor (see :class:`server.telemetry.RingReader`)."""
        return RingReader(self.ring, start=start, max_lag_s=max_lag_s)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.ring.close()
        self._stats.close()

