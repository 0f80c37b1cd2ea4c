"""The protocol between the web process and the loop process: every message that crosses the
boundary, as a frozen dataclass.

What crosses, and which way:

* web -> loop, over the command queue: :class:`Request` (a request id and one command). One
  command type per loop command (:data:`COMMANDS`), its fields the command's arguments:
  :class:`GetState`, :class:`GetGains`, :class:`SetGains`, :class:`SetController`,
  :class:`StartTrajectory`, :class:`Stop`, :class:`SetEstimator`, :class:`ResetEstimator`,
  :class:`ClearFault`, and :class:`Shutdown` (the process's own). :class:`Untyped` carries a
  command by name and keyword arguments (``LoopClient.command(name, **kwargs)``); the loop
  decodes it with :func:`command_from`, so a bad one is rejected, and counted, there like
  any other.
* loop -> web, over the reply queue: a :class:`Reply` per request (``ok``, ``k`` = the first
  sample with the command in effect, its typed ``result``, or ``kind`` + ``error``); an
  :class:`EventBatch` of :class:`Event` s after a batch that logged any; :class:`Ready` once
  the kernels are loaded; :class:`LoopFailed` if the process fails.
* Results: :class:`Gains`, :class:`ControllerState`, :class:`TrajectoryStarted`,
  :class:`Stopping`, :class:`EstimatorTuning`, :class:`EstimatorReset`,
  :class:`FaultCleared` and :class:`LoopState`; motions are described by
  :class:`MotionSummary` (a whole motion) and :class:`PartSummary` (one part of it: the
  approach, the motion, or a stop).
* loop -> web, through shared memory: :class:`LoopStats`. Its stored fields (those with a
  record kind in their metadata) define the statistics record's layout
  (:data:`STATS_LAYOUT`: name and kind, each stored as one float64); the record keeps
  :data:`STATS_LAYOUT_HASH` in its header and a reader whose layout differs refuses to attach
  (:class:`server.telemetry.LayoutMismatch`). :meth:`LoopStats.from_record` is the one place
  the raw values are normalised (codes to names, counters to int, flags to bool, NaN to
  None) and the derived fields are computed.

Events are made JSON-safe when the loop creates them (:meth:`Event.create`: nested
dataclasses to dicts, tuples to lists, numpy to Python, NaN to None) and encoded once, at the
edge (:meth:`Event.to_json`, then the WebSocket's encoder). Replies and statistics become
JSON at the HTTP edge only: :func:`to_plain` (dataclasses to dicts, tuples to lists), then
:func:`server.jsonable.jsonable`; the HTTP bodies keep the keys the dict protocol had.

Why plain frozen dataclasses: the messages are pickled through ``multiprocessing`` queues
(which pickles dataclasses, and the planned motions they carry, as they are), they cost
nothing to build in the loop between batches, they import no kernels (only the controller's
mode names, from the numba-free ``estimator_core.tunables``; the loop process and the web
process both import this module), and they cannot be changed after they are sent.
Validation of the values stays where it is: pydantic at the HTTP edge
(:mod:`server.api_models`) and the loop's own checks (which also guard the compatibility
path), both through :func:`estimator_core.tunables.check`, so a dataclass here only fixes
names and types; msgspec or pydantic models would add a second validation layer and a
dependency on the loop's side for no gain. The names of :class:`SetGains` and
:class:`SetEstimator` are those of the tunables tables (checked by tests/test_tunables.py).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

from estimator_core.tunables import CONTROLLER_MODES
from server.jsonable import jsonable

LOOP_STATES = ("starting", "warming_up", "running", "stopped", "error")
SCHEDULING = ("normal", "nice", "fifo")  # scheduling_code
STOP_DURATION_S = 0.4  # default smooth-stop time (one period of the 2.5 Hz mode)


def to_plain(value: Any) -> Any:
    """Dataclasses (nested) as dicts, tuples as lists; everything else as it is."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {k: to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    return value


# ----------------------------------------------------------------------------- commands


