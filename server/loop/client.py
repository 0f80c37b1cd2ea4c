"""The parent's handle on a running loop process: commands and their replies, the event log,
the statistics, telemetry readers."""

from __future__ import annotations

import collections
import itertools
import queue
import threading
import time

from server.protocol import (
    STATS_FIELDS,
    STATS_LAYOUT_HASH,
    Command,
    Event,
    EventBatch,
    LoopStats,
    Reply,
    Request,
    Untyped,
)
from server.telemetry import RingReader, SharedRecord, TelemetryRing

EVENT_HISTORY = 1000  # events the client keeps


class LoopClient:
    """The parent's handle on a running loop: commands, statistics, telemetry readers.
    Thread-safe (replies are routed by request id by one background thread)."""

    def __init__(self, cmd_q, reply_q, stats_name: str, ring_name: str, is_alive):
        self._cmd_q, self._reply_q = cmd_q, reply_q
        self._stats = SharedRecord.attach(stats_name, STATS_FIELDS, STATS_LAYOUT_HASH)
        self.ring = TelemetryRing.attach(ring_name)
        self._is_alive = is_alive
        self._ids = itertools.count(1)
        self._cond = threading.Condition()
        self._replies: dict[int, Reply] = {}
        self._waiting: set[int] = set()
        self.events: list = []  # unsolicited messages (e.g. a LoopFailed report)
        self._log: collections.deque[Event] = collections.deque(maxlen=EVENT_HISTORY)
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
                if isinstance(msg, Reply) and msg.id in self._waiting:
                    self._replies[msg.id] = msg
                    self._cond.notify_all()
                elif isinstance(msg, EventBatch):
                    self._log.extend(msg.events)
                    self._cond.notify_all()
                elif not isinstance(msg, Reply) or msg.id is None:
                    self.events.append(msg)
                # else: the caller timed out; drop the late reply

    def request(self, command: Command, timeout: float = 5.0) -> Reply:
        """Send one command (:mod:`server.protocol`) and wait for its reply. Raises
        TimeoutError without a reply in ``timeout`` s, RuntimeError if the loop process is
        not running."""
        name = command.command if isinstance(command, Untyped) else command.name
        if not self._is_alive():
            raise RuntimeError("the loop process is not running")
        rid = next(self._ids)
        with self._cond:
            self._waiting.add(rid)
        try:
            self._cmd_q.put(Request(rid, command))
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

    def command(self, name: str, timeout: float = 5.0, **kwargs) -> dict:
        """Compatibility form of :meth:`request`: a command by name (decoded, and rejected if
        bad, in the loop) and its reply as a dict (:meth:`server.protocol.Reply.as_dict`)."""
        return self.request(Untyped(name, kwargs), timeout).as_dict()

    def events_since(self, seq: int) -> tuple[list[Event], int]:
        """Events the loop logged with ``seq`` >= the given one (the newest
        :data:`EVENT_HISTORY` are kept) and the next seq to ask for."""
        with self._cond:
            out = [e for e in self._log if e.seq >= seq]
            nxt = self._log[-1].seq + 1 if self._log else seq
        return out, max(nxt, seq)

    def read_stats(self) -> LoopStats:
        """A consistent snapshot of the loop statistics, normalised
        (:meth:`server.protocol.LoopStats.from_record`; ``heartbeat_age_s`` against this
        process's monotonic clock)."""
        return LoopStats.from_record(self._stats.snapshot(), time.monotonic())

    def stats(self) -> dict:
        """:meth:`read_stats` as a dict."""
        return self.read_stats().as_dict()

    def reader(self, start: str | int = "now", max_lag_s: float = 1.0) -> RingReader:
        """A telemetry reader with its own cursor (see :class:`server.telemetry.RingReader`)."""
        return RingReader(self.ring, start=start, max_lag_s=max_lag_s)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.ring.close()
        self._stats.close()

