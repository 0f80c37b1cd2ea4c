"""The estimator block of Fig. 2: actuator filters -> DAE UKF -> end-effector estimate.

Inputs per sample: encoder positions s (2,) and gauge curvatures kappa (n_gauges,) only (never
the drive commands, never the truth). Outputs: end-effector position and velocity with their
covariance, the estimated curvature at every gauge, the drive estimates and health figures.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from estimator_core._jit import njit, njit_borrowing
from estimator_core.estimation.actuator_filter import (
    ActuatorFilterModel,
    ActuatorFilterParameters,
    ActuatorWork,
    actuator_filters_step,
    actuator_model,
    make_actuator_work,
)
from estimator_core.estimation.dae_ukf import (
    DaeUkfParameters,
    StepHealth,
    UkfTuning,
    UkfWork,
    dae_initialise,
    dae_ukf_step,
    ee_estimate_into,
    make_tuning,
    make_work,
)
from estimator_core.estimation.fault_detection import (
    DETECTORS,
    M_CLOCK,
    M_EVENTS,
    M_FLAGS,
    M_LATCH,
    M_RUN_E0,
    FaultDetectionParameters,
    FaultTuning,
    after_reinitialise,
    clear_latch,
    encoder_gate_result,
    health_after_step_into,
    latch,
    make_monitor,
    monitor_readings_into,
    reset_monitor,
)
from estimator_core.model.dynamics import (
    close_constraints,
    curvature_into,
    input_matrix_into,
    mass_matrix_into,
    tangent_basis,
)
from estimator_core.model.kinematics import rigid_angles
from estimator_core.model.modes import ModalBasis, ModelConstants, modal_basis
from estimator_core.params import ParameterError, RigParameters


@dataclass(frozen=True)
class EstimatorParameters:
    """Both filters of the estimator."""

    dae: DaeUkfParameters = field(default_factory=DaeUkfParameters)
    actuator: ActuatorFilterParameters = field(default_factory=ActuatorFilterParameters)
    faults: FaultDetectionParameters = field(default_factory=FaultDetectionParameters)


class EstimatorOutput(NamedTuple):
    ee: np.ndarray  # (2,) end-effector position
    ee_vel: np.ndarray  # (2,)
    ee_cov: np.ndarray  # (4, 4) covariance of [p, v]
    kappa: np.ndarray  # (n_gauges,) estimated curvature C_kappa q_e
    offset: np.ndarray  # (n_used,) estimated gauge offsets
    drives: np.ndarray  # (2, 3) s, s', s''
    q: np.ndarray
    qd: np.ndarray
    residual: float
    newton_iterations: int
    newton_converged: bool
    nis: float
    n_accepted: int


class EstimatorCounters(NamedTuple):
    steps: int
    newton_nonconverged: int
    gauge_gated: int
    gauge_missing: int
    encoder_missing: int
    cholesky_repairs: int
    # fault detections, one per detector (estimator_core.estimation.fault_detection.DETECTORS)
    gauge_stuck: int
    gauge_offset_jump: int
    encoder_frozen: int
    encoder_glitch: int
    encoder_jump: int
    divergence: int  # = re-initialisations of the DAE filter
    drive_following: int


N_COUNTS = len(EstimatorCounters._fields)
COUNT_DETECTORS = EstimatorCounters._fields.index(DETECTORS[0])
assert EstimatorCounters._fields[COUNT_DETECTORS:] == DETECTORS


# positions in the counts array (the fields of EstimatorCounters)
COUNT_STEPS = EstimatorCounters._fields.index("steps")
COUNT_NEWTON_NONCONVERGED = EstimatorCounters._fields.index("newton_nonconverged")
COUNT_GAUGE_GATED = EstimatorCounters._fields.index("gauge_gated")
COUNT_GAUGE_MISSING = EstimatorCounters._fields.index("gauge_missing")
COUNT_ENCODER_MISSING = EstimatorCounters._fields.index("encoder_missing")
COUNT_CHOLESKY_REPAIRS = EstimatorCounters._fields.index("cholesky_repairs")
# positions in the health tuple dae_ukf_step returns (the fields of StepHealth)
H_RESIDUAL_POSITION = StepHealth._fields.index("residual_position")
H_RESIDUAL_VELOCITY = StepHealth._fields.index("residual_velocity")
H_ITERATIONS = StepHealth._fields.index("newton_iterations")
H_CONVERGED = StepHealth._fields.index("newton_converged")
H_NIS = StepHealth._fields.index("nis")
H_ACCEPTED = StepHealth._fields.index("n_accepted")
H_GATED = StepHealth._fields.index("n_gated")
H_MISSING = StepHealth._fields.index("n_missing")
H_REPAIRS = StepHealth._fields.index("repairs")


class EstimatorBatch(NamedTuple):
    ee: np.ndarray  # (N, 2)
    ee_vel: np.ndarray
    ee_cov: np.ndarray  # (N, 4, 4)
    kappa: np.ndarray  # (N, n_gauges)
    offset: np.ndarray  # (N, n_used)
    drives: np.ndarray  # (N, 2, 3)
    q: np.ndarray
    qd: np.ndarray
    residual: np.ndarray  # (N,) max(position, velocity) residual after closure
    newton_iterations: np.ndarray  # (N,) int
    nis: np.ndarray  # (N,) NaN where no gauge was accepted
    n_accepted: np.ndarray  # (N,) int
    fault_flags: np.ndarray  # (N,) int64, bits FF_* of estimator_core.estimation.fault_detection


class ActuatorFilterState(NamedTuple):
    """State of the two actuator filters (Singer model, one per drive)."""

    x: np.ndarray  # (2, 3) s, s', s'' per drive
    P: np.ndarray  # (2, 3, 3)
    work: ActuatorWork


class DaeFilterState(NamedTuple):
    """State of the DAE UKF on the minimal coordinates (8)."""

    x: np.ndarray  # (2f,) [q_hat, q_hat']
    P: np.ndarray  # (2m + nb, 2m + nb) covariance of [z, b]
    b: np.ndarray  # (nb,) estimated gauge offsets
    J: np.ndarray  # (f, m) J_c of the last expansion point
    sdd_prev: np.ndarray  # (2,) drive accelerations of the previous sample
    work: UkfWork  # scratch; also holds the step's expansion-point basis and (J^T M J)^{-1}


class EstimatorState(NamedTuple):
    """Explicit state of the estimator block."""

    actuator: ActuatorFilterState
    dae: DaeFilterState
    counts: np.ndarray  # (N_COUNTS,) int64, the fields of EstimatorCounters (accumulated)
    monitor: np.ndarray  # the fault detectors' state (layout: fault_detection.M_*, G_*, D_*)
    events: np.ndarray  # (EVENT_CAPACITY, 4) ring of detections: sample, detector, target, value


class EstimatorParams(NamedTuple):
    """Parameters of the estimator's kernels."""

    actuator: ActuatorFilterModel
    c: ModelConstants  # the estimator's model
    tuning: UkfTuning
    faults: FaultTuning


