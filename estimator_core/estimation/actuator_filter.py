"""Actuator filters, eqs. (14)-(15): one UKF per drive on Singer's acceleration model.

State [s, s', s''] of each drive; s'' is a first-order Markov process with time constant 1/alpha
(Singer 1970), alpha = 10/7 s^-1 as in the paper. The transition (14) is used as printed; the
process noise Q is Singer's discrete-time covariance, computed exactly by Van Loan's matrix
exponential (Singer's closed form loses all digits to cancellation at alpha T = 3.6e-4).
Measurement (15): the encoder position with its noise (white noise and quantisation).

The outputs s, s', s'' and their covariance are the DAE UKF's rheonomic inputs (s, s') and its
input u = s''. The filters never see the drive commands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.linalg as sla

from estimator_core._jit import njit
from estimator_core.estimation.ukf import (
    kalman_update_into,
    merwe_weights,
    sigma_points_into,
    unscented_cov_into,
    unscented_mean_into,
)
from estimator_core.params import ParameterError
from estimator_core.tunables import check


@dataclass(frozen=True)
class ActuatorFilterParameters:
    """Singer-model UKF of one drive (SI units)."""

    alpha: float = 10.0 / 7.0  # 1/s, inverse manoeuvre time constant (paper)
    sigma_m: float = 2.0  # m/s^2, manoeuvre (acceleration) standard deviation
    sigma_encoder: float = math.sqrt(1e-12 + 1e-12 / 12.0)  # m: 1 um noise + 1 um quantisation
    T: float = 0.25e-3  # s
    sigma_alpha: float = 1.0  # Merwe scaled sigma points
    sigma_beta: float = 2.0
    sigma_kappa: float = 0.0
    P0_position: float = 1e-6  # m, initial standard deviations
    P0_velocity: float = 1e-3  # m/s
    P0_acceleration: float = 1e-1  # m/s^2

    def __post_init__(self) -> None:
        object.__setattr__(self, "sigma_m", check("sigma_m", self.sigma_m,
                                                  where="ActuatorFilterParameters."))
        for name in ("alpha", "sigma_encoder", "T", "P0_position", "P0_velocity",
                     "P0_acceleration"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"ActuatorFilterParameters.{name} must be finite and > 0, "
                                     f"got {v!r}")
        merwe_weights(3, self.sigma_alpha, self.sigma_beta, self.sigma_kappa)

    def transition(self) -> np.ndarray:
        """F of eq. (14)."""
        a, T = self.alpha, self.T
        e = math.exp(-a * T)
        return np.array([
            [1.0, T, (a * T + math.expm1(-a * T)) / a**2],
            [0.0, 1.0, -math.expm1(-a * T) / a],
            [0.0, 0.0, e],
        ])

    def process_noise(self) -> np.ndarray:
        """Singer's Q: int_0^T e^{A t} G (2 alpha sigma_m^2) G^T e^{A^T t} dt (Van Loan)."""
        A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -self.alpha]])
        GqG = np.zeros((3, 3))
        GqG[2, 2] = 2.0 * self.alpha * self.sigma_m**2
        M = np.zeros((6, 6))
        M[:3, :3] = -A
        M[:3, 3:] = GqG
        M[3:, 3:] = A.T
        E = sla.expm(M * self.T)
        F = E[3:, 3:].T
        Q = F @ E[:3, 3:]
        return 0.5 * (Q + Q.T)

    def initial_covariance(self) -> np.ndarray:
        return np.diag([self.P0_position**2, self.P0_velocity**2, self.P0_acceleration**2])


class ActuatorFilterModel(NamedTuple):
    """Arrays of the two filters for the kernel."""

    F: np.ndarray  # (3, 3)
    Q: np.ndarray  # (3, 3)
    R: float
    Wm: np.ndarray  # (7,)
    Wc: np.ndarray
    scale: float


class ActuatorWork(NamedTuple):
    X: np.ndarray  # (7, 3) sigma points
    Xf: np.ndarray  # (7, 3) propagated
    L: np.ndarray  # (3, 3)
    xm: np.ndarray  # (3,)
    Pm: np.ndarray  # (3, 3)
    Y: np.ndarray  # (7, 1)
    ym: np.ndarray  # (1,)
    Pxy: np.ndarray  # (3, 1)
    Pyy: np.ndarray  # (1, 1)


def actuator_model(p: ActuatorFilterParameters) -> ActuatorFilterModel:
    w = merwe_weights(3, p.sigma_alpha, p.sigma_beta, p.sigma_kappa)
    return ActuatorFilterModel(np.ascontiguousarray(p.transition()),
                               np.ascontiguousarray(p.process_noise()), float(p.sigma_encoder**2),
                               w.Wm, w.Wc, w.scale)


@njit
def make_actuator_work():
    return ActuatorWork(np.zeros((7, 3)), np.zeros((7, 3)), np.zeros((3, 3)), np.zeros(3),
                        np.zeros((3, 3)), np.zeros((7, 1)), np.zeros(1), np.zeros((3, 1)),
                        np.zeros((1, 1)))


