"""Input-shaped feedforward: ZV and ZVD shapers on the scalar path parameter.

A shaper is a train of impulses A_i at t_i (sum A_i = 1, A_i >= 0).  Shaping convolves the
rest-to-rest profile of every motion segment with it, p_s(t) = sum_i A_i p(t - t_i) (and p_s',
p_s'' alike), so the geometry of the path is untouched: a circle stays on the circle, a line on
its segment, and a point-to-point motion still stops at every waypoint.  Each segment grows by
the shaper's ``delay``; the holds are unchanged.  Designed for a mode at f, zeta, the shaped
motion leaves (ideally) no residual vibration of that mode (Singer & Seering 1990).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator_core.model.analysis import drives_locked_modes
from estimator_core.model.modes import ModalBasis
from estimator_core.motion.trajectories import Array, Trajectory, _Timed
from estimator_core.params import HOME_POSE, ParameterError
from estimator_core.tunables import SHAPER_KINDS


def _real(name: str, value: object, allowed: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ParameterError(f"Shaper.{name} must be a real number {allowed}, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise ParameterError(f"Shaper.{name} must be finite ({allowed}), got {value!r}")
    return x


def _check_kind(kind: object) -> str:
    if not isinstance(kind, str) or kind not in SHAPER_KINDS:
        raise ParameterError(f"Shaper.kind must be one of {SHAPER_KINDS}, got {kind!r}")
    return kind


@dataclass(frozen=True)
class Shaper:
    """Zero-vibration shaper ``kind`` ("none", "zv", "zvd") for a mode at ``frequency_hz`` [Hz]
    (> 0) with damping ratio ``damping_ratio`` in [0, 1)."""

    kind: str
    frequency_hz: float
    damping_ratio: float = 0.0

    def __post_init__(self) -> None:
        _check_kind(self.kind)
        f = _real("frequency_hz", self.frequency_hz, "> 0 Hz")
        if f <= 0.0:
            raise ParameterError(f"Shaper.frequency_hz must be > 0 Hz, got {f!r}")
        zeta = _real("damping_ratio", self.damping_ratio, "in [0, 1)")
        if not 0.0 <= zeta < 1.0:
            raise ParameterError(f"Shaper.damping_ratio must be in [0, 1), got {zeta!r}")
        object.__setattr__(self, "frequency_hz", f)
        object.__setattr__(self, "damping_ratio", zeta)

    @property
    def damped_period(self) -> float:
        """T_d = 2 pi / (omega sqrt(1 - zeta^2)) [s]."""
        return 1.0 / (self.frequency_hz * math.sqrt(1.0 - self.damping_ratio**2))

    @property
    def times(self) -> Array:
        """Impulse times [s], ascending, the first at 0."""
        half = 0.5 * self.damped_period
        return np.array({"none": [0.0], "zv": [0.0, half],
                         "zvd": [0.0, half, 2.0 * half]}[self.kind])

    @property
    def amplitudes(self) -> Array:
        """Impulse amplitudes (non-negative, sum 1)."""
        z = self.damping_ratio
        K = math.exp(-z * math.pi / math.sqrt(1.0 - z * z))
        if self.kind == "zv":
            return np.array([1.0, K]) / (1.0 + K)
        if self.kind == "zvd":
            return np.array([1.0, 2.0 * K, K * K]) / (1.0 + K) ** 2
        return np.array([1.0])

    @property
    def delay(self) -> float:
        """Time of the last impulse [s]: how much longer each shaped segment lasts."""
        return float(self.times[-1])


def model_shaper(kind: str, basis: ModalBasis, pose: ArrayLike | None = None) -> Shaper:
    """Shaper ``kind`` for the first drives-locked mode of ``basis`` at EE ``pose`` [m].

    ``pose`` defaults to :data:`HOME_POSE`; callers should pass the trajectory's end pose, since
    the residual vibration is excited at (and rings after) the end of the motion.
    """
    _check_kind(kind)
    modes = drives_locked_modes(basis, ee=HOME_POSE if pose is None else pose)
    return Shaper(kind, float(modes.frequencies_hz[0]), float(modes.damping_ratios[0]))


@dataclass(frozen=True)
class ShapedTrajectory(_Timed):
    """``base`` with the profile of each motion segment convolved with ``shaper``.

    Segment i starts once segment i - 1 (shaped) has ended and lasts its base duration plus
    ``shaper.delay``; holds, start/end points and the path geometry are those of ``base``.
    """

    base: Trajectory
    shaper: Shaper

    def __post_init__(self) -> None:
        if not isinstance(self.base, _Timed):
            raise TypeError("shaped() needs a trajectory from estimator_core.motion.trajectories, "
                            f"got {type(self.base).__name__}")
        if not isinstance(self.shaper, Shaper):
            raise TypeError(f"shaped() needs a Shaper, got {type(self.shaper).__name__}")

    @property
    def hold_before(self) -> float:
        return self.base.hold_before  # type: ignore[attr-defined]

    @property
    def hold_after(self) -> float:
        return self.base.hold_after  # type: ignore[attr-defined]

    @property
    def duration(self) -> float:
        """Shaped motion time [s]: base duration plus one shaper delay per segment."""
        n = len(self.base.segments)  # type: ignore[attr-defined]
        return self.base.duration + n * self.shaper.delay  # type: ignore[attr-defined]

    @property
    def segments(self) -> tuple[tuple[float, float], ...]:
        """(start [s], duration [s]) of each shaped segment, back to back from motion_start."""
        _, base_durs = self.base._segment_table()  # type: ignore[attr-defined]
        durs = base_durs + self.shaper.delay
        starts = self.motion_start + np.concatenate(([0.0], np.cumsum(durs)[:-1]))
        return tuple((float(a), float(d)) for a, d in zip(starts, durs, strict=True))

    @property
    def segment_starts(self) -> Array:
        """Absolute start time of each shaped segment [s]."""
        return self._segment_table()[0]

    @property
    def segment_durations(self) -> Array:
        """Duration of each shaped segment [s]."""
        return self._segment_table()[1]

    @property
    def start_point(self) -> Array:
        return self.base.start_point

    @property
    def end_point(self) -> Array:
        return self.base.end_point

    def path_point(self, p: ArrayLike) -> Array:
        """The base trajectory's ``path_point`` (shaping does not change the path)."""
        return self.base.path_point(p)

    def _profile(self, seg: NDArray[np.intp], t_local: Array) -> tuple[Array, Array, Array]:
        p, pd, pdd = (np.zeros_like(t_local) for _ in range(3))
        for a, ti in zip(self.shaper.amplitudes, self.shaper.times, strict=True):
            q, qd, qdd = self.base._profile(seg, t_local - ti)  # type: ignore[attr-defined]
            p, pd, pdd = p + a * q, pd + a * qd, pdd + a * qdd
        return p, pd, pdd

    def _geometry(self, seg: NDArray[np.intp], p: Array, pd: Array,
                  pdd: Array) -> tuple[Array, Array, Array]:
        return self.base._geometry(seg, p, pd, pdd)  # type: ignore[attr-defined]


def shaped(trajectory: Trajectory, shaper: Shaper) -> ShapedTrajectory:
    """``trajectory`` with every motion segment shaped by ``shaper``.

    See :class:`ShapedTrajectory`; kind "none" reproduces ``trajectory`` exactly.
    """
    return ShapedTrajectory(trajectory, shaper)
