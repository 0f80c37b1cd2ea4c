"""Discrete-time LTI filters of the end-effector feedback controller (section 5, Fig. 6).

* the bending-mode compensation G_c(s) of eq. (19): the inverse of the first drives-locked
  bending mode times a second-order low-pass that keeps the product proper;
* first-order high-passes on the gauge signals (offset), on the estimated end-effector velocity
  error (drift) and on the acceleration corrections a_c before they are integrated into s_c,
  s_c' (Morlock et al., 2015).

Kernels (compiled, allocation-free, scalars out, states updated in place) run one sample of a
second-order section or a first-order section in transposed direct form II, as
``scipy.signal.lfilter``; they may be called below reference-count-free entry points
(``njit_borrowing``). Design functions are plain numpy: the bilinear (Tustin) transform
s = K (z - 1) / (z + 1), K = 2 / T, or K = w_p / tan(w_p T / 2) when pre-warped so that the
digital response at w_p equals the analog one exactly.

Coefficient layouts (a0 normalised to 1): second order [b0, b1, b2, a1, a2], state (2,);
first order [b0, b1, a1], state (1,).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from estimator_core._jit import njit
from estimator_core.params import ParameterError
from estimator_core.tunables import check

# ---------------------------------------------------------------------------------------------
# kernels


@njit
def biquad_step(coef, state, x):
    """One sample of the second-order section coef = [b0, b1, b2, a1, a2] (transposed direct
    form II); state (2,) is updated in place. Returns the output y."""
    y = coef[0] * x + state[0]
    state[0] = coef[1] * x - coef[3] * y + state[1]
    state[1] = coef[2] * x - coef[4] * y
    return y


@njit
def first_order_step(coef, state, x):
    """One sample of the first-order section coef = [b0, b1, a1]; state (1,) in place."""
    y = coef[0] * x + state[0]
    state[0] = coef[1] * x - coef[2] * y
    return y


@njit
def biquad_reset_to_dc(coef, state, x):
    """Set state to the steady state of a constant input x: the next outputs for input x are
    (b0 + b1 + b2) / (1 + a1 + a2) x from the first sample. Needs no pole at z = 1."""
    y = (coef[0] + coef[1] + coef[2]) / (1.0 + coef[3] + coef[4]) * x
    state[1] = coef[2] * x - coef[4] * y
    state[0] = coef[1] * x - coef[3] * y + state[1]


@njit
def first_order_reset_to_dc(coef, state, x):
    """Set state to the steady state of a constant input x (output (b0 + b1) / (1 + a1) x).
    Needs no pole at z = 1."""
    y = (coef[0] + coef[1]) / (1.0 + coef[2]) * x
    state[0] = coef[1] * x - coef[2] * y


# ---------------------------------------------------------------------------------------------
# design


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)


def _check_T(T, where: str) -> float:
    if not (_is_number(T) and math.isfinite(T) and T > 0):
        raise ParameterError(f"{where}: sample time T must be finite and > 0 s, got {T!r}")
    return float(T)


def _tustin_gain(T: float, prewarp_rad_s, where: str) -> float:
    """K of s = K (z - 1) / (z + 1)."""
    if prewarp_rad_s is None:
        return 2.0 / T
    w = prewarp_rad_s
    if not (_is_number(w) and math.isfinite(w) and 0.0 < w < math.pi / T):
        raise ParameterError(f"{where}: prewarp_rad_s must be finite and in (0, pi/T) = "
                             f"(0, {math.pi / T:.6g}) rad/s, got {w!r}")
    return float(w) / math.tan(0.5 * float(w) * T)


def _polynomial(c, order: int, name: str, where: str) -> np.ndarray:
    """Analog coefficients, highest power first, left-padded with zeros to order + 1."""
    try:
        arr = np.asarray(c, dtype=float)
    except (TypeError, ValueError):
        arr = np.zeros((0,))
    if arr.ndim != 1 or not 1 <= arr.size <= order + 1:
        raise ParameterError(f"{where}: {name} must be a 1-d sequence of 1 to {order + 1} "
                             f"coefficients (highest power first), got {c!r}")
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{where}: {name} must be finite, got {c!r}")
    return np.concatenate([np.zeros(order + 1 - arr.size), arr])


def tustin_biquad(b_s, a_s, T, prewarp_rad_s=None) -> np.ndarray:
    """Bilinear transform of (b2 s^2 + b1 s + b0) / (a2 s^2 + a1 s + a0) into
    [b0, b1, b2, a1, a2] (z^-1 powers, a0 = 1), as ``scipy.signal.bilinear(b_s, a_s, fs=K/2)``.

    b_s, a_s: highest power first (shorter b_s is left-padded); a2 must be nonzero.
    prewarp_rad_s: w_p in (0, pi/T) to match the analog response exactly at w_p.
    """
    where = "tustin_biquad"
    T = _check_T(T, where)
    b = _polynomial(b_s, 2, "b_s", where)
    a = _polynomial(a_s, 2, "a_s", where)
    if a[0] == 0.0:
        raise ParameterError(f"{where}: a_s must be second order (a2 != 0), got {a_s!r}; "
                             f"use tustin_first_order for first-order sections")
    K = _tustin_gain(T, prewarp_rad_s, where)
    K2 = K * K
    num = np.array([b[0] * K2 + b[1] * K + b[2], 2.0 * (b[2] - b[0] * K2),
                    b[0] * K2 - b[1] * K + b[2]])
    den = np.array([a[0] * K2 + a[1] * K + a[2], 2.0 * (a[2] - a[0] * K2),
                    a[0] * K2 - a[1] * K + a[2]])
    if den[0] == 0.0:
        raise ParameterError(f"{where}: a_s has a root at s = K = {K:.6g} 1/s, the transformed "
                             f"section cannot be normalised (a0 = 0)")
    return np.array([num[0], num[1], num[2], den[1], den[2]]) / den[0]


def tustin_first_order(b_s, a_s, T, prewarp_rad_s=None) -> np.ndarray:
    """Bilinear transform of (b1 s + b0) / (a1 s + a0) into [b0, b1, a1] (a0 = 1); see
    :func:`tustin_biquad`. a1 must be nonzero."""
    where = "tustin_first_order"
    T = _check_T(T, where)
    b = _polynomial(b_s, 1, "b_s", where)
    a = _polynomial(a_s, 1, "a_s", where)
    if a[0] == 0.0:
        raise ParameterError(f"{where}: a_s must be first order (a1 != 0), got {a_s!r}")
    K = _tustin_gain(T, prewarp_rad_s, where)
    d0 = a[0] * K + a[1]
    if d0 == 0.0:
        raise ParameterError(f"{where}: a_s has a root at s = K = {K:.6g} 1/s, the transformed "
                             f"section cannot be normalised (a0 = 0)")
    return np.array([b[0] * K + b[1], b[1] - b[0] * K, a[1] - a[0] * K]) / d0


def highpass_coefficients(corner_hz, T) -> np.ndarray:
    """First-order high-pass s / (s + w_c), w_c = 2 pi corner_hz, Tustin pre-warped at w_c
    (exactly -3 dB at the corner, gain 0 at DC, 1 at Nyquist). 0 < corner_hz < 0.5/T."""
    T = _check_T(T, "highpass_coefficients")
    if not (_is_number(corner_hz) and math.isfinite(corner_hz) and 0.0 < corner_hz < 0.5 / T):
        raise ParameterError(f"highpass_coefficients: corner_hz must be finite, > 0 and below "
                             f"the Nyquist frequency 0.5/T = {0.5 / T:.6g} Hz, got {corner_hz!r}")
    wc = 2.0 * math.pi * float(corner_hz)
    return tustin_first_order([1.0, 0.0], [1.0, wc], T, prewarp_rad_s=wc)


# ---------------------------------------------------------------------------------------------
# bending-mode compensation, eq. (19)


@dataclass(frozen=True)
class CompensatorParameters:
    """G_c(s) of eq. (19), SI units:

        G_c(s) = (s^2 / w1^2 + 2 z1 w1 / w1^2 s + 1) / (s^2 / wf^2 + 2 zf wf / wf^2 s + 1),

    the inverse first bending mode (w1, z1) times a low-pass (wf, zf); DC gain 1. All four
    coefficients must be finite and > 0, which makes the poles (and the zeros) stable.
    The sample time enters in :func:`compensator_coefficients` (w1 < pi/T checked there).
    """

    omega1_sq: float  # s^-2, w1^2 (paper: 246.1)
    two_zeta1_omega1: float  # s^-1, 2 z1 w1 (paper: 0.228)
    omega_f_sq: float = 1000.0  # s^-2, wf^2
    two_zeta_f_omega_f: float = 33.0  # s^-1, 2 zf wf
    prewarp: bool = True  # Tustin pre-warped at w1 (exact notch of the inverse mode)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "prewarp":
                if not isinstance(v, (bool, np.bool_)):
                    raise ParameterError(f"CompensatorParameters.prewarp must be a bool, "
                                         f"got {v!r}")
            elif not (_is_number(v) and math.isfinite(v) and v > 0):
                raise ParameterError(f"CompensatorParameters.{f.name} must be finite and > 0 "
                                     f"(stable, minimum-phase G_c), got {v!r}")

    @classmethod
    def paper(cls) -> CompensatorParameters:
        """The constants printed in eq. (19)."""
        return cls(246.1, 0.228, 1000.0, 33.0)

    @classmethod
    def from_mode(cls, frequency_hz: float, damping_ratio: float, *, omega_f_sq: float = 1000.0,
                  two_zeta_f_omega_f: float = 33.0, prewarp: bool = True,
                  ) -> CompensatorParameters:
        """From a first mode: w1 = 2 pi frequency_hz (> 0), z1 = damping_ratio (> 0)."""
        for name, v in (("frequency_hz", frequency_hz), ("damping_ratio", damping_ratio)):
            if not (_is_number(v) and math.isfinite(v) and v > 0):
                raise ParameterError(f"CompensatorParameters.from_mode: {name} must be finite "
                                     f"and > 0, got {v!r}")
        w1 = 2.0 * math.pi * float(frequency_hz)
        return cls(w1 * w1, 2.0 * float(damping_ratio) * w1, omega_f_sq, two_zeta_f_omega_f,
                   prewarp)

    @property
    def omega1(self) -> float:
        """w1 in rad/s."""
        return math.sqrt(self.omega1_sq)

    @property
    def zeta1(self) -> float:
        return self.two_zeta1_omega1 / (2.0 * self.omega1)

    def analog(self) -> tuple[np.ndarray, np.ndarray]:
        """(b_s, a_s) of eq. (19), highest power first (scipy's convention)."""
        b = np.array([1.0, self.two_zeta1_omega1, self.omega1_sq]) / self.omega1_sq
        a = np.array([1.0, self.two_zeta_f_omega_f, self.omega_f_sq]) / self.omega_f_sq
        return b, a


def compensator_coefficients(p: CompensatorParameters, T) -> np.ndarray:
    """[b0, b1, b2, a1, a2] of G_c (eq. (19)) by Tustin, pre-warped at w1 if p.prewarp.
    Requires w1 below the Nyquist frequency pi/T."""
    T = _check_T(T, "compensator_coefficients")
    if not p.omega1 < math.pi / T:
        raise ParameterError(f"CompensatorParameters.omega1_sq: w1 = {p.omega1:.6g} rad/s must "
                             f"be below the Nyquist frequency pi/T = {math.pi / T:.6g} rad/s")
    b, a = p.analog()
    return tustin_biquad(b, a, T, prewarp_rad_s=p.omega1 if p.prewarp else None)


def model_compensator(basis, *, omega_f_sq: float = 1000.0, two_zeta_f_omega_f: float = 33.0,
                      prewarp: bool = True) -> CompensatorParameters:
    """G_c from the model's first drives-locked bending mode at the home pose (for the
    reference rig: w1^2 = 244.6 s^-2, 2 z1 w1 = 0.2283 s^-1, cf. 246.1 and 0.228 in (19))."""
    from estimator_core.model.analysis import (
        drives_locked_modes,  # the model stack only where it is needed
    )

    modes = drives_locked_modes(basis)
    return CompensatorParameters.from_mode(float(modes.frequencies_hz[0]),
                                           float(modes.damping_ratios[0]),
                                           omega_f_sq=omega_f_sq,
                                           two_zeta_f_omega_f=two_zeta_f_omega_f,
                                           prewarp=prewarp)


# ---------------------------------------------------------------------------------------------
# high-pass filters of Fig. 6

BYPASS = (1.0, 0.0, 0.0)  # first-order coefficients of y = x


class HighPassCoefficients(NamedTuple):
    gauge: np.ndarray  # (3,) first-order sections, [b0, b1, a1]
    velocity_error: np.ndarray
    acceleration: np.ndarray


@dataclass(frozen=True)
class HighPassParameters:
    """Corner frequencies (Hz) of the three first-order high-passes of Fig. 6.

    gauge_hz: on the strain-gauge signals (measurement offset). Default 0 = bypassed: the
        estimator's augmented random-walk offset states (section 4.2) already remove the offset.
    velocity_error_hz: on the estimated end-effector velocity error (drift).
    acceleration_hz: on the acceleration corrections a_c before they are integrated into s_c
        and s_c' (no drift of s_c after the controller is switched off).

    Each corner must lie in its range of :data:`estimator_core.tunables.CONTROLLER_TUNABLES`
    ([0, 2] Hz: 0 bypasses the filter, y = x; up to 2 Hz the closed loop was checked stable,
    below the 2.5 Hz mode); :meth:`coefficients` also requires it below the Nyquist frequency
    0.5/T.
    """

    gauge_hz: float = 0.0
    velocity_error_hz: float = 0.05
    acceleration_hz: float = 0.05

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, check(f.name, getattr(self, f.name),
                                                   where="HighPassParameters."))

    def coefficients(self, T) -> HighPassCoefficients:
        """(gauge, velocity_error, acceleration) first-order coefficients [b0, b1, a1];
        a bypassed filter gets [1, 0, 0]."""
        T = _check_T(T, "HighPassParameters.coefficients")
        out = []
        for f in fields(self):
            v = getattr(self, f.name)
            if v == 0.0:
                out.append(np.array(BYPASS))
                continue
            if not v < 0.5 / T:
                raise ParameterError(f"HighPassParameters.{f.name} = {v!r} Hz must be below the "
                                     f"Nyquist frequency 0.5/T = {0.5 / T:.6g} Hz")
            out.append(highpass_coefficients(v, T))
        return HighPassCoefficients(*out)