@njit
def estimator_monitor_into(state, params, s_raw, kappa_raw, cmd, s_meas, kappa_meas):
    """The fault detectors on the raw readings of the next sample (stage 1 of
    :mod:`~estimator_core.estimation.fault_detection`: stuck gauges, frozen encoders), ahead
    of :func:`estimator_step`: s_meas (2,), kappa_meas (n_gauges,) receive what the filters
    get. ``cmd`` (3, 2): the sample's drive command (NaN where unknown)."""
    monitor_readings_into(state.monitor, state.events, state.counts, COUNT_DETECTORS,
                          params.faults, s_raw, kappa_raw, cmd, s_meas, kappa_meas)


@njit
def estimator_step(state, params, s_meas, kappa_meas, cmd, ee_p, ee_v, ee_cov, kap):
    """One sample on ``state`` (:class:`EstimatorState`): both actuator filters, the DAE UKF,
    the fault detectors after them (stage 2 of :mod:`~estimator_core.estimation.
    fault_detection`: encoder glitches and jumps, gauge offset jumps, divergence ->
    re-initialisation from the actuator filters, drive following against ``cmd`` (3, 2)),
    the end-effector estimate (ee_p, ee_v (2,), ee_cov (4, 4)) and the estimated curvature kap.

    Accumulates state.counts (the fields of :class:`EstimatorCounters`). Returns the DAE
    step's health tuple.
    """
    act = state.actuator
    dae = state.dae
    c = params.c
    ft = params.faults
    mon = state.monitor
    xa = act.x
    Pa = act.P
    x = dae.x
    J = dae.J
    sdd_prev = dae.sdd_prev
    w = dae.work
    counts = state.counts
    w_d = w.rw.d
    gate = ft.encoder_gate if ft.enabled else 0.0
    skipped, rep_a, bits = actuator_filters_step(xa, Pa, s_meas, params.actuator, act.work,
                                                 gate, mon[M_RUN_E0], mon[M_RUN_E0 + 1],
                                                 ft.encoder_jump_samples)
    for d in range(2):
        encoder_gate_result(mon, state.events, counts, COUNT_DETECTORS, d, (bits >> d) & 1 != 0,
                            (bits >> (2 + d)) & 1 != 0)
    s_k = xa[:, 0]  # views: drive position and velocity estimates of this sample
    sd_k = xa[:, 1]
    health = dae_ukf_step(x, dae.P, dae.b, J, sdd_prev, s_k, sd_k, kappa_meas, c,
                          params.tuning, w)
    for d in range(2):
        sdd_prev[d] = xa[d, 2]
    f = J.shape[0]
    finite = True
    for i in range(2 * f):
        if not np.isfinite(x[i]):
            finite = False
    for i in range(dae.P.shape[0]):
        if not np.isfinite(dae.P[i, i]):
            finite = False
    tip = 0.0
    for i in range(f - 2):
        tip += c.phi_L[i] * x[2 + i]
    t = params.tuning
    reason = health_after_step_into(mon, state.events, counts, COUNT_DETECTORS, ft, kappa_meas,
                                    t.gauge_index, w.ym, w.Pyy, w.acc, dae.P,
                                    dae.P.shape[0] - dae.b.shape[0], tip, finite, s_k, cmd)
    if reason >= 0:
        if dae_initialise(x, dae.P, dae.b, J, sdd_prev, s_k, sd_k, xa[:, 2], c, t.P0_reinit, w,
                          finite, reason == 0):
            after_reinitialise(mon, state.events, counts, COUNT_DETECTORS, reason)
        else:  # the drive estimates admit no assembly: nothing to start from; say so
            latch(mon)
    ee_estimate_into(x, dae.P, s_k, sd_k, Pa[:, :2, :2], c, J, w, ee_p, ee_v, ee_cov)
    ee_cov[0, 0] += params.tuning.ee_model_var  # the output's kinematic model error
    ee_cov[1, 1] += params.tuning.ee_model_var
    curvature_into(x[:J.shape[0]], c, kap)
    for g in range(kap.shape[0]):
        kap[g] += w_d[g]  # estimated curvature includes the left-out modes' quasi-static part
    counts[COUNT_STEPS] += 1
    if not health[H_CONVERGED]:
        counts[COUNT_NEWTON_NONCONVERGED] += 1
    counts[COUNT_GAUGE_GATED] += health[H_GATED]
    counts[COUNT_GAUGE_MISSING] += health[H_MISSING]
    counts[COUNT_ENCODER_MISSING] += skipped
    counts[COUNT_CHOLESKY_REPAIRS] += health[H_REPAIRS] + rep_a
    return health


