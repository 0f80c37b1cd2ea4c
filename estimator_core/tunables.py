"""What a user may tune, defined once: names, symbols, units and bounds of the controller gains
(section 5 of the paper, eqs. (16)-(19), and the modal damping beyond it) and of the
estimator's live tuning (sections 3-4), the controller's mode names, its per-sample status
bits, and :func:`check`, the one check (and message) of a tuned value.

The parameter dataclasses (``ControllerParameters``, ``HighPassParameters``,
``ActuatorFilterParameters``, ``DaeUkfParameters``), the HTTP models, the loop's command
checks, the CLI's help and the dashboard's limits (``/api/config`` ``gain_bounds``) all derive
from the tables here. Imports only the standard library and :mod:`estimator_core.params`
(no numpy, no numba), so the web side may use it.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

from estimator_core.params import ParameterError

# ---------------------------------------------------------------------------------- names

CONTROLLER_MODES = ("off", "paper", "damping", "paper+damping")
FEEDTHROUGH_SOURCES = ("exact", "table")  # D_r (17) every sample, or the paper's table
SHAPER_KINDS = ("none", "zv", "zvd")  # input shaping of a motion (estimator_core.motion.shaping)

# bits of the controller's per-sample status (ControllerState.flags, the closed loop's flags)
FLAG_SATURATED = 1  # the command was limited to the drive limits
FLAG_SINGULAR = 2  # D_r (17) ill-conditioned: not inverted
FLAG_NONFINITE = 4  # a non-finite input or correction: the return law held the sample
FLAG_FAULT = 8  # the closed loop replaced a non-finite command by the feedforward
FLAG_ESTIMATOR_FAULT = 16  # the estimator's fault is latched: the controller is switched off

PAPER_GAINS = (5.0, 20.0)  # P s^-2, D s^-1 of the paper's experiment (Fig. 7)


# ---------------------------------------------------------------------------------- tables


@dataclass(frozen=True)
class Interval:
    """A range of real numbers; an open end excludes its value."""

    lower: float
    upper: float
    lower_open: bool = False
    upper_open: bool = False

    def __contains__(self, value: float) -> bool:
        above = value > self.lower if self.lower_open else value >= self.lower
        below = value < self.upper if self.upper_open else value <= self.upper
        return above and below

    def text(self, unit: str) -> str:
        """``[lo, hi] unit``, an open end named after it (``[0, 200] 1/s, 0 excluded``)."""
        shown = f"[{self.lower:g}, {self.upper:g}]" + (f" {unit}" if unit else "")
        excluded = [f"{v:g}" for v, is_open in ((self.lower, self.lower_open),
                                               (self.upper, self.upper_open)) if is_open]
        return shown + (f", {' and '.join(excluded)} excluded" if excluded else "")


@dataclass(frozen=True)
class Tunable:
    """One tunable value: ``name`` as in the dataclasses, the API and the loop's commands."""

    name: str
    symbol: str  # the paper's symbol (or the one used here where the paper has none)
    unit: str
    bounds: Interval  # accepted (for P and D: the validated, stable box)
    block: str  # the parameter dataclass it lives in
    description: str  # one line
    unstable_bounds: Interval | None = None  # P, D: accepted with allow_unstable

    def allowed(self, allow_unstable: bool = False) -> Interval:
        return self.unstable_bounds if (allow_unstable and self.unstable_bounds) else self.bounds


_UNSTABLE = Interval(0.0, 200.0, lower_open=True)  # P, D of the stability map, exclusive of 0
_CORNER = Interval(0.0, 2.0)  # high-pass corners (0 = bypass), closed loop checked stable

