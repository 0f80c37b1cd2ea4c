"""Fault detection of the estimator block: notice a sensor or the filter going wrong, say so,
and come back.

Two stages around the filters of :mod:`estimator_core.estimation.estimator`:

1. :func:`monitor_readings_into`, on the raw readings, ahead of everything else (in the
   closed loop ahead of the gauge high-pass too):

   - **stuck gauge**: the same raw reading ``stuck_samples`` times in a row. With white noise
     sigma and an ADC step q, n equal readings in a row occur at a sample with probability
     (q / (sigma sqrt(2 pi)))^(n-1) / sqrt(n) (q << sigma). ``stuck_samples`` is the smallest n
     for which that gives at most ``stuck_rate`` false alarms per gauge-hour with the noise at
     ``arming_ratio`` (half) of ``gauge_noise`` (8 for the default 1e-3 1/m and 1e-5 1/m). The
     detector is *armed* only while the gauge's own readings show that noise: the rms of its
     sample-to-sample increments (an average over ``noise_samples``) is at least
     ``arming_ratio`` sqrt(2) ``gauge_noise``. Exact readings (the ``clean`` profile) repeat
     legitimately at rest and never arm it; quantised noisy readings (the ``default``
     profile) arm it within ~20 ms. A stuck gauge is excluded (its reading is treated as
     missing) until its reading changes again.
   - **frozen encoder**: the same reading ``frozen_samples`` times in a row while the command
     moves (|s'_cmd| > ``frozen_speed`` throughout) by at least ``frozen_travel`` (20 encoder
     steps). A drive that stops (a clamp) behind a noisy encoder still changes its reading;
     a frozen encoder does not. While flagged, that drive's update is skipped; the flag clears
     when the reading changes or the command stops (at rest a frozen encoder cannot be told
     from a drive at rest; with exact readings, the ``clean`` profile, neither can a stopped
     drive).

2. :func:`health_after_step_into`, after both filters:

   - **encoder glitch / jump** (in :func:`~estimator_core.estimation.actuator_filter.
     singer_ukf_step`): a reading more than ``encoder_gate`` sigma off the prediction is
     rejected (a glitch); after ``encoder_jump_samples`` rejections in a row the drive filter
     takes the new level (its covariance inflated by the innovation: an encoder jump).
   - **gauge offset jump**: ``offset_jump_samples`` consecutive gated readings on one gauge
     (the default profile's outliers last at most 4 samples) whose innovations stay within
     ``jump_flatness`` gauge_noise of each other (a step is flat; a model error in a fast
     motion drifts) and are at most ``max_offset_jump`` inflate that gauge's offset variance
     by the innovation squared, so
     the offset state absorbs the step (the gauge is not dropped). A larger innovation is not
     a zero-offset step (in a violent motion the model's error is): it is left to the
     divergence watch.
   - **divergence**: the windowed normalised innovation (each used gauge's nu^2 / S before the
     gate, capped at ``nis_cap``, averaged over an exponential window of ``nis_window`` s) above
     ``nis_bound`` for ``divergence_time`` s, or a non-finite or implausible state (tip
     deflection beyond ``deflection_limit``), re-initialises the DAE filter from the actuator
     filters' current estimates (:func:`~estimator_core.estimation.dae_ukf.dae_initialise`;
     valid in motion: the rigid coordinates from the drive estimates; the elastic estimate
     kept after an innovation-triggered divergence, zeroed after a non-finite or implausible
     state; the covariance widened to ``P0_reinit_tip``) and latches the estimator fault (the
     closed loop switches the controller off, bumplessly, until it is enabled again). Where
     the drive estimates admit no assembly nothing is re-initialised, but the fault latches.
   - **drive following**: the command more than ``following_limit`` from the drive estimate
     for ``following_time`` s (a drive that stops following; not while its encoder is
     flagged frozen) latches the fault too.

Every detection is counted per detector (:data:`DETECTORS`) and logged as an event (sample,
detector, target) in a ring of :data:`EVENT_CAPACITY` rows that the block drains.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from estimator_core._jit import njit
from estimator_core.params import ParameterError

DETECTORS = ("gauge_stuck", "gauge_offset_jump", "encoder_frozen", "encoder_glitch",
             "encoder_jump", "divergence", "drive_following")
(DET_GAUGE_STUCK, DET_OFFSET_JUMP, DET_ENCODER_FROZEN, DET_ENCODER_GLITCH, DET_ENCODER_JUMP,
 DET_DIVERGENCE, DET_DRIVE_FOLLOWING) = range(len(DETECTORS))
DIVERGENCE_REASONS = ("innovation", "non-finite", "implausible")

# per-sample flag bits (EstimatorBatch.fault_flags)
FF_GAUGE_STUCK = 0  # + gauge (3 bits): excluded as stuck
FF_GAUGE_JUMP = 3  # + gauge: offset jump absorbed at this sample
FF_GAUGE_GATED = 6  # + gauge: reading rejected by the gate
FF_ENCODER_FROZEN = 9  # + drive (2 bits): update skipped as frozen
FF_ENCODER_GATED = 11  # + drive: reading rejected by the encoder gate
FF_REINIT = 13  # the DAE filter was re-initialised at this sample
FF_LATCHED = 14  # the estimator fault is latched (controller off until enabled again)
FF_DRIVE_FOLLOWING = 15  # + drive: the drive does not follow its command
FLAG_NAMES = {**{f"gauge{g + 1}_stuck": FF_GAUGE_STUCK + g for g in range(3)},
              **{f"gauge{g + 1}_offset_jump": FF_GAUGE_JUMP + g for g in range(3)},
              **{f"gauge{g + 1}_gated": FF_GAUGE_GATED + g for g in range(3)},
              **{f"drive{d + 1}_encoder_frozen": FF_ENCODER_FROZEN + d for d in range(2)},
              **{f"drive{d + 1}_encoder_gated": FF_ENCODER_GATED + d for d in range(2)},
              "reinitialised": FF_REINIT, "latched": FF_LATCHED,
              **{f"drive{d + 1}_following": FF_DRIVE_FOLLOWING + d for d in range(2)}}

EVENT_CAPACITY = 512
# the monitor's state vector: per gauge, per drive, then the block's own entries
MAX_GAUGES = 3
G_LAST, G_RUN, G_EMA, G_ARMED, G_STUCK, G_GATED_RUN, G_NU_MIN, G_NU_MAX = range(8)
GAUGE_BLOCK = 8
D_LAST, D_TRAVEL, D_FROZEN, D_FOLLOW_T, D_RUN = range(5)
DRIVE_BLOCK = 5
M_BASE = MAX_GAUGES * GAUGE_BLOCK + 2 * DRIVE_BLOCK
(M_NIS, M_ABOVE, M_LATCH, M_CLOCK, M_EVENTS, M_FLAGS, M_RUN_E0, M_RUN_E1) = range(M_BASE,
                                                                                 M_BASE + 8)
MONITOR_SIZE = M_BASE + 8


def stuck_samples(noise: float, quantum: float, rate_per_hour: float, T: float,
                  arming_ratio: float) -> int:
    """Smallest n with at most ``rate_per_hour`` runs of n equal readings per hour for white
    noise ``arming_ratio * noise`` read through an ADC of step ``quantum`` (module docstring);
    0 when either is 0 (no noise or no ADC: the detector cannot work and stays off)."""
    if noise <= 0 or quantum <= 0:
        return 0
    p = quantum / (arming_ratio * noise * math.sqrt(2.0 * math.pi))
    if p >= 1.0:
        return 0
    per_hour = 3600.0 / T
    for n in range(2, 1000):
        if per_hour * p ** (n - 1) / math.sqrt(n) <= rate_per_hour:
            return n
    return 0


@dataclass(frozen=True)
class FaultDetectionParameters:
    """Thresholds of the fault detectors (module docstring); SI units, curvature in 1/m."""

    enabled: bool = True
    gauge_noise: float = 1e-3  # 1/m, the gauges' white noise the stuck detector is built for
    gauge_quantum: float = 1e-5  # 1/m, their ADC step (the default sensor profile's)
    stuck_rate: float = 1e-6  # stuck false alarms per gauge-hour allowed at the arming floor
    arming_ratio: float = 0.5  # armed while the increments' rms >= ratio sqrt(2) gauge_noise
    noise_samples: int = 256  # averaging length of the squared increments
    offset_jump_samples: int = 100  # consecutive gated readings -> offset jump (25 ms: long
    # enough for a model error in a fast motion to drift out of jump_flatness)
    max_offset_jump: float = 0.05  # 1/m (50 sigma_kappa): a larger innovation is no offset
    # step (a gauge's zero does not jump that far; large motions do): left to the watch
    jump_flatness: float = 6.0  # gauge_noise: a step is flat; the gated run's innovations
    # must stay within this spread (a model error in a fast motion drifts through it)
    encoder_gate: float = 12.0  # |innovation| / sqrt(S) above which an encoder reading is a
    # glitch (nominal runs reach 6.4: the controller's corrections are abrupt for Singer)
    encoder_jump_samples: int = 2  # consecutive glitches -> the drive filter re-acquires (a
    # glitch is one sample; a drive that stops hard pulls its readings off the Singer model)
    frozen_speed: float = 1e-3  # m/s, |s'_cmd| above which a drive must move
    frozen_travel: float = 20e-6  # m, commanded travel without a reading change -> frozen
    frozen_samples: int = 20  # ... and at least this many identical readings: a drive at
    # rest behind a noisy encoder (1 um noise, 1 um steps) repeats a reading 20 times in a row
    # with probability ~5e-9 per sample, a frozen encoder always does
    nis_window: float = 0.1  # s, exponential window of the normalised innovation
    nis_bound: float = 24.0  # its bound: nominal and mismatch runs stay below 2.6; a filter
    # whose gauge is gated for good reaches the cap (25); the self-exciting (5, 20) loop's
    # bursts of gating stay under it for seconds
    nis_cap: float = 25.0  # per-sample cap of nu^2 / S (the gate squared)
    divergence_time: float = 0.25  # s above the bound -> re-initialise
    deflection_limit: float = 0.3  # m, estimated elastic tip deflection beyond: implausible (the
    # default line deflects the tip by 70 mm)
    following_limit: float = 1e-3  # m, |s_cmd - s_hat| beyond which a drive does not follow
    following_time: float = 0.02  # s ... for this long -> drive following fault
    T: float = 0.25e-3

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "enabled":
                if not isinstance(v, bool):
                    raise ParameterError(f"FaultDetectionParameters.enabled must be a bool, "
                                         f"got {v!r}")
                continue
            if f.type == "int" or isinstance(f.default, int):
                if not (isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 100000):
                    raise ParameterError(f"FaultDetectionParameters.{f.name} must be an "
                                         f"integer in [1, 100000], got {v!r}")
                continue
            zero_ok = f.name in ("gauge_noise", "gauge_quantum")
            if not (isinstance(v, (int, float)) and not isinstance(v, bool)
                    and math.isfinite(v) and (v >= 0 if zero_ok else v > 0)):
                raise ParameterError(f"FaultDetectionParameters.{f.name} must be finite and "
                                     f"{'>= 0' if zero_ok else '> 0'}, got {v!r}")
        if not self.arming_ratio <= 1.0:
            raise ParameterError(f"arming_ratio must lie in (0, 1], got {self.arming_ratio!r}")
        if not self.nis_bound < self.nis_cap:
            raise ParameterError(f"nis_bound ({self.nis_bound}) must lie below nis_cap "
                                 f"({self.nis_cap})")

    @property
    def stuck_samples(self) -> int:
        """Equal readings in a row that flag a stuck gauge (0: detector off)."""
        return stuck_samples(self.gauge_noise, self.gauge_quantum, self.stuck_rate, self.T,
                             self.arming_ratio)

    def tuning(self) -> FaultTuning:
        T = self.T
        return FaultTuning(
            enabled=bool(self.enabled), stuck_samples=self.stuck_samples,
            arming_level=(self.arming_ratio * self.gauge_noise) ** 2 * 2.0,
            noise_alpha=1.0 / self.noise_samples, offset_jump_samples=self.offset_jump_samples,
            max_offset_jump=float(self.max_offset_jump),
            jump_spread=float(self.jump_flatness * self.gauge_noise),
            encoder_gate=float(self.encoder_gate),
            encoder_jump_samples=self.encoder_jump_samples,
            frozen_speed=float(self.frozen_speed), frozen_travel=float(self.frozen_travel),
            frozen_samples=self.frozen_samples,
            nis_alpha=min(1.0, T / self.nis_window), nis_bound=float(self.nis_bound),
            nis_cap=float(self.nis_cap),
            divergence_samples=max(1, int(round(self.divergence_time / T))),
            deflection_limit=float(self.deflection_limit),
            following_limit=float(self.following_limit),
            following_samples=max(1, int(round(self.following_time / T))), T=float(T))


class FaultTuning(NamedTuple):
    """:class:`FaultDetectionParameters` as the kernels read them."""

    enabled: bool
    stuck_samples: int
    arming_level: float  # squared increment average that arms the stuck detector
    noise_alpha: float
    offset_jump_samples: int
    max_offset_jump: float
    jump_spread: float  # 1/m, the largest spread of a gated run's innovations for a step
    encoder_gate: float
    encoder_jump_samples: int
    frozen_speed: float
    frozen_travel: float
    frozen_samples: int
    nis_alpha: float
    nis_bound: float
    nis_cap: float
    divergence_samples: int
    deflection_limit: float
    following_limit: float
    following_samples: int
    T: float


def make_monitor() -> tuple[np.ndarray, np.ndarray]:
    """A fresh monitor state vector and event ring."""
    mon = np.zeros(MONITOR_SIZE)
    reset_monitor(mon, 0)
    return mon, np.zeros((EVENT_CAPACITY, 4))


def reset_monitor(mon: np.ndarray, clock: int) -> None:
    """No history: last readings unknown, nothing flagged, the clock at ``clock`` (the sample
    index of the last reading; the next one is clock + 1). The event count is kept."""
    events = mon[M_EVENTS]
    mon[:] = 0.0
    for g in range(MAX_GAUGES):
        mon[g * GAUGE_BLOCK + G_LAST] = np.nan
    for d in range(2):
        mon[MAX_GAUGES * GAUGE_BLOCK + d * DRIVE_BLOCK + D_LAST] = np.nan
    mon[M_NIS] = 1.0
    mon[M_CLOCK] = float(clock)
    mon[M_EVENTS] = events


@njit
def log_event(mon, events, detector, target, value):
    """Append (sample, detector, target, value) to the ring."""
    n = int(mon[M_EVENTS])
    row = n % events.shape[0]
    events[row, 0] = mon[M_CLOCK]
    events[row, 1] = detector
    events[row, 2] = target
    events[row, 3] = value
    mon[M_EVENTS] = n + 1


@njit
def _set_flag(mon, bit):
    flags = int(mon[M_FLAGS])
    mon[M_FLAGS] = float(flags | (1 << bit))


@njit
def _clear_flag(mon, bit):
    flags = int(mon[M_FLAGS])
    mon[M_FLAGS] = float(flags & ~(1 << bit))


@njit
def monitor_readings_into(mon, events, counts, count0, ft, s_raw, k_raw, cmd, s_out, k_out):
    """Stage 1 (module docstring) on the raw readings of the next sample: the stuck-gauge and
    frozen-encoder detectors; s_out (2,), k_out (n_gauges,) receive the readings the filters
    get (NaN where excluded). ``counts[count0 + detector]`` counts the detections; ``cmd``
    (3, 2) the sample's drive command (NaN: unknown, the frozen detector stays off)."""
    mon[M_CLOCK] += 1.0
    keep = int(mon[M_FLAGS]) & ((1 << FF_LATCHED) | (0b111 << FF_GAUGE_STUCK)
                                | (0b11 << FF_ENCODER_FROZEN) | (0b11 << FF_DRIVE_FOLLOWING))
    mon[M_FLAGS] = float(keep)  # the per-sample bits start clear
    n_stuck = ft.stuck_samples
    for g in range(k_raw.shape[0]):
        y = k_raw[g]
        k_out[g] = y
        if not ft.enabled or g >= MAX_GAUGES:
            continue
        o = g * GAUGE_BLOCK
        if not np.isfinite(y):
            mon[o + G_RUN] = 0.0
            continue
        last = mon[o + G_LAST]
        if y == last:
            mon[o + G_RUN] += 1.0
        else:
            if mon[o + G_STUCK] > 0:
                mon[o + G_STUCK] = 0.0
                _clear_flag(mon, FF_GAUGE_STUCK + g)
                log_event(mon, events, DET_GAUGE_STUCK, g, 0.0)
            if np.isfinite(last):
                inc = y - last
                mon[o + G_EMA] += ft.noise_alpha * (inc * inc - mon[o + G_EMA])
            mon[o + G_RUN] = 0.0
            mon[o + G_ARMED] = 1.0 if mon[o + G_EMA] >= ft.arming_level else 0.0
        mon[o + G_LAST] = y
        if (n_stuck > 0 and mon[o + G_STUCK] == 0 and mon[o + G_ARMED] > 0
                and mon[o + G_RUN] + 1.0 >= n_stuck):
            mon[o + G_STUCK] = 1.0
            _set_flag(mon, FF_GAUGE_STUCK + g)
            counts[count0 + DET_GAUGE_STUCK] += 1
            log_event(mon, events, DET_GAUGE_STUCK, g, 1.0)
        if mon[o + G_STUCK] > 0:
            k_out[g] = np.nan
    for d in range(2):
        y = s_raw[d]
        s_out[d] = y
        if not ft.enabled:
            continue
        o = MAX_GAUGES * GAUGE_BLOCK + d * DRIVE_BLOCK
        if not np.isfinite(y):
            continue
        v = cmd[1, d]
        moving = np.isfinite(v) and abs(v) > ft.frozen_speed
        if y == mon[o + D_LAST] and moving:
            mon[o + D_TRAVEL] += abs(v) * ft.T
            mon[o + D_RUN] += 1.0
        else:
            mon[o + D_TRAVEL] = 0.0
            mon[o + D_RUN] = 0.0
        mon[o + D_LAST] = y
        frozen = (moving and mon[o + D_TRAVEL] >= ft.frozen_travel
                  and mon[o + D_RUN] + 1.0 >= ft.frozen_samples)
        if frozen and mon[o + D_FROZEN] == 0:
            counts[count0 + DET_ENCODER_FROZEN] += 1
            log_event(mon, events, DET_ENCODER_FROZEN, d, 1.0)
            _set_flag(mon, FF_ENCODER_FROZEN + d)
        elif not frozen and mon[o + D_FROZEN] > 0:
            log_event(mon, events, DET_ENCODER_FROZEN, d, 0.0)
            _clear_flag(mon, FF_ENCODER_FROZEN + d)
        mon[o + D_FROZEN] = 1.0 if frozen else 0.0
        if frozen:
            s_out[d] = np.nan