@njit
def estimator_sample_into(k, state, params, s_meas, kappa_meas, cmd, out):
    """:func:`estimator_step` on one sample (readings after :func:`estimator_monitor_into`),
    recorded in row k of ``out`` (an :class:`EstimatorBatch`). Returns the step's health
    tuple."""
    dae = state.dae
    xa = state.actuator.x
    x = dae.x
    b = dae.b
    f = dae.J.shape[0]
    nb = b.shape[0]
    h = estimator_step(state, params, s_meas, kappa_meas, cmd, out.ee[k], out.ee_vel[k],
                       out.ee_cov[k], out.kappa[k])
    for i in range(nb):
        out.offset[k, i] = b[i]
    for d in range(2):
        for j in range(3):
            out.drives[k, d, j] = xa[d, j]
    for i in range(f):
        out.q[k, i] = x[i]
        out.qd[k, i] = x[f + i]
    out.residual[k] = max(h[H_RESIDUAL_POSITION], h[H_RESIDUAL_VELOCITY])
    out.newton_iterations[k] = h[H_ITERATIONS]
    out.nis[k] = h[H_NIS]
    out.n_accepted[k] = h[H_ACCEPTED]
    out.fault_flags[k] = int(state.monitor[M_FLAGS])
    return h


@njit_borrowing
def estimator_run_into(state, params, S_raw, K_raw, cmds, s_meas, k_meas, out):
    """Run the estimator over N samples (raw readings S_raw (N, 2), K_raw (N, n_gauges); the
    drive commands cmds (N, 3, 2), NaN where unknown) into the preallocated
    :class:`EstimatorBatch` ``out``; s_meas (2,), k_meas (n_gauges,) are scratch.
    Allocation-free, without reference counting (see :func:`~estimator_core._jit.
    njit_borrowing`)."""
    for k in range(S_raw.shape[0]):
        estimator_monitor_into(state, params, S_raw[k], K_raw[k], cmds[k], s_meas, k_meas)
        estimator_sample_into(k, state, params, s_meas, k_meas, cmds[k], out)


