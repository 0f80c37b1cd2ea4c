"""Injected faults of the emulated rig: the sensor and drive failures a real rig shows.

A fault has a kind, a target, a start ``t0`` and a duration (s, on the emulator's clock: the
reading of sample j is taken at t_j = j T) and, for some kinds, a parameter:

==================  ========  ==============================================================
kind                target    effect on the samples j with t0 <= t_j < t0 + duration
==================  ========  ==============================================================
``gauge-nan``       gaugeN    the gauge delivers NaN (dropout)
``gauge-stuck``     gaugeN    the gauge repeats its last raw reading before t0
``gauge-offset``    gaugeN    PARAM sigma_kappa added to the reading (a zero-offset step)
``gauge-burst``     gaugeN    PARAM sigma_kappa added (an outlier burst; at least one sample)
``encoder-glitch``  driveN    PARAM m added to the encoder reading (duration 0: one sample)
``encoder-frozen``  driveN    the encoder repeats its last reading before t0
``drive-clamp``     driveN    the drive stops following beyond the position PARAM m (below)
==================  ========  ==============================================================

Gauge amplitudes are in units of :data:`FAULT_SIGMA_KAPPA`, the default profile's gauge noise
(1e-3 1/m), whatever the run's sensor profile, so a fault means the same on clean sensors. The
gauge parameters act ahead of the ADC (the reading is quantised after them); NaN and stuck act
on the ADC's output. ``duration`` may be ``inf`` (the fault lasts to the end of the run).

**drive-clamp**: while the fault lasts, the drive's servo is commanded min(s_cmd, PARAM) with
s'_cmd = s''_cmd = 0 wherever the command is beyond PARAM (max(s_cmd, PARAM) if the drive is
already beyond PARAM at t0: it may not cross PARAM coming back either). The drive decelerates
under its own servo (overshooting a little: 0.4 mm from 0.2 m/s) and stays at PARAM as at
an end stop; the encoder keeps reading where the
drive really is, and the loop is not told: the command it computes (and records) is unchanged.
After the fault the servo follows the command again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from estimator_core._jit import njit
from estimator_core.params import ParameterError

FAULT_KINDS = ("gauge-nan", "gauge-stuck", "gauge-offset", "gauge-burst", "encoder-glitch",
               "encoder-frozen", "drive-clamp")
(GAUGE_NAN, GAUGE_STUCK, GAUGE_OFFSET, GAUGE_BURST, ENCODER_GLITCH, ENCODER_FROZEN,
 DRIVE_CLAMP) = range(len(FAULT_KINDS))
GAUGE_KINDS = FAULT_KINDS[:4]
DRIVE_KINDS = FAULT_KINDS[4:]
WITH_PARAM = ("gauge-offset", "gauge-burst", "encoder-glitch", "drive-clamp")
FAULT_SIGMA_KAPPA = 1e-3  # 1/m: the unit of the gauge amplitudes (the default profile's noise)
N_GAUGES = 3
GAUGE_TARGETS = tuple(f"gauge{i + 1}" for i in range(N_GAUGES))
DRIVE_TARGETS = ("drive1", "drive2")
MAX_GAUGE_AMPLITUDE = 1e4  # sigma_kappa
MAX_ENCODER_JUMP = 0.1  # m
MAX_CLAMP_POSITION = 0.30  # m, the rig's stroke
PARAM_UNITS = {"gauge-offset": "sigma_kappa", "gauge-burst": "sigma_kappa",
               "encoder-glitch": "m", "drive-clamp": "m"}
FAULT_SYNTAX = "KIND:TARGET:T0:DURATION[:PARAM]"
MAX_TIME_S = 1e6  # s (11.6 days at 4 kHz: 4e9 samples), the largest t0 and finite duration
_NEVER = float(2 ** 62)  # the end sample of a fault lasting to the end of the run

# columns of the kernel's schedule rows
FS_KIND, FS_TARGET, FS_K0, FS_K1, FS_PARAM = range(5)


@dataclass(frozen=True)
class FaultSpec:
    """One injected fault (see the module docstring). ``param`` in sigma_kappa for the gauge
    kinds, in m for the encoder and drive kinds; None for the kinds that take none."""

    kind: str
    target: str
    t0: float
    duration: float
    param: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ParameterError(f"fault kind must be one of {', '.join(FAULT_KINDS)}; "
                                 f"got {self.kind!r}")
        targets = GAUGE_TARGETS if self.kind in GAUGE_KINDS else DRIVE_TARGETS
        if self.target not in targets:
            raise ParameterError(f"the target of a {self.kind} fault must be one of "
                                 f"{', '.join(targets)}; got {self.target!r}")
        if not (_is_number(self.t0) and math.isfinite(self.t0) and 0 <= self.t0 <= MAX_TIME_S):
            raise ParameterError(f"fault t0 must be a number of seconds in [0, {MAX_TIME_S:g}]; "
                                 f"got {self.t0!r}")
        if not (_is_number(self.duration) and not math.isnan(self.duration)
                and (0 <= self.duration <= MAX_TIME_S or math.isinf(self.duration))
                and self.duration >= 0):
            raise ParameterError(f"fault duration must be a number of seconds in [0, "
                                 f"{MAX_TIME_S:g}] or inf (to the end of the run); got "
                                 f"{self.duration!r}")
        if self.duration == 0 and self.kind != "encoder-glitch":
            raise ParameterError(f"a {self.kind} fault needs a duration > 0 s (only "
                                 "encoder-glitch takes 0: one sample)")
        if self.kind == "gauge-burst" and math.isinf(self.duration):
            raise ParameterError("a gauge-burst lasts a finite number of samples: give its "
                                 "duration in s")
        if self.kind in WITH_PARAM:
            unit = PARAM_UNITS[self.kind]
            limit = {"sigma_kappa": MAX_GAUGE_AMPLITUDE, "m": MAX_ENCODER_JUMP}[unit]
            if self.kind == "drive-clamp":
                limit = MAX_CLAMP_POSITION
            p = self.param
            if p is None:
                raise ParameterError(f"a {self.kind} fault needs PARAM ({unit}): "
                                     f"{FAULT_SYNTAX}")
            ok = _is_number(p) and math.isfinite(p) and abs(p) <= limit
            if self.kind != "drive-clamp":
                ok = ok and p != 0
            if not ok:
                what = ("a position within the stroke, |PARAM| <= "
                        if self.kind == "drive-clamp" else "nonzero with |PARAM| <= ")
                raise ParameterError(f"the PARAM of a {self.kind} fault must be {what}"
                                     f"{limit:g} {unit}; got {p!r}")
        elif self.param is not None:
            raise ParameterError(f"a {self.kind} fault takes no PARAM; got {self.param!r}")

    @property
    def target_index(self) -> int:
        """0-based gauge or drive index."""
        return int(self.target[-1]) - 1

    def param_si(self) -> float:
        """The parameter in SI units (1/m for the gauge amplitudes, m otherwise; 0 if none)."""
        if self.param is None:
            return 0.0
        if PARAM_UNITS[self.kind] == "sigma_kappa":
            return float(self.param) * FAULT_SIGMA_KAPPA
        return float(self.param)

    def samples(self, T: float) -> tuple[int, int]:
        """(k0, k1): the samples j with k0 <= j < k1 the fault acts on."""
        k0 = int(math.ceil(self.t0 / T - 1e-9))
        if math.isinf(self.duration):
            return k0, int(_NEVER)
        n = int(round(self.duration / T))
        if self.kind in ("encoder-glitch", "gauge-burst"):
            n = max(n, 1)
        return k0, k0 + max(n, 1)

    def as_dict(self) -> dict:
        return {"kind": self.kind, "target": self.target, "t0": self.t0,
                "duration": self.duration, "param": self.param}


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def parse_fault(text: str) -> FaultSpec:
    """``KIND:TARGET:T0:DURATION[:PARAM]`` (the CLI's --fault) as a :class:`FaultSpec`; raises
    ParameterError naming the part that is wrong."""
    parts = str(text).split(":")
    if len(parts) not in (4, 5):
        raise ParameterError(f"a fault is {FAULT_SYNTAX} (4 or 5 parts separated by ':'); "
                             f"got {text!r}")
    kind, target = parts[0].strip(), parts[1].strip()
    if kind not in FAULT_KINDS:
        raise ParameterError(f"KIND must be one of {', '.join(FAULT_KINDS)}; got {kind!r}")

    def number(name: str, value: str, unit: str) -> float:
        try:
            v = float(value)
        except ValueError:
            raise ParameterError(f"{name} must be a number ({unit}); got {value!r}") from None
        return v

    t0 = number("T0", parts[2], "s")
    duration = number("DURATION", parts[3], "s")
    param = number("PARAM", parts[4], PARAM_UNITS.get(kind, "none")) if len(parts) == 5 \
        else None
    return FaultSpec(kind, target, t0, duration, param)


class FaultState(NamedTuple):
    """The faults of one emulator and what they hold between samples (kernel state)."""

    schedule: np.ndarray  # (n, 5) rows [kind, target, k0, k1, param_si] (columns FS_*)
    hold: np.ndarray  # (n,) the held reading (stuck, frozen) or clamp side; NaN until set
    clock: np.ndarray  # (1,) int64: the index j of the sample being read
    last: np.ndarray  # (2 + n_gauges,) the last readings produced: encoders, gauges
    cmd: np.ndarray  # (3, 2) the command the drives get (clamped)


def fault_schedule(specs, T: float, n_gauges: int = N_GAUGES) -> np.ndarray:
    """The kernel's schedule rows of the :class:`FaultSpec` list ``specs``."""
    rows = np.zeros((len(specs), 5))
    for i, spec in enumerate(specs):
        if not isinstance(spec, FaultSpec):
            raise TypeError(f"faults must be FaultSpec objects, got {type(spec).__name__}")
        if spec.kind in GAUGE_KINDS and spec.target_index >= n_gauges:
            raise ParameterError(f"the rig has {n_gauges} gauges; got {spec.target!r}")
        k0, k1 = spec.samples(T)
        rows[i] = (FAULT_KINDS.index(spec.kind), spec.target_index, k0, k1, spec.param_si())
    return rows


def make_fault_state(schedule: np.ndarray, n_gauges: int) -> FaultState:
    n = schedule.shape[0]
    return FaultState(np.ascontiguousarray(schedule, dtype=float).reshape(n, 5),
                      np.full(n, np.nan), np.zeros(1, dtype=np.int64),
                      np.full(2 + n_gauges, np.nan), np.zeros((3, 2)))


@njit
def _active(row, j):
    return row[FS_K0] <= j < row[FS_K1]


@njit
def analog_fault(fs, j, gauge):
    """What the gauge faults add to gauge ``gauge``'s analog reading of sample j [1/m]."""
    add = 0.0
    sch = fs.schedule
    for i in range(sch.shape[0]):
        kind = int(sch[i, FS_KIND])
        if (kind == GAUGE_OFFSET or kind == GAUGE_BURST) and int(sch[i, FS_TARGET]) == gauge \
                and _active(sch[i], j):
            add += sch[i, FS_PARAM]
    return add


@njit
def encoder_fault(fs, j, drive):
    """What the glitches add to encoder ``drive``'s reading of sample j [m]."""
    add = 0.0
    sch = fs.schedule
    for i in range(sch.shape[0]):
        if int(sch[i, FS_KIND]) == ENCODER_GLITCH and int(sch[i, FS_TARGET]) == drive \
                and _active(sch[i], j):
            add += sch[i, FS_PARAM]
    return add


@njit
def digital_faults_into(fs, j, s_meas, k_meas):
    """The faults on the converters' outputs of sample j (NaN, stuck gauge, frozen encoder),
    in place; then the readings become the last ones (:attr:`FaultState.last`)."""
    sch = fs.schedule
    last = fs.last
    for i in range(sch.shape[0]):
        kind = int(sch[i, FS_KIND])
        tgt = int(sch[i, FS_TARGET])
        if not _active(sch[i], j):
            continue
        if kind == GAUGE_NAN:
            k_meas[tgt] = np.nan
        elif kind == GAUGE_STUCK:
            if np.isnan(fs.hold[i]):
                v = last[2 + tgt]
                fs.hold[i] = v if np.isfinite(v) else k_meas[tgt]
            k_meas[tgt] = fs.hold[i]
        elif kind == ENCODER_FROZEN:
            if np.isnan(fs.hold[i]):
                v = last[tgt]
                fs.hold[i] = v if np.isfinite(v) else s_meas[tgt]
            s_meas[tgt] = fs.hold[i]
    for d in range(2):
        last[d] = s_meas[d]
    for g in range(k_meas.shape[0]):
        last[2 + g] = k_meas[g]


@njit
def drive_command_into(fs, j, s, cmd):
    """The command (3, 2) the drives get in sample j (into fs.cmd): ``cmd`` with every active
    drive clamp applied (``s`` (2,): the drives' positions at the sample's start)."""
    out = fs.cmd
    for r in range(3):
        for d in range(2):
            out[r, d] = cmd[r, d]
    sch = fs.schedule
    for i in range(sch.shape[0]):
        if int(sch[i, FS_KIND]) != DRIVE_CLAMP or not _active(sch[i], j):
            continue
        d = int(sch[i, FS_TARGET])
        p = sch[i, FS_PARAM]
        if np.isnan(fs.hold[i]):
            fs.hold[i] = 1.0 if s[d] <= p else -1.0  # the side the drive is on at t0
        beyond = out[0, d] > p if fs.hold[i] > 0 else out[0, d] < p
        if beyond:
            out[0, d] = p
            out[1, d] = 0.0
            out[2, d] = 0.0
