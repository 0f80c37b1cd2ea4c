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
    ActuatorFilterParameters,
    actuator_filters_step,
    actuator_model,
    make_actuator_work,
)
from estimator_core.estimation.dae_ukf import (
    DaeUkfParameters,
    dae_ukf_step,
    ee_estimate_into,
    make_tuning,
    make_work,
)
from estimator_core.model.dynamics import (
    close_constraints,
    curvature_into,
    tangent_basis,
    tangent_basis_into,
)
from estimator_core.model.kinematics import rigid_angles
from estimator_core.model.modes import ModalBasis, modal_basis
from estimator_core.params import ParameterError, RigParameters


@dataclass(frozen=True)
class EstimatorParameters:
    """Both filters of the estimator."""

    dae: DaeUkfParameters = field(default_factory=DaeUkfParameters)
    actuator: ActuatorFilterParameters = field(default_factory=ActuatorFilterParameters)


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


@njit
def estimator_step(xa, Pa, x, P, b, J, sdd_prev, s_meas, kappa_meas, am, aw, c, t, w,
                   ee_p, ee_v, ee_cov, kap, counts):
    """One sample: both actuator filters, the DAE UKF, the end-effector estimate.

    counts (int64, 6): steps, newton_nonconverged, gauge_gated, gauge_missing,
    encoder_missing, cholesky_repairs (accumulated). Returns the DAE step's health tuple.
    """
    w_d = w.rw.d
    skipped, rep_a = actuator_filters_step(xa, Pa, s_meas, am, aw)
    s_k = xa[:, 0]  # views: drive position and velocity estimates of this sample
    sd_k = xa[:, 1]
    health = dae_ukf_step(x, P, b, J, sdd_prev, s_k, sd_k, kappa_meas, c, t, w)
    for d in range(2):
        sdd_prev[d] = xa[d, 2]
    ee_estimate_into(x, P, s_k, sd_k, Pa[:, :2, :2], c, J, w, ee_p, ee_v, ee_cov)
    curvature_into(x[:J.shape[0]], c, kap)
    for g in range(kap.shape[0]):
        kap[g] += w_d[g]  # estimated curvature includes the left-out modes' quasi-static part
    counts[0] += 1
    if not health[3]:
        counts[1] += 1
    counts[2] += health[6]
    counts[3] += health[7]
    counts[4] += skipped
    counts[5] += health[8] + rep_a
    return health


@njit
def estimator_sample_into(k, xa, Pa, x, P, b, J, sdd_prev, s_meas, kappa_meas, am, aw, c, t, w,
                          counts, out):
    """:func:`estimator_step` on one sample, recorded in row k of ``out``
    (an :class:`EstimatorBatch`). Returns the step's health tuple."""
    f = J.shape[0]
    nb = b.shape[0]
    h = estimator_step(xa, Pa, x, P, b, J, sdd_prev, s_meas, kappa_meas, am, aw, c, t, w,
                       out.ee[k], out.ee_vel[k], out.ee_cov[k], out.kappa[k], counts)
    for i in range(nb):
        out.offset[k, i] = b[i]
    for d in range(2):
        for j in range(3):
            out.drives[k, d, j] = xa[d, j]
    for i in range(f):
        out.q[k, i] = x[i]
        out.qd[k, i] = x[f + i]
    out.residual[k] = max(h[0], h[1])
    out.newton_iterations[k] = h[2]
    out.nis[k] = h[4]
    out.n_accepted[k] = h[5]
    return h


@njit_borrowing
def estimator_run_into(xa, Pa, x, P, b, J, sdd_prev, S_meas, K_meas, am, aw, c, t, w, counts,
                       out):
    """Run the estimator over N samples (S_meas (N, 2), K_meas (N, n_gauges)) into the
    preallocated :class:`EstimatorBatch` ``out``. Allocation-free, without reference counting
    (see :func:`~estimator_core._jit.njit_borrowing`)."""
    for k in range(S_meas.shape[0]):
        estimator_sample_into(k, xa, Pa, x, P, b, J, sdd_prev, S_meas[k], K_meas[k], am, aw, c,
                              t, w, counts, out)


