"""The estimator's numerical kernels one by one, against independent numpy / scipy / filterpy
computations: the small dense products of ``estimator_core.linalg``, the Kalman update shared by
the actuator filters and the DAE UKF (``kalman_update_into``), and the DAE UKF's equation
groups (projection (4), map (8)/(9)/(11), output (10), innovation gate, closure (12)-(13))."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator_core import linalg
from estimator_core.estimation.dae_ukf import (
    DaeUkfParameters,
    gate_innovations,
    make_tuning,
    make_work,
    output_sigma_points,
    posterior_into,
    tangent_point_into,
    tangent_projection,
)
from estimator_core.estimation.ukf import (
    kalman_update_into,
    merwe_weights,
    sigma_points_into,
    unscented_cov_into,
    unscented_mean_into,
)
from estimator_core.model.dynamics import (
    close_constraints_inplace,
    constraint_jacobian,
    constraint_velocity_residual,
    constraints,
    tangent_basis,
)
from estimator_core.model.modes import modal_basis
from estimator_core.params import RigParameters

RIG = RigParameters()
BASES = {("pinned", 2): modal_basis(RIG, "pinned", 2),
         ("clamped", 3): modal_basis(RIG, "clamped", 3)}

dims = st.integers(1, 7)
seeds = st.integers(0, 2**32 - 1)


def _spd(rng, n, scale=1.0):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T + 0.1 * np.eye(n))


# --- linalg ----------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(n=dims, k=dims, p=dims, seed=seeds)
def test_products_equal_numpy(n, k, p, seed):
    rng = np.random.default_rng(seed)
    A, B, Bt, At = (rng.standard_normal(s) for s in ((n, k), (k, p), (p, k), (k, n)))
    out = np.full((n, p), np.nan)
    linalg.matmul_into(A, B, out)
    np.testing.assert_allclose(out, A @ B, rtol=1e-12, atol=1e-12)
    out = np.full((n, p), np.nan)
    linalg.matmul_t_into(A, Bt, out)
    np.testing.assert_allclose(out, A @ Bt.T, rtol=1e-12, atol=1e-12)
    out = np.full((n, p), np.nan)
    linalg.matmul_tn_into(At, B, out)
    np.testing.assert_allclose(out, At.T @ B, rtol=1e-12, atol=1e-12)
    x, z = rng.standard_normal(k), rng.standard_normal(n)
    v = np.full(n, np.nan)
    linalg.matvec_into(A, x, v)
    np.testing.assert_allclose(v, A @ x, rtol=1e-12, atol=1e-12)
    v = np.full(n, np.nan)
    linalg.affine_into(z, A, x, v)
    np.testing.assert_allclose(v, z + A @ x, rtol=1e-12, atol=1e-12)
    z0 = z.copy()
    linalg.affine_into(z, A, x, z)  # in place on the start vector
    np.testing.assert_allclose(z, z0 + A @ x, rtol=1e-12, atol=1e-12)
    assert linalg.inner(x, 2.0 * x) == pytest.approx(2.0 * float(x @ x), rel=1e-12)


@settings(max_examples=60, deadline=None)
@given(n=dims, k=dims, seed=seeds, s=st.floats(-3.0, 3.0))
def test_sandwich_add_symmetrize_copy_equal_numpy(n, k, seed, s):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, k))
    P = rng.standard_normal((k, k))
    out, tmp = np.full((n, n), np.nan), np.full((n, k), np.nan)
    linalg.sandwich_into(A, P, out, tmp)
    np.testing.assert_allclose(out, A @ P @ A.T, rtol=1e-11, atol=1e-11)
    T = rng.standard_normal((k, k))  # out = P itself (square A), as transport_covariance does
    P2 = P.copy()
    linalg.sandwich_into(T, P2, P2, np.empty((k, k)))
    np.testing.assert_allclose(P2, T @ P @ T.T, rtol=1e-11, atol=1e-11)
    B = rng.standard_normal((n, k))
    out = np.full((n, k), np.nan)
    linalg.add_scaled_into(A, B, s, out)
    np.testing.assert_allclose(out, A + s * B, rtol=1e-12, atol=1e-12)
    A2 = A.copy()
    linalg.add_scaled_into(A2, B, s, A2)
    np.testing.assert_array_equal(A2, out)
    S = np.full((k, k), np.nan)
    linalg.symmetrize_into(P, S)
    np.testing.assert_allclose(S, 0.5 * (P + P.T), rtol=1e-15, atol=0)
    C = np.full((n, k), np.nan)
    linalg.copy_into(A, C)
    np.testing.assert_array_equal(C, A)
    # strided views (the kernels pass blocks of larger arrays)
    big = np.zeros((n + 2, 2 * k + 1))
    linalg.matmul_into(A, P, big[1:n + 1, k:2 * k])
    np.testing.assert_allclose(big[1:n + 1, k:2 * k], A @ P, rtol=1e-12, atol=1e-12)
    assert not big[0].any() and not big[:, :k].any() and not big[:, 2 * k:].any()


# --- the shared Kalman update ------------------------------------------------------------------


def _kalman_work(n, ny):
    return np.zeros((ny, ny)), np.zeros((ny, ny)), np.zeros((n, ny)), np.zeros(ny)


@settings(max_examples=60, deadline=None)
@given(n=dims, ny=st.integers(1, 4), seed=seeds, data=st.data())
def test_kalman_update_equals_the_textbook_linear_update(n, ny, seed, data):
    """Linear model y = H x + v: Pxy = P H^T, S = H P H^T + R. Over the accepted rows the
    update must be the textbook K = P H_a^T S_a^{-1}, x+ = x + K (y_a - H_a x),
    P+ = (I - K H_a) P, NIS = nu^T S_a^{-1} nu; rejected rows leave no trace (their readings
    may be NaN)."""
    rng = np.random.default_rng(seed)
    accept = np.array(data.draw(st.lists(st.booleans(), min_size=ny, max_size=ny)), float)
    x0 = rng.standard_normal(n)
    P0 = _spd(rng, n)
    H = rng.standard_normal((ny, n))
    R = _spd(rng, ny, 0.3)
    y = H @ x0 + rng.standard_normal(ny)
    y[accept == 0.0] = np.nan
    S = H @ P0 @ H.T + R
    Pxy = P0 @ H.T
    x, P = x0.copy(), P0.copy()
    used, nis = kalman_update_into(x, P, H @ x0, y, S, Pxy, accept, *_kalman_work(n, ny))
    a = accept != 0.0
    assert used == a.sum()
    if not a.any():
        assert np.isnan(nis)
        np.testing.assert_array_equal(x, x0)
        np.testing.assert_array_equal(P, P0)
        return
    Ha, Ra = H[a], R[np.ix_(a, a)]
    Sa = Ha @ P0 @ Ha.T + Ra
    K = P0 @ Ha.T @ np.linalg.inv(Sa)
    nu = y[a] - Ha @ x0
    np.testing.assert_allclose(x, x0 + K @ nu, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(P, (np.eye(n) - K @ Ha) @ P0, rtol=1e-9, atol=1e-10)
    assert nis == pytest.approx(float(nu @ np.linalg.solve(Sa, nu)), rel=1e-9)


def test_kalman_update_rejects_a_non_positive_definite_innovation_covariance():
    rng = np.random.default_rng(1)
    x0, P0 = rng.standard_normal(3), _spd(rng, 3)
    x, P = x0.copy(), P0.copy()
    S = np.array([[1.0, 2.0], [2.0, 1.0]])  # indefinite
    used, nis = kalman_update_into(x, P, np.zeros(2), np.ones(2), S, rng.standard_normal((3, 2)),
                                   np.ones(2), *_kalman_work(3, 2))
    assert used == 0 and np.isnan(nis)
    np.testing.assert_array_equal(x, x0)
    np.testing.assert_array_equal(P, P0)


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 5), ny=st.integers(1, 3), seed=seeds)
def test_kalman_update_on_unscented_moments_equals_filterpy_ukf_update(n, ny, seed):
    """The UKF measurement update as filterpy does it (UnscentedKalmanFilter.update after the
    prior's sigma points), here with a linear output so both see the same moments."""
    rng = np.random.default_rng(seed)
    x0, P0 = rng.standard_normal(n), _spd(rng, n)
    H = rng.standard_normal((ny, n))
    R = _spd(rng, ny, 0.2)
    z = H @ x0 + rng.standard_normal(ny)
    alpha, beta, kappa = 0.5, 2.0, 3.0 - n
    points = MerweScaledSigmaPoints(n, alpha, beta, kappa)
    ukf = UnscentedKalmanFilter(n, ny, 1.0, hx=lambda s: H @ s, fx=lambda s, dt: s,
                                points=points)
    ukf.x, ukf.P, ukf.R = x0.copy(), P0.copy(), R
    ukf.sigmas_f = points.sigma_points(x0, P0)
    ukf.update(z)

    w = merwe_weights(n, alpha, beta, kappa)
    X = np.empty((2 * n + 1, n))
    sigma_points_into(x0, P0.copy(), w.scale, np.empty((n, n)), X, 1e-30)
    np.testing.assert_allclose(X, ukf.sigmas_f, rtol=1e-12, atol=1e-12)
    xm, Y, ym = np.empty(n), X @ H.T, np.empty(ny)
    unscented_mean_into(X, w.Wm, xm)
    unscented_mean_into(Y, w.Wm, ym)
    Pyy, Pxy = np.empty((ny, ny)), np.empty((n, ny))
    unscented_cov_into(Y, ym, Y, ym, w.Wc, Pyy)
    unscented_cov_into(X, xm, Y, ym, w.Wc, Pxy)
    x, P = x0.copy(), P0.copy()  # filterpy's update starts from ukf.x, P (= these moments)
    used, _ = kalman_update_into(x, P, ym, z, Pyy + R, Pxy, np.ones(ny), *_kalman_work(n, ny))
    assert used == ny
    np.testing.assert_allclose(x, ukf.x, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(P, ukf.P, rtol=1e-9, atol=1e-10)


# --- DAE UKF equation groups -------------------------------------------------------------------


def _state(basis, rng, s=(0.02, -0.1)):
    """A configuration near rest on the constraints at drive positions s, with q' on (5a)."""
    from estimator_core.estimation.estimator import rest_configuration

    q, _ = rest_configuration(RIG, basis.constants, np.asarray(s, float))
    q = q.copy()
    q[2:] += 1e-3 * rng.standard_normal(q.size - 2)
    qd = rng.standard_normal(q.size) * 0.1
    return q, qd


@pytest.mark.parametrize("key", list(BASES))
def test_tangent_projection_is_the_qr_of_the_constraint_jacobian(key):
    """(4): [Q_c J_c] orthogonal, Q_c R_c = C^T, C J_c = 0; P carried into the new basis by
    T = J_new^T J_old (identity when the basis does not change); J_prev takes J_c."""
    basis = BASES[key]
    c = basis.constants
    m = basis.n_modes
    f, nb = m + 2, 3
    rng = np.random.default_rng(4)
    q, qd = _state(basis, rng)
    w = make_work(f, nb, 3)
    x = np.concatenate([q, qd])
    J_old = tangent_basis(q + 0.01 * rng.standard_normal(f), c)[1]
    J_prev = J_old.copy()
    N = 2 * m + nb
    P0 = _spd(rng, N)
    P = P0.copy()
    tangent_projection(x, P, J_prev, c, w.Ct, w.Qf, w.Rc, w.vf, w.T2, w.tmpNN)
    Q, Rc = w.Qf, w.Rc
    C = constraint_jacobian(q, c)
    np.testing.assert_allclose(Q.T @ Q, np.eye(f), atol=1e-13)
    np.testing.assert_allclose(Q[:, :2] @ Rc, C.T, atol=1e-13)
    assert Rc[1, 0] == 0.0
    np.testing.assert_allclose(C @ Q[:, 2:], 0.0, atol=1e-13)
    np.testing.assert_array_equal(J_prev, Q[:, 2:])
    T = J_prev.T @ J_old
    T2 = np.eye(N)
    T2[:m, :m] = T
    T2[m:2 * m, m:2 * m] = T
    np.testing.assert_allclose(P, T2 @ P0 @ T2.T, rtol=1e-12, atol=1e-13)
    P = P0.copy()
    tangent_projection(x, P, J_prev, c, w.Ct, w.Qf, w.Rc, w.vf, w.T2, w.tmpNN)  # same point
    np.testing.assert_allclose(P, P0, rtol=1e-12, atol=1e-13)


def test_tangent_point_and_posterior_map():
    """(8)/(11): q = q_hat + J xi, q' = q'_hat + J xi'; the posterior symmetrises P and takes
    the offsets from z+."""
    rng = np.random.default_rng(2)
    f, m, nb = 5, 3, 2
    N = 2 * m + nb
    xhat = rng.standard_normal(2 * f)
    Jc = rng.standard_normal((f, m))
    z = rng.standard_normal(N)
    q, qd = np.empty(f), np.empty(f)
    tangent_point_into(xhat, Jc, z, q, qd)
    np.testing.assert_allclose(q, xhat[:f] + Jc @ z[:m], rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(qd, xhat[f:] + Jc @ z[m:2 * m], rtol=1e-13, atol=1e-14)
    Pm = rng.standard_normal((N, N))
    P, b, x = np.empty((N, N)), np.empty(nb), xhat.copy()
    posterior_into(x, Jc, z, Pm, P, b)
    np.testing.assert_allclose(P, 0.5 * (Pm + Pm.T), rtol=1e-15)
    np.testing.assert_array_equal(b, z[2 * m:])
    np.testing.assert_array_equal(x, np.concatenate([q, qd]))  # (11) in place of x_hat


def _tuning(n_modes, **kw):
    p = DaeUkfParameters(n_modes=n_modes, **kw)
    basis = BASES[("pinned", 2)] if n_modes == 2 else modal_basis(RIG, "pinned", n_modes)
    return p, make_tuning(p, basis.constants.C_kappa), basis


def test_output_of_the_remapped_sigma_points():
    """(10): Y_i = b_i + C_kappa q_e,i + d at the used gauges; ym, Pyy + R and Pzy are the
    weighted moments."""
    p, t, basis = _tuning(2, static_correction=True, gauges=(2, 0))  # index map matters
    m, nb = 2, len(p.used_gauges)
    N = 2 * m + nb
    ns = 2 * N + 1
    rng = np.random.default_rng(7)
    w = make_work(m + 2, nb, 3)
    w.X[:] = rng.standard_normal((ns, N))
    QE = rng.standard_normal((ns, m))
    w.rw.d[:] = rng.standard_normal(3)
    zm = np.asarray(t.Wm) @ w.X
    w.zm[:] = zm
    output_sigma_points(w.X, QE, w.zm, t.C_out, w.rw.d, t.gauge_index, t.Wm, t.Wc, t.R, w.Y,
                        w.ym, w.Pyy, w.Pzy)
    Y = w.X[:, 2 * m:] + QE @ np.asarray(t.C_out).T + w.rw.d[np.asarray(t.gauge_index)]
    np.testing.assert_allclose(w.Y, Y, rtol=1e-13, atol=1e-14)
    ym = np.asarray(t.Wm) @ Y
    np.testing.assert_allclose(w.ym, ym, rtol=1e-12, atol=1e-14)
    Wc = np.asarray(t.Wc)
    np.testing.assert_allclose(w.Pyy, (Y - ym).T @ (Wc[:, None] * (Y - ym)) + t.R,
                               rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(w.Pzy, (w.X - zm).T @ (Wc[:, None] * (Y - ym)),
                               rtol=1e-11, atol=1e-13)


def test_gate_rejects_readings_beyond_the_gate_and_counts_missing_ones():
    p, t, _ = _tuning(2, gate=5.0)
    nb = len(p.used_gauges)
    assert nb == 3
    w = make_work(4, nb, 3)
    w.ym[:] = [0.1, 0.2, 0.3]
    S = np.diag([1e-6, 4e-6, 9e-6])
    w.Pyy[:] = S
    sd = np.sqrt(np.diag(S))
    y = np.array([0.1 + 4.9 * sd[0], 0.2 - 5.1 * sd[1], np.nan])  # in, out, missing
    y_all = np.full(5, 99.0)
    y_all[np.asarray(t.gauge_index)] = y
    gi = np.asarray(t.gauge_index)
    assert gate_innovations(y_all, gi, t.gate, w.ym, w.Pyy, w.nu, w.acc) == (1, 1, 1)
    np.testing.assert_array_equal(w.acc, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(w.nu[:2], y[:2])
    # the update then uses the accepted gauge only: a scalar Kalman update on gauge 0
    N = 4 + nb
    rng = np.random.default_rng(3)
    Pm0 = _spd(rng, N, 1e-6)
    zm0 = rng.standard_normal(N) * 1e-3
    Pzy = rng.standard_normal((N, nb)) * 1e-7
    zm, Pm = zm0.copy(), Pm0.copy()
    n_acc, nis = kalman_update_into(zm, Pm, w.ym, w.nu, w.Pyy, Pzy, w.acc, w.Sa, w.L, w.Ka,
                                    w.nu)  # as the DAE step calls it: e in place of y
    assert n_acc == 1
    K = Pzy[:, 0] / S[0, 0]
    np.testing.assert_allclose(zm, zm0 + K * (y[0] - 0.1), rtol=1e-10, atol=1e-16)
    np.testing.assert_allclose(Pm, Pm0 - np.outer(K, K) * S[0, 0], rtol=1e-10, atol=1e-20)
    assert nis == pytest.approx(4.9**2, rel=1e-9)
    y_all[gi] = np.nan  # nothing to update with
    assert gate_innovations(y_all, gi, t.gate, w.ym, w.Pyy, w.nu, w.acc) == (0, 0, 3)
    assert not w.acc.any()


@pytest.mark.parametrize("key", list(BASES))
def test_closure_lands_where_scipy_solves_the_constraints(key):
    """(11) then (12)-(13) from a start value off the constraints, along Q_c of the expansion
    point:
    the point q0 + Q_c eta with c(q, s) = 0 (scipy's root finder) and the velocity
    q'0 + Q_c eta' with C(q) q' + c' = 0 (a linear solve)."""
    basis = BASES[key]
    c = basis.constants
    m = basis.n_modes
    f, nb = m + 2, 3
    rng = np.random.default_rng(11)
    q_hat, qd_hat = _state(basis, rng)
    _, t, _ = _tuning(2)
    t = t._replace(newton_iterations=20, newton_tolerance=1e-13)
    w = make_work(f, nb, 3)
    x = np.concatenate([q_hat, qd_hat])
    J_prev = tangent_basis(q_hat, c)[1]
    tangent_projection(x, np.eye(2 * m + nb), J_prev, c, w.Ct, w.Qf, w.Rc, w.vf, w.T2, w.tmpNN)
    Qc = w.Qf[:, :2].copy()
    s, sd = np.array([0.0205, -0.0998]), np.array([0.3, -0.2])
    # the start value (11) off the constraints: z+ moves q along J_c, plus a normal error
    z = np.concatenate([1e-3 * rng.standard_normal(m), 0.05 * rng.standard_normal(m),
                        np.zeros(nb)])
    posterior_into(x, w.Qf[:, 2:], z, np.eye(2 * m + nb), np.empty((2 * m + nb,) * 2),
                   np.empty(nb))
    x[:f] += 2e-4 * rng.standard_normal(f)
    x[f:] += 0.05 * rng.standard_normal(f)
    q0, qd0 = x[:f].copy(), x[f:].copy()
    it, rp, rv, ok = close_constraints_inplace(x[:f], x[f:], s, sd, w.Qf[:, :2], w.Rc, c,
                                               t.newton_iterations, t.newton_tolerance, w.r2)
    assert ok and 1 <= it <= 20 and max(rp, rv) <= 1e-13
    sol = scipy.optimize.root(lambda eta: constraints(q0 + Qc @ eta, s, c), np.zeros(2),
                              tol=1e-15)
    # scipy's own root: its residual, not its status (scipy 1.17's hybr reports "not making
    # good progress" at tol=1e-15 after it has reached ~1e-17 on one basis)
    assert np.max(np.abs(sol.fun)) <= 1e-14, sol
    q_ref = q0 + Qc @ sol.x
    np.testing.assert_allclose(x[:f], q_ref, rtol=0, atol=1e-12)
    C = constraint_jacobian(q_ref, c)
    crate = np.array([sd[0] - sd[1], 0.0])
    eta_d = np.linalg.solve(C @ Qc, -(C @ qd0 + crate))
    np.testing.assert_allclose(x[f:], qd0 + Qc @ eta_d, rtol=0, atol=1e-10)
    np.testing.assert_allclose(constraint_velocity_residual(x[:f], x[f:], sd, c), 0.0,
                               atol=1e-12)
