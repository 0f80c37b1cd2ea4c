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

Each group of equations is one kernel, called in this order by :func:`dae_ukf_step`:
:func:`tangent_projection` (4) (with :func:`prepare_projection` for (6b) and
:func:`residual_mode_curvature` for (10)), :func:`origin_sigma_points` and
:func:`tangent_point_into` (8), :func:`time_update` (6), :func:`remap_sigma_points` (9),
:func:`output_sigma_points` (10), :func:`gate_innovations` and the Kalman update shared with
the actuator filters (:func:`~estimator_core.estimation.ukf.kalman_update_into`),
:func:`posterior_into` (11), :func:`~estimator_core.model.dynamics.close_constraints_inplace`
(12)-(13).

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
    kalman_update_into,
    merwe_weights,
    sigma_points_into,
    unscented_cov_into,
    unscented_mean_into,
)
from estimator_core.linalg import (
    add_scaled_into,
    affine_into,
    copy_into,
    inner,
    invert_into,
    matmul_into,
    matmul_tn_into,
    matvec_into,
    sandwich_into,
    symmetrize_into,
)
from estimator_core.model.dynamics import (
    close_constraints_inplace,
    constraint_velocity_terms_into,
    ee_position_into,
    ee_position_jacobian_into,
    ee_velocity_into,
    force_vector_into,
    input_matrix_into,
    mass_matrix_into,
    rigid_angles_into,
    tangent_basis_into,
)
from estimator_core.model.modes import MAX_MODES, MODE_FAMILIES
from estimator_core.params import ParameterError
from estimator_core.tunables import check

INTEGRATORS = ("euler", "rk4")
_ONE = np.ones(1, dtype=np.int64)
EULER = 0
RK4 = 1
KINEMATICS = ("linear", "second-order")
SIGMA_EE_SECOND_ORDER = 1e-4  # m, see DaeUkfParameters.sigma_ee_model