@dataclass(frozen=True)
class Command:
    """A loop command; ``name`` is its wire name (:data:`COMMANDS`)."""

    name: ClassVar[str] = ""
    _unknown: ClassVar[str] = "{name} takes no argument(s) {unknown}; allowed: {allowed}"
    #: fields that may be given as None explicitly (elsewhere None only means "not given")
    _none_allowed: ClassVar[frozenset[str]] = frozenset()

    def arguments(self) -> dict[str, Any]:
        """The given arguments (fields that are not None), for the event log."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if getattr(self, f.name) is not None}


@dataclass(frozen=True)
class GetState(Command):
    name: ClassVar[str] = "get_state"


@dataclass(frozen=True)
class GetGains(Command):
    name: ClassVar[str] = "get_gains"


@dataclass(frozen=True)
class SetGains(Command):
    """Any subset of :data:`GAIN_NAMES` (None: unchanged); ``allow_unstable`` for P, D
    outside the validated box (None: kept while P, D are unchanged)."""

    name: ClassVar[str] = "set_gains"
    _unknown: ClassVar[str] = "unknown gain(s) {unknown}; allowed: {allowed}"
    _none_allowed: ClassVar[frozenset[str]] = frozenset({"allow_unstable"})
    P: float | None = None
    D: float | None = None
    K: float | None = None
    velocity_error_hz: float | None = None
    acceleration_hz: float | None = None
    gauge_hz: float | None = None
    return_frequency_hz: float | None = None
    allow_unstable: bool | None = None

    def changes(self) -> dict[str, Any]:
        return {n: v for n, v in self.arguments().items() if n != "allow_unstable"}


#: The tunable gains (every field of SetGains but the opt-in).
GAIN_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(SetGains)
                                    if f.name != "allow_unstable")


@dataclass(frozen=True)
class SetController(Command):
    name: ClassVar[str] = "set_controller"
    _none_allowed: ClassVar[frozenset[str]] = frozenset({"mode"})
    enabled: bool
    mode: str | None = None  # None: keep the current mode


@dataclass(frozen=True)
class StartTrajectory(Command):
    name: ClassVar[str] = "start_trajectory"
    plan: Any  # server.planning.PlannedMotion (planned in the web process)
    queue: bool = False


@dataclass(frozen=True)
class Stop(Command):
    name: ClassVar[str] = "stop"
    duration: float | None = None  # None: STOP_DURATION_S


@dataclass(frozen=True)
class SetEstimator(Command):
    """Any subset of :data:`ESTIMATOR_SETTINGS` (None: unchanged)."""

    name: ClassVar[str] = "set_estimator"
    _unknown: ClassVar[str] = "unknown estimator setting(s) {unknown}; allowed: {allowed}"
    sigma_m: float | None = None
    q_position: float | None = None
    q_velocity: float | None = None
    q_offset: float | None = None
    sigma_kappa: float | None = None

    def changes(self) -> dict[str, Any]:
        return self.arguments()


#: The estimator's live settings (the fields of SetEstimator).
ESTIMATOR_SETTINGS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(SetEstimator))


@dataclass(frozen=True)
class ResetEstimator(Command):
    name: ClassVar[str] = "reset_estimator"


@dataclass(frozen=True)
class ClearFault(Command):
    name: ClassVar[str] = "clear_fault"


@dataclass(frozen=True)
class InjectFault(Command):
    """Inject one fault into the emulated rig (``rig_emulator.plant.faults``): the fields of
    ``flexrig simulate --fault``; ``t0`` on the loop's clock (s; None: the next sample),
    ``duration`` None: to the end (inf)."""

    name: ClassVar[str] = "inject_fault"
    _none_allowed: ClassVar[frozenset[str]] = frozenset({"t0", "duration", "param"})
    kind: str
    target: str
    t0: float | None = None
    duration: float | None = None
    param: float | None = None


@dataclass(frozen=True)
class GetFaults(Command):
    name: ClassVar[str] = "get_faults"


@dataclass(frozen=True)
class ClearFaults(Command):
    """Remove every injected fault from the next sample on."""

    name: ClassVar[str] = "clear_faults"


@dataclass(frozen=True)
class Shutdown(Command):
    """End the loop process (answered by the pacer, not the loop core)."""

    name: ClassVar[str] = "shutdown"


#: The loop core's commands by wire name (Shutdown is the process's).
COMMANDS: dict[str, type[Command]] = {c.name: c for c in (
    GetState, GetGains, SetGains, SetController, StartTrajectory, Stop, SetEstimator,
    ResetEstimator, ClearFault, InjectFault, GetFaults, ClearFaults)}
#: Commands that change nothing (not counted as applied, not logged).
QUERIES = (GetState, GetGains, GetFaults)


@dataclass(frozen=True)
class Untyped(Command):
    """A command by name and keyword arguments (the compatibility form), decoded in the loop
    by :func:`command_from`."""

    name: ClassVar[str] = "untyped"
    command: Any = None
    kwargs: Any = None


def command_from(name: Any, kwargs: Any = None) -> Command:
    """The typed command of a name and keyword arguments; ValueError / TypeError saying what
    is wrong and what is allowed."""
    cls = COMMANDS.get(name) if isinstance(name, str) else None
    if cls is None:
        raise ValueError(f"unknown command {name!r}; known: {', '.join(COMMANDS)}")
    kwargs = {} if kwargs is None else kwargs
    if not isinstance(kwargs, dict):
        raise TypeError("command arguments must be a dict")
    allowed = [f.name for f in dataclasses.fields(cls)]
    unknown = set(kwargs) - set(allowed)
    if unknown:
        raise ValueError(cls._unknown.format(name=name, unknown=sorted(unknown),
                                             allowed=allowed))
    nones = sorted(k for k, v in kwargs.items() if v is None and k not in cls._none_allowed)
    if nones:
        raise ValueError(f"{name}: {', '.join(nones)} must be given a value, got None (leave "
                         f"{'it' if len(nones) == 1 else 'them'} out to keep the current "
                         f"value)")
    required = [f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    missing = [n for n in required if n not in kwargs]
    if missing:
        raise ValueError(f"{name} needs {', '.join(repr(n) for n in missing)}; allowed: "
                         f"{allowed}")
    return cls(**kwargs)


@dataclass(frozen=True)
class Request:
    """One command on the command queue; ``id`` routes its reply (None: no reply wanted)."""

    id: int | None
    command: Command


# ----------------------------------------------------------------------------- motions


@dataclass(frozen=True)
class MotionSummary:
    """One planned motion (all its parts), as started or queued: the planner's summary, the
    loop's id and the samples [start_k, end_k) it runs."""

    type: str
    start: tuple[float, float]
    end: tuple[float, float]
    duration_s: float
    shaper: str
    approach: bool
    parts: int
    id: int
    start_k: int
    end_k: int

    @classmethod
    def of(cls, plan, motion_id: int, start_k: int) -> MotionSummary:
        """The summary of a :class:`server.planning.PlannedMotion` starting at ``start_k``."""
        s = plan.summary()
        return cls(type=s["type"], start=tuple(s["start"]), end=tuple(s["end"]),
                   duration_s=s["duration_s"], shaper=s["shaper"], approach=s["approach"],
                   parts=s["parts"], id=motion_id, start_k=start_k,
                   end_k=start_k + plan.n_samples)