#: The controller's gains (PUT /api/gains, the loop's set_gains), in the API's order. The box
#: of P and D is the stability map's (docs/controller.md; no growth after the motion, within
#: 0.5 mm for 60 s at rest on seeds 0-4) that is stable for both modes; D 15 and above
#: self-excite with the paper's 1-mode estimator.
CONTROLLER_TUNABLES: dict[str, Tunable] = {t.name: t for t in (
    Tunable("P", "P", "1/s^2", Interval(5.0, 20.0), "ControllerParameters",
            "PD stiffness gain of (18)", _UNSTABLE),
    Tunable("D", "D", "1/s", Interval(5.0, 12.5), "ControllerParameters",
            "PD damping gain of (18)", _UNSTABLE),
    Tunable("K", "K", "1/s", Interval(0.0, 10.0), "ControllerParameters",
            "modal damping gain, added to 2 zeta_1 omega_1 of the first mode"),
    Tunable("velocity_error_hz", "f_v", "Hz", _CORNER, "HighPassParameters",
            "high-pass corner of the velocity error (Fig. 6; 0 = bypass)"),
    Tunable("acceleration_hz", "f_a", "Hz", _CORNER, "HighPassParameters",
            "high-pass corner of the acceleration corrections a_c (Fig. 6; 0 = bypass)"),
    Tunable("gauge_hz", "f_g", "Hz", _CORNER, "HighPassParameters",
            "high-pass corner of the gauge signals (Fig. 6; 0 = bypass)"),
    Tunable("return_frequency_hz", "w_r / 2 pi", "Hz", Interval(0.05, 5.0),
            "ControllerParameters", "return-to-zero frequency of s_c when switched off"),
)}

#: The estimator's live tuning (PUT /api/estimator, the loop's set_estimator).
ESTIMATOR_TUNABLES: dict[str, Tunable] = {t.name: t for t in (
    Tunable("sigma_m", "sigma_m", "m/s^2", Interval(1e-3, 1e3), "ActuatorFilterParameters",
            "actuator filters' manoeuvre (acceleration) std, Singer model (14)-(15)"),
    Tunable("q_position", "q_xi", "(kg^1/2 m)^2/s", Interval(1e-16, 1.0), "DaeUkfParameters",
            "process noise density of the modal positions"),
    Tunable("q_velocity", "q_xi'", "(kg^1/2 m/s)^2/s", Interval(1e-12, 1e2),
            "DaeUkfParameters", "process noise density of the modal velocities"),
    Tunable("q_offset", "q_b", "(1/m)^2/s", Interval(1e-14, 1.0), "DaeUkfParameters",
            "random walk density of the gauge offsets"),
    Tunable("sigma_kappa", "sigma_kappa", "1/m", Interval(1e-6, 1e-1), "DaeUkfParameters",
            "gauge (curvature) noise std"),
)}

TUNABLES: dict[str, Tunable] = {**CONTROLLER_TUNABLES, **ESTIMATOR_TUNABLES}
GAIN_NAMES: tuple[str, ...] = tuple(CONTROLLER_TUNABLES)
ESTIMATOR_NAMES: tuple[str, ...] = tuple(ESTIMATOR_TUNABLES)
BOX_GAINS = ("P", "D")  # the gains with a validated box and an allow_unstable range


def box(name: str) -> tuple[float, float]:
    """(lower, upper) of a tunable's accepted (for P, D: validated) range."""
    b = TUNABLES[name].bounds
    return b.lower, b.upper


# ---------------------------------------------------------------------------------- check


def _is_real(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def check(name: str, value: object, *, allow_unstable: bool = False, where: str = "") -> float:
    """``value`` of the tunable ``name`` as a float, or :class:`ParameterError` saying what was
    wrong and what is allowed (``where`` prefixes the name, e.g. ``"HighPassParameters."``).
    P and D outside their validated box need ``allow_unstable`` (then up to 200)."""
    t = TUNABLES[name]
    allowed = t.allowed(allow_unstable)
    ok = _is_real(value) and math.isfinite(float(value)) and float(value) in allowed
    if ok:
        return float(value)
    message = f"{where}{name} must be a number in {allowed.text(t.unit)}, got {value!r}"
    wide = t.unstable_bounds
    if (wide is not None and not allow_unstable and _is_real(value)
            and math.isfinite(float(value)) and float(value) in wide):
        message += (": outside the validated (stable) box the closed loop was found unstable "
                    "or not checked (stability map, docs/controller.md); pass "
                    'allow_unstable=True (API "allow_unstable": true, CLI '
                    "--allow-unstable-gains) to use it anyway")
    raise ParameterError(message)