@dataclass(frozen=True)
class DaeUkfParameters:
    """Tuning of the DAE UKF (SI units; curvature in 1/m). Fixed before any run."""

    n_modes: int = 1
    family: str = "pinned"
    kinematics: str = "linear"  # "linear" (the paper's) or "second-order" (foreshortening)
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
    sigma_ee_model: float | None = None  # m, std of the end-effector output's kinematic model
    # error, added to its covariance; None: 0 for `linear` kinematics, SIGMA_EE_SECOND_ORDER
    # for `second-order` (docs/geometric-nonlinearity.md)
    gate: float = 5.0  # per-gauge |innovation| / sqrt(S_gg) above which a reading is rejected
    P0_position: float = 1e-5  # initial std of xi (the start: at rest, undeformed)
    P0_velocity: float = 1e-4  # initial std of xi'
    P0_reinit_tip: float = 5e-3  # m: after a re-initialisation (in motion, or after the
    # divergence watch) the filter knows nothing of the link's deflection: the first mode's
    # position std covers this tip deflection (a 5 mm deflection is ~19 sigma_kappa at the
    # middle gauge; the start's P0 would gate it for good), its velocity std omega_1 times
    # that, mode i sqrt(K_11 / K_ii) of mode 1's position std (the same strain energy); the
    # controller is off while the filter re-converges (estimator_core.estimation.
    # fault_detection)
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
        if self.kinematics not in KINEMATICS:
            raise ParameterError(f"estimator kinematics must be one of {KINEMATICS}, "
                                 f"got {self.kinematics!r}")
        if self.integrator is not None and self.integrator not in INTEGRATORS:
            raise ParameterError(f"integrator must be one of {INTEGRATORS}, "
                                 f"got {self.integrator!r}")
        if self.gauges is not None:
            g = tuple(self.gauges)
            if not g or len(set(g)) != len(g) or any(
                    not isinstance(i, int) or i < 0 for i in g):
                raise ParameterError(f"gauges must be distinct gauge indices >= 0, got {g!r}")
        for name in ("q_position", "q_velocity", "q_offset", "sigma_kappa"):  # tunables
            v = getattr(self, name)
            if not (name == "q_velocity" and v is None):  # None: the family's default
                object.__setattr__(self, name, check(name, v, where="DaeUkfParameters."))
        for name in ("gate", "P0_position", "P0_velocity", "P0_offset", "P0_reinit_tip",
                     "newton_tolerance", "T", "covariance_floor"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"DaeUkfParameters.{name} must be finite and > 0, "
                                     f"got {v!r}")
        if not (math.isfinite(self.sigma_unmodelled) and self.sigma_unmodelled >= 0):
            raise ParameterError("sigma_unmodelled must be finite and >= 0")
        if self.sigma_ee_model is not None and not (
                isinstance(self.sigma_ee_model, (int, float))
                and math.isfinite(self.sigma_ee_model) and 0 <= self.sigma_ee_model <= 0.01):
            raise ParameterError(f"sigma_ee_model must be None or in [0, 0.01] m, "
                                 f"got {self.sigma_ee_model!r}")
        if not (isinstance(self.newton_iterations, int) and 1 <= self.newton_iterations <= 50):
            raise ParameterError("newton_iterations must be an integer in [1, 50]")
        merwe_weights(self.state_dim, self.sigma_alpha, self.sigma_beta, self.sigma_kappa_ut)

    @property
    def used_gauges(self) -> tuple[int, ...]:
        if self.gauges is not None:
            return tuple(self.gauges)
        return (1,) if self.n_modes == 1 else (0, 1, 2)

    @property
    def used_sigma_ee_model(self) -> float:
        if self.sigma_ee_model is not None:
            return float(self.sigma_ee_model)
        return SIGMA_EE_SECOND_ORDER if self.kinematics == "second-order" else 0.0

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
        """P0 of [xi, xi', b] at the start."""
        m, nb = self.n_modes, len(self.used_gauges)
        return np.diag(np.concatenate([np.full(m, self.P0_position**2),
                                       np.full(m, self.P0_velocity**2),
                                       np.full(nb, self.P0_offset**2)]))

    def reinit_covariance(self, stiffness: np.ndarray, phi_tip: float) -> np.ndarray:
        """P of [xi, xi', b] after a re-initialisation (see ``P0_reinit_tip``): ``stiffness``
        the modal stiffnesses K_ii of the mass-normalised modes, ``phi_tip`` the first mode's
        tip deflection per unit xi_1 (the offsets' block is the start's; a re-initialisation
        keeps the offsets and their covariance)."""
        m, nb = self.n_modes, len(self.used_gauges)
        k = np.asarray(stiffness, dtype=float).reshape(m)
        if not (np.all(k > 0) and abs(phi_tip) > 0):
            raise ParameterError("reinit_covariance needs positive modal stiffnesses and a "
                                 "nonzero first-mode tip deflection")
        std1 = self.P0_reinit_tip / abs(phi_tip)
        return np.diag(np.concatenate([(std1 * np.sqrt(k[0] / k)) ** 2,
                                       np.full(m, (math.sqrt(k[0]) * std1) ** 2),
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
    ee_model_var: float  # sigma_ee_model^2 [m^2], added to the end-effector position covariance
    P0: np.ndarray  # (N, N) initial covariance (the start)
    P0_reinit: np.ndarray  # (N, N) covariance after a re-initialisation


def make_tuning(p: DaeUkfParameters, C_kappa: np.ndarray, stiffness: np.ndarray | None = None,
                phi_tip: float | None = None) -> UkfTuning:
    """The kernel's arrays of ``p`` for the model's gauge rows C_kappa; ``stiffness`` (modal
    stiffnesses) and ``phi_tip`` (first mode's tip deflection) set the re-initialisation
    covariance (:meth:`DaeUkfParameters.reinit_covariance`; None: the start's)."""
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
                     p.used_static_correction, float(p.used_sigma_ee_model**2),
                     np.ascontiguousarray(p.initial_covariance()),
                     np.ascontiguousarray(p.initial_covariance() if stiffness is None
                                          else p.reinit_covariance(stiffness, phi_tip)))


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
    Xf: np.ndarray  # (2N+1, N) propagated; then q_e of the re-mapped sigma points (9) in
    # its first m columns (no field of its own: a larger work tuple slowed the whole step)
    zm: np.ndarray  # (N,) prior mean, then posterior
    zero: np.ndarray  # (N,)
    Pm: np.ndarray  # (N, N) prior covariance, then posterior
    Y: np.ndarray  # (2N+1, nb)
    ym: np.ndarray  # (nb,)
    Pyy: np.ndarray  # (nb, nb) output covariance, then S = Pyy + R
    Pzy: np.ndarray  # (N, nb)
    T2: np.ndarray  # (N, N) transport
    tmpNN: np.ndarray  # (N, N)
    Sa: np.ndarray  # (nb, nb)
    Ka: np.ndarray  # (N, nb)
    nu: np.ndarray  # (nb,) readings of the used gauges, then their (whitened) innovations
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


# --- (4): projection -------------------------------------------------------------------------


@njit
def transport_covariance(P, J_new, J_old, m, T2, w_tmpNN):
    """P <- T2 P T2^T with T2 = blockdiag(J_new^T J_old, J_new^T J_old, I) (in place)."""
    N = P.shape[0]
    for i in range(N):
        for j in range(N):
            T2[i, j] = 1.0 if i == j else 0.0
    matmul_tn_into(J_new, J_old, T2[:m, :m])
    copy_into(T2[:m, :m], T2[m:2 * m, m:2 * m])
    sandwich_into(T2, P, P, w_tmpNN)


@njit(inline="always")  # called once per step: inlined, no call cost
def tangent_projection(x, P, J_prev, c, Ct, Qf, Rc, vf, T2, tmp):
    """(4) at the expansion point x_hat = x: QR of C^T -> [Q_c J_c] into Qf, R_c into Rc
    (Ct, vf: QR work); P carried from the previous basis J_prev into J_c
    (:func:`transport_covariance`, T2 and tmp (N, N) work), and J_prev <- J_c."""
    f = J_prev.shape[0]
    m = J_prev.shape[1]
    tangent_basis_into(x[:f], c, Ct, Qf, Rc, vf)
    Jc = Qf[:, 2:]
    transport_covariance(P, Jc, J_prev, m, T2, tmp)
    copy_into(Jc, J_prev)


@njit
def prepare_projection(xhat, Jc, c, w):
    """Once per step: (J^T M J)^{-1} at the expansion point. Only M[0, 0] of M(q) depends on q
    (through q_e^T M_ww q_e), so at any sigma point J^T M J differs from it by the rank-one
    term (M00 - M00_hat) j0 j0^T, j0 = J[0, :], which Sherman-Morrison handles in O(m^2)."""
    f = Jc.shape[0]
    M = w.M
    mass_matrix_into(xhat[:f], c, M)
    matmul_into(M, Jc, w.MJ)
    matmul_tn_into(Jc, w.MJ, w.A)
    invert_into(w.A, w.Ainv)
    matvec_into(w.Ainv, Jc[0], w.u_sm)
    w.ref[0] = M[0, 0]
    w.ref[1] = inner(Jc[0], w.u_sm)


# --- (8): sigma points and map ---------------------------------------------------------------


@njit
def tangent_point_into(xhat, Jc, z, q, qd):
    """The map (8), (9), (11): q = q_hat + J_c xi, q' = q'_hat + J_c xi' for z = [xi, xi', ...]
    (xhat = [q_hat, q'_hat], 2f)."""
    f = Jc.shape[0]
    m = Jc.shape[1]
    affine_into(xhat[:f], Jc, z[:m], q)
    affine_into(xhat[f:2 * f], Jc, z[m:2 * m], qd)


@njit(inline="always")  # called once per step: inlined, no call cost
def origin_sigma_points(P, b, scale, floor, L, zero, X, active):
    """Origin-centred sigma points Z_{k-1} of P^+_{k-1} in z = [xi, xi'] (the offsets about b)
    into X (zero: the centre, L: Cholesky work), and active: 1 for the rows that move z (the
    centre and those with a nonzero z part; the offset-only rows share the centre's z
    trajectory). Returns 1 if P was repaired."""
    m2 = X.shape[1] - b.shape[0]
    for i in range(m2):
        zero[i] = 0.0
    for i in range(b.shape[0]):
        zero[m2 + i] = b[i]
    repairs = sigma_points_into(zero, P, scale, L, X, floor)
    for i in range(X.shape[0]):
        moves = 1 if i == 0 else 0
        for j in range(m2):
            if X[i, j] != 0.0:
                moves = 1
                break
        active[i] = moves
    return repairs


# --- (6): time update ------------------------------------------------------------------------


@njit
def minimal_rhs_rows(Z, active, xhat, Jc, Qc, Rc, sdd, c, w, OUT):
    """z' of the minimal-coordinate equations (6) at x = x_hat + J~ Z[r] (eq. (8)) for every
    row r with active[r] != 0, into OUT[r]. Needs :func:`prepare_projection` for this step.
    The last row evaluated leaves M, B, f and Q R^{-T} c'' in w.

    Runs per sigma point (and RK4 stage): its loops are written out, because a call of a
    :mod:`~estimator_core.linalg` helper costs about as much as the helper's arithmetic at
    these sizes (measured: +15 % for the whole step at n_e = 6 with helpers here)."""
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


@njit(inline="always")  # called once per step: inlined, no call cost
def time_update(X, Xf, active, xhat, Jc, Qc, Rc, sdd, c, rw, sw, T, integrator, Wm, Wc, Q, zm,
                Pm):
    """(6) over one sample for the sigma points X about x_hat (mapped by (8)), with the drive
    input u = s'' of step k-1: the z part (first 2m columns) of the active rows advanced by
    forward Euler or classical RK4 into Xf (the inactive rows take the centre's z); prior
    mean zm and covariance Pm + Q_k. Needs :func:`prepare_projection` and
    :func:`origin_sigma_points` of this step."""
    m = Jc.shape[1]
    ns = Xf.shape[0]
    copy_into(X, Xf)
    Zf = Xf[:, :2 * m]
    K1 = sw.K1
    minimal_rhs_rows(Xf, active, xhat, Jc, Qc, Rc, sdd, c, rw, K1)
    if integrator == EULER:
        for r in range(ns):
            if active[r]:
                for i in range(2 * m):
                    Xf[r, i] += T * K1[r, i]
    else:
        K2 = sw.K2
        K3 = sw.K3
        K4 = sw.K4
        Zt = sw.Zt
        add_scaled_into(Zf, K1, 0.5 * T, Zt)
        minimal_rhs_rows(Zt, active, xhat, Jc, Qc, Rc, sdd, c, rw, K2)
        add_scaled_into(Zf, K2, 0.5 * T, Zt)
        minimal_rhs_rows(Zt, active, xhat, Jc, Qc, Rc, sdd, c, rw, K3)
        add_scaled_into(Zf, K3, T, Zt)
        minimal_rhs_rows(Zt, active, xhat, Jc, Qc, Rc, sdd, c, rw, K4)
        for r in range(ns):
            if active[r]:
                for i in range(2 * m):
                    Xf[r, i] += T / 6.0 * (K1[r, i] + 2.0 * K2[r, i] + 2.0 * K3[r, i]
                                           + K4[r, i])
    for i in range(1, ns):
        if active[i] == 0:
            for j in range(2 * m):
                Xf[i, j] = Xf[0, j]
    unscented_mean_into(Xf, Wm, zm)
    unscented_cov_into(Xf, zm, Xf, zm, Wc, Pm)
    add_scaled_into(Pm, Q, 1.0, Pm)


# --- (9), (10): re-map and output ------------------------------------------------------------


@njit(inline="always")  # called once per step: inlined, no call cost
def remap_sigma_points(x, Jc, zm, Pm, scale, floor, L, X, QE):
    """New sigma points Z~_k of the prior (zm, Pm) into X (L: Cholesky work) and the map (9)
    to the elastic coordinates the output needs: QE[i] = q_hat_e + (J_c xi_i)_e
    (x = x_hat). Returns 1 if P_k^- was repaired."""
    f = Jc.shape[0]
    m = Jc.shape[1]
    repairs = sigma_points_into(zm, Pm, scale, L, X, floor)
    for i in range(X.shape[0]):  # per sigma point: loops written out (see minimal_rhs_rows)
        for e in range(f - 2):
            qe = x[2 + e]
            for j in range(m):
                qe += Jc[2 + e, j] * X[i, j]
            QE[i, e] = qe
    return repairs


@njit(inline="always")  # called once per step: inlined, no call cost
def output_sigma_points(X, QE, zm, C_out, d, gauge_index, Wm, Wc, R, Y, ym, Pyy, Pzy):
    """Output (10) of the re-mapped sigma points (X, their q_e in QE): the curvature at the
    used gauges, kappa = b + C_kappa q_e + d (d: the left-out modes' quasi-static curvature at
    every gauge), into Y; the predicted output ym, the innovation covariance Pyy + R into Pyy
    and the cross covariance Pzy (zm: the sigma points' mean)."""
    nb = Y.shape[1]
    m2 = X.shape[1] - nb
    ne = QE.shape[1]
    for i in range(X.shape[0]):  # per sigma point: loops written out (see minimal_rhs_rows)
        for gi in range(nb):
            acc = X[i, m2 + gi]
            for e in range(ne):
                acc += C_out[gi, e] * QE[i, e]
            Y[i, gi] = acc + d[gauge_index[gi]]
    unscented_mean_into(Y, Wm, ym)
    unscented_cov_into(Y, ym, Y, ym, Wc, Pyy)
    unscented_cov_into(X, zm, Y, ym, Wc, Pzy)
    add_scaled_into(Pyy, R, 1.0, Pyy)


# --- gated update, (11) ----------------------------------------------------------------------


@njit(inline="always")  # called once per step: inlined, no call cost
def gate_innovations(y, gauge_index, gate, ym, S, yu, acc):
    """Per-gauge innovation gate: the used gauges' readings y[gauge_index] into yu and
    acc[g] = 1.0 where |y_g - ym_g| <= gate sqrt(S_gg) (S: innovation covariance), else 0.0;
    NaN (non-finite) readings are missing. Returns (accepted, gated, missing)."""
    n_acc = 0
    n_gated = 0
    n_missing = 0
    for gi in range(ym.shape[0]):
        yg = y[gauge_index[gi]]
        yu[gi] = yg
        if not np.isfinite(yg):
            acc[gi] = 0.0
            n_missing += 1
            continue
        nu = yg - ym[gi]
        if nu * nu > gate * gate * S[gi, gi]:
            acc[gi] = 0.0
            n_gated += 1
            continue
        acc[gi] = 1.0
        n_acc += 1
    return n_acc, n_gated, n_missing


@njit(inline="always")  # called once per step: inlined, no call cost
def posterior_into(x, Jc, zm, Pm, P, b):
    """Posterior of the step: P <- P+ (Pm symmetrised), b <- the offsets of z+ = zm, and the
    start value (11) x_{k,0} = x_hat + J~ z+ in place of x = x_hat."""
    f = Jc.shape[0]
    symmetrize_into(Pm, P)
    m2 = zm.shape[0] - b.shape[0]
    for i in range(b.shape[0]):
        b[i] = zm[m2 + i]
    tangent_point_into(x, Jc, zm, x[:f], x[f:2 * f])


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
    """One DAE UKF step in place (x = [q, q'] (2f), P (N, N), b (nb,), J_prev (f, m)), Fig. 2:

    1. (4) QR of C^T at x_hat = x, P into the new tangent basis: :func:`tangent_projection`;
       (J_c^T M J_c)^{-1} for (6b): :func:`prepare_projection`; the left-out modes'
       quasi-static curvature for (10): :func:`residual_mode_curvature`.
    2. Origin-centred sigma points Z_{k-1} of (8): :func:`origin_sigma_points`.
    3. Time update (6) through the map (8) (:func:`tangent_point_into`), prior z_k^-,
       P_k^- + Q_k: :func:`time_update`.
    4. New sigma points and the re-map (9): :func:`remap_sigma_points`.
    5. Output (10), predicted output, S = Pyy + R, Pzy: :func:`output_sigma_points`.
    6. Gated update: the per-gauge gate (:func:`gate_innovations`), then the Kalman update
       over the accepted gauges (:func:`~estimator_core.estimation.ukf.kalman_update_into`).
    7. Posterior P+, b+ and the start value (11) in x: :func:`posterior_into`.
    8. Closure (12)-(13) at the drive state of step k, Q_c and R_c of (4) held fixed:
       :func:`~estimator_core.model.dynamics.close_constraints_inplace`.

    The kernels take the arrays they use, not the work tuples: every array a call carries is
    passed as its fields, so handing a kernel the whole UkfWork (60 arrays) costs more than
    the kernel's own arithmetic at n_e = 1.

    sdd_prev: drive acceleration of step k-1 (the input u of the time step; the drive
    velocity enters (6) only through c', which J_c^T Q_c = 0 removes);
    s_k, sd_k: drive position and velocity of step k (closure); y: all gauge readings at k.
    Returns the step's health figures (see :class:`StepHealth`).
    """
    f = J_prev.shape[0]
    rw = w.rw
    tangent_projection(x, P, J_prev, c, w.Ct, w.Qf, w.Rc, w.vf, w.T2, w.tmpNN)  # (4)
    Qc = w.Qf[:, :2]
    Jc = w.Qf[:, 2:]
    Rc = w.Rc
    prepare_projection(x, Jc, c, rw)  # (J^T M J)^{-1} of (6b)
    residual_mode_curvature(x, Jc, Qc, Rc, sdd_prev, c, rw, t.static_correction)  # in (10)
    repairs = origin_sigma_points(P, b, t.scale, t.floor, w.L, w.zero, w.X, w.active)  # (8)
    time_update(w.X, w.Xf, w.active, x, Jc, Qc, Rc, sdd_prev, c, rw, w.sw, t.T, t.integrator,
                t.Wm, t.Wc, t.Q, w.zm, w.Pm)  # (8), (6)
    QE = w.Xf[:, :Jc.shape[1]]  # free once the prior is formed
    repairs += remap_sigma_points(x, Jc, w.zm, w.Pm, t.scale, t.floor, w.L, w.X, QE)  # (9)
    output_sigma_points(w.X, QE, w.zm, t.C_out, rw.d, t.gauge_index, t.Wm, t.Wc, t.R, w.Y,
                        w.ym, w.Pyy, w.Pzy)  # (10)
    n_acc, n_gated, n_missing = gate_innovations(y, t.gauge_index, t.gate, w.ym, w.Pyy, w.nu,
                                                 w.acc)
    nis = np.nan
    if n_acc > 0:
        n_acc, nis = kalman_update_into(w.zm, w.Pm, w.ym, w.nu, w.Pyy, w.Pzy, w.acc, w.Sa, w.L,
                                        w.Ka, w.nu)
    posterior_into(x, Jc, w.zm, w.Pm, P, b)  # (11)
    it, rp, rv, ok = close_constraints_inplace(x[:f], x[f:], s_k, sd_k, Qc, Rc, c,
                                               t.newton_iterations, t.newton_tolerance,
                                               w.r2)  # (12)-(13)
    return rp, rv, it, ok, nis, n_acc, n_gated, n_missing, repairs


@njit
def dae_initialise(x, P, b, J, sdd_prev, s, sd, sdd, c, P0, w, keep_offsets, keep_elastic):
    """Start the DAE UKF in place at the drive state s, s', s'' (2,) each: the rigid angles at
    s, q_e = 0 (kept, with q_e', when ``keep_elastic`` and finite), closed onto (12)-(13) with
    the velocities of s'; P's elastic block P0's (the
    offsets b and their variances kept when ``keep_offsets``, else b = 0 with P0's); J the
    tangent basis there, the left-out modes' correction cleared. Used at the start (at rest,
    P0 = UkfTuning.P0) and to re-initialise in motion from the actuator filters' estimates
    (UkfTuning.P0_reinit). Returns False (state unchanged) where the drives admit no
    assembly."""
    f = J.shape[0]
    m = f - 2
    q = x[:f]
    qd = x[f:]
    a = w.r2
    if not rigid_angles_into(s, c, a):
        return False
    q[0] = a[0]
    q[1] = a[1]
    keep = keep_elastic
    for i in range(2, f):
        if not (np.isfinite(q[i]) and np.isfinite(qd[i])):
            keep = False
    for i in range(f):
        if i < 2 or not keep:
            qd[i] = 0.0
            if i >= 2:
                q[i] = 0.0
    tangent_basis_into(q, c, w.Ct, w.Qf, w.Rc, w.vf)
    close_constraints_inplace(q, qd, s, sd, w.Qf[:, :2], w.Rc, c, 20, 1e-13, w.r2)
    tangent_basis_into(q, c, w.Ct, w.Qf, w.Rc, w.vf)
    for i in range(f):
        for j in range(m):
            J[i, j] = w.Qf[i, 2 + j]
    N = P.shape[0]
    m2 = N - b.shape[0]
    for i in range(N):
        for j in range(N):
            if i < m2 or j < m2 or not keep_offsets:
                P[i, j] = P0[i, j]
    if not keep_offsets:
        for i in range(b.shape[0]):
            b[i] = 0.0
    for d in range(2):
        sdd_prev[d] = sdd[d]
    for g in range(w.rw.d.shape[0]):
        w.rw.d[g] = 0.0
    w.rw.d_tip[0] = 0.0
    return True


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
    # G for the state: rows [p; v] (4), columns z = [xi (m), xi' (m)]:
    # G_z = [[G_q J, 0], [G_vq J, G_q J]]
    Gz = w.Gz
    matmul_into(Gq, Jc_q, Gz[:2, :m])
    matmul_into(Gvq, Jc_q, Gz[2:, :m])
    copy_into(Gz[:2, :m], Gz[2:, m:])
    for r in range(2):
        for j in range(m):
            Gz[r, m + j] = 0.0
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