@dataclass(frozen=True)
class PartSummary:
    """One part of a motion (``type``: the approach, the motion's kind, or "stop"); its
    samples [start_k, end_k) once it runs (None while queued)."""

    id: int
    part: int
    parts: int
    type: str
    start: tuple[float, float]
    end: tuple[float, float]
    duration_s: float
    shaper: str
    start_k: int | None
    end_k: int | None
    motion: MotionSummary


# ----------------------------------------------------------------------------- results


@dataclass(frozen=True)
class Gains:
    P: float
    D: float
    K: float
    velocity_error_hz: float
    acceleration_hz: float
    gauge_hz: float
    return_frequency_hz: float
    allow_unstable: bool
    warning: str | None


@dataclass(frozen=True)
class ControllerState:
    enabled: bool
    mode: str


@dataclass(frozen=True)
class TrajectoryStarted:
    trajectory: MotionSummary
    queued: bool
    start_k: int
    end_k: int


@dataclass(frozen=True)
class Stopping:
    stopping: bool  # False: nothing was running (the queue, if any, is dropped)
    end_k: int
    dropped: int
    pose: tuple[float, float]


@dataclass(frozen=True)
class EstimatorTuning:
    sigma_m: float
    q_position: float
    q_velocity: float
    q_offset: float
    sigma_kappa: float


