"""A filterpy build of the estimator (Fig. 2), written the way a filterpy user would script it.

The same algorithm as :mod:`estimator_core.estimation.estimator` /
:mod:`estimator_core.estimation.dae_ukf`, but every
filter is a ``filterpy.kalman.UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints`` and plain
numpy ``fx``/``hx`` functions around the project's model kernels (``mass_matrix``,
``force_vector``, ``input_matrix``, ``constraint_velocity_terms``, ``tangent_basis``,
``close_constraints``, ``ee_position``). It serves two purposes: an independent oracle for the
compiled kernels (same end-effector estimate within 1e-6 m over the default line) and the
baseline of the ``speedup_vs_filterpy`` benchmark. It is not used by the server.

Per sample k (the order of :func:`estimator_core.estimation.estimator.estimator_step`):

1. Actuator filters: one UKF per drive, ``fx = F @ x``, ``hx = x[:1]``, Singer Q and encoder R
   of :func:`estimator_core.estimation.actuator_filter.actuator_model`; ``predict``, then
   ``update`` with the encoder reading (skipped when it is NaN).
2. DAE UKF in the local coordinates z = [xi, xi', b] about the closed estimate x_hat of step
   k-1: Q_c, J_c, R_c = tangent_basis(q_hat); P carried into the new basis by
   T = blockdiag(J_new^T J_old, J_new^T J_old, I); ``ukf.x = [0, b]``, ``ukf.P = T P T^T``;
   ``predict`` integrates the minimal equations (6) (Euler or RK4) with the drive acceleration
   of step k-1; per-gauge innovation gate on filterpy's redrawn sigma points, then ``update``
   on the accepted gauges only (``hx`` and ``R`` restricted), none accepted: no update.
3. x_{k,0} = x_hat + J~ z+, Newton closure at the drive state of step k, end-effector position.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter, unscented_transform

from estimator_core.estimation.actuator_filter import actuator_model
from estimator_core.estimation.dae_ukf import DaeUkfParameters
from estimator_core.estimation.estimator import EstimatorParameters, rest_configuration
from estimator_core.model.dynamics import (
    close_constraints,
    constraint_velocity_terms,
    ee_position,
    force_vector,
    input_matrix,
    mass_matrix,
    tangent_basis,
)
from estimator_core.model.modes import ModalBasis, modal_basis
from estimator_core.params import ParameterError, RigParameters


def _actuator_ukf(params: EstimatorParameters) -> UnscentedKalmanFilter:
    ap = params.actuator
    am = actuator_model(ap)
    F = am.F

    def fx(x, dt):
        return F @ x

    def hx(x):
        return x[:1]

    points = MerweScaledSigmaPoints(3, alpha=ap.sigma_alpha, beta=ap.sigma_beta,
                                    kappa=ap.sigma_kappa)
    ukf = UnscentedKalmanFilter(dim_x=3, dim_z=1, dt=ap.T, hx=hx, fx=fx, points=points)
    ukf.Q = am.Q.copy()
    ukf.R = np.array([[am.R]])
    return ukf


class FilterpyEstimator:
    """The estimator of :class:`estimator_core.estimation.estimator.Estimator` on filterpy's UKF.

    ``reset(s_meas0)`` starts from the same state as ``Estimator.reset``; ``step(s_meas,
    kappa_meas)`` returns the end-effector position estimate (2,).
    """

    def __init__(self, rig: RigParameters, params: EstimatorParameters | None = None,
                 basis: ModalBasis | None = None):
        self.rig = rig
        self.params = params or EstimatorParameters()
        p: DaeUkfParameters = self.params.dae
        if abs(p.T - rig.T) > 1e-15 or abs(self.params.actuator.T - rig.T) > 1e-15:
            raise ParameterError(f"estimator sample time must equal the rig's T = {rig.T} s")
        self.basis = basis or modal_basis(rig, p.family, p.n_modes)
        self.c = self.basis.constants
        self.m = p.n_modes
        self.f = p.n_modes + 2
        self.gauges = np.array(p.used_gauges, dtype=np.int64)
        if np.any(self.gauges >= self.c.C_kappa.shape[0]):
            raise ParameterError(f"gauge indices {p.used_gauges} exceed the "
                                 f"{self.c.C_kappa.shape[0]} gauges of the rig")
        self.nb = self.gauges.size
        self.N = p.state_dim
        self.C_out = self.c.C_kappa[self.gauges]
        self.rk4 = p.used_integrator == "rk4"
        self.static_correction = p.used_static_correction
        self.gate = float(p.gate)
        self.points = MerweScaledSigmaPoints(self.N, alpha=p.sigma_alpha, beta=p.sigma_beta,
                                             kappa=p.sigma_kappa_ut)
        self.ukf = UnscentedKalmanFilter(dim_x=self.N, dim_z=self.nb, dt=p.T, hx=self.hx,
                                         fx=self.fx, points=self.points)
        self.ukf.Q = p.process_noise()
        self.ukf.R = p.measurement_noise()
        self._initialised = False

    # ------------------------------------------------------------------ model around x_hat

    def minimal_rhs(self, zz: np.ndarray) -> np.ndarray:
        """z' = [xi', xi''] of the minimal equations (6) at x = x_hat + J~ zz, eq. (8)."""
        m, c, J = self.m, self.c, self.Jc
        q = self.q_hat + J @ zz[:m]
        qd = self.qd_hat + J @ zz[m:]
        M = mass_matrix(q, c)
        B = input_matrix(q, c)
        fv = force_vector(q, qd, c)
        cdd = constraint_velocity_terms(q, qd, c)
        cdd[0] += self.sdd[0] - self.sdd[1]  # c'' of (5b)
        w = self.Qc @ np.linalg.solve(self.Rc.T, cdd)  # Q_c R_c^{-T} c''
        rhs = fv + B @ self.sdd + M @ w
        xidd = np.linalg.solve(J.T @ M @ J, J.T @ rhs)
        return np.concatenate([J.T @ qd, xidd])

    def fx(self, z: np.ndarray, dt: float) -> np.ndarray:
        """One sample of (6) from z (Euler or classical RK4); the offsets b stay."""
        n2 = 2 * self.m
        out = z.copy()
        zz = z[:n2]
        k1 = self.minimal_rhs(zz)
        if not self.rk4:
            out[:n2] = zz + dt * k1
            return out
        k2 = self.minimal_rhs(zz + 0.5 * dt * k1)
        k3 = self.minimal_rhs(zz + 0.5 * dt * k2)
        k4 = self.minimal_rhs(zz + dt * k3)
        out[:n2] = zz + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return out

    def hx(self, z: np.ndarray) -> np.ndarray:
        """(10): C_kappa (q_hat_e + (J_c xi)_e) + b + quasi-static curvature of left-out modes."""
        m = self.m
        qe = self.q_hat[2:] + self.Jc[2:] @ z[:m]
        return self.C_out @ qe + z[2 * m:] + self.d[self.gauges]

    def residual_mode_curvature(self) -> tuple[np.ndarray, float]:
        """Quasi-static curvature of the left-out modes at the expansion point (all gauges) and
        their tip deflection along e_2."""
        c = self.c
        ng = c.C_kappa.shape[0]
        if not self.static_correction:
            return np.zeros(ng), 0.0
        m, J, sdd = self.m, self.Jc, self.sdd
        q, qd = self.q_hat, self.qd_hat
        M = mass_matrix(q, c)
        B = input_matrix(q, c)
        fv = force_vector(q, qd, c)
        cdd = constraint_velocity_terms(q, qd, c)
        cdd[0] += sdd[0] - sdd[1]
        w = self.Qc @ np.linalg.solve(self.Rc.T, cdd)
        xidd = self.minimal_rhs(np.zeros(2 * m))[m:]
        qdd = J @ xidd - w
        lam = np.linalg.solve(self.Rc, self.Qc.T @ (M @ qdd - fv - B @ sdd))
        sa, ca = np.sin(q[0]), np.cos(q[0])
        e2lam = -sa * lam[0] + ca * lam[1]
        loads = np.array([sa * sdd[0], -qdd[0], e2lam])
        return c.kr_s * loads[0] + c.kr_a * loads[1] + c.kr_J * loads[2], float(c.kr_tip @ loads)

    # ------------------------------------------------------------------ state

    def reset(self, s_meas: np.ndarray) -> None:
        """Start at rest, undeformed, at the measured drive positions (as Estimator.reset)."""
        s0 = np.asarray(s_meas, dtype=float).reshape(2)
        if not np.all(np.isfinite(s0)):
            raise ValueError("the estimator needs finite encoder readings to start")
        q, qd = rest_configuration(self.rig, self.c, s0)
        self.actuators = [_actuator_ukf(self.params) for _ in range(2)]
        for d, ukf in enumerate(self.actuators):
            ukf.x = np.array([s0[d], 0.0, 0.0])
            ukf.P = self.params.actuator.initial_covariance()
        self.q_hat = q
        self.qd_hat = qd
        self.P = self.params.dae.initial_covariance()
        self.b = np.zeros(self.nb)
        self.J_prev = tangent_basis(q, self.c)[1]
        self.sdd_prev = np.zeros(2)
        self._initialised = True

    def step(self, s_meas: np.ndarray, kappa_meas: np.ndarray) -> np.ndarray:
        """One sample: encoder positions (2,), gauge curvatures (n_gauges,) -> end-effector."""
        if not self._initialised:
            raise RuntimeError("call reset() before stepping the estimator")
        p = self.params.dae
        m, nb = self.m, self.nb
        s_meas = np.asarray(s_meas, dtype=float)
        y = np.asarray(kappa_meas, dtype=float)
        # 1. actuator filters with the encoder reading of step k
        for d, act in enumerate(self.actuators):
            act.predict()
            if np.isfinite(s_meas[d]):
                act.update(s_meas[d:d + 1])
        xa = np.array([act.x for act in self.actuators])
        s_k, sd_k, sdd_k = xa[:, 0].copy(), xa[:, 1].copy(), xa[:, 2].copy()
        # 2. tangent basis at the expansion point, covariance transport
        Qc, Jc, Rc = tangent_basis(self.q_hat, self.c)
        T2 = np.eye(self.N)
        Tj = Jc.T @ self.J_prev
        T2[:m, :m] = Tj
        T2[m:2 * m, m:2 * m] = Tj
        self.Qc, self.Jc, self.Rc = Qc, Jc, Rc
        self.sdd = self.sdd_prev
        self.d, self.d_tip = self.residual_mode_curvature()
        ukf = self.ukf
        ukf.x = np.concatenate([np.zeros(2 * m), self.b])
        ukf.P = T2 @ self.P @ T2.T
        ukf.predict()
        # per-gauge gate on the predicted measurement (filterpy's redrawn sigma points)
        sigmas_h = np.array([self.hx(s) for s in ukf.sigmas_f])
        zp, S = unscented_transform(sigmas_h, ukf.Wm, ukf.Wc, ukf.R)
        accepted = []
        for gi in range(nb):
            yg = y[self.gauges[gi]]
            if not np.isfinite(yg):
                continue
            nu = yg - zp[gi]
            if nu * nu > self.gate * self.gate * S[gi, gi]:
                continue
            accepted.append(gi)
        if accepted:
            acc = np.array(accepted)
            ukf.update(y[self.gauges[acc]], R=ukf.R[np.ix_(acc, acc)],
                       hx=lambda z: self.hx(z)[acc])
        self.P = 0.5 * (ukf.P + ukf.P.T)
        z = ukf.x
        self.b = z[2 * m:].copy()
        # 3. (11) and Newton closure (12)-(13) at the drive state of step k
        q0 = self.q_hat + Jc @ z[:m]
        qd0 = self.qd_hat + Jc @ z[m:2 * m]
        q, qd, _, _, _, _ = close_constraints(q0, qd0, s_k, sd_k, Qc, Rc, self.c,
                                              p.newton_iterations, p.newton_tolerance)
        self.q_hat, self.qd_hat = q, qd
        self.J_prev = Jc
        self.sdd_prev = sdd_k
        e2 = np.array([-np.sin(q[0]), np.cos(q[0])])
        return ee_position(q, s_k, self.c) + self.d_tip * e2

    def run(self, S_meas: np.ndarray, K_meas: np.ndarray) -> np.ndarray:
        """End-effector estimates (N, 2) over N samples (N calls of :meth:`step`)."""
        return np.array([self.step(S_meas[k], K_meas[k]) for k in range(S_meas.shape[0])])
