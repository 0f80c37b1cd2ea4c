"""Telemetry of the real-time loop in shared memory: a fixed-capacity ring of float64 rows (one
per sample, :data:`TELEMETRY_CHANNELS`, from the channel table of :mod:`server.channels`) and
a small record of named values (the loop statistics), both lock-free for their single writer.

Layout of a ring segment (``multiprocessing.shared_memory``)::

    [0, 128)       header: int64 magic, version, capacity, n_channels, reserve, commit,
                   writer pid, names length; float64 sample rate (offset 64)
    [128, 1152)    channel names, UTF-8, comma separated (readers check them)
    [1152, ...)    data: capacity x n_channels float64, row of absolute index k in slot
                   k % capacity

Absolute index = the writer's row count = the loop's sample index (the loop appends every
sample from sample 0 on).

Publication protocol (one writer, any number of readers, no locks):

* the writer stores ``reserve = w + n`` (the rows it is about to overwrite end there), copies
  the n rows into their slots, then stores ``commit = w + n``;
* a reader loads ``commit`` (rows below it are complete), copies the rows it wants, then loads
  ``reserve`` again: a row k whose slot may have been overwritten meanwhile has
  ``k < reserve - capacity`` and is dropped (reported as part of the gap), like a seqlock's
  retry but without retrying.

Why this is enough across processes on x86-64: the counters are aligned 8-byte slots read and
written by single ``mov`` instructions (numpy scalar access), hence atomic; the x86 memory
model (TSO) keeps a core's stores in program order as seen by other cores and never reorders a
load with a later load. So a reader that sees ``commit = c`` also sees every row store the
writer issued before storing ``c``; and if its copy saw any store of a row that the writer
issued after storing ``reserve = r``, its later load of ``reserve`` sees at least ``r``, so a
torn slot is always detected. The writer's row copies are small ``memcpy`` calls (kilobytes),
far below glibc's non-temporal-store threshold, and even string/non-temporal stores are
ordered before a following ordinary store on x86 (glibc fences its non-temporal loops). Every
step is a separate Python-level call into C, so no compiler can move the stores across each
other. On weakly ordered CPUs (ARM) this argument does not hold; an explicit fence (e.g. a
tiny compiled helper) would be needed there.

A slow reader never blocks the writer: :meth:`RingReader.read_new` skips ahead to the newest
``max_lag_s`` (1 s) when it is further behind and reports the number of skipped samples.
"""

from __future__ import annotations

import hashlib
import os
import time
from multiprocessing import shared_memory
from typing import NamedTuple

import numpy as np

from estimator_core.params import RigParameters
from server.channels import LOOP_MODES, MAX_DRAWN_MODES, RING_COLUMNS  # noqa: F401 (re-exported)

SAMPLE_RATE_HZ = 1.0 / RigParameters.T  # the rig's sample time T (0.25 ms): 4 kHz
DEFAULT_RING_SECONDS = 30.0
#: The ring's columns, in ring order: the ``ring`` rows of the channel table (server.channels).
TELEMETRY_CHANNELS: tuple[str, ...] = RING_COLUMNS
CHANNEL_INDEX: dict[str, int] = {name: i for i, name in enumerate(TELEMETRY_CHANNELS)}

_MAGIC = 0x464C5852494754  # "FLXRIGT"
_VERSION = 1
_H_MAGIC, _H_VERSION, _H_CAPACITY, _H_NCH, _H_RESERVE, _H_COMMIT, _H_PID, _H_NAMES = range(8)
_HEADER_BYTES = 128
_NAMES_BYTES = 1024
_DATA_OFFSET = _HEADER_BYTES + _NAMES_BYTES


class RingRead(NamedTuple):
    """Result of a ring read: ``rows`` (n, n_channels) with absolute indices ``k`` (n,);
    the range [k0, k1) the read covered (after any skip) and ``gap``, the samples skipped
    (too old, or overwritten while copying) before or inside it."""

    rows: np.ndarray
    k: np.ndarray
    k0: int
    k1: int
    gap: int

    def column(self, name: str) -> np.ndarray:
        return self.rows[:, CHANNEL_INDEX[name]]


