"""End-effector reference trajectories and the rigid-model drive feedforward.

Every motion uses the rest-to-rest C^3 profile p(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7
(velocity, acceleration and jerk vanish at both ends), framed by holds at the start and end
pose.  :func:`feedforward` maps a trajectory through the rigid inverse kinematics to the drive
references s_d, s_d', s_d'' on the sample grid t_k = k T and checks the drive limits.

A trajectory is a sequence of motion ``segments`` (start time, duration); within segment i a
scalar profile (p, p', p'') from ``_profile`` is mapped to the EE position, velocity and
acceleration by ``_geometry(i, p, p', p'')``.  Input shaping (:mod:`estimator_core.motion.shaping`)
replaces only the profile and reuses the geometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator_core.model.kinematics import KinematicsError, inverse_kinematics_derivatives
from estimator_core.params import RigParameters

Array = NDArray[np.float64]

MIN_SEGMENT_LENGTH: float = 1e-9  # m, shorter segments count as zero-length


class TrajectoryError(ValueError):
    """A trajectory is malformed or infeasible for the rig."""


# ----------------------------------------------------------------------------- profile


def profile(tau: ArrayLike) -> tuple[Array, Array, Array, Array]:
    """p(tau) and its first three tau-derivatives, tau clipped to [0, 1].

    p = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7, p' = 140 tau^3 (1 - tau)^3,
    p'' = 420 tau^2 (1 - tau)^2 (1 - 2 tau), p''' = 840 tau (1 - tau) (1 - 5 tau + 5 tau^2).
    """
    x = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    y = 1.0 - x
    p = x**4 * (35.0 + x * (-84.0 + x * (70.0 - 20.0 * x)))
    dp = 140.0 * x**3 * y**3
    ddp = 420.0 * x**2 * y**2 * (1.0 - 2.0 * x)
    dddp = 840.0 * x * y * (1.0 - 5.0 * x + 5.0 * x**2)
    return p, dp, ddp, dddp


def rest_to_rest(t: ArrayLike, duration: ArrayLike) -> tuple[Array, Array, Array, Array]:
    """p(t / duration) and its time derivatives dp/dt, d^2p/dt^2, d^3p/dt^3."""
    dur = np.asarray(duration, dtype=float)
    p, dp, ddp, dddp = profile(np.asarray(t, dtype=float) / dur)
    return p, dp / dur, ddp / dur**2, dddp / dur**3


# ----------------------------------------------------------------------------- validation


def _number(owner: str, name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TrajectoryError(f"{owner} {name} must be a real number, got {value!r}")
    if not math.isfinite(float(value)):
        raise TrajectoryError(f"{owner} {name} must be finite, got {value!r}")
    return float(value)


def _positive(owner: str, name: str, value: object) -> float:
    x = _number(owner, name, value)
    if x <= 0.0:
        raise TrajectoryError(f"{owner} {name} must be > 0, got {x!r}")
    return x


def _non_negative(owner: str, name: str, value: object) -> float:
    x = _number(owner, name, value)
    if x < 0.0:
        raise TrajectoryError(f"{owner} {name} must be >= 0 s, got {x!r}")
    return x


def _points(owner: str, name: str, value: object, single: bool) -> Array:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise TrajectoryError(f"{owner} {name} must be numeric (x, y) in m, got {value!r}") from err
    if single and arr.shape != (2,):
        raise TrajectoryError(f"{owner} {name} must be a point (x, y) in m, got shape {arr.shape}")
    if not single and (arr.ndim != 2 or arr.shape[1] != 2):
        raise TrajectoryError(f"{owner} {name} must be a sequence of (x, y) points in m, "
                              f"got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise TrajectoryError(f"{owner} {name} must be finite, got {value!r}")
    return arr


def _xy(point) -> str:
    """(x, y) for a message, e.g. ``(0.55, 0.7)``."""
    return f"({float(point[0]):.4g}, {float(point[1]):.4g})"


def _init_timing(obj: object, owner: str) -> None:
    for name, check in (("duration", _positive), ("hold_before", _non_negative),
                        ("hold_after", _non_negative)):
        object.__setattr__(obj, name, check(owner, name, getattr(obj, name)))


def _path_parameter(p: ArrayLike) -> tuple[Array, bool]:
    arr = np.asarray(p, dtype=float)
    if arr.ndim > 1:
        raise TrajectoryError(f"path parameter must be a scalar or 1-d array, got shape "
                              f"{arr.shape}")
    if not (np.isfinite(arr).all() and np.all((arr >= 0.0) & (arr <= 1.0))):
        raise TrajectoryError("path parameter p must lie in [0, 1]")
    return np.atleast_1d(arr), arr.ndim == 0


class _Timed:
    """Shared timing and sampling of a motion framed by holds.

    Subclasses provide ``duration``, ``hold_before``, ``hold_after`` and ``_geometry``; a motion
    with several rest-to-rest segments also overrides ``segments``.
    """

    @property
    def total_duration(self) -> float:
        """hold_before + duration + hold_after [s]."""
        return self.hold_before + self.duration + self.hold_after  # type: ignore[attr-defined]

    @property
    def motion_start(self) -> float:
        """Time the motion starts [s]."""
        return self.hold_before  # type: ignore[attr-defined]

    @property
    def motion_end(self) -> float:
        """Time the motion ends [s]."""
        return self.hold_before + self.duration  # type: ignore[attr-defined]

    @property
    def segments(self) -> tuple[tuple[float, float], ...]:
        """Motion segments as (absolute start time [s], duration [s]); p runs 0 -> 1 in each."""
        return ((self.motion_start, self.duration),)  # type: ignore[attr-defined]

    def _times(self, t: ArrayLike) -> Array:
        arr = np.atleast_1d(np.asarray(t, dtype=float))
        if arr.ndim != 1 or not np.isfinite(arr).all():
            raise TrajectoryError(f"sample times must be a finite scalar or 1-d array, got "
                                  f"shape {arr.shape}")
        return arr

    def _segment_table(self) -> tuple[Array, Array]:
        """Segment start times and durations as arrays (n_segments,)."""
        table = np.array(self.segments, dtype=float).reshape(-1, 2)
        return table[:, 0], table[:, 1]

    def _profile(self, seg: NDArray[np.intp], t_local: Array) -> tuple[Array, Array, Array]:
        """(p, dp/dt, d2p/dt2) at time t_local since the start of segment seg (both (N,))."""
        p, pd, pdd, _ = rest_to_rest(t_local, self._segment_table()[1][seg])
        return p, pd, pdd

    def _geometry(self, seg: NDArray[np.intp], p: Array, pd: Array,
                  pdd: Array) -> tuple[Array, Array, Array]:
        """EE position, velocity, acceleration (N, 2) for profile values (N,) in segment seg."""
        raise NotImplementedError

    def sample(self, t: ArrayLike) -> tuple[Array, Array, Array]:
        """EE position, velocity, acceleration (N, 2) at times t (N,)."""
        t = self._times(t)
        starts, durs = self._segment_table()
        seg = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(durs) - 1)
        return self._geometry(seg, *self._profile(seg, t - starts[seg]))


class Trajectory(Protocol):
    """Interface of the EE trajectories below."""

    @property
    def total_duration(self) -> float: ...

    @property
    def motion_start(self) -> float: ...

    @property
    def motion_end(self) -> float: ...

    @property
    def start_point(self) -> Array: ...

    @property
    def end_point(self) -> Array: ...

    def path_point(self, p: ArrayLike) -> Array: ...

    def sample(self, t: ArrayLike) -> tuple[Array, Array, Array]: ...


# ----------------------------------------------------------------------------- trajectories


@dataclass(frozen=True)
class LineTrajectory(_Timed):
    """Straight line start -> end [m] in ``duration`` [s], held before and after."""

    start: tuple[float, float]
    end: tuple[float, float]
    duration: float
    hold_before: float = 1.0
    hold_after: float = 1.0

    def __post_init__(self) -> None:
        owner = "line"
        for name in ("start", "end"):
            pt = _points(owner, name, getattr(self, name), single=True)
            object.__setattr__(self, name, (float(pt[0]), float(pt[1])))
        _init_timing(self, owner)
        length = float(np.hypot(*(self.end_point - self.start_point)))
        if length <= MIN_SEGMENT_LENGTH:
            raise TrajectoryError(f"a line needs an end point different from its start: "
                                  f"start and end are both {_xy(self.start)} m (they must be "
                                  f"more than {MIN_SEGMENT_LENGTH:g} m apart)")

    @property
    def start_point(self) -> Array:
        return np.array(self.start)

    @property
    def end_point(self) -> Array:
        return np.array(self.end)

    def path_point(self, p: ArrayLike) -> Array:
        """EE position at path parameter p in [0, 1] (uniform in arc length)."""
        q, scalar = _path_parameter(p)
        pts = self.start_point + q[:, None] * (self.end_point - self.start_point)
        return pts[0] if scalar else pts

    def _geometry(self, seg: NDArray[np.intp], p: Array, pd: Array,
                  pdd: Array) -> tuple[Array, Array, Array]:
        delta = self.end_point - self.start_point
        return (self.start_point + p[:, None] * delta, pd[:, None] * delta,
                pdd[:, None] * delta)


@dataclass(frozen=True)
class CircleTrajectory(_Timed):
    """EE = center + radius (cos theta, sin theta), theta = start_angle + 2 pi turns p(tau)."""

    center: tuple[float, float]
    radius: float
    duration: float
    turns: float = 1.0
    start_angle: float = math.pi / 2
    hold_before: float = 1.0
    hold_after: float = 1.0

    def __post_init__(self) -> None:
        owner = "circle"
        c = _points(owner, "center", self.center, single=True)
        object.__setattr__(self, "center", (float(c[0]), float(c[1])))
        object.__setattr__(self, "radius", _positive(owner, "radius", self.radius))
        object.__setattr__(self, "turns", _positive(owner, "turns", self.turns))
        object.__setattr__(self, "start_angle", _number(owner, "start_angle", self.start_angle))
        _init_timing(self, owner)

    def _point(self, theta: Array) -> Array:
        return np.array(self.center) + self.radius * np.column_stack((np.cos(theta),
                                                                      np.sin(theta)))

    @property
    def start_point(self) -> Array:
        return self._point(np.array([self.start_angle]))[0]

    @property
    def end_point(self) -> Array:
        return self._point(np.array([self.start_angle + 2.0 * math.pi * self.turns]))[0]

    def path_point(self, p: ArrayLike) -> Array:
        """EE position at path parameter p in [0, 1] (uniform in angle)."""
        q, scalar = _path_parameter(p)
        pts = self._point(self.start_angle + 2.0 * math.pi * self.turns * q)
        return pts[0] if scalar else pts

    def _geometry(self, seg: NDArray[np.intp], p: Array, pd: Array,
                  pdd: Array) -> tuple[Array, Array, Array]:
        sweep = 2.0 * math.pi * self.turns
        theta, w, wd = self.start_angle + sweep * p, sweep * pd, sweep * pdd
        radial = np.column_stack((np.cos(theta), np.sin(theta)))
        tangent = np.column_stack((-np.sin(theta), np.cos(theta)))
        pos = np.array(self.center) + self.radius * radial
        vel = self.radius * w[:, None] * tangent
        acc = self.radius * (wd[:, None] * tangent - (w**2)[:, None] * radial)
        return pos, vel, acc


@dataclass(frozen=True)
class PointToPointTrajectory(_Timed):
    """Rest-to-rest straight segments through ``waypoints``, stopping at each one.

    Each segment uses the C^3 profile; segment durations are proportional to segment length and
    sum to ``duration`` (equal average speed on every segment).
    """

    waypoints: tuple[tuple[float, float], ...]
    duration: float
    hold_before: float = 1.0
    hold_after: float = 1.0

    def __post_init__(self) -> None:
        owner = "point-to-point motion"
        pts = _points(owner, "waypoints", self.waypoints, single=False)
        if pts.shape[0] < 2:
            raise TrajectoryError(f"a {owner} needs at least 2 waypoints, got "
                                  f"{pts.shape[0]}")
        lengths = np.hypot(*np.diff(pts, axis=0).T)
        short = np.flatnonzero(lengths <= MIN_SEGMENT_LENGTH)
        if short.size:
            i = int(short[0])
            raise TrajectoryError(f"waypoints {i + 1} and {i + 2} (counting from 1) are the "
                                  f"same point {_xy(pts[i])} m: consecutive waypoints must "
                                  f"differ (by more than {MIN_SEGMENT_LENGTH:g} m)")
        object.__setattr__(self, "waypoints", tuple((float(x), float(y)) for x, y in pts))
        _init_timing(self, owner)

    @property
    def start_point(self) -> Array:
        return np.array(self.waypoints[0])

    @property
    def end_point(self) -> Array:
        return np.array(self.waypoints[-1])

    @property
    def segment_durations(self) -> Array:
        """Duration of each segment [s], proportional to its length."""
        lengths = np.hypot(*np.diff(np.array(self.waypoints), axis=0).T)
        return self.duration * lengths / lengths.sum()

    @property
    def segment_starts(self) -> Array:
        """Absolute start time of each segment [s]."""
        return self.motion_start + np.concatenate(([0.0], np.cumsum(self.segment_durations)[:-1]))

    @property
    def segments(self) -> tuple[tuple[float, float], ...]:
        """(start [s], duration [s]) of each waypoint-to-waypoint segment."""
        return tuple((float(a), float(d)) for a, d in zip(self.segment_starts,
                                                          self.segment_durations, strict=True))

    def path_point(self, p: ArrayLike) -> Array:
        """EE position at normalised motion time p in [0, 1]."""
        q, scalar = _path_parameter(p)
        pts = self.sample(self.motion_start + q * self.duration)[0]
        return pts[0] if scalar else pts

    def _geometry(self, seg: NDArray[np.intp], p: Array, pd: Array,
                  pdd: Array) -> tuple[Array, Array, Array]:
        wps = np.array(self.waypoints)
        delta = wps[seg + 1] - wps[seg]
        return wps[seg] + p[:, None] * delta, pd[:, None] * delta, pdd[:, None] * delta


@dataclass(frozen=True)
class HoldTrajectory(_Timed):
    """Rest at ``point`` [m]: the motion the service holds while idle, and the reference of
    the at-rest stability check (no motion, so no feedforward: only the feedback acts)."""

    point: tuple[float, float]
    duration: float = 0.01
    hold_before: float = 0.0
    hold_after: float = 0.0

    def __post_init__(self) -> None:
        pt = np.asarray(self.point, dtype=float)
        if pt.shape != (2,) or not np.all(np.isfinite(pt)):
            raise ValueError(f"the point to hold must be two finite numbers (x, y) in m, got "
                             f"{self.point!r}")
        object.__setattr__(self, "point", (float(pt[0]), float(pt[1])))
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError("a hold's duration must be > 0 s")

    @property
    def start_point(self) -> np.ndarray:
        return np.array(self.point)

    @property
    def end_point(self) -> np.ndarray:
        return np.array(self.point)

    def path_point(self, p) -> np.ndarray:
        q = np.asarray(p, dtype=float)
        pts = np.broadcast_to(self.start_point, (*q.shape, 2))
        return np.array(pts)

    def _geometry(self, seg, p, pd, pdd):
        n = np.shape(p)[0]
        return (np.broadcast_to(self.start_point, (n, 2)).copy(), np.zeros((n, 2)),
                np.zeros((n, 2)))


STOP_MIN_S = 0.05  # s, shortest and longest stop of a StoppingTrajectory
STOP_MAX_S = 5.0


def _smoothstep(u):
    """10u^3 - 15u^4 + 6u^5 and its first two derivatives, u clipped to [0, 1]."""
    u = np.clip(u, 0.0, 1.0)
    return (u ** 3 * (10.0 - 15.0 * u + 6.0 * u * u), 30.0 * u * u * (1.0 - u) ** 2,
            60.0 * u * (1.0 - u) * (1.0 - 2.0 * u))


@dataclass(frozen=True, eq=False)
class StoppingTrajectory:
    """``base`` from its time ``t0`` on, with its clock slowed to a halt: base time
    t0 + sigma(t), sigma' = 1 - smoothstep(t / duration), so sigma(duration) = duration / 2.
    Position, velocity (x sigma') and acceleration (x sigma'^2 plus the path velocity x
    sigma'') are continuous with the base at t = 0, and zero velocity and acceleration from
    t = duration on. The points are the base's own (already validated) path points."""

    base: Trajectory
    t0: float
    duration: float

    def __post_init__(self) -> None:
        if not (isinstance(self.duration, (int, float)) and math.isfinite(self.duration)
                and STOP_MIN_S <= self.duration <= STOP_MAX_S):
            raise ValueError(f"stop duration must be in [{STOP_MIN_S:g}, {STOP_MAX_S:g}] s, "
                             f"got {self.duration!r}")
        if not (math.isfinite(self.t0) and 0.0 <= self.t0 <= self.base.total_duration + 1e-9):
            raise ValueError(f"stop time t0 = {self.t0!r} is outside the base trajectory")

    def _sigma(self, t):
        tau = np.asarray(t, dtype=float)
        d = self.duration
        u = np.clip(tau / d, 0.0, 1.0)
        # sigma = integral of (1 - S(u)) d t, S = 10u^3 - 15u^4 + 6u^5
        integral_s = d * u ** 4 * (2.5 - 3.0 * u + u * u)
        sigma = np.where(tau < d, tau - integral_s, 0.5 * d)
        S, Sp, _ = _smoothstep(u)
        rate = np.where(tau < d, 1.0 - S, 0.0)
        rate_d = np.where(tau < d, -Sp / d, 0.0)
        return sigma, rate, rate_d

    @property
    def total_duration(self) -> float:
        return float(self.duration)

    @property
    def motion_start(self) -> float:
        return 0.0

    @property
    def motion_end(self) -> float:
        return float(self.duration)

    @property
    def start_point(self) -> np.ndarray:
        return np.asarray(self.base.sample(np.array([self.t0]))[0][0])

    @property
    def end_point(self) -> np.ndarray:
        return np.asarray(self.base.sample(np.array([self._end_time]))[0][0])

    @property
    def _end_time(self) -> float:
        return min(self.t0 + 0.5 * self.duration, float(self.base.total_duration))

    def sample(self, t):
        sigma, rate, rate_d = self._sigma(t)
        tb = np.minimum(self.t0 + sigma, float(self.base.total_duration))
        past = (self.t0 + sigma) >= float(self.base.total_duration)
        pos, vel, acc = self.base.sample(tb)
        r = np.where(past, 0.0, rate)[..., None]
        rd = np.where(past, 0.0, rate_d)[..., None]
        return pos, vel * r, acc * r * r + vel * rd

    def path_point(self, p):
        q = np.asarray(p, dtype=float)
        t = self.t0 + q * (self._end_time - self.t0)
        return self.base.sample(np.atleast_1d(t))[0].reshape(*q.shape, 2)


def default_line() -> LineTrajectory:
    """Reference line (0.40, 0.80) -> (0.55, 0.70) m in 0.5 s with 1 s holds."""
    return LineTrajectory(start=(0.40, 0.80), end=(0.55, 0.70), duration=0.5)


# ----------------------------------------------------------------------------- feedforward


@dataclass(frozen=True, eq=False)
class Feedforward:
    """Sampled EE reference and rigid-model drive feedforward (read-only arrays)."""

    t: Array  # (N,) s
    ee_des: Array  # (N, 2) m
    ee_vel_des: Array  # (N, 2) m/s
    ee_acc_des: Array  # (N, 2) m/s^2
    s_d: Array  # (N, 2) m
    sd_d: Array  # (N, 2) m/s
    sdd_d: Array  # (N, 2) m/s^2

    def __post_init__(self) -> None:
        n = np.shape(self.t)[0]
        for name in ("t", "ee_des", "ee_vel_des", "ee_acc_des", "s_d", "sd_d", "sdd_d"):
            arr = np.array(getattr(self, name), dtype=float)
            expected = (n,) if name == "t" else (n, 2)
            if arr.shape != expected:
                raise ValueError(f"Feedforward.{name} must have shape {expected}, got "
                                 f"{arr.shape}")
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)


def _check_limit(t: Array, values: Array, limit: float, what: str, symbol: str,
                 unit: str) -> None:
    over = np.abs(values) > limit
    if not over.any():
        return
    k, j = (int(v) for v in np.argwhere(over)[0])
    peak = int(np.argmax(np.abs(values[:, j])))
    sym = symbol.format(i=j + 1)
    raise TrajectoryError(
        f"trajectory exceeds the drive {what} limit: drive {j + 1} at t = {t[k]:.4f} s has "
        f"|{sym}| = {abs(values[k, j]):.3f} {unit} > {limit:.3f} {unit} (peak "
        f"{abs(values[peak, j]):.3f} {unit} at t = {t[peak]:.4f} s); use a longer duration")


def feedforward(rig: RigParameters, trajectory: Trajectory, T: float | None = None) -> Feedforward:
    """Sample ``trajectory`` at t_k = k T, k = 0..round(total_duration / T), and compute s_d,
    s_d', s_d'' by :func:`inverse_kinematics_derivatives`.

    Raises :class:`TrajectoryError` if a pose is unreachable/singular/outside the stroke
    (|s_i| <= stroke) or if |s_i'| > v_max or |s_i''| > a_max; checks run in that order and
    each reports the earliest offending time.  ``T`` defaults to ``rig.T``.
    """
    T = rig.T if T is None else _positive("feedforward", "T", T)
    n = round(trajectory.total_duration / T)
    t = np.arange(n + 1) * T
    pos, vel, acc = trajectory.sample(t)
    try:
        s, sd, sdd = inverse_kinematics_derivatives(rig, pos, vel, acc)
    except KinematicsError as err:
        if err.index is None:
            raise TrajectoryError(f"trajectory is infeasible: {err}") from err
        raise TrajectoryError(f"trajectory is infeasible at t = {t[err.index]:.4f} s: "
                              f"{err.detail}") from err
    _check_limit(t, sd, rig.v_max, "velocity", "ds{i}/dt", "m/s")
    _check_limit(t, sdd, rig.a_max, "acceleration", "d2s{i}/dt2", "m/s^2")
    return Feedforward(t=t, ee_des=pos, ee_vel_des=vel, ee_acc_des=acc, s_d=s, sd_d=sd,
                       sdd_d=sdd)


def validate_trajectory(rig: RigParameters, trajectory: Trajectory) -> None:
    """Raise :class:`TrajectoryError` unless ``trajectory`` is feasible; see :func:`feedforward`."""
    feedforward(rig, trajectory)