@njit
def singer_ukf_step(x, P, y, m, w, gate, run, jump_n):
    """One UKF step (predict with (14), update with (15)) of one drive, in place.

    x (3,), P (3, 3); y the encoder reading (NaN: no update). A reading with |innovation| >
    gate sqrt(S) is rejected (gate 0: no gate); ``run`` rejections came before it in a row,
    and the ``jump_n``-th in a row is taken instead, with the innovation squared added to the
    position variance (and (nu / (jump_n T))^2 to the velocity's): the drive filter re-acquires
    after an encoder jump (see :mod:`estimator_core.estimation.fault_detection`). Returns
    (updated, repairs, gated, jumped).
    The update is the one shared with the DAE UKF (:func:`kalman_update_into`); the 3 x 3
    products are written out with their sizes, which lets the compiler unroll them (the
    generic :mod:`~estimator_core.linalg` helpers cost a third of this step here).
    """
    m_F = m.F
    m_Q = m.Q
    w_X = w.X
    w_Xf = w.Xf
    w_Y = w.Y
    w_xm = w.xm
    w_Pm = w.Pm
    w_ym = w.ym
    w_Pyy = w.Pyy
    # (14) for every sigma point, X_f = X F^T; prior mean and covariance + Q
    repairs = sigma_points_into(x, P, m.scale, w.L, w_X, 1e-30)
    for i in range(7):
        for a in range(3):
            acc = 0.0
            for b in range(3):
                acc += m_F[a, b] * w_X[i, b]
            w_Xf[i, a] = acc
    unscented_mean_into(w_Xf, m.Wm, w_xm)
    unscented_cov_into(w_Xf, w_xm, w_Xf, w_xm, m.Wc, w_Pm)
    for a in range(3):
        for b in range(3):
            w_Pm[a, b] += m_Q[a, b]
    # new sigma points from the prior (as filterpy and the paper do); output (15): Y = s
    repairs += sigma_points_into(w_xm, w_Pm, m.scale, w.L, w_X, 1e-30)
    for i in range(7):
        w_Y[i, 0] = w_X[i, 0]
    unscented_mean_into(w_Y, m.Wm, w_ym)
    unscented_cov_into(w_Y, w_ym, w_Y, w_ym, m.Wc, w_Pyy)
    w_Pyy[0, 0] += m.R  # S = Pyy + R
    unscented_cov_into(w_X, w_xm, w_Y, w_ym, m.Wc, w.Pxy)
    # the update of the prior (a NaN reading is not accepted: the prior stays)
    for a in range(3):
        x[a] = w_xm[a]
        for b in range(3):
            P[a, b] = w_Pm[a, b]
    # work of the update from arrays free by now (no new fields: a larger ActuatorWork made
    # the whole estimator step 40 % slower, see kalman_update_into): the reading and its
    # innovation in Y[0], the gating decision in Y[1], S_a in Pyy, G in Pxy, L in L
    y_arr = w_Y[0]
    accept = w_Y[1]
    y_arr[0] = y
    finite = np.isfinite(y)
    gated = False
    jumped = False
    if finite and gate > 0.0:
        nu = y - w_ym[0]
        if nu * nu > gate * gate * w_Pyy[0, 0]:
            gated = True
            if run + 1 >= jump_n:  # re-acquire: the prior widened to take the new level
                gated = False
                jumped = True
                d2 = nu * nu
                vT = nu / (jump_n * m_F[0, 1])
                P[0, 0] += d2
                P[1, 1] += vT * vT
                w_Pyy[0, 0] += d2
                w.Pxy[0, 0] += d2
    accept[0] = 1.0 if finite and not gated else 0.0
    used, _ = kalman_update_into(x, P, w_ym, y_arr, w_Pyy, w.Pxy, accept, w_Pyy, w.L, w.Pxy,
                                 y_arr)
    return used > 0, repairs, gated, jumped


@njit
def actuator_filters_step(x, P, y, m, w, gate, run0, run1, jump_n):
    """Both drives: x (2, 3), P (2, 3, 3), y (2,) encoder readings; gate, jump_n and each
    drive's rejections in a row (run0, run1) as in :func:`singer_ukf_step` (the runs are the
    caller's to keep). Returns (skipped: readings missing, repairs, bits): bit d set where drive
    d's reading was gated, bit 2 + d where drive d re-acquired."""
    skipped = 0
    repairs = 0
    bits = 0
    for d in range(2):
        ok, r, g, j = singer_ukf_step(x[d], P[d], y[d], m, w, gate, run0 if d == 0 else run1,
                                      jump_n)
        if g:
            bits |= 1 << d
        if j:
            bits |= 1 << (2 + d)
        repairs += r
        if not ok and not g:  # missing (a gated reading is counted by the caller)
            skipped += 1
    return skipped, repairs, bits


class ActuatorFilters:
    """Block: encoder positions in, drive estimates (s, s', s'') and covariances out."""

    def __init__(self, params: ActuatorFilterParameters | None = None):
        self.params = params or ActuatorFilterParameters()
        self.model = actuator_model(self.params)
        self._work = make_actuator_work()
        self.x = np.zeros((2, 3))
        self.P = np.zeros((2, 3, 3))
        self.skipped = 0
        self.repairs = 0

    def reset(self, s0: np.ndarray) -> None:
        """At rest at measured positions s0."""
        self.x = np.zeros((2, 3))
        self.x[:, 0] = np.asarray(s0, dtype=float).reshape(2)
        self.P = np.repeat(self.params.initial_covariance()[None], 2, axis=0)
        self.skipped = 0
        self.repairs = 0

    def step(self, s_meas: np.ndarray) -> np.ndarray:
        """Filter one encoder sample (2,); returns the estimates (2, 3)."""
        y = np.asarray(s_meas, dtype=float).reshape(2)
        skipped, repairs, _ = actuator_filters_step(self.x, self.P, y, self.model, self._work,
                                                    0.0, 0.0, 0.0, 1)
        self.skipped += skipped
        self.repairs += repairs
        return self.x.copy()