def allocate_batch(N: int, f: int, n_gauges: int, n_used: int) -> EstimatorBatch:
    """Uninitialised output arrays of :func:`estimator_run_into` for N samples."""
    return EstimatorBatch(np.empty((N, 2)), np.empty((N, 2)), np.empty((N, 4, 4)),
                          np.empty((N, n_gauges)), np.empty((N, n_used)), np.empty((N, 2, 3)),
                          np.empty((N, f)), np.empty((N, f)), np.empty(N),
                          np.empty(N, dtype=np.int64), np.empty(N), np.empty(N, dtype=np.int64))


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
    """Estimator block with explicit state: call :meth:`reset`, then :meth:`step` per sample."""

    def __init__(self, rig: RigParameters, params: EstimatorParameters | None = None,
                 basis: ModalBasis | None = None):
        self.rig = rig
        self.params = params or EstimatorParameters()
        p = self.params.dae
        if abs(p.T - rig.T) > 1e-15 or abs(self.params.actuator.T - rig.T) > 1e-15:
            raise ParameterError(f"estimator sample time must equal the rig's T = {rig.T} s")
        self.basis = basis or modal_basis(rig, p.family, p.n_modes)
        self.c = self.basis.constants
        self.tuning = make_tuning(p, self.c.C_kappa)
        self.f = p.n_modes + 2
        self.n_used = len(p.used_gauges)
        self._am = actuator_model(self.params.actuator)
        self._aw = make_actuator_work()
        self._w = make_work(self.f, self.n_used, self.c.C_kappa.shape[0])
        self.counts = np.zeros(6, dtype=np.int64)
        self._initialised = False

    def retune(self, params: EstimatorParameters) -> None:
        """New noise settings (Q, R, sigma_m, gate, ...) from the next step on; the state and
        covariances carry on. The model's structure (modes, family, gauges, integrator, sample
        time) must stay the same: that needs a new Estimator."""
        if not isinstance(params, EstimatorParameters):
            raise TypeError(f"params must be an EstimatorParameters, got "
                            f"{type(params).__name__}")
        old, new = self.params.dae, params.dae
        for name in ("n_modes", "family", "used_gauges", "used_integrator", "T"):
            if getattr(old, name) != getattr(new, name):
                raise ParameterError(f"retune cannot change {name} ({getattr(old, name)!r} -> "
                                     f"{getattr(new, name)!r}); build a new Estimator")
        if params.actuator.T != self.params.actuator.T:
            raise ParameterError("retune cannot change the actuator filters' sample time")
        tuning = make_tuning(new, self.c.C_kappa)
        am = actuator_model(params.actuator)
        self.params, self.tuning, self._am = params, tuning, am

    def reset(self, s_meas: np.ndarray) -> None:
        """Start at rest, undeformed, at the measured drive positions."""
        s0 = np.asarray(s_meas, dtype=float).reshape(2)
        if not np.all(np.isfinite(s0)):
            raise ValueError("the estimator needs finite encoder readings to start")
        q, qd = rest_configuration(self.rig, self.c, s0)
        self.xa = np.zeros((2, 3))
        self.xa[:, 0] = s0
        self.Pa = np.repeat(self.params.actuator.initial_covariance()[None], 2, axis=0)
        self.x = np.concatenate([q, qd])
        self.P = np.ascontiguousarray(self.params.dae.initial_covariance())
        self.b = np.zeros(self.n_used)
        self.J = np.ascontiguousarray(tangent_basis(q, self.c)[1])
        self.sdd_prev = np.zeros(2)
        self.counts[:] = 0
        self._initialised = True
        w = self._w
        w.rw.d[:] = 0.0  # no left-out-mode correction before the first step
        w.rw.d_tip[:] = 0.0
        tangent_basis_into(q, self.c, w.Ct, w.Qf, w.Rc, w.vf)
        ee, ev, cov = np.empty(2), np.empty(2), np.empty((4, 4))
        ee_estimate_into(self.x, self.P, s0, np.zeros(2), self.Pa[:, :2, :2], self.c, self.J, w,
                         ee, ev, cov)
        self.initial_ee, self.initial_ee_vel, self.initial_ee_cov = ee, ev, cov

    def _check(self, s_meas, kappa_meas):
        if not self._initialised:
            raise RuntimeError("call reset() before stepping the estimator")
        s = np.ascontiguousarray(s_meas, dtype=float)
        k = np.ascontiguousarray(kappa_meas, dtype=float)
        return s, k

    def step(self, s_meas: np.ndarray, kappa_meas: np.ndarray) -> EstimatorOutput:
        s, k = self._check(s_meas, kappa_meas)
        if s.shape != (2,) or k.shape != (self.c.C_kappa.shape[0],):
            raise ValueError(f"expected s (2,) and kappa ({self.c.C_kappa.shape[0]},), "
                             f"got {s.shape} and {k.shape}")
        ee, ev, cov, kap = np.empty(2), np.empty(2), np.empty((4, 4)), np.empty(k.size)
        h = estimator_step(self.xa, self.Pa, self.x, self.P, self.b, self.J, self.sdd_prev, s,
                           k, self._am, self._aw, self.c, self.tuning, self._w, ee, ev, cov,
                           kap, self.counts)
        f = self.f
        return EstimatorOutput(ee, ev, cov, kap, self.b.copy(), self.xa.copy(),
                               self.x[:f].copy(), self.x[f:].copy(), max(h[0], h[1]), int(h[2]),
                               bool(h[3]), float(h[4]), int(h[5]))

    def run(self, S_meas: np.ndarray, K_meas: np.ndarray) -> EstimatorBatch:
        """Run over N samples at once (same results as N calls of :meth:`step`)."""
        S, K = self._check(S_meas, K_meas)
        if S.ndim != 2 or S.shape[1] != 2 or K.shape != (S.shape[0], self.c.C_kappa.shape[0]):
            raise ValueError(f"expected S (N, 2) and K (N, {self.c.C_kappa.shape[0]}), "
                             f"got {S.shape} and {K.shape}")
        out = allocate_batch(S.shape[0], self.f, K.shape[1], self.n_used)
        estimator_run_into(self.xa, self.Pa, self.x, self.P, self.b, self.J, self.sdd_prev,
                           S, K, self._am, self._aw, self.c, self.tuning, self._w, self.counts,
                           out)
        return out

    @property
    def counters(self) -> EstimatorCounters:
        return EstimatorCounters(*(int(v) for v in self.counts))