@dataclass(frozen=True)
class EstimatorReset:
    reset_k: int
    # "reinitialised": the DAE filter from the actuator filters (valid in motion), or
    # "at_rest": the whole estimator at rest at the last readings (non-finite drive estimates)
    how: str = "reinitialised"


@dataclass(frozen=True)
class InjectedFault:
    """One injected fault and the samples [sample, end_sample) it acts on (end_sample None:
    to the end)."""

    kind: str
    target: str
    t0: float
    duration: float | None  # None: inf
    param: float | None
    sample: int
    end_sample: int | None


@dataclass(frozen=True)
class EstimatorHealth:
    """The estimator's fault detectors (``estimator_core.estimation.fault_detection``): the
    flags after the last sample (bits and names), the latch, the detections per detector."""

    flags: int
    flag_names: tuple[str, ...]
    latched: bool
    detections: dict[str, int]


@dataclass(frozen=True)
class FaultsState:
    """The reply to :class:`GetFaults`, :class:`InjectFault` and :class:`ClearFaults`."""

    source: str  # the rig source the faults act on ("emulated")
    faults: tuple[InjectedFault, ...]
    removed: int  # faults ClearFaults removed (0 otherwise)
    health: EstimatorHealth


@dataclass(frozen=True)
class FaultCleared:
    cleared: bool


@dataclass(frozen=True)
class ControllerStatus:
    enabled: bool
    mode: str
    flags_latched: int
    allow_unstable: bool
    warning: str | None


@dataclass(frozen=True)
class EstimatorStatus:
    tuning: EstimatorTuning
    counters: dict[str, int]
    health: EstimatorHealth | None = None


@dataclass(frozen=True)
class LoopState:
    """The reply to :class:`GetState`."""

    k: int
    t: float
    mode: str  # idle, running, fault
    trajectory: PartSummary | None
    queue: tuple[PartSummary, ...]
    commanded_pose: tuple[float, float]
    tail_pose: tuple[float, float]
    controller: ControllerStatus
    gains: Gains
    estimator: EstimatorStatus
    fault: bool
    fault_samples: int
    saturated_samples: int
    halted: bool
    error: str | None
    faults: tuple[InjectedFault, ...] = ()  # injected into the emulated rig


Result = (Gains | ControllerState | TrajectoryStarted | Stopping | EstimatorTuning
          | EstimatorReset | FaultCleared | FaultsState | LoopState | None)


# ----------------------------------------------------------------------------- replies, events


@dataclass(frozen=True)
class Reply:
    """The loop's answer to one :class:`Request`: applied (``ok``, ``k``, ``result``) or
    rejected (``kind``: "invalid" bad arguments, "conflict" not possible now, "internal";
    ``error``: what was wrong and what is allowed)."""

    ok: bool
    k: int | None
    result: Result = None
    kind: str | None = None
    error: str | None = None
    id: int | None = None

    @classmethod
    def rejected(cls, kind: str, error: str) -> Reply:
        return cls(ok=False, k=None, kind=kind, error=error)

    def as_dict(self) -> dict[str, Any]:
        """The dict form (``LoopClient.command``): {"ok", "k", "result" | "kind", "error",
        "id"}, the result as plain data."""
        if self.ok:
            return {"ok": True, "k": self.k, "result": to_plain(self.result), "id": self.id}
        return {"ok": False, "k": None, "kind": self.kind, "error": self.error, "id": self.id}


@dataclass(frozen=True)
class Event:
    """Something the loop logged at sample ``k``: ``type`` and a JSON-safe ``payload``."""

    seq: int
    k: int
    type: str
    payload: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def create(cls, seq: int, k: int, kind: str, **info: Any) -> Event:
        return cls(int(seq), int(k), kind, jsonable(to_plain(info)))

    def to_json(self) -> dict[str, Any]:
        """The event as clients see it: {"seq", "k", "type", **payload}."""
        return {"seq": self.seq, "k": self.k, "type": self.type, **self.payload}


