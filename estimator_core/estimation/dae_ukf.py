"""UKF for the DAE (1) in local minimal coordinates, eqs. (4)-(13) and Fig. 2 of the paper.

Per step k, with the closed estimate x_hat = [q, q'] of step k-1 as expansion point:

1. QR of C^T at q_hat (4) -> Q_c, R_c, J_c; the covariance is carried into the new tangent
   basis (see *covariance transport* below).
2. Origin-centred sigma points Z in z = [xi, xi'] (plus the gauge offsets b) from P (Merwe).
3. Map (8): q_i = q_hat + J_c xi_i, q'_i = q'_hat + J_c xi'_i; evaluate the minimal equations
   (6) with the drive inputs of step k-1 (s', s'' from the actuator filters); time step by
   forward Euler (the paper) or classical RK4.
4. Prior mean and covariance + Q_k; new sigma points; map (9); output (10): curvature at the
   used gauges, kappa = C_kappa q_e + b.
5. Posterior z+, P+ (standard UKF update over the gauges that pass the gate), (11), then
   Newton-Raphson (12)-(13) on position and velocity constraints at the drive state of step k.

Covariance transport: P lives in the tangent basis J_c of its expansion point. When the next
step's basis J_c' differs, P is mapped by T = J_c'^T J_c (for [xi, xi'] alike): the tangent-space
covariance seen in q coordinates, J P J^T, is projected onto the new tangent space. For `pinned`
modes J_c = [0; I] always and T = I; for `clamped` modes J_c turns with alpha_1 and T is a
rotation (up to the tiny normal component of the old basis).

Gauge zero offsets are augmented random-walk states b, one per used gauge (section 4.2). Outliers
are rejected by a per-gauge innovation gate; NaN readings skip that gauge. Both are counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from estimator_core._jit import njit
from estimator_core.estimation.ukf import (
    cholesky_into,
    merwe_weights,
    sigma_points_into,
    unscented_cov_into,
    unscented_mean_into,
)
from estimator_core.linalg import invert_into
from estimator_core.model.dynamics import (
    close_constraints_inplace,
    constraint_velocity_terms_into,
    ee_position_into,
    ee_position_jacobian_into,
    ee_velocity_into,
    force_vector_into,
    input_matrix_into,
    mass_matrix_into,
    tangent_basis_into,
)
from estimator_core.model.modes import MAX_MODES, MODE_FAMILIES
from estimator_core.params import ParameterError

INTEGRATORS = ("euler", "rk4")
_ONE = np.ones(1, dtype=np.int64)
EULER = 0
RK4 = 1


@dataclass(frozen=True)
class DaeUkfParameters:
    """Tuning of the DAE UKF (SI units; curvature in 1/m). Fixed before any run."""

    n_modes: int = 1
    family: str = "pinned"
    gauges: tuple[int, ...] | None = None  # None: middle gauge for 1 mode, all three else
    integrator: str | None = None  # None: 'euler' for 1 mode (paper), 'rk4' else
    # process noise spectral densities, per elastic coordinate (mass-normalised modes)
    q_position: float = 1e-8  # (xi) [kg^1/2 m]^2 / s
    q_velocity: float | None = None  # (xi') [kg^1/2 m / s]^2 / s; None: 3e-4 for `pinned`,
    # 1e-2 for `clamped` (a few cantilever modes leave a larger model error, see README)
    q_offset: float = 1e-5  # (b) (1/m)^2 / s: offset random walk, 10x the sensor's (see README)
    sigma_kappa: float = 1e-3  # 1/m, gauge white noise
    sigma_unmodelled: float = 0.0  # 1/m, curvature of modes the model lacks (added to R)
    static_correction: bool = True  # left-out modes' quasi-static curvature in (10) and tip
    # deflection in the end-effector estimate (see README)
    gate: float = 5.0  # per-gauge |innovation| / sqrt(S_gg) above which a reading is rejected
    P0_position: float = 1e-5  # initial std of xi
    P0_velocity: float = 1e-4  # initial std of xi'
    P0_offset: float = 2e-3 / math.sqrt(3.0)  # initial std of b: uniform in +-2e-3
    sigma_alpha: float = 1.0  # Merwe scaled sigma points (lambda = 0 with kappa = 0)
    sigma_beta: float = 2.0
    sigma_kappa_ut: float = 0.0
    newton_iterations: int = 4
    newton_tolerance: float = 1e-12
    covariance_floor: float = 1e-30  # eigenvalue floor when a covariance is repaired
    T: float = 0.25e-3

    def __post_init__(self) -> None:
        if not (isinstance(self.n_modes, int) and 1 <= self.n_modes <= MAX_MODES):
            raise ParameterError(f"estimator n_modes must be an integer in [1, {MAX_MODES}], "
                                 f"got {self.n_modes!r}")
        if self.family not in MODE_FAMILIES:
            raise ParameterError(f"estimator family must be one of {MODE_FAMILIES}, "
                                 f"got {self.family!r}")
        if self.integrator is not None and self.integrator not in INTEGRATORS:
            raise ParameterError(f"integrator must be one of {INTEGRATORS}, "
                                 f"got {self.integrator!r}")
        if self.gauges is not None:
            g = tuple(self.gauges)
            if not g or len(set(g)) != len(g) or any(
                    not isinstance(i, int) or i < 0 for i in g):
                raise ParameterError(f"gauges must be distinct gauge indices >= 0, got {g!r}")
        if self.q_velocity is not None:
            v = self.q_velocity
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"DaeUkfParameters.q_velocity must be finite and > 0 "
                                     f"(or None for the family's default), got {v!r}")
        for name in ("q_position", "q_offset", "sigma_kappa", "gate",
                     "P0_position", "P0_velocity", "P0_offset", "newton_tolerance", "T",
                     "covariance_floor"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"DaeUkfParameters.{name} must be finite and > 0, "
                                     f"got {v!r}")
        if not (math.isfinite(self.sigma_unmodelled) and self.sigma_unmodelled >= 0):
            raise ParameterError("sigma_unmodelled must be finite and >= 0")
        if not (isinstance(self.newton_iterations, int) and 1 <= self.newton_iterations <= 50):
            raise ParameterError("newton_iterations must be an integer in [1, 50]")
        merwe_weights(self.state_dim, self.sigma_alpha, self.sigma_beta, self.sigma_kappa_ut)

    @property
    def used_gauges(self) -> tuple[int, ...]:
        if self.gauges is not None:
            return tuple(self.gauges)
        return (1,) if self.n_modes == 1 else (0, 1, 2)

    @property
    def used_static_correction(self) -> bool:
        return bool(self.static_correction)

    @property
    def used_q_velocity(self) -> float:
        if self.q_velocity is not None:
            return float(self.q_velocity)
        return 3e-4 if self.family == "pinned" else 1e-2

    @property
    def used_integrator(self) -> str:
        if self.integrator is not None:
            return self.integrator
        return "euler" if self.n_modes == 1 else "rk4"

    @property
    def state_dim(self) -> int:
        return 2 * self.n_modes + len(self.used_gauges)

    def process_noise(self) -> np.ndarray:
        m, nb = self.n_modes, len(self.used_gauges)
        return np.diag(np.concatenate([np.full(m, self.q_position * self.T),
                                       np.full(m, self.used_q_velocity * self.T),
                                       np.full(nb, self.q_offset * self.T)]))

    def measurement_noise(self) -> np.ndarray:
        nb = len(self.used_gauges)
        return np.eye(nb) * (self.sigma_kappa**2 + self.sigma_unmodelled**2)

    def initial_covariance(self) -> np.ndarray:
        m, nb = self.n_modes, len(self.used_gauges)
        return np.diag(np.concatenate([np.full(m, self.P0_position**2),
                                       np.full(m, self.P0_velocity**2),
                                       np.full(nb, self.P0_offset**2)]))


class UkfTuning(NamedTuple):
    """Arrays of the DAE UKF for the kernel."""

    Wm: np.ndarray
    Wc: np.ndarray
    scale: float
    Q: np.ndarray  # (N, N)
    R: np.ndarray  # (nb, nb)
    C_out: np.ndarray  # (nb, n) curvature rows of the used gauges
    gauge_index: np.ndarray  # (nb,) int64 indices into the measurement vector
    gate: float
    integrator: int
    newton_iterations: int
    newton_tolerance: float
    floor: float
    T: float
    static_correction: bool


def make_tuning(p: DaeUkfParameters, C_kappa: np.ndarray) -> UkfTuning:
    idx = np.array(p.used_gauges, dtype=np.int64)
    if np.any(idx >= C_kappa.shape[0]):
        raise ParameterError(f"gauge indices {p.used_gauges} exceed the {C_kappa.shape[0]} "
                             "gauges of the rig")
    w = merwe_weights(p.state_dim, p.sigma_alpha, p.sigma_beta, p.sigma_kappa_ut)
    return UkfTuning(w.Wm, w.Wc, w.scale, np.ascontiguousarray(p.process_noise()),
                     np.ascontiguousarray(p.measurement_noise()),
                     np.ascontiguousarray(C_kappa[idx]), idx, float(p.gate),
                     EULER if p.used_integrator == "euler" else RK4, int(p.newton_iterations),
                     float(p.newton_tolerance), float(p.covariance_floor), float(p.T),
                     p.used_static_correction)


class RhsWork(NamedTuple):
    """Scratch of the minimal equations (6); passed on its own because every array handle a
    call carries costs a reference-count round trip."""

    M: np.ndarray  # (f, f)
    B: np.ndarray  # (f, 2)
    fv: np.ndarray  # (f,)
    g: np.ndarray  # (2,)
    wq: np.ndarray  # (f,) Q R^{-T} c''
    rhs: np.ndarray  # (f,)
    MJ: np.ndarray  # (f, m)
    A: np.ndarray  # (m, m)
    bm: np.ndarray  # (m,)
    qi: np.ndarray  # (f,)
    qdi: np.ndarray  # (f,)
    Ainv: np.ndarray  # (m, m) (J^T M(q_hat) J)^{-1} of the step
    u_sm: np.ndarray  # (m,) Ainv J[0, :] (Sherman-Morrison vector)
    ref: np.ndarray  # (2,) [M[0,0] at q_hat, J[0,:] . u_sm]
    d: np.ndarray  # (n_gauges,) quasi-static curvature of the left-out modes
    d_tip: np.ndarray  # (1,) their quasi-static tip deflection along e_2
    qdd: np.ndarray  # (f,) q'' at the expansion point
    zdot: np.ndarray  # (2m,)
    Z0: np.ndarray  # (1, 2m) zero row (expansion point)
    O1: np.ndarray  # (1, 2m)


class StageWork(NamedTuple):
    K1: np.ndarray  # (ns, 2m) RK4 stages of all sigma points
    K2: np.ndarray
    K3: np.ndarray
    K4: np.ndarray
    Zt: np.ndarray  # (ns, 2m)


class UkfWork(NamedTuple):
    """Scratch arrays of one estimator (allocated once)."""

    rw: RhsWork
    sw: StageWork
    L: np.ndarray  # (N, N)
    X: np.ndarray  # (2N+1, N) sigma points
    Xf: np.ndarray  # (2N+1, N) propagated
    zm: np.ndarray  # (N,) prior mean
    zero: np.ndarray  # (N,)
    Pm: np.ndarray  # (N, N) prior covariance
    Y: np.ndarray  # (2N+1, nb)
    ym: np.ndarray  # (nb,)
    Pyy: np.ndarray  # (nb, nb)
    Pzy: np.ndarray  # (N, nb)
    T2: np.ndarray  # (N, N) transport
    tmpNN: np.ndarray  # (N, N)
    Sa: np.ndarray  # (nb, nb)
    Ka: np.ndarray  # (N, nb)
    nu: np.ndarray  # (nb,)
    acc: np.ndarray  # (nb,) accepted flags as float
    Gq: np.ndarray  # (2, f)
    Gvq: np.ndarray  # (2, f)
    Ct: np.ndarray  # (f, 2) C^T (QR work)
    Qf: np.ndarray  # (f, f) [Q_c J_c] of the step's expansion point
    Rc: np.ndarray  # (2, 2) R_c
    vf: np.ndarray  # (f,)
    Gz: np.ndarray  # (4, 2m) end-effector [p; v] sensitivity to z
    Gs: np.ndarray  # (4, 2) ... to one drive's [s, s']
    r2: np.ndarray  # (2,)
    active: np.ndarray  # (ns,) int64: 1 where a sigma point moves z


@njit
def make_work(f, nb, ng):
    m = f - 2
    N = 2 * m + nb
    ns = 2 * N + 1
    rw = RhsWork(np.zeros((f, f)), np.zeros((f, 2)), np.zeros(f), np.zeros(2), np.zeros(f),
                 np.zeros(f), np.zeros((f, m)), np.zeros((m, m)), np.zeros(m), np.zeros(f),
                 np.zeros(f), np.zeros((m, m)), np.zeros(m), np.zeros(2), np.zeros(ng),
                 np.zeros(1), np.zeros(f), np.zeros(2 * m), np.zeros((1, 2 * m)),
                 np.zeros((1, 2 * m)))
    sw = StageWork(np.zeros((ns, 2 * m)), np.zeros((ns, 2 * m)), np.zeros((ns, 2 * m)),
                   np.zeros((ns, 2 * m)), np.zeros((ns, 2 * m)))
    return UkfWork(rw, sw, np.zeros((N, N)), np.zeros((ns, N)), np.zeros((ns, N)), np.zeros(N),
                   np.zeros(N), np.zeros((N, N)), np.zeros((ns, nb)), np.zeros(nb),
                   np.zeros((nb, nb)), np.zeros((N, nb)), np.zeros((N, N)), np.zeros((N, N)),
                   np.zeros((nb, nb)), np.zeros((N, nb)), np.zeros(nb), np.zeros(nb),
                   np.zeros((2, f)), np.zeros((2, f)), np.zeros((f, 2)), np.zeros((f, f)),
                   np.zeros((2, 2)), np.zeros(f), np.zeros((4, 2 * m)), np.zeros((4, 2)),
                   np.zeros(2), np.zeros(ns, dtype=np.int64))


@njit
def prepare_projection(xhat, Jc, c, w):
    """Once per step: (J^T M J)^{-1} at the expansion point. Only M[0, 0] of M(q) depends on q
    (through q_e^T M_ww q_e), so at any sigma point J^T M J differs from it by the rank-one
    term (M00 - M00_hat) j0 j0^T, j0 = J[0, :], which Sherman-Morrison handles in O(m^2)."""
    f = Jc.shape[0]
    m = Jc.shape[1]
    M = w.M
    mass_matrix_into(xhat[:f], c, M)
    MJ = w.MJ
    A = w.A
    Ainv = w.Ainv
    for i in range(f):
        for j in range(m):
            acc = 0.0
            for k in range(f):
                acc += M[i, k] * Jc[k, j]
            MJ[i, j] = acc
    for a in range(m):
        for b in range(m):
            acc = 0.0
            for i in range(f):
                acc += Jc[i, a] * MJ[i, b]
            A[a, b] = acc
    invert_into(A, Ainv)
    u = w.u_sm
    su = 0.0
    for a in range(m):
        acc = 0.0
        for b in range(m):
            acc += Ainv[a, b] * Jc[0, b]
        u[a] = acc
        su += Jc[0, a] * acc
    w.ref[0] = M[0, 0]
    w.ref[1] = su


@njit
def minimal_rhs_rows(Z, active, xhat, Jc, Qc, Rc, sdd, c, w, OUT):
    """z' of the minimal-coordinate equations (6) at x = x_hat + J~ Z[r] (eq. (8)) for every
    row r with active[r] != 0, into OUT[r]. Needs :func:`prepare_projection` for this step.
    The last row evaluated leaves M, B, f and Q R^{-T} c'' in w."""
    f = Jc.shape[0]
    m = Jc.shape[1]
    qi = w.qi
    qdi = w.qdi
    wq = w.wq
    rhs = w.rhs
    bm = w.bm
    Ainv = w.Ainv
    u = w.u_sm
    M00_ref = w.ref[0]
    su = w.ref[1]
    M = w.M
    B = w.B
    fv = w.fv
    g = w.g
    for r in range(Z.shape[0]):
        if active[r] == 0:
            continue
        for i in range(f):
            a = xhat[i]
            b = xhat[f + i]
            for j in range(m):
                a += Jc[i, j] * Z[r, j]
                b += Jc[i, j] * Z[r, m + j]
            qi[i] = a
            qdi[i] = b
        mass_matrix_into(qi, c, M)
        input_matrix_into(qi, c, B)
        force_vector_into(qi, qdi, c, fv)
        constraint_velocity_terms_into(qi, qdi, c, g)
        g0 = g[0] + sdd[0] - sdd[1]  # c'' of (5b)
        v0 = g0 / Rc[0, 0]
        v1 = (g[1] - Rc[0, 1] * v0) / Rc[1, 1]
        for i in range(f):
            wq[i] = Qc[i, 0] * v0 + Qc[i, 1] * v1
        for i in range(f):
            acc = fv[i] + B[i, 0] * sdd[0] + B[i, 1] * sdd[1]
            for j in range(f):
                acc += M[i, j] * wq[j]
            rhs[i] = acc
        for a in range(m):
            acc = 0.0
            for i in range(f):
                acc += Jc[i, a] * rhs[i]
            bm[a] = acc
        # xi'' = (J^T M J)^{-1} J^T rhs by Sherman-Morrison about the expansion point
        delta = M[0, 0] - M00_ref
        j0y = 0.0
        for a in range(m):
            acc = 0.0
            for b in range(m):
                acc += Ainv[a, b] * bm[b]
            OUT[r, m + a] = acc
            j0y += Jc[0, a] * acc
        fac = delta * j0y / (1.0 + delta * su)
        for a in range(m):
            OUT[r, m + a] -= fac * u[a]
            acc = 0.0
            for i in range(f):
                acc += Jc[i, a] * qdi[i]
            OUT[r, a] = acc  # xi' of (6a): J^T q' (J^T Q = 0)


@njit
def residual_mode_curvature(x, Jc, Qc, Rc, sdd, c, w, use):
    """Quasi-static curvature the left-out modes put into each gauge at the expansion point,
    from the residual flexibility of the FE beam (mode-acceleration method), into w.d:
    kr_s sin(alpha_1) s_1'' - kr_a alpha_1'' + kr_J (e_2 . lambda); the same loads' tip
    deflection along e_2 into w.d_tip. Zero if ``use`` is False.
    """
    w_B = w.B
    w_M = w.M
    w_d = w.d
    w_fv = w.fv
    w_qdd = w.qdd
    w_wq = w.wq
    w_zdot = w.zdot
    ng = w_d.shape[0]
    if not use:
        for g in range(ng):
            w_d[g] = 0.0
        w.d_tip[0] = 0.0
        return
    f = Jc.shape[0]
    m = Jc.shape[1]
    w.Z0[0, :] = 0.0
    minimal_rhs_rows(w.Z0, _ONE, x, Jc, Qc, Rc, sdd, c, w, w.O1)
    for i in range(2 * m):
        w_zdot[i] = w.O1[0, i]
    # q'' = J xi'' - Q R^{-T} c''  (w_wq holds Q R^{-T} c'' at the expansion point)
    for i in range(f):
        acc = -w_wq[i]
        for j in range(m):
            acc += Jc[i, j] * w_zdot[m + j]
        w_qdd[i] = acc
    # lambda = R^{-1} Q^T (M q'' - f - B s'')
    r0 = 0.0
    r1 = 0.0
    for i in range(f):
        acc = -w_fv[i] - w_B[i, 0] * sdd[0] - w_B[i, 1] * sdd[1]
        for j in range(f):
            acc += w_M[i, j] * w_qdd[j]
        r0 += Qc[i, 0] * acc
        r1 += Qc[i, 1] * acc
    lam1 = r1 / Rc[1, 1]
    lam0 = (r0 - Rc[0, 1] * lam1) / Rc[0, 0]
    sa = np.sin(x[0])
    ca = np.cos(x[0])
    e2lam = -sa * lam0 + ca * lam1
    for g in range(ng):
        w_d[g] = c.kr_s[g] * sa * sdd[0] - c.kr_a[g] * w_qdd[0] + c.kr_J[g] * e2lam
    kt = c.kr_tip
    w.d_tip[0] = kt[0] * sa * sdd[0] - kt[1] * w_qdd[0] + kt[2] * e2lam
    return


@njit
def propagate_sigma_points(Xf, active, xhat, Jc, Qc, Rc, sdd, c, w, sw, T, integrator):
    """Advance the z part (first 2m columns) of the active sigma points in place, one sample."""
    m = Jc.shape[1]
    ns = Xf.shape[0]
    K1 = sw.K1
    if integrator == EULER:
        minimal_rhs_rows(Xf, active, xhat, Jc, Qc, Rc, sdd, c, w, K1)
        for r in range(ns):
            if active[r]:
                for i in range(2 * m):
                    Xf[r, i] += T * K1[r, i]
        return
    K2 = sw.K2
    K3 = sw.K3
    K4 = sw.K4
    Zt = sw.Zt
    minimal_rhs_rows(Xf, active, xhat, Jc, Qc, Rc, sdd, c, w, K1)
    for r in range(ns):
        for i in range(2 * m):
            Zt[r, i] = Xf[r, i] + 0.5 * T * K1[r, i]
    minimal_rhs_rows(Zt, active, xhat, Jc, Qc, Rc, sdd, c, w, K2)
    for r in range(ns):
        for i in range(2 * m):
            Zt[r, i] = Xf[r, i] + 0.5 * T * K2[r, i]
    minimal_rhs_rows(Zt, active, xhat, Jc, Qc, Rc, sdd, c, w, K3)
    for r in range(ns):
        for i in range(2 * m):
            Zt[r, i] = Xf[r, i] + T * K3[r, i]
    minimal_rhs_rows(Zt, active, xhat, Jc, Qc, Rc, sdd, c, w, K4)
    for r in range(ns):
        if active[r]:
            for i in range(2 * m):
                Xf[r, i] += T / 6.0 * (K1[r, i] + 2.0 * K2[r, i] + 2.0 * K3[r, i] + K4[r, i])


@njit
def transport_covariance(P, J_new, J_old, m, T2, w_tmpNN):
    """P <- T2 P T2^T with T2 = blockdiag(J_new^T J_old, J_new^T J_old, I) (in place)."""
    N = P.shape[0]
    f = J_new.shape[0]
    for i in range(N):
        for j in range(N):
            T2[i, j] = 1.0 if i == j else 0.0
    for a in range(m):
        for b in range(m):
            acc = 0.0
            for i in range(f):
                acc += J_new[i, a] * J_old[i, b]
            T2[a, b] = acc
            T2[m + a, m + b] = acc
    for i in range(N):
        for j in range(N):
            acc = 0.0
            for k in range(N):
                acc += T2[i, k] * P[k, j]
            w_tmpNN[i, j] = acc
    for i in range(N):
        for j in range(N):
            acc = 0.0
            for k in range(N):
                acc += w_tmpNN[i, k] * T2[j, k]
            P[i, j] = acc


class StepHealth(NamedTuple):
    residual_position: float
    residual_velocity: float
    newton_iterations: int
    newton_converged: bool
    nis: float
    n_accepted: int
    n_gated: int
    n_missing: int
    repairs: int


@njit
def dae_ukf_step(x, P, b, J_prev, sdd_prev, s_k, sd_k, y, c, t, w):
    """One DAE UKF step in place (x = [q, q'] (2f), P (N, N), b (nb,), J_prev (f, m)).

    sdd_prev: drive acceleration of step k-1 (the input u of the time step; the drive
    velocity enters (6) only through c', which J_c^T Q_c = 0 removes);
    s_k, sd_k: drive position and velocity of step k (closure); y: all gauge readings at k.
    Returns the step's health figures (see :class:`StepHealth`).
    """
    t_C_out = t.C_out
    t_Q = t.Q
    t_R = t.R
    t_Wc = t.Wc
    t_Wm = t.Wm
    t_gauge_index = t.gauge_index
    w_Ka = w.Ka
    w_L = w.L
    w_Pm = w.Pm
    w_Pyy = w.Pyy
    w_Pzy = w.Pzy
    w_Sa = w.Sa
    w_X = w.X
    w_Xf = w.Xf
    w_Y = w.Y
    w_acc = w.acc
    rw = w.rw
    w_d = rw.d
    w_nu = w.nu
    w_qdi = rw.qdi
    w_qi = rw.qi
    w_ym = w.ym
    w_zero = w.zero
    w_zm = w.zm
    f = J_prev.shape[0]
    m = f - 2
    nb = b.shape[0]
    N = 2 * m + nb
    ns = 2 * N + 1
    q = x[:f]
    tangent_basis_into(q, c, w.Ct, w.Qf, w.Rc, w.vf)
    Qc = w.Qf[:, :2]
    Jc = w.Qf[:, 2:]
    Rc = w.Rc
    transport_covariance(P, Jc, J_prev, m, w.T2, w.tmpNN)
    for i in range(f):
        for j in range(m):
            J_prev[i, j] = Jc[i, j]
    # sigma points about z = 0 (offsets about b)
    for i in range(2 * m):
        w_zero[i] = 0.0
    for i in range(nb):
        w_zero[2 * m + i] = b[i]
    repairs = sigma_points_into(w_zero, P, t.scale, w_L, w_X, t.floor)
    prepare_projection(x, Jc, c, rw)
    residual_mode_curvature(x, Jc, Qc, Rc, sdd_prev, c, rw, t.static_correction)
    # time step (the offset-only sigma points share the centre's z trajectory)
    active = w.active
    for i in range(ns):
        for j in range(N):
            w_Xf[i, j] = w_X[i, j]
        moves = 1 if i == 0 else 0
        for j in range(2 * m):
            if w_X[i, j] != 0.0:
                moves = 1
                break
        active[i] = moves
    propagate_sigma_points(w_Xf, active, x, Jc, Qc, Rc, sdd_prev, c, rw, w.sw, t.T,
                           t.integrator)
    for i in range(1, ns):
        if active[i] == 0:
            for j in range(2 * m):
                w_Xf[i, j] = w_Xf[0, j]
    unscented_mean_into(w_Xf, t_Wm, w_zm)
    unscented_cov_into(w_Xf, w_zm, w_Xf, w_zm, t_Wc, w_Pm)
    for i in range(N):
        for j in range(N):
            w_Pm[i, j] += t_Q[i, j]
    # new sigma points, map (9), output (10)
    repairs += sigma_points_into(w_zm, w_Pm, t.scale, w_L, w_X, t.floor)
    for i in range(ns):
        for gi in range(nb):
            acc = w_X[i, 2 * m + gi]
            for e in range(m):
                # q_e of sigma point i: q_hat_e + (J xi)_e
                qe = x[2 + e]
                for j in range(m):
                    qe += Jc[2 + e, j] * w_X[i, j]
                acc += t_C_out[gi, e] * qe
            w_Y[i, gi] = acc + w_d[t_gauge_index[gi]]
    unscented_mean_into(w_Y, t_Wm, w_ym)
    unscented_cov_into(w_Y, w_ym, w_Y, w_ym, t_Wc, w_Pyy)
    unscented_cov_into(w_X, w_zm, w_Y, w_ym, t_Wc, w_Pzy)
    # gate each gauge; NaN readings are missing
    n_acc = 0
    n_gated = 0
    n_missing = 0
    for gi in range(nb):
        yg = y[t_gauge_index[gi]]
        if not np.isfinite(yg):
            w_acc[gi] = 0.0
            n_missing += 1
            continue
        S = w_Pyy[gi, gi] + t_R[gi, gi]
        nu = yg - w_ym[gi]
        if nu * nu > t.gate * t.gate * S:
            w_acc[gi] = 0.0
            n_gated += 1
            continue
        w_acc[gi] = 1.0
        w_nu[n_acc] = nu
        n_acc += 1
    nis = np.nan
    # posterior over the accepted gauges
    if n_acc > 0:
        ia = 0
        for gi in range(nb):
            if w_acc[gi] == 0.0:
                continue
            ja = 0
            for gj in range(nb):
                if w_acc[gj] == 0.0:
                    continue
                w_Sa[ia, ja] = w_Pyy[gi, gj] + t_R[gi, gj]
                ja += 1
            for r in range(N):
                w_Ka[r, ia] = w_Pzy[r, gi]
            ia += 1
    # K = Pzy_a Sa^{-1} through the Cholesky factor of Sa (PD: R > 0)
    if n_acc > 0 and not cholesky_into(w_Sa[:n_acc, :n_acc], w_L[:n_acc, :n_acc]):
        n_acc = 0
    if n_acc > 0:
        Lc = w_L[:n_acc, :n_acc]
        # whitened innovation e = L^{-1} nu (in place on nu); NIS = e.e
        nis = 0.0
        for i in range(n_acc):
            s = w_nu[i]
            for k in range(i):
                s -= Lc[i, k] * w_nu[k]
            w_nu[i] = s / Lc[i, i]
            nis += w_nu[i] * w_nu[i]
        # G = Pzy_a L^{-T} (N x n_acc): z+ = zm + G e, P+ = Pm - G G^T
        for r in range(N):
            for i in range(n_acc):
                s = w_Ka[r, i]
                for k in range(i):
                    s -= w_Ka[r, k] * Lc[i, k]
                w_Ka[r, i] = s / Lc[i, i]
        for r in range(N):
            acc = 0.0
            for i in range(n_acc):
                acc += w_Ka[r, i] * w_nu[i]
            w_zm[r] += acc
        for r in range(N):
            for s_ in range(N):
                acc = 0.0
                for i in range(n_acc):
                    acc += w_Ka[r, i] * w_Ka[s_, i]
                w_Pm[r, s_] -= acc
    for i in range(N):
        for j in range(N):
            P[i, j] = 0.5 * (w_Pm[i, j] + w_Pm[j, i])
    for i in range(nb):
        b[i] = w_zm[2 * m + i]
    # (11): x_{k,0} = x_hat + J~ z+, then Newton (12)-(13) at the drive state of step k
    for i in range(f):
        a = 0.0
        d = 0.0
        for j in range(m):
            a += Jc[i, j] * w_zm[j]
            d += Jc[i, j] * w_zm[m + j]
        w_qi[i] = x[i] + a
        w_qdi[i] = x[f + i] + d
    it, rp, rv, ok = close_constraints_inplace(w_qi, w_qdi, s_k, sd_k, Qc, Rc, c,
                                               t.newton_iterations, t.newton_tolerance, w.r2)
    for i in range(f):
        x[i] = w_qi[i]
        x[f + i] = w_qdi[i]
    return rp, rv, it, ok, nis, n_acc, n_gated, n_missing, repairs


@njit
def ee_estimate_into(x, P, s, sd, Ps, c, Jc_q, w, out_p, out_v, cov):  # w: UkfWork
    """End-effector position and velocity of the estimate and their 4x4 covariance
    G_z P_zz G_z^T + G_s P_s G_s^T ([px, py, vx, vy]). The position includes the left-out
    modes' quasi-static tip deflection of the step (w.rw.d_tip, see
    :func:`residual_mode_curvature`).

    Ps (2, 3, 3): actuator-filter covariances; Jc_q: tangent basis of x (f, m).
    """
    w_Gq = w.Gq
    w_Gvq = w.Gvq
    f = Jc_q.shape[0]
    m = f - 2
    q = x[:f]
    qd = x[f:]
    ee_position_into(q, s, c, out_p)
    ee_velocity_into(q, qd, s, sd, c, out_v)
    # quasi-static tip deflection of the left-out modes (zero without the static correction)
    d_tip = w.rw.d_tip[0]
    out_p[0] -= np.sin(q[0]) * d_tip
    out_p[1] += np.cos(q[0]) * d_tip
    Gq = w_Gq
    Gvq = w_Gvq
    ee_position_jacobian_into(q, qd, c, Gq, Gvq)
    Qc = w.Qf[:, :2]  # basis of the step's expansion point, the one P lives in
    Rc = w.Rc
    # closure sensitivity to the drives: dq = D_s ds with D_s = -Q_c R_c^{-T} c_s
    # c_s = [[1, -1], [0, 0]] -> R^{-T} c_s columns: R^{-T} e_x and -R^{-T} e_x
    v0 = 1.0 / Rc[0, 0]
    v1 = -Rc[0, 1] * v0 / Rc[1, 1]
    # G for the state: rows [p; v] (4), columns z = [xi (m), xi' (m)]
    cov[:, :] = 0.0
    Gz = w.Gz
    for r in range(2):
        for j in range(m):
            a = 0.0
            bv = 0.0
            for i in range(f):
                a += Gq[r, i] * Jc_q[i, j]
                bv += Gvq[r, i] * Jc_q[i, j]
            Gz[r, j] = a
            Gz[2 + r, j] = bv
            Gz[2 + r, m + j] = a
    for r in range(4):
        for s_ in range(4):
            acc = 0.0
            for i in range(2 * m):
                for j in range(2 * m):
                    acc += Gz[r, i] * P[i, j] * Gz[s_, j]
            cov[r, s_] = acc
    # drives: per drive d, columns [s_d, s'_d]
    for d in range(2):
        sign = 1.0 if d == 0 else -1.0
        Gs = w.Gs
        Gs[:, :] = 0.0
        dps0 = 0.0
        dps1 = 0.0
        dvs0 = 0.0
        dvs1 = 0.0
        for i in range(f):
            Ds = -sign * (Qc[i, 0] * v0 + Qc[i, 1] * v1)
            dps0 += Gq[0, i] * Ds
            dps1 += Gq[1, i] * Ds
            dvs0 += Gvq[0, i] * Ds
            dvs1 += Gvq[1, i] * Ds
        direct = 1.0 if d == 0 else 0.0  # the end-effector rides on sled 1
        Gs[0, 0] = direct + dps0
        Gs[1, 0] = dps1
        Gs[2, 0] = dvs0
        Gs[3, 0] = dvs1
        Gs[2, 1] = direct + dps0
        Gs[3, 1] = dps1
        for r in range(4):
            for s_ in range(4):
                acc = 0.0
                for i in range(2):
                    for j in range(2):
                        acc += Gs[r, i] * Ps[d, i, j] * Gs[s_, j]
                cov[r, s_] += acc


