"""End-effector feedback controller, section 5 of the paper (16)-(19), and the modal damping
that goes beyond it.

Per sample, from the estimate of that sample (never the truth) and the desired motion, one
kernel per equation group, called in turn by :func:`controller_step`:

1. :func:`pd_demand_into`: errors e = p_d - p_hat, e' = HP(v_d - v_hat) (high-pass against
   velocity drift); the paper's PD (18) as an end-effector acceleration demand u = P e + D e'
   (the desired acceleration is in the feedforward already), bending-mode compensation G_c
   (19) on u;
2. :func:`controller_feedthrough_into`, :func:`feedthrough_inverse`: a_pd = D_r^{-1} G_c(u)
   with the rigid feedthrough (17) at the estimated drive positions (exact, or the nearest of
   the paper's 101 linearisations along the trajectory); an ill-conditioned D_r
   (cond > cond_max) is flagged and not inverted;
3. :func:`modal_damping_accelerations`: a_dmp = -K xi'_1 w / (gamma^T w), w = (D_r^T D_r)^{-1}
   gamma, with gamma the first-mode input influence of the drive accelerations (xi''_1 = ... +
   gamma^T s''), so the loop adds K to 2 zeta_1 omega_1 of the first mode;
4. a_c = HP(a_pd + a_dmp) while enabled (in mode ``damping`` the return law below is added, or
   the integrated damping accelerations would drift); when disabled, or for a sample with a
   non-finite input, the critically damped :func:`return_acceleration` a_c = -w_r^2 s_c -
   2 w_r s_c' (not high-passed) brings the corrections back to zero (tau_off = 6.64 / w_r to
   1 % of a start from rest); :func:`limit_and_integrate` limits a_c and integrates it into
   s_c, s_c' (exactly, for a constant a_c over the sample). The filters keep their state
   across on/off, so switching on continues from the current state (bumpless).

The kernels are allocation-free and return no arrays (they run below the reference-count-free
closed-loop entry point). Names, units and bounds of the gains: :mod:`estimator_core.tunables`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from estimator_core._jit import njit, njit_borrowing
from estimator_core.control.filters import (
    CompensatorParameters,
    HighPassParameters,
    biquad_step,
    compensator_coefficients,
    first_order_step,
)
from estimator_core.model.kinematics import COND_MAX
from estimator_core.params import ParameterError, RigParameters
from estimator_core.tunables import (
    CONTROLLER_MODES,
    CONTROLLER_TUNABLES,
    FEEDTHROUGH_SOURCES,
    FLAG_NONFINITE,
    FLAG_SATURATED,
    FLAG_SINGULAR,
    PAPER_GAINS,
    box,
    check,
)

# the gains' bounds (aliases of the tunables table, for the stability map's points)
P_BOUNDS = box("P")  # 1/s^2, the validated (stable) box
D_BOUNDS = box("D")  # 1/s
K_BOUNDS = box("K")  # 1/s, added 2 zeta_1 omega_1; 20 left 0.65 mm at rest in `damping`
RETURN_BOUNDS_HZ = box("return_frequency_hz")

# named indices into ControllerKernelParams.values
(KP_P, KP_D, KP_K, KP_WR, KP_ALIM, KP_VLIM, KP_STROKE, KP_COND, KP_T, KP_X10, KP_X20, KP_LJ,
 KP_L2, KP_L) = range(14)
# indices into the int64 switch array
SW_ENABLED, SW_PAPER, SW_DAMPING, SW_COMPENSATION, SW_TABLE = range(5)
COND_MAX_RANGE = (2.0, 1e6)  # accepted cond_max


@dataclass(frozen=True)
class ControllerParameters:
    """Tuning of the end-effector controller (SI units). Validated on construction against
    :data:`estimator_core.tunables.CONTROLLER_TUNABLES` (P, D: the stable box of the stability
    map, docs/controller.md; up to 200 with ``allow_unstable``)."""

    P: float = PAPER_GAINS[0]  # s^-2, the paper's P
    D: float = D_BOUNDS[1]  # s^-1: the paper's 20 self-excites here; the nearest in the box
    K: float = 6.0  # s^-1, modal damping gain (added 2 zeta_1 omega_1)
    compensation: bool = True  # G_c (19) on the PD signals
    compensator: CompensatorParameters | None = None  # None: from the model's first mode
    highpass: HighPassParameters = field(default_factory=HighPassParameters)
    feedthrough: str = "exact"  # 'exact' J_r(s) every sample, or the paper's 'table'
    return_frequency_hz: float = 0.5  # w_r / 2 pi of the return to zero when switched off
    cond_max: float = COND_MAX
    explore: bool = False  # the same as allow_unstable (the stability map's older name)
    allow_unstable: bool = False  # True: P, D in (0, 200] outside the validated (stable) box

    def __post_init__(self) -> None:
        for name in ("explore", "allow_unstable"):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(f"{name} must be True or False, got "
                                     f"{getattr(self, name)!r}")
        wide = self.explore or self.allow_unstable
        for name in ("P", "D", "K", "return_frequency_hz"):  # bounds: estimator_core.tunables
            object.__setattr__(self, name, check(name, getattr(self, name),
                                                 allow_unstable=wide, where="controller "))
        if self.feedthrough not in FEEDTHROUGH_SOURCES:
            raise ParameterError(f"feedthrough must be one of {FEEDTHROUGH_SOURCES}, "
                                 f"got {self.feedthrough!r}")
        if not isinstance(self.compensation, bool):
            raise ParameterError(f"compensation must be True or False, got "
                                 f"{self.compensation!r}")
        if self.compensator is not None and not isinstance(self.compensator,
                                                           CompensatorParameters):
            raise ParameterError("compensator must be a CompensatorParameters or None")
        if not isinstance(self.highpass, HighPassParameters):
            raise ParameterError("highpass must be a HighPassParameters")
        lo, hi = COND_MAX_RANGE
        c = self.cond_max
        if (isinstance(c, bool) or not isinstance(c, (int, float, np.floating, np.integer))
                or not (math.isfinite(c) and lo <= c <= hi)):
            raise ParameterError(f"controller cond_max must be a number in [{lo:g}, {hi:g}], "
                                 f"got {c!r}")

    @classmethod
    def for_mode(cls, mode: str, **overrides) -> ControllerParameters:
        """Documented defaults of a controller mode (docs/controller.md): `paper` the paper's
        P = 5 s^-2 and the box's largest D (the paper's D = 20 s^-1 self-excites on this rig;
        it stays reachable with ``allow_unstable=True``); `paper+damping` P = 10 s^-2,
        D = 10 s^-1, K = 6 s^-1; `damping` and `off` K = 6 s^-1. ``overrides`` replace single
        fields."""
        if mode not in CONTROLLER_MODES:
            raise ParameterError(f"controller mode must be one of {CONTROLLER_MODES}, "
                                 f"got {mode!r}")
        base = {"paper+damping": {"P": 10.0, "D": 10.0}}.get(mode, {})
        return cls(**{**base, **overrides})

    @property
    def within_box(self) -> bool:
        """P and D inside the validated (stable) box."""
        return all(getattr(self, n) in CONTROLLER_TUNABLES[n].bounds for n in ("P", "D"))

    @property
    def warning(self) -> str | None:
        """What to show the operator when the gains lie outside the validated box (None
        inside it)."""
        if self.within_box:
            return None
        p, d = CONTROLLER_TUNABLES["P"], CONTROLLER_TUNABLES["D"]
        return (f"gains P = {self.P:g} {p.unit}, D = {self.D:g} {d.unit} are outside the "
                f"validated box P in {p.bounds.text(p.unit)}, D in {d.bounds.text(d.unit)}: "
                f"the closed loop may self-excite (stability map, docs/controller.md)")

    @property
    def tau_off(self) -> float:
        """Time [s] for the corrections to return to 1 % after switching off."""
        return 6.638 / (2.0 * math.pi * self.return_frequency_hz)


class ControllerKernelParams(NamedTuple):
    """Numbers of the controller kernel; replaced in place between batches."""

    values: np.ndarray  # (14,) see the KP_P ... KP_L indices
    gc: np.ndarray  # (5,) biquad of G_c
    hp_vel: np.ndarray  # (3,) first-order high-pass on the velocity error
    hp_acc: np.ndarray  # (3,) ... on a_c
    table_s: np.ndarray  # (n, 2) drive positions of the D_r table
    table_D: np.ndarray  # (n, 2, 2) D_r at those positions
    switches: np.ndarray  # (5,) int64: enabled, paper, damping, compensation, table
    hp_gauge: np.ndarray  # (3,) high-pass of the gauge readings, which the closed loop
    #                       applies ahead of the estimator (Fig. 6), not this kernel


class ControllerState(NamedTuple):
    """Explicit state of the controller block."""

    gc: np.ndarray  # (2, 2) G_c states, x and y channel
    hp_vel: np.ndarray  # (2, 1)
    hp_acc: np.ndarray  # (2, 1)
    corr: np.ndarray  # (3, 2) s_c, s_c', a_c (the correction of the next command)
    scratch: np.ndarray  # (8,)
    flags: np.ndarray  # (1,) int64 status bits of the last sample


def make_controller_state() -> ControllerState:
    return ControllerState(np.zeros((2, 2)), np.zeros((2, 1)), np.zeros((2, 1)),
                           np.zeros((3, 2)), np.zeros(8), np.zeros(1, dtype=np.int64))


def mode_switches(mode: str, enabled: bool, params: ControllerParameters) -> np.ndarray:
    """The int64 switch array of a controller mode."""
    if mode not in CONTROLLER_MODES:
        raise ParameterError(f"controller mode must be one of {CONTROLLER_MODES}, got {mode!r}")
    if not isinstance(enabled, bool):
        raise ParameterError(f"enabled must be True or False, got {enabled!r}")
    sw = np.zeros(5, dtype=np.int64)
    sw[SW_ENABLED] = int(enabled and mode != "off")
    sw[SW_PAPER] = int(mode in ("paper", "paper+damping"))
    sw[SW_DAMPING] = int(mode in ("damping", "paper+damping"))
    sw[SW_COMPENSATION] = int(params.compensation)
    sw[SW_TABLE] = int(params.feedthrough == "table")
    return sw


def kernel_params(params: ControllerParameters, rig: RigParameters, compensator:
                  CompensatorParameters, table: tuple[np.ndarray, np.ndarray] | None,
                  switches: np.ndarray) -> ControllerKernelParams:
    """Arrays of the kernel for validated parameters (table: the paper's D_r table)."""
    T = rig.T
    values = np.array([params.P, params.D, params.K, 2.0 * math.pi * params.return_frequency_hz,
                       rig.a_max, rig.v_max, rig.stroke, params.cond_max, T, rig.x_10,
                       rig.x_20, rig.l_J, rig.l_2, rig.L])
    hg, hv, ha = (np.ascontiguousarray(h, dtype=float)
                  for h in params.highpass.coefficients(T))
    if table is None:
        ts, tD = np.zeros((1, 2)), np.zeros((1, 2, 2))
    else:
        ts, tD = (np.ascontiguousarray(a, dtype=float) for a in table)
    return ControllerKernelParams(values, np.ascontiguousarray(
        compensator_coefficients(compensator, T), dtype=float), hv, ha, ts, tD,
        np.ascontiguousarray(switches, dtype=np.int64), hg)


@njit
def rigid_feedthrough_into(s, x_10, x_20, l_J, l_2, L, D):
    """D_r(s) of (17) (EE acceleration per drive acceleration of the rigid equivalent model,
    see :func:`estimator_core.model.kinematics.feedthrough_matrix`) into D (2, 2). Returns its
    2-norm condition number (inf where the geometry does not exist)."""
    p1x = x_10 + s[0]
    p2x = x_20 + s[1]
    d = p2x - p1x
    if d == 0.0:
        return np.inf
    a = (d * d + l_J * l_J - l_2 * l_2) / (2.0 * d)
    jy2 = l_J * l_J - a * a
    if not jy2 > 0.0:
        return np.inf
    jy = np.sqrt(jy2)
    c1 = a
    c2 = a - d
    k = L / l_J
    cross = k * c1 * c2 / (jy * d)
    D[0, 0] = 1.0 - k + k * c1 / d
    D[0, 1] = -k * c2 / d
    D[1, 0] = -cross
    D[1, 1] = cross
    return condition_2x2(D)


@njit
def condition_2x2(D):
    """2-norm condition number of a 2 x 2 matrix (inf where singular or non-finite); the
    kernel twin of ``kinematics._condition``."""
    frob2 = D[0, 0] ** 2 + D[0, 1] ** 2 + D[1, 0] ** 2 + D[1, 1] ** 2
    det = abs(D[0, 0] * D[1, 1] - D[0, 1] * D[1, 0])
    if not det > 0.0:
        return np.inf
    return (frob2 + np.sqrt(max(frob2 * frob2 - 4.0 * det * det, 0.0))) / (2.0 * det)


@njit
def nearest_table_entry(table_s, s):
    """Index of the D_r table pose nearest (in drive space) to s."""
    best = 0
    dbest = np.inf
    for i in range(table_s.shape[0]):
        d0 = table_s[i, 0] - s[0]
        d1 = table_s[i, 1] - s[1]
        dd = d0 * d0 + d1 * d1
        if dd < dbest:
            dbest = dd
            best = i
    return best


@njit(inline="always")  # a step of controller_step: inlined, no call cost
def controller_inputs_finite(p_est, v_est, p_des, v_des, s_est, xi_dot, gamma):
    """True when every input of :func:`controller_step` is finite (a non-finite one must not
    reach the filter states)."""
    ok = np.isfinite(xi_dot) and np.isfinite(gamma[0]) and np.isfinite(gamma[1])
    for i in range(2):
        if not (np.isfinite(p_est[i]) and np.isfinite(v_est[i]) and np.isfinite(p_des[i])
                and np.isfinite(v_des[i]) and np.isfinite(s_est[i])):
            ok = False
    return ok


@njit(inline="always")  # a step of controller_step: inlined, no call cost
def pd_demand_into(kp, cs, p_est, v_est, p_des, v_des, u):
    """PD (18) as an end-effector acceleration demand u = P e + D HP(e') per axis (the
    desired acceleration is in the feedforward), then G_c (19) on u if switched on; u (2,).
    Steps the velocity-error high-pass and G_c states."""
    v = kp.values
    for i in range(2):
        e = p_des[i] - p_est[i]
        ed = first_order_step(kp.hp_vel, cs.hp_vel[i], v_des[i] - v_est[i])
        ui = v[KP_P] * e + v[KP_D] * ed
        if kp.switches[SW_COMPENSATION]:
            ui = biquad_step(kp.gc, cs.gc[i], ui)
        u[i] = ui


@njit(inline="always")  # a step of controller_step: inlined, no call cost
def controller_feedthrough_into(kp, s_est, inputs_ok, D):
    """D_r (17) at the estimated drive positions into D (2, 2): the nearest entry of the
    paper's table, or exact (only for finite inputs). Returns its condition number (inf
    where not evaluated)."""
    v = kp.values
    if kp.switches[SW_TABLE]:
        j = nearest_table_entry(kp.table_s, s_est)
        for a in range(2):
            for b in range(2):
                D[a, b] = kp.table_D[j, a, b]
        return condition_2x2(D)
    if inputs_ok:
        return rigid_feedthrough_into(s_est, v[KP_X10], v[KP_X20], v[KP_LJ], v[KP_L2], v[KP_L], D)
    return np.inf


@njit
def solve_2x2(D, b0, b1):
    """x = D^{-1} b of a 2 x 2 matrix by Cramer's rule (D regular)."""
    det_ = D[0, 0] * D[1, 1] - D[0, 1] * D[1, 0]
    return (D[1, 1] * b0 - D[0, 1] * b1) / det_, (-D[1, 0] * b0 + D[0, 0] * b1) / det_


@njit(inline="always")  # a step of controller_step: inlined, no call cost
def feedthrough_inverse(D, cond, cond_max, u):
    """Drive accelerations a_pd = D_r^{-1} u of (18). Returns (a_pd0, a_pd1, singular): an
    ill-conditioned D_r (not cond <= cond_max) is not inverted (zeros, singular True)."""
    if not cond <= cond_max:
        return 0.0, 0.0, True
    a0, a1 = solve_2x2(D, u[0], u[1])
    return a0, a1, False


@njit(inline="always")  # a step of controller_step: inlined, no call cost
def modal_damping_accelerations(D, cond, cond_max, gamma, xi_dot, K):
    """a_dmp = -K xi'_1 w / (gamma^T w) (beyond the paper): with gamma the first mode's input
    influence of the drive accelerations (xi''_1 = ... + gamma^T s''), the loop adds K to
    2 zeta_1 omega_1. Direction w = W gamma, W = (D_r^T D_r)^{-1}: the drive acceleration
    that moves the rigid end-effector least per unit of modal effect (w = gamma where D_r is
    ill-conditioned). Zero where gamma^T w is not > 0."""
    w0 = gamma[0]
    w1 = gamma[1]
    if cond <= cond_max:
        m00 = D[0, 0] * D[0, 0] + D[1, 0] * D[1, 0]
        m01 = D[0, 0] * D[0, 1] + D[1, 0] * D[1, 1]
        m11 = D[0, 1] * D[0, 1] + D[1, 1] * D[1, 1]
        dm = m00 * m11 - m01 * m01
        w0 = (m11 * gamma[0] - m01 * gamma[1]) / dm
        w1 = (-m01 * gamma[0] + m00 * gamma[1]) / dm
    g2 = gamma[0] * w0 + gamma[1] * w1
    if not g2 > 0.0:
        return 0.0, 0.0
    fac = -K * xi_dot / g2
    return fac * w0, fac * w1


@njit(inline="always")  # a step of controller_step: inlined, no call cost
def return_acceleration(wr, s_c, sd_c):
    """The critically damped return to zero a_c = -w_r^2 s_c - 2 w_r s_c' (1 % of a start
    from rest after 6.64 / w_r)."""
    return -wr * wr * s_c - 2.0 * wr * sd_c


@njit(inline="always")  # a step of controller_step: inlined, no call cost
def limit_and_integrate(corr, i, a, T, a_max, v_max, stroke, cmd_next):
    """Limit a_c of drive i so that the total command (feedforward cmd_next (3, 2) plus the
    correction) stays within |s''| <= a_max, |s'| <= v_max, |s| <= stroke, integrating
    exactly for a constant a_c over the sample: s_c' += T a_c, s_c += T s_c' + T^2 a_c / 2
    (at the stroke limit s_c' is set to 0). Writes corr[:, i] = s_c, s_c', a_c; returns True
    if a limit acted."""
    saturated = False
    a_lo = -a_max - cmd_next[2, i]
    a_hi = a_max - cmd_next[2, i]
    if a < a_lo or a > a_hi:
        a = min(max(a, a_lo), a_hi)
        saturated = True
    vd = corr[1, i] + T * a
    sd = corr[0, i] + T * corr[1, i] + 0.5 * T * T * a
    v_lo = -v_max - cmd_next[1, i]
    v_hi = v_max - cmd_next[1, i]
    if vd < v_lo or vd > v_hi:
        vd = min(max(vd, v_lo), v_hi)
        saturated = True
    s_lo = -stroke - cmd_next[0, i]
    s_hi = stroke - cmd_next[0, i]
    if sd < s_lo or sd > s_hi:
        sd = min(max(sd, s_lo), s_hi)
        vd = 0.0
        saturated = True
    corr[0, i] = sd
    corr[1, i] = vd
    corr[2, i] = a
    return saturated


@njit
def controller_step(kp, cs, p_est, v_est, p_des, v_des, s_est, xi_dot, gamma, cmd_next):
    """One sample of the controller block (see the module docstring), in place on ``cs``.

    Inputs (estimates and the desired motion only): p_est, v_est (2,) estimated end-effector
    position and velocity; p_des, v_des (2,) desired; s_est (2,) estimated drive positions;
    xi_dot the estimated first-mode modal velocity; gamma (2,) its input influence of the
    drive accelerations; cmd_next (3, 2) the feedforward command the correction is added to
    (for the limits). Writes the correction (s_c, s_c', a_c) into cs.corr and the status bits
    into cs.flags[0]; returns the status bits.
    """
    v = kp.values
    sw = kp.switches
    flags = 0
    # a non-finite input must not reach the filter states: flag it, hold the filters and
    # fall back to the return law for this sample
    inputs_ok = controller_inputs_finite(p_est, v_est, p_des, v_des, s_est, xi_dot, gamma)
    if not inputs_ok:
        flags |= FLAG_NONFINITE
    # 1-2: PD (18) on the end-effector error, G_c (19) on the signals
    u = cs.scratch[0:2]
    if inputs_ok:
        pd_demand_into(kp, cs, p_est, v_est, p_des, v_des, u)
    else:
        u[0] = 0.0
        u[1] = 0.0
    # 3: through D_r^{-1} (17) at the estimated drive positions
    D = cs.scratch[2:6].reshape((2, 2))
    cond = controller_feedthrough_into(kp, s_est, inputs_ok, D)
    a_pd0 = 0.0
    a_pd1 = 0.0
    if inputs_ok:
        a_pd0, a_pd1, singular = feedthrough_inverse(D, cond, v[KP_COND], u)
        if singular:
            flags |= FLAG_SINGULAR
    # 4: modal damping through the first mode's input influence
    a_d0 = 0.0
    a_d1 = 0.0
    if inputs_ok:
        a_d0, a_d1 = modal_damping_accelerations(D, cond, v[KP_COND], gamma, xi_dot, v[KP_K])
    # 5: switch, high-pass, limit, integrate
    corr = cs.corr
    for i in range(2):
        # the feedback part is high-passed; the return law is not (it must reach zero)
        ret = return_acceleration(v[KP_WR], corr[0, i], corr[1, i])
        fb = 0.0
        if sw[SW_PAPER]:
            fb += a_pd0 if i == 0 else a_pd1
        if sw[SW_DAMPING]:
            fb += a_d0 if i == 0 else a_d1
        if sw[SW_ENABLED] and inputs_ok:
            a = first_order_step(kp.hp_acc, cs.hp_acc[i], fb)
            if not sw[SW_PAPER]:
                a += ret  # damping alone: nothing else holds s_c, so it leaks back to zero
        else:
            first_order_step(kp.hp_acc, cs.hp_acc[i], 0.0)  # the filter relaxes while off
            a = ret
        if not np.isfinite(a):
            flags |= FLAG_NONFINITE
            a = 0.0
            cs.hp_acc[i, 0] = 0.0
        if limit_and_integrate(corr, i, a, v[KP_T], v[KP_ALIM], v[KP_VLIM], v[KP_STROKE], cmd_next):
            flags |= FLAG_SATURATED
    cs.flags[0] = flags
    return flags


@njit_borrowing
def controller_run_into(kp, cs, P_est, V_est, P_des, V_des, S_est, XI_dot, GAMMA, CMD_next,
                        CORR, FLAGS):
    """:func:`controller_step` over N recorded samples (rows of the inputs), the corrections
    (N, 3, 2) and status bits (N,) into CORR and FLAGS. Allocation-free, no reference counting
    (replays and benchmarks; the closed loop calls :func:`controller_step` itself)."""
    for k in range(P_est.shape[0]):
        FLAGS[k] = controller_step(kp, cs, P_est[k], V_est[k], P_des[k], V_des[k], S_est[k],
                                   XI_dot[k], GAMMA[k], CMD_next[k])
        for r in range(3):
            for i in range(2):
                CORR[k, r, i] = cs.corr[r, i]


class DesiredMotion(NamedTuple):
    """Desired end-effector motion at the estimate's instant and the feedforward command the
    correction will be added to."""

    position: np.ndarray  # (2,)
    velocity: np.ndarray  # (2,)
    next_command: np.ndarray  # (3, 2) s, s', s'' of the next sample


class ControllerOutput(NamedTuple):
    correction: np.ndarray  # (3, 2) s_c, s_c', a_c for the next command
    flags: int  # FLAG_* bits
    xi_dot: float
    gamma: np.ndarray  # (2,)


class Controller:
    """The controller block for step-by-step use from Python (the closed-loop kernel calls
    the same :func:`controller_step`). Its inputs are typed: :meth:`step` takes the
    estimator's :class:`~estimator_core.estimation.estimator.EstimatorOutput` and a
    :class:`DesiredMotion` and refuses anything else, the emulator's truth included."""

    def __init__(self, rig: RigParameters, estimator_constants, params: ControllerParameters,
                 mode: str = "paper", enabled: bool = True,
                 compensator: CompensatorParameters | None = None,
                 table: tuple[np.ndarray, np.ndarray] | None = None):
        if not isinstance(params, ControllerParameters):
            raise TypeError("params must be a ControllerParameters")
        comp = params.compensator or compensator
        if comp is None:
            raise ParameterError("a compensator is needed: params.compensator or compensator "
                                 "(e.g. filters.model_compensator(basis))")
        self.rig, self.c, self.params = rig, estimator_constants, params
        self.kernel = kernel_params(params, rig, comp, table,
                                    mode_switches(mode, enabled, params))
        self.state = make_controller_state()

    def set_switches(self, mode: str, enabled: bool) -> None:
        self.kernel.switches[:] = mode_switches(mode, enabled, self.params)

    def step(self, estimate, desired: DesiredMotion) -> ControllerOutput:
        from estimator_core.estimation.estimator import EstimatorOutput  # the block's input type

        if not isinstance(estimate, EstimatorOutput):
            raise TypeError("the controller takes the estimator's output (EstimatorOutput), "
                            f"got {type(estimate).__name__}: it must never see the truth")
        if not isinstance(desired, DesiredMotion):
            raise TypeError(f"desired must be a DesiredMotion, got {type(desired).__name__}")
        gamma = first_mode_gamma(estimate.q, self.c)
        xi_dot = float(estimate.qd[2])
        flags = controller_step(self.kernel, self.state, np.ascontiguousarray(estimate.ee),
                                np.ascontiguousarray(estimate.ee_vel),
                                np.ascontiguousarray(desired.position, dtype=float),
                                np.ascontiguousarray(desired.velocity, dtype=float),
                                np.ascontiguousarray(estimate.drives[:, 0]), xi_dot, gamma,
                                np.ascontiguousarray(desired.next_command, dtype=float))
        return ControllerOutput(self.state.corr.copy(), int(flags), xi_dot, gamma)


def first_mode_gamma(q: np.ndarray, c) -> np.ndarray:
    """d q_e1'' / d s'' (2,) of the minimal equations (6) at q, with the tangent basis at q
    (the kernel the closed loop evaluates with the estimator's expansion-point basis)."""
    from estimator_core.estimation.estimator import first_mode_input_influence
    from estimator_core.model.dynamics import mass_matrix, tangent_basis

    q = np.ascontiguousarray(q, dtype=float)
    Qc, Jc, Rc = tangent_basis(q, c)
    Ainv = np.linalg.inv(Jc.T @ mass_matrix(q, c) @ Jc)
    f, m = Jc.shape
    gamma = np.empty(2)
    first_mode_input_influence(q, Jc, Qc, Rc, Ainv, c, np.empty((f, f)), np.empty((f, 2)),
                               np.empty((f, 2)), np.empty((m, 2)), gamma)
    return gamma