@njit
def encoder_gate_result(mon, events, counts, count0, d, gated, jumped):
    """Book one drive filter's gate decision (see singer_ukf_step): flags, counts, events."""
    run_slot = M_RUN_E0 + d
    if gated:
        _set_flag(mon, FF_ENCODER_GATED + d)
        if mon[run_slot] == 0:
            counts[count0 + DET_ENCODER_GLITCH] += 1
            log_event(mon, events, DET_ENCODER_GLITCH, d, 1.0)
        mon[run_slot] += 1.0
    else:
        mon[run_slot] = 0.0
    if jumped:
        counts[count0 + DET_ENCODER_JUMP] += 1
        log_event(mon, events, DET_ENCODER_JUMP, d, 1.0)
        mon[run_slot] = 0.0


@njit
def health_after_step_into(mon, events, counts, count0, ft, y, gauge_index, ym, S, acc, P,
                           m2, qe_tip, x_finite, s_hat, cmd):
    """Stage 2 (module docstring) after the DAE step: gauge offset jumps (P inflated in place),
    the windowed normalised innovation and the divergence test, drive following. ``y`` the
    gauge readings the filter got, ``ym``, ``S``, ``acc`` the step's predicted output,
    innovation covariance and gate decisions (used gauges), ``m2`` = 2 m (the offsets' first
    row in P), ``qe_tip`` the estimated elastic tip deflection, ``x_finite`` whether state and
    covariance are finite, ``s_hat`` the drive position estimates. Returns the divergence
    reason (-1: none; an index of DIVERGENCE_REASONS)."""
    if not ft.enabled:
        return -1
    total = 0.0
    n_fin = 0
    for gi in range(ym.shape[0]):
        g = gauge_index[gi]
        o = g * GAUGE_BLOCK
        yg = y[g]
        if not np.isfinite(yg):
            mon[o + G_GATED_RUN] = 0.0
            continue
        nu = yg - ym[gi]
        z2 = nu * nu / S[gi, gi]
        total += min(z2, ft.nis_cap)
        n_fin += 1
        if acc[gi] == 0.0:
            _set_flag(mon, FF_GAUGE_GATED + g)
            if mon[o + G_GATED_RUN] == 0:
                mon[o + G_NU_MIN] = nu
                mon[o + G_NU_MAX] = nu
            mon[o + G_NU_MIN] = min(mon[o + G_NU_MIN], nu)
            mon[o + G_NU_MAX] = max(mon[o + G_NU_MAX], nu)
            mon[o + G_GATED_RUN] += 1.0
            if mon[o + G_GATED_RUN] >= ft.offset_jump_samples:
                flat = mon[o + G_NU_MAX] - mon[o + G_NU_MIN] <= ft.jump_spread
                if flat and abs(nu) <= ft.max_offset_jump:
                    b = m2 + gi
                    P[b, b] += nu * nu  # the offset may take the step: the next reading passes
                    _set_flag(mon, FF_GAUGE_JUMP + g)
                    counts[count0 + DET_OFFSET_JUMP] += 1
                    log_event(mon, events, DET_OFFSET_JUMP, g, nu)
                mon[o + G_GATED_RUN] = 0.0  # a new run (and spread) from the next reading
        else:
            mon[o + G_GATED_RUN] = 0.0
    if n_fin > 0:
        mon[M_NIS] += ft.nis_alpha * (total / n_fin - mon[M_NIS])
    if mon[M_NIS] > ft.nis_bound:
        mon[M_ABOVE] += 1.0
    else:
        mon[M_ABOVE] = 0.0
    for d in range(2):
        o = MAX_GAUGES * GAUGE_BLOCK + d * DRIVE_BLOCK
        c = cmd[0, d]
        measured = mon[o + D_FROZEN] == 0  # a frozen encoder's drive estimate coasts
        if np.isfinite(c) and measured and abs(c - s_hat[d]) > ft.following_limit:
            mon[o + D_FOLLOW_T] += 1.0
            if mon[o + D_FOLLOW_T] == ft.following_samples:
                counts[count0 + DET_DRIVE_FOLLOWING] += 1
                log_event(mon, events, DET_DRIVE_FOLLOWING, d, c - s_hat[d])
                _set_flag(mon, FF_DRIVE_FOLLOWING + d)
                latch(mon)
        else:
            if mon[o + D_FOLLOW_T] >= ft.following_samples:
                log_event(mon, events, DET_DRIVE_FOLLOWING, d, 0.0)
                _clear_flag(mon, FF_DRIVE_FOLLOWING + d)
            mon[o + D_FOLLOW_T] = 0.0
    if not x_finite:
        return 1
    if abs(qe_tip) > ft.deflection_limit:
        return 2
    if mon[M_ABOVE] >= ft.divergence_samples:
        return 0
    return -1


@njit
def latch(mon):
    mon[M_LATCH] = 1.0
    _set_flag(mon, FF_LATCHED)


@njit
def after_reinitialise(mon, events, counts, count0, reason):
    """Book a re-initialisation (reason: an index of DIVERGENCE_REASONS): count, event, flag,
    latch; the innovation window starts afresh."""
    counts[count0 + DET_DIVERGENCE] += 1
    log_event(mon, events, DET_DIVERGENCE, reason, 1.0)
    _set_flag(mon, FF_REINIT)
    latch(mon)
    mon[M_NIS] = 1.0
    mon[M_ABOVE] = 0.0
    for g in range(MAX_GAUGES):
        mon[g * GAUGE_BLOCK + G_GATED_RUN] = 0.0


def clear_latch(mon: np.ndarray) -> None:
    """Acknowledge the latched estimator fault (the controller is being enabled again)."""
    mon[M_LATCH] = 0.0
    mon[M_FLAGS] = float(int(mon[M_FLAGS]) & ~(1 << FF_LATCHED))


def flag_names(flags: int) -> list[str]:
    """The names (:data:`FLAG_NAMES`) of the bits set in ``flags``."""
    return [name for name, bit in FLAG_NAMES.items() if int(flags) >> bit & 1]