@dataclass(frozen=True)
class EventBatch:
    events: tuple[Event, ...]


@dataclass(frozen=True)
class Ready:
    """The loop process has loaded its kernels and runs."""

    pid: int
    warmup_s: float
    sample_index: int
    commands: tuple[str, ...]


@dataclass(frozen=True)
class LoopFailed:
    error: str  # the traceback


# ----------------------------------------------------------------------------- statistics


def _stored(kind: str, codes: tuple[str, ...] = ()) -> Any:
    """A field stored in the statistics record: kind "int", "bool", "float" or "code" (an
    index into ``codes``, the field holding the name)."""
    return field(metadata={"record": kind, "codes": codes})


@dataclass(frozen=True)
class LoopStats:
    """The loop statistics: the stored fields in record order, then the derived ones."""

    pid: int = _stored("int")
    state: str = _stored("code", LOOP_STATES)
    sample_index: int = _stored("int")
    t_sim: float | None = _stored("float")
    heartbeat: float | None = _stored("float")  # the loop's time.monotonic()
    speed: float | None = _stored("float")
    batches: int = _stored("int")
    rtf_last: float | None = _stored("float")
    rtf_min: float | None = _stored("float")
    overruns: int = _stored("int")
    slip_s: float | None = _stored("float")
    lateness_p50_ms: float | None = _stored("float")
    lateness_p99_ms: float | None = _stored("float")
    lateness_max_ms: float | None = _stored("float")
    compute_us_per_sample: float | None = _stored("float")
    compute_us_per_sample_max: float | None = _stored("float")
    fault: bool = _stored("bool")
    flags_latched: int = _stored("int")
    fault_samples: int = _stored("int")
    saturated_samples: int = _stored("int")
    halted: bool = _stored("bool")
    controller_enabled: bool = _stored("bool")
    controller_mode_code: int = _stored("int")
    trajectory_active: bool = _stored("bool")
    commands_applied: int = _stored("int")
    commands_rejected: int = _stored("int")
    warmup_s: float | None = _stored("float")
    scheduling_code: int = _stored("int")
    # derived
    heartbeat_age_s: float | None = None  # against the reader's monotonic clock
    controller_mode: str | None = None
    scheduling: str = "normal"

    @classmethod
    def from_record(cls, raw: dict[str, float], now: float) -> LoopStats:
        """Normalise a record snapshot (``now``: the reader's ``time.monotonic()``). NaN (not
        written yet): a counter 0, a flag False, the state "starting", a number None."""
        values: dict[str, Any] = {}
        for f in _STORED:
            kind, v = f.metadata["record"], raw[f.name]
            finite = math.isfinite(v)
            if kind == "int":
                values[f.name] = int(v) if finite else 0
            elif kind == "bool":
                values[f.name] = bool(v) if finite else False
            elif kind == "code":
                values[f.name] = f.metadata["codes"][int(v)] if finite else f.metadata["codes"][0]
            else:
                values[f.name] = float(v) if finite else None
        hb, mode, sched = raw["heartbeat"], raw["controller_mode_code"], raw["scheduling_code"]
        return cls(**values, heartbeat_age_s=now - hb if math.isfinite(hb) else None,
                   controller_mode=CONTROLLER_MODES[int(mode)] if math.isfinite(mode) else None,
                   scheduling=SCHEDULING[int(sched)] if math.isfinite(sched) else "normal")

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_STORED = tuple(f for f in dataclasses.fields(LoopStats) if "record" in f.metadata)
#: The statistics record's layout: (name, kind) per float64 slot, in order.
STATS_LAYOUT: tuple[tuple[str, str], ...] = tuple((f.name, f.metadata["record"])
                                                  for f in _STORED)
STATS_FIELDS: tuple[str, ...] = tuple(name for name, _ in STATS_LAYOUT)
#: 63 bits of a SHA-256 of the layout and the code tables; stored in the record's header.
STATS_LAYOUT_HASH: int = int.from_bytes(hashlib.sha256(repr(
    [(f.name, f.metadata["record"], f.metadata["codes"]) for f in _STORED]
    + [CONTROLLER_MODES, SCHEDULING]).encode()).digest()[:8], "little") >> 1
