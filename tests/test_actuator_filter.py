"""Actuator filters (14)-(15) against filterpy's UKF and KF and scipy's discretisation."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from filterpy.kalman import KalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter
from scipy.integrate import quad_vec

from estimator_core.estimation.actuator_filter import (
    ActuatorFilterParameters,
    ActuatorFilters,
    actuator_model,
    make_actuator_work,
    singer_ukf_step,
)
from estimator_core.estimation.ukf import merwe_weights
from estimator_core.params import ParameterError

P = ActuatorFilterParameters()


def test_transition_is_the_exponential_of_the_singer_model():
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -P.alpha]])
    np.testing.assert_allclose(P.transition(), sla.expm(A * P.T), rtol=1e-12, atol=1e-18)


def test_process_noise_matches_quadrature_of_singer_covariance():
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -P.alpha]])
    q = 2 * P.alpha * P.sigma_m**2

    def integrand(t):
        E = sla.expm(A * t)
        return q * np.outer(E[:, 2], E[:, 2])

    Q_ref, _ = quad_vec(integrand, 0.0, P.T, epsabs=0, epsrel=1e-13)
    Q = P.process_noise()
    scale = np.sqrt(np.outer(np.diag(Q_ref), np.diag(Q_ref)))
    assert np.max(np.abs(Q - Q_ref) / scale) < 1e-9
    # leading-order Singer terms for alpha T << 1: q T^5/20, q T^3/3, q T
    assert Q[0, 0] == pytest.approx(q * P.T**5 / 20, rel=1e-3)
    assert Q[2, 2] == pytest.approx(q * P.T, rel=1e-3)


def test_weights_are_filterpys():
    for n, a, b, k in [(3, 1.0, 2.0, 0.0), (5, 0.5, 2.0, -2.0), (2, 1e-3, 2.0, 1.0)]:
        fp = MerweScaledSigmaPoints(n, alpha=a, beta=b, kappa=k)
        w = merwe_weights(n, a, b, k)
        np.testing.assert_allclose(w.Wm, fp.Wm, rtol=1e-14)
        np.testing.assert_allclose(w.Wc, fp.Wc, rtol=1e-14)
    with pytest.raises(ParameterError, match="alpha"):
        merwe_weights(3, 0.0, 2.0, 0.0)


def _drive_measurements(n, rng):
    t = np.arange(n) * P.T
    s = 0.05 * np.sin(2 * np.pi * 1.3 * t) + 0.02 * t
    return s + 1e-6 * rng.standard_normal(n)


def test_ukf_equals_filterpy_ukf_and_kf_after_1000_steps():
    F, Q, R = P.transition(), P.process_noise(), P.sigma_encoder**2
    x0 = np.array([0.01, 0.0, 0.0])
    P0 = P.initial_covariance()
    ys = _drive_measurements(1000, np.random.default_rng(3))

    ukf = UnscentedKalmanFilter(3, 1, P.T, hx=lambda x: x[:1], fx=lambda x, dt: F @ x,
                                points=MerweScaledSigmaPoints(3, P.sigma_alpha, P.sigma_beta,
                                                              P.sigma_kappa))
    ukf.x, ukf.P, ukf.Q, ukf.R = x0.copy(), P0.copy(), Q, np.array([[R]])
    kf = KalmanFilter(3, 1)
    kf.x, kf.P, kf.F, kf.Q = x0.copy()[:, None], P0.copy(), F, Q
    kf.H, kf.R = np.array([[1.0, 0.0, 0.0]]), np.array([[R]])
    m = actuator_model(P)
    w = make_actuator_work()
    x, Pm = x0.copy(), P0.copy()
    for y in ys:
        ukf.predict()
        ukf.update(np.array([y]))
        kf.predict()
        kf.update(np.array([[y]]))
        singer_ukf_step(x, Pm, y, m, w, 0.0, 0.0, 1)  # no gate: the textbook filter
    for ref_x, ref_P in ((ukf.x, ukf.P), (kf.x[:, 0], kf.P)):
        sd = np.sqrt(np.diag(ref_P))
        assert np.all(np.abs(x - ref_x) <= 1e-9 * sd)
        assert np.all(np.abs(Pm - ref_P) <= 1e-9 * np.outer(sd, sd))


def test_missing_encoder_sample_skips_the_update():
    f = ActuatorFilters()
    f.reset([0.0, -0.1])
    f.step([0.0, -0.1])
    P_before = f.P.copy()
    f.step([np.nan, -0.1])
    assert f.skipped == 1
    assert f.P[0, 0, 0] > P_before[0, 0, 0]  # prediction only: uncertainty grows
    assert f.P[1, 0, 0] < f.P[0, 0, 0]


def test_tracks_a_drive_motion():
    rng = np.random.default_rng(0)
    t = np.arange(8000) * P.T
    s = 0.1 * np.sin(2 * np.pi * 1.0 * t)
    sdd = -0.1 * (2 * np.pi) ** 2 * np.sin(2 * np.pi * t)
    f = ActuatorFilters()
    f.reset([0.0, 0.0])
    est = np.array([f.step(np.array([v, v]) + 1e-6 * rng.standard_normal(2))[0]
                    for v in np.round(s / 1e-6) * 1e-6])
    late = slice(4000, None)
    assert np.sqrt(np.mean((est[late, 0] - s[late]) ** 2)) < 2e-6
    rms = np.sqrt(np.mean((est[late, 2] - sdd[late]) ** 2))
    assert rms < 0.25 * np.sqrt(np.mean(sdd[late] ** 2))