@njit
def first_mode_input_influence(q, Jc, Qc, Rc, Ainv, c, M, B, W, G, gamma):
    """d q_e1'' / d s'' (2,) of the minimal equations (6) at q into gamma: q'' = J xi'' -
    Q R^{-T} c'' with xi'' = (J^T M J)^{-1} J^T (f + B s'' + M Q R^{-T} c''), c'' depending on
    s'' through E = [[1, -1], [0, 0]]. Ainv = (J^T M J)^{-1}; M (f, f), B (f, 2), W (f, 2),
    G (m, 2) are scratch. The closed loop evaluates it at the estimator's expansion point
    (:attr:`DaeFilterState.work`), the controller block at the estimate itself."""
    f = Jc.shape[0]
    m = Jc.shape[1]
    mass_matrix_into(q, c, M)
    input_matrix_into(q, c, B)
    y00 = 1.0 / Rc[0, 0]
    y01 = -y00
    y10 = -Rc[0, 1] * y00 / Rc[1, 1]
    y11 = -Rc[0, 1] * y01 / Rc[1, 1]
    for i in range(f):
        W[i, 0] = Qc[i, 0] * y00 + Qc[i, 1] * y10
        W[i, 1] = Qc[i, 0] * y01 + Qc[i, 1] * y11
    for a in range(m):
        for col in range(2):
            acc = 0.0
            for i in range(f):
                r = B[i, col]
                for j in range(f):
                    r += M[i, j] * W[j, col]
                acc += Jc[i, a] * r
            G[a, col] = acc
    for col in range(2):
        acc = -W[2, col]
        for a in range(m):
            xa = 0.0
            for b in range(m):
                xa += Ainv[a, b] * G[b, col]
            acc += Jc[2, a] * xa
        gamma[col] = acc


def allocate_batch(N: int, f: int, n_gauges: int, n_used: int) -> EstimatorBatch:
    """Uninitialised output arrays of :func:`estimator_run_into` for N samples."""
    return EstimatorBatch(np.empty((N, 2)), np.empty((N, 2)), np.empty((N, 4, 4)),
                          np.empty((N, n_gauges)), np.empty((N, n_used)), np.empty((N, 2, 3)),
                          np.empty((N, f)), np.empty((N, f)), np.empty(N),
                          np.empty(N, dtype=np.int64), np.empty(N), np.empty(N, dtype=np.int64),
                          np.empty(N, dtype=np.int64))