class TelemetryRing:
    """One ring segment. :meth:`create` (the owner, which also :meth:`unlink` s it) or
    :meth:`attach` by name (any process)."""

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool):
        self._shm = shm
        self.owner = owner
        buf = shm.buf
        self._hdr = np.ndarray((8,), dtype=np.int64, buffer=buf, offset=0)
        self._rate = np.ndarray((1,), dtype=np.float64, buffer=buf, offset=64)
        if int(self._hdr[_H_MAGIC]) != _MAGIC or int(self._hdr[_H_VERSION]) != _VERSION:
            raise ValueError(f"shared memory {shm.name!r} is not a telemetry ring (version "
                             f"{_VERSION})")
        self.capacity = int(self._hdr[_H_CAPACITY])
        self.n_channels = int(self._hdr[_H_NCH])
        n_names = int(self._hdr[_H_NAMES])
        self.channels = tuple(bytes(buf[_HEADER_BYTES:_HEADER_BYTES + n_names])
                              .decode().split(","))
        if len(self.channels) != self.n_channels:
            raise ValueError("telemetry ring header and channel names disagree")
        self.sample_rate_hz = float(self._rate[0])
        self._data = np.ndarray((self.capacity, self.n_channels), dtype=np.float64,
                                buffer=buf, offset=_DATA_OFFSET)

    # -- life cycle --------------------------------------------------------------------------
    @classmethod
    def create(cls, capacity: int | None = None, channels: tuple[str, ...] = TELEMETRY_CHANNELS,
               sample_rate_hz: float = SAMPLE_RATE_HZ, name: str | None = None
               ) -> TelemetryRing:
        """A new zeroed ring of ``capacity`` rows (default 30 s of samples)."""
        if capacity is None:
            capacity = int(round(DEFAULT_RING_SECONDS * sample_rate_hz))
        if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) \
                or capacity < 1:
            raise ValueError(f"capacity must be a positive integer, got {capacity!r}")
        if not (np.isfinite(sample_rate_hz) and sample_rate_hz > 0):
            raise ValueError(f"sample_rate_hz must be > 0, got {sample_rate_hz!r}")
        names = ",".join(channels).encode()
        if len(names) > _NAMES_BYTES or any("," in c for c in channels) or not channels:
            raise ValueError("channel names must be non-empty, comma-free and short")
        size = _DATA_OFFSET + int(capacity) * len(channels) * 8
        shm = shared_memory.SharedMemory(name=name, create=True, size=size)
        hdr = np.ndarray((8,), dtype=np.int64, buffer=shm.buf, offset=0)
        hdr[:] = 0
        np.ndarray((1,), dtype=np.float64, buffer=shm.buf, offset=64)[0] = sample_rate_hz
        shm.buf[_HEADER_BYTES:_HEADER_BYTES + len(names)] = names
        hdr[_H_CAPACITY] = int(capacity)
        hdr[_H_NCH] = len(channels)
        hdr[_H_NAMES] = len(names)
        hdr[_H_VERSION] = _VERSION
        hdr[_H_MAGIC] = _MAGIC  # last: an attaching reader checks it
        return cls(shm, owner=True)

    @classmethod
    def attach(cls, name: str) -> TelemetryRing:
        return cls(shared_memory.SharedMemory(name=name, create=False), owner=False)

    @property
    def name(self) -> str:
        return self._shm.name

    def close(self) -> None:
        """Detach this process (the arrays of this object become unusable)."""
        self._hdr = self._rate = self._data = None  # release the buffer exports first
        _detach(self._shm)

    def unlink(self) -> None:
        """Remove the segment (owner only); attached processes keep their mapping."""
        _remove(self._shm)

    # -- counters ----------------------------------------------------------------------------
    @property
    def write_count(self) -> int:
        """Rows published so far (= the absolute index of the next row)."""
        return int(self._hdr[_H_COMMIT])

    @property
    def oldest(self) -> int:
        """Absolute index of the oldest row still in the ring."""
        return max(0, int(self._hdr[_H_RESERVE]) - self.capacity)

    def writer(self) -> RingWriter:
        return RingWriter(self)

    def reader(self, start: str | int = "now", max_lag_s: float = 1.0) -> RingReader:
        return RingReader(self, start=start, max_lag_s=max_lag_s)

    # -- reading -----------------------------------------------------------------------------
    def _gather(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Rows of the absolute indices idx (all below commit); returns (rows, idx, dropped)
        with the rows that may have been overwritten during the copy removed."""
        rows = self._data[idx % self.capacity]  # fancy indexing: one copy, wraps naturally
        oldest_valid = int(self._hdr[_H_RESERVE]) - self.capacity  # loaded after the copy
        if idx.size and idx[0] < oldest_valid:
            keep = idx >= oldest_valid
            dropped = int(idx.size - np.count_nonzero(keep))
            return rows[keep], idx[keep], dropped
        return rows, idx, 0

    def read(self, k0: int, k1: int, step: int = 1) -> RingRead:
        """Rows of absolute indices [k0, k1) (every ``step``-th index that is a multiple of
        ``step``), clipped to what is published and still held; ``gap`` counts the requested
        samples no longer in the ring."""
        k0, k1, step = int(k0), int(k1), max(1, int(step))
        c = self.write_count
        k1 = min(k1, c)
        oldest = max(0, c - self.capacity)
        gap = 0
        if k0 < oldest:
            gap = min(oldest, k1) - k0
            k0 = oldest
        if k1 <= k0:
            return RingRead(np.empty((0, self.n_channels)), np.empty(0, dtype=np.int64),
                            k0, max(k0, k1), max(gap, 0))
        first = -(-k0 // step) * step
        idx = np.arange(first, k1, step, dtype=np.int64)
        rows, idx, dropped = self._gather(idx)
        return RingRead(rows, idx, k0, k1, gap + dropped * step)


class RingWriter:
    """The single writer of a ring (no locks: see the module docstring)."""

    def __init__(self, ring: TelemetryRing):
        self.ring = ring
        hdr = ring._hdr
        self._count = int(hdr[_H_COMMIT])
        hdr[_H_PID] = os.getpid()

    @property
    def count(self) -> int:
        return self._count

    def append(self, rows: np.ndarray) -> int:
        """Write rows (n, n_channels) at the next n absolute indices and publish them.
        Returns the new write count."""
        ring = self.ring
        rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != ring.n_channels:
            raise ValueError(f"rows must have shape (n, {ring.n_channels}), got {rows.shape}")
        n = rows.shape[0]
        if n > ring.capacity:
            raise ValueError(f"cannot append {n} rows to a ring of capacity {ring.capacity}")
        if n == 0:
            return self._count
        hdr, data, cap = ring._hdr, ring._data, ring.capacity
        w = self._count
        hdr[_H_RESERVE] = w + n  # 1. announce the slots about to be overwritten
        i = w % cap
        first = min(n, cap - i)
        data[i:i + first] = rows[:first]  # 2. the rows
        if first < n:
            data[:n - first] = rows[first:]
        hdr[_H_COMMIT] = w + n  # 3. publish
        self._count = w + n
        return self._count


class RingReader:
    """A reader with its own cursor (absolute index of the next row it has not consumed).

    ``start``: "now" (only rows written from now on), "oldest" (everything still held) or an
    absolute index."""

    def __init__(self, ring: TelemetryRing, start: str | int = "now", max_lag_s: float = 1.0):
        self.ring = ring
        if start == "now":
            self.cursor = ring.write_count
        elif start == "oldest":
            self.cursor = ring.oldest
        elif isinstance(start, (int, np.integer)) and not isinstance(start, bool):
            self.cursor = int(start)
        else:
            raise ValueError(f"start must be 'now', 'oldest' or an index, got {start!r}")
        if not (np.isfinite(max_lag_s) and max_lag_s > 0):
            raise ValueError(f"max_lag_s must be > 0, got {max_lag_s!r}")
        self.max_lag = max(1, min(int(round(max_lag_s * ring.sample_rate_hz)), ring.capacity))
        self.total_gap = 0

    def lag(self) -> int:
        """Samples published but not yet consumed by this reader."""
        return max(0, self.ring.write_count - self.cursor)

    def read_new(self, max_rows: int | None = None, decimate_to_hz: float | None = 1000.0
                 ) -> RingRead:
        """Rows published since the cursor, every step-th absolute index (step =
        round(sample rate / decimate_to_hz); None: every row), at most ``max_rows`` of them
        (the cursor then stops after the last row returned). If the cursor is more than
        ``max_lag_s`` behind, it first skips to the newest ``max_lag_s`` and ``gap`` reports
        the skipped samples."""
        ring = self.ring
        step = 1
        if decimate_to_hz is not None:
            if not (np.isfinite(decimate_to_hz) and decimate_to_hz > 0):
                raise ValueError(f"decimate_to_hz must be > 0 or None, got {decimate_to_hz!r}")
            step = max(1, int(round(ring.sample_rate_hz / decimate_to_hz)))
        if max_rows is not None and (isinstance(max_rows, bool) or int(max_rows) < 1):
            raise ValueError(f"max_rows must be a positive integer or None, got {max_rows!r}")
        c = ring.write_count
        if c < self.cursor:  # the writer restarted: follow it
            self.cursor = c
        gap = 0
        if c - self.cursor > self.max_lag:
            gap = c - self.max_lag - self.cursor
            self.cursor = c - self.max_lag
        k0 = self.cursor
        first = -(-k0 // step) * step
        idx = np.arange(first, c, step, dtype=np.int64)
        k1 = c
        if max_rows is not None and idx.size > max_rows:
            k1 = int(idx[max_rows])
            idx = idx[:max_rows]
        rows, idx, dropped = ring._gather(idx)
        gap += dropped * step
        self.cursor = k1
        self.total_gap += gap
        return RingRead(rows, idx, k0, k1, gap)


# ------------------------------------------------------------------------------ records


class LayoutMismatch(ValueError):
    """A shared record written with another layout than the reader's."""


class SharedRecord:
    """A few named float64 values in shared memory, one writer, consistent snapshots by a
    seqlock: the writer makes the sequence odd, writes, makes it even; a reader retries while
    it is odd or changed during its copy (same x86 ordering argument as the ring).

    Header (64 bytes): int64 sequence, int64 layout hash. The creator stores ``layout_hash``
    (default: a hash of the field names); :meth:`attach` refuses a record whose hash or size
    differs from the layout it expects (:class:`LayoutMismatch`)."""

    def __init__(self, shm: shared_memory.SharedMemory, fields: tuple[str, ...], owner: bool,
                 layout_hash: int | None = None):
        self.fields = tuple(fields)
        self.layout_hash = names_hash(self.fields) if layout_hash is None else int(layout_hash)
        if shm.size < 64 + 8 * len(self.fields):
            _detach(shm)
            raise LayoutMismatch(f"shared record {shm.name!r} holds fewer values than the "
                                 f"{len(self.fields)} this reader expects")
        self._shm = shm
        self.owner = owner
        self.index = {f: i for i, f in enumerate(self.fields)}
        self._seq = np.ndarray((1,), dtype=np.int64, buffer=shm.buf, offset=0)
        self._hash = np.ndarray((1,), dtype=np.int64, buffer=shm.buf, offset=8)
        self._values = np.ndarray((len(self.fields),), dtype=np.float64, buffer=shm.buf,
                                  offset=64)
        self.local = np.zeros(len(self.fields))  # the writer's staging copy

    @classmethod
    def create(cls, fields: tuple[str, ...], layout_hash: int | None = None) -> SharedRecord:
        shm = shared_memory.SharedMemory(create=True, size=64 + 8 * len(fields))
        rec = cls(shm, fields, owner=True, layout_hash=layout_hash)
        rec._seq[0] = 0
        rec._hash[0] = rec.layout_hash
        rec._values[:] = np.nan
        return rec

    @classmethod
    def attach(cls, name: str, fields: tuple[str, ...],
               layout_hash: int | None = None) -> SharedRecord:
        rec = cls(shared_memory.SharedMemory(name=name, create=False), fields, owner=False,
                  layout_hash=layout_hash)
        stored = int(rec._hash[0])
        if stored != rec.layout_hash:
            rec.close()
            raise LayoutMismatch(f"shared record {name!r} has layout hash {stored:#x}, this "
                                 f"reader expects {rec.layout_hash:#x}: the writer and the "
                                 f"reader run different versions of its layout (restart "
                                 f"both)")
        return rec

    @property
    def name(self) -> str:
        return self._shm.name

    def publish(self, values: np.ndarray | None = None) -> None:
        """Write ``values`` (default: :attr:`local`) as one consistent snapshot."""
        v = self.local if values is None else values
        s = int(self._seq[0])
        self._seq[0] = s + 1
        self._values[:] = v
        self._seq[0] = s + 2

    def snapshot(self, timeout: float = 1.0) -> dict[str, float]:
        """A consistent copy of the values. The writer may be descheduled in the middle of a
        publish (odd sequence): after a few spins the reader sleeps briefly between tries;
        TimeoutError only if no consistent copy was seen for ``timeout`` s."""
        deadline = None
        tries = 0
        while True:
            s1 = int(self._seq[0])
            if not s1 & 1:
                v = self._values.copy()
                if int(self._seq[0]) == s1:
                    return dict(zip(self.fields, v.tolist(), strict=True))
            tries += 1
            if tries > 50:
                now = time.monotonic()
                if deadline is None:
                    deadline = now + timeout
                elif now > deadline:
                    raise TimeoutError("shared record: no consistent snapshot (writer stuck "
                                       "in a publish?)")
                time.sleep(50e-6)

    def close(self) -> None:
        self._seq = self._hash = self._values = None  # release the buffer exports first
        _detach(self._shm)

    def unlink(self) -> None:
        _remove(self._shm)


def names_hash(fields: tuple[str, ...]) -> int:
    """63 bits of a SHA-256 of the field names (the default layout hash of a record)."""
    return int.from_bytes(hashlib.sha256(",".join(fields).encode()).digest()[:8],
                          "little") >> 1


def _detach(shm) -> None:
    try:
        shm.close()
    except BufferError:  # a caller still holds a view; the mapping goes with the process
        pass


def _remove(shm) -> None:
    try:
        shm.unlink()
    except FileNotFoundError:
        pass