def rest_configuration(rig: RigParameters, c, s0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """At rest and undeformed at drive positions s0: rigid angles, q_e = 0, closed (12)-(13)."""
    a1, a2 = rigid_angles(rig, s0)
    f = c.phi_J.shape[0] + 2
    q = np.zeros(f)
    q[0], q[1] = float(a1), float(a2)
    Qc, _, Rc = tangent_basis(q, c)
    q, qd, _, _, _, _ = close_constraints(q, np.zeros(f), s0, np.zeros(2), Qc, Rc, c, 20, 1e-13)
    return q, qd


class Estimator:
    """Estimator block with explicit state: call :meth:`reset`, then :meth:`step` per sample
    (or :meth:`run` per batch). Its kernel tuples (:attr:`kernel_state`,
    :attr:`kernel_params`) are what :func:`estimator_run_into` and the closed loop's kernel
    advance."""

    def __init__(self, rig: RigParameters, params: EstimatorParameters | None = None,
                 basis: ModalBasis | None = None):
        self.rig = rig
        self.params = params or EstimatorParameters()
        p = self.params.dae
        if (abs(p.T - rig.T) > 1e-15 or abs(self.params.actuator.T - rig.T) > 1e-15
                or abs(self.params.faults.T - rig.T) > 1e-15):
            raise ParameterError(f"estimator sample time must equal the rig's T = {rig.T} s")
        self.basis = basis or modal_basis(rig, p.family, p.n_modes)
        # the estimator's kinematics: the paper's geometrically linear FFRF or second order
        self.c = self.basis.constants._replace(
            second_order=1.0 if p.kinematics == "second-order" else None)
        self.f = p.n_modes + 2
        self.n_used = len(p.used_gauges)
        self._params = EstimatorParams(actuator_model(self.params.actuator), self.c,
                                       make_tuning(p, self.c.C_kappa, *self._modal()),
                                       self.params.faults.tuning())
        self._actuator_work = make_actuator_work()
        self._dae_work = make_work(self.f, self.n_used, self.c.C_kappa.shape[0])
        self.counts = np.zeros(N_COUNTS, dtype=np.int64)
        self._monitor, self._events = make_monitor()
        self._events_read = 0
        self._state: EstimatorState | None = None

    def _modal(self) -> tuple[np.ndarray, float]:
        """The modal stiffnesses and the first mode's tip deflection (the re-initialisation
        covariance, :meth:`DaeUkfParameters.reinit_covariance`)."""
        return np.ascontiguousarray(np.diag(self.c.K_ee)), float(self.c.phi_L[0])

    # -- kernel interface ----------------------------------------------------------------
    @property
    def kernel_state(self) -> EstimatorState:
        """The state the kernels advance in place (new arrays after each :meth:`reset`)."""
        if self._state is None:
            raise RuntimeError("call reset() before stepping the estimator")
        return self._state

    @property
    def kernel_params(self) -> EstimatorParams:
        """The kernels' parameters (a new tuple after :meth:`retune`)."""
        return self._params

    def allocate_batch(self, n: int) -> EstimatorBatch:
        return allocate_batch(n, self.f, self.c.C_kappa.shape[0], self.n_used)

    @property
    def tuning(self) -> UkfTuning:
        return self._params.tuning

    # the state's arrays (views of kernel_state)
    xa = property(lambda self: self.kernel_state.actuator.x, doc="(2, 3) s, s', s''")
    Pa = property(lambda self: self.kernel_state.actuator.P, doc="(2, 3, 3)")
    x = property(lambda self: self.kernel_state.dae.x, doc="(2f,) [q_hat, q_hat']")
    P = property(lambda self: self.kernel_state.dae.P, doc="covariance of [z, b]")
    b = property(lambda self: self.kernel_state.dae.b, doc="(nb,) gauge offsets")
    J = property(lambda self: self.kernel_state.dae.J, doc="(f, m) J_c")
    sdd_prev = property(lambda self: self.kernel_state.dae.sdd_prev, doc="(2,)")

    # -- commands ------------------------------------------------------------------------
    def retune(self, params: EstimatorParameters) -> None:
        """New noise settings (Q, R, sigma_m, gate, ...) from the next step on; the state and
        covariances carry on. The model's structure (modes, family, gauges, integrator, sample
        time, kinematics) must stay the same: that needs a new Estimator."""
        if not isinstance(params, EstimatorParameters):
            raise TypeError(f"params must be an EstimatorParameters, got "
                            f"{type(params).__name__}")
        old, new = self.params.dae, params.dae
        for name in ("n_modes", "family", "kinematics", "used_gauges", "used_integrator", "T"):
            if getattr(old, name) != getattr(new, name):
                raise ParameterError(f"retune cannot change {name} ({getattr(old, name)!r} -> "
                                     f"{getattr(new, name)!r}); build a new Estimator")
        if params.actuator.T != self.params.actuator.T or params.faults.T != old.T:
            raise ParameterError("retune cannot change the filters' sample time")
        tuning = make_tuning(new, self.c.C_kappa, *self._modal())
        am = actuator_model(params.actuator)
        self.params = params
        self._params = self._params._replace(actuator=am, tuning=tuning,
                                             faults=params.faults.tuning())

    def reset(self, s_meas: np.ndarray, sample: int = 0) -> None:
        """Start at rest, undeformed, at the measured drive positions; the fault detectors
        start without history, their clock at ``sample`` (the index of this reading)."""
        s0 = np.asarray(s_meas, dtype=float).reshape(2)
        if not np.all(np.isfinite(s0)):
            raise ValueError("the estimator needs finite encoder readings to start")
        rigid_angles(self.rig, s0)  # raises a KinematicsError naming the pose if none
        xa = np.zeros((2, 3))
        xa[:, 0] = s0
        Pa = np.repeat(self.params.actuator.initial_covariance()[None], 2, axis=0)
        f = self.f
        x = np.zeros(2 * f)
        N = self._params.tuning.P0.shape[0]
        P = np.zeros((N, N))
        J = np.zeros((f, f - 2))
        self.counts[:] = 0
        w = self._dae_work
        reset_monitor(self._monitor, int(sample))
        self._events_read = int(self._monitor[M_EVENTS])
        self._state = EstimatorState(
            ActuatorFilterState(xa, Pa, self._actuator_work),
            DaeFilterState(x, P, np.zeros(self.n_used), J, np.zeros(2), w), self.counts,
            self._monitor, self._events)
        dae = self._state.dae
        dae_initialise(x, P, dae.b, J, dae.sdd_prev, s0, np.zeros(2), np.zeros(2), self.c,
                       self._params.tuning.P0, w, False, False)
        self._set_initial_estimate()

    def _set_initial_estimate(self) -> None:
        st = self._state
        x, P, J, w = st.dae.x, st.dae.P, st.dae.J, st.dae.work
        ee, ev, cov = np.empty(2), np.empty(2), np.empty((4, 4))
        ee_estimate_into(x, P, st.actuator.x[:, 0].copy(), st.actuator.x[:, 1].copy(),
                         st.actuator.P[:, :2, :2], self.c, J, w, ee, ev, cov)
        cov[0, 0] += self._params.tuning.ee_model_var
        cov[1, 1] += self._params.tuning.ee_model_var
        self.initial_ee, self.initial_ee_vel, self.initial_ee_cov = ee, ev, cov

    def reinitialise(self) -> None:
        """Re-initialise the DAE filter from the actuator filters' current estimates (valid in
        motion: the rigid configuration at s_hat, closed with the velocities of s_hat'), its
        elastic estimate kept where finite, the covariance the re-initialisation's
        (``DaeUkfParameters.P0_reinit_tip``); the gauge offsets, the actuator filters and the
        detectors' history carry on. What the divergence watch does, on demand (the service's
        estimator reset); not counted as a detection, but it latches the estimator fault like
        one: the closed loop switches the controller off while the estimate re-converges."""
        st = self.kernel_state
        dae, xa = st.dae, st.actuator.x
        if not np.all(np.isfinite(xa)):
            raise ValueError("the actuator filters' estimates are not finite: reset() instead")
        rigid_angles(self.rig, xa[:, 0])  # raises a KinematicsError naming the pose if none
        dae_initialise(dae.x, dae.P, dae.b, dae.J, dae.sdd_prev, xa[:, 0].copy(),
                       xa[:, 1].copy(), xa[:, 2].copy(), self.c, self._params.tuning.P0_reinit,
                       dae.work, True, True)
        latch(self._monitor)
        self._set_initial_estimate()

    # -- fault detection -----------------------------------------------------------------
    @property
    def fault_latched(self) -> bool:
        """An estimator fault (re-initialisation, drive following) is latched."""
        return bool(self._monitor[M_LATCH] > 0)

    def clear_fault_latch(self) -> None:
        """Acknowledge the latched fault (when the controller is enabled again)."""
        clear_latch(self._monitor)

    @property
    def fault_flags(self) -> int:
        """The detectors' flags after the last sample (bits FF_* of fault_detection)."""
        return int(self._monitor[M_FLAGS])

    @property
    def sample_clock(self) -> int:
        """The fault detectors' index of the last reading."""
        return int(self._monitor[M_CLOCK])

    def drain_events(self) -> list[tuple[int, str, int, float]]:
        """The detections logged since the last drain, oldest first: (sample, detector,
        target, value); target is the gauge or drive index (0-based; the reason index of
        DIVERGENCE_REASONS for 'divergence'), value 1 at an onset, 0 at an end (the
        innovation for an offset jump, the following error for drive following). Rows the
        ring overwrote before a drain are lost (counted in the counters all the same)."""
        n = int(self._monitor[M_EVENTS])
        cap = self._events.shape[0]
        first = max(self._events_read, n - cap)
        rows = [self._events[i % cap] for i in range(first, n)]
        self._events_read = n
        return [(int(r[0]), DETECTORS[int(r[1])], int(r[2]), float(r[3])) for r in rows]

    # -- stepping ------------------------------------------------------------------------
    def _check(self, s_meas, kappa_meas):
        if self._state is None:
            raise RuntimeError("call reset() before stepping the estimator")
        s = np.ascontiguousarray(s_meas, dtype=float)
        k = np.ascontiguousarray(kappa_meas, dtype=float)
        return s, k

    def _commands(self, cmd, n: int | None) -> np.ndarray:
        shape = (3, 2) if n is None else (n, 3, 2)
        if cmd is None:
            return np.full(shape, np.nan)
        c = np.ascontiguousarray(cmd, dtype=float)
        if c.shape != shape:
            raise ValueError(f"expected the drive commands with shape {shape} (s, s', s'' per "
                             f"drive), got {c.shape}")
        return c

    def step(self, s_meas: np.ndarray, kappa_meas: np.ndarray,
             cmd: np.ndarray | None = None) -> EstimatorOutput:
        """One sample of raw readings; ``cmd`` (3, 2) the sample's drive command (s, s', s''
        per drive), for the frozen-encoder and drive-following detectors only (None: unknown,
        those detectors stay off); the filters never see it."""
        s, k = self._check(s_meas, kappa_meas)
        if s.shape != (2,) or k.shape != (self.c.C_kappa.shape[0],):
            raise ValueError(f"expected s (2,) and kappa ({self.c.C_kappa.shape[0]},), "
                             f"got {s.shape} and {k.shape}")
        c = self._commands(cmd, None)
        ee, ev, cov, kap = np.empty(2), np.empty(2), np.empty((4, 4)), np.empty(k.size)
        sm, km = np.empty(2), np.empty(k.size)
        estimator_monitor_into(self._state, self._params, s, k, c, sm, km)
        h = StepHealth(*estimator_step(self._state, self._params, sm, km, c, ee, ev, cov,
                                       kap))
        f = self.f
        return EstimatorOutput(ee, ev, cov, kap, self.b.copy(), self.xa.copy(),
                               self.x[:f].copy(), self.x[f:].copy(),
                               max(h.residual_position, h.residual_velocity),
                               int(h.newton_iterations), bool(h.newton_converged), float(h.nis),
                               int(h.n_accepted))

    def run(self, S_meas: np.ndarray, K_meas: np.ndarray,
            cmds: np.ndarray | None = None) -> EstimatorBatch:
        """Run over N samples at once (same results as N calls of :meth:`step`); ``cmds``
        (N, 3, 2) or None as in :meth:`step`."""
        S, K = self._check(S_meas, K_meas)
        if S.ndim != 2 or S.shape[1] != 2 or K.shape != (S.shape[0], self.c.C_kappa.shape[0]):
            raise ValueError(f"expected S (N, 2) and K (N, {self.c.C_kappa.shape[0]}), "
                             f"got {S.shape} and {K.shape}")
        C = self._commands(cmds, S.shape[0])
        out = self.allocate_batch(S.shape[0])
        estimator_run_into(self._state, self._params, S, K, C, np.empty(2),
                           np.empty(K.shape[1]), out)
        return out

    @property
    def counters(self) -> EstimatorCounters:
        return EstimatorCounters(*(int(v) for v in self.counts))
