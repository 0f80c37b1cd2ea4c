"""Flexible multibody model (1): modes, output matrix, mass matrix, constraints, Jacobians."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator_core.model import dynamics as model
from estimator_core.model.analysis import drives_locked_modes, rest_state, static_tip_load
from estimator_core.model.kinematics import KinematicsError, rigid_angles
from estimator_core.model.modes import modal_basis
from estimator_core.params import ParameterError, RigParameters

REFERENCE_HZ = np.array([2.489, 16.155, 37.759, 60.986, 116.99, 141.66])
RIG = RigParameters()


@pytest.fixture(scope="module")
def pinned6():
    return modal_basis(RIG, "pinned", 6)


@pytest.fixture(scope="module")
def clamped4():
    return modal_basis(RIG, "clamped", 4)


@pytest.mark.parametrize("n_modes", [1, 2, 3, 4, 5, 6])
def test_pinned_drives_locked_frequencies(n_modes):
    f = drives_locked_modes(modal_basis(RIG, "pinned", n_modes)).frequencies_hz
    assert f.shape == (n_modes,)
    np.testing.assert_allclose(f, REFERENCE_HZ[:n_modes], rtol=5e-3)


def test_clamped_drives_locked_frequencies_converge_to_reference():
    f = drives_locked_modes(modal_basis(RIG, "clamped", 10)).frequencies_hz
    np.testing.assert_allclose(f[:4], REFERENCE_HZ[:4], rtol=5e-3)
    # with few cantilever modes the pin at the joint is represented poorly: the error shows
    f4 = drives_locked_modes(modal_basis(RIG, "clamped", 4)).frequencies_hz
    assert abs(f4[3] / REFERENCE_HZ[3] - 1) > 5e-3


def test_first_mode_matches_paper_compensator(pinned6):
    """G_c of (19): omega_1^2 = 246.1 s^-2 and 2 zeta_1 omega_1 = 0.228 s^-1 within 1 %."""
    m = drives_locked_modes(pinned6)
    w1 = 2 * np.pi * m.frequencies_hz[0]
    assert w1**2 == pytest.approx(246.1, rel=0.01)
    assert 2 * m.damping_ratios[0] * w1 == pytest.approx(0.228, rel=0.01)
    assert m.damping_ratios[0] == pytest.approx(RIG.zeta_1, rel=1e-5)


def test_static_curvature_under_tip_force_has_the_beam_theory_value_and_sign(pinned6):
    q, _ = rest_state(pinned6)
    e2 = np.array([-np.sin(q[0]), np.cos(q[0])])
    _, kappa = static_tip_load(pinned6, 1.0 * e2)
    gauges = np.array(RIG.gauge_positions)
    expected = (RIG.L - RIG.l_J) * gauges / (RIG.l_J * RIG.EI)
    np.testing.assert_allclose(expected, [0.01786, 0.03571, 0.05357], rtol=2e-4)
    np.testing.assert_allclose(kappa, expected, rtol=1e-3)


def test_static_curvature_with_one_mode_is_not_exact():
    """The check can fail: a single mode misses the static shape by several per cent."""
    b = modal_basis(RIG, "pinned", 1)
    q, _ = rest_state(b)
    e2 = np.array([-np.sin(q[0]), np.cos(q[0])])
    _, kappa = static_tip_load(b, e2)
    expected = (RIG.L - RIG.l_J) * np.array(RIG.gauge_positions) / (RIG.l_J * RIG.EI)
    assert np.max(np.abs(kappa / expected - 1)) > 1e-2


def test_pinned_modes_leave_constraints_independent_of_elastic_coordinates(pinned6, clamped4):
    assert np.max(np.abs(pinned6.constants.phi_J)) < 1e-12
    assert np.max(np.abs(clamped4.constants.phi_J)) > 0.1


def test_rejects_bad_mode_requests():
    with pytest.raises(ParameterError, match="n_modes"):
        modal_basis(RIG, "pinned", 0)
    with pytest.raises(ParameterError, match="n_modes"):
        modal_basis(RIG, "pinned", 11)
    with pytest.raises(ParameterError, match="family"):
        modal_basis(RIG, "free", 2)


def _workspace_state(basis, s1, s2, qe_scale, rng):
    try:
        a1, a2 = rigid_angles(basis.rig, np.array([s1, s2]))
    except KinematicsError:
        return None
    q = np.zeros(basis.n_modes + 2)
    q[0], q[1] = float(a1), float(a2)
    q[2:] = qe_scale * rng.standard_normal(basis.n_modes) / np.arange(1, basis.n_modes + 1) ** 2
    qd = rng.standard_normal(q.size)
    return q, qd


@settings(max_examples=60, deadline=None)
@given(s1=st.floats(-0.3, 0.3), s2=st.floats(-0.3, 0.3), qe=st.floats(0.0, 0.05),
       seed=st.integers(0, 2**31 - 1), family=st.sampled_from(["pinned", "clamped"]))
def test_mass_matrix_symmetric_positive_definite_over_workspace(s1, s2, qe, seed, family):
    basis = modal_basis(RIG, family, 4) if family == "clamped" else _PINNED6
    st_ = _workspace_state(basis, s1, s2, qe, np.random.default_rng(seed))
    if st_ is None:
        return
    M = model.mass_matrix(st_[0], basis.constants)
    np.testing.assert_allclose(M, M.T, atol=1e-15)
    assert np.min(np.linalg.eigvalsh(M)) > 0


_PINNED6 = modal_basis(RIG, "pinned", 6)


def _fd(fun, x, eps=1e-6):
    cols = []
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = eps
        cols.append((fun(x + dx) - fun(x - dx)) / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("family,n", [("pinned", 6), ("clamped", 4)])
def test_constraint_derivatives_match_finite_differences(family, n):
    basis = modal_basis(RIG, family, n)
    c = basis.constants
    rng = np.random.default_rng(3)
    q, qd = _workspace_state(basis, 0.05, -0.05, 0.02, rng)
    s = np.array([0.05, -0.05])
    sd = rng.standard_normal(2)
    sdd = rng.standard_normal(2)
    C = model.constraint_jacobian(q, c)
    np.testing.assert_allclose(C, _fd(lambda x: model.constraints(x, s, c), q), atol=1e-8)
    # c' = dc/ds s'
    dcds = _fd(lambda x: model.constraints(q, x, c), s)
    np.testing.assert_allclose(model.constraint_rate(sd), dcds @ sd, atol=1e-9)
    # c'' along a path q(t) = q + qd t + qdd t^2/2, s(t) likewise: d^2c/dt^2 = C qdd + c''
    qdd = rng.standard_normal(q.size)

    def c_of_t(t):
        return model.constraints(q + qd * t + 0.5 * qdd * t * t, s + sd * t + 0.5 * sdd * t * t, c)

    h = 1e-4
    c2 = (c_of_t(h) - 2 * c_of_t(0.0) + c_of_t(-h)) / h**2
    np.testing.assert_allclose(C @ qdd + model.constraint_acceleration_terms(q, qd, sdd, c), c2,
                               atol=1e-6)


@pytest.mark.parametrize("family,n", [("pinned", 6), ("clamped", 4)])
def test_end_effector_velocity_matches_finite_differences(family, n):
    basis = modal_basis(RIG, family, n)
    c = basis.constants
    rng = np.random.default_rng(5)
    q, qd = _workspace_state(basis, -0.02, 0.1, 0.03, rng)
    s = np.array([-0.02, 0.1])
    sd = rng.standard_normal(2)
    h = 1e-6
    fd = (model.ee_position(q + h * qd, s + h * sd, c)
          - model.ee_position(q - h * qd, s - h * sd, c)) / (2 * h)
    np.testing.assert_allclose(model.ee_velocity(q, qd, s, sd, c), fd, atol=1e-8)


def _kinetic_energy_from_fe(basis):
    """Independent kinetic energy of the mechanism from the FE mass matrices.

    A point of the long link moves with v = s1' e_x + alpha1' (l e2 - w e1) + w' e2. Both
    components in (e1, e2) are Hermite fields whose nodal values and slopes follow from q, so
    the consistent FE mass integrates 1/2 int |v|^2 dm (with m_E and J_E) exactly.
    """
    beam, c = basis.beam, basis.constants
    n_nodes = basis.rig.n_elements + 1
    ell = np.repeat(np.arange(n_nodes) * beam.h, 2)
    value = np.tile([1.0, 0.0], n_nodes)
    slope = 1.0 - value

    def T(q, qd, sd):
        a, ad = q[0], qd[0]
        u = basis.Phi @ q[2:]
        ud = basis.Phi @ qd[2:]
        v1 = sd[0] * np.cos(a) * value - ad * u
        v2 = -sd[0] * np.sin(a) * value + ad * (ell * value + slope) + ud
        T_long = 0.5 * v2 @ beam.M @ v2 + 0.5 * v1 @ beam.M_translational @ v1
        T_short = (0.5 * c.I_2 * qd[1] ** 2 + 0.5 * c.m_short * sd[1] ** 2
                   - sd[1] * qd[1] * c.S_2 * np.sin(q[1]))
        return T_long + T_short

    return T


@pytest.mark.parametrize("family,n", [("pinned", 3), ("clamped", 3)])
def test_equations_of_motion_match_lagrange_on_independent_kinetic_energy(family, n):
    """M, B and the Coriolis/centrifugal part of f in (1a) from Lagrange's equations."""
    basis = modal_basis(RIG, family, n)
    c = basis.constants
    T = _kinetic_energy_from_fe(basis)
    rng = np.random.default_rng(11)
    q, qd = _workspace_state(basis, 0.0, -0.1, 0.02, rng)
    sd = rng.standard_normal(2)
    zero = np.zeros(2)
    # T is quadratic in the velocities: central differences of it are exact up to round-off
    M_fd = _fd(lambda v: _fd(lambda w: T(q, w, zero), v, 1e-3), qd, 1e-3)
    np.testing.assert_allclose(model.mass_matrix(q, c), M_fd, rtol=1e-6, atol=1e-9)
    Msq = _fd(lambda v: _fd(lambda w: T(q, v, w), sd, 1e-3), qd, 1e-3)  # d2T / dsd dqd
    np.testing.assert_allclose(-model.input_matrix(q, c), Msq.T, rtol=1e-6, atol=1e-9)

    def p(qq):  # generalised momentum dT/dqd
        return _fd(lambda w: T(qq, w, sd), qd, 1e-3)

    h = 1e-5
    dpdt = (p(q + h * qd) - p(q - h * qd)) / (2 * h)  # q'' = 0, s'' = 0
    dTdq = _fd(lambda x: T(x, qd, sd), q, 1e-6)
    f_lagrange = -(dpdt - dTdq)
    undamped = c._replace(K_ee=np.zeros_like(c.K_ee), D_ee=np.zeros_like(c.D_ee))
    np.testing.assert_allclose(model.force_vector(q, qd, undamped), f_lagrange, rtol=1e-4,
                               atol=1e-6)


_CLAMPED4 = modal_basis(RIG, "clamped", 4)


@settings(max_examples=60, deadline=None)
@given(s1=st.floats(-0.3, 0.3), s2=st.floats(-0.3, 0.3), qe=st.floats(0.0, 0.05),
       seed=st.integers(0, 2**31 - 1), family=st.sampled_from(["pinned", "clamped"]))
def test_tangent_basis_is_the_qr_of_the_constraint_jacobian(s1, s2, qe, seed, family):
    """(4): C^T = [Q_c J_c] [R_c; 0], so C J_c = 0, J_c^T J_c = I, Q_c^T Q_c = I,
    Q_c^T J_c = 0, C^T = Q_c R_c with R_c upper triangular, at poses over the workspace and
    deformed states, for both families (clamped: C depends on q_e)."""
    basis = _CLAMPED4 if family == "clamped" else _PINNED6
    st_ = _workspace_state(basis, s1, s2, qe, np.random.default_rng(seed))
    if st_ is None:
        return
    q = st_[0]
    C = model.constraint_jacobian(q, basis.constants)
    Qc, Jc, Rc = model.tangent_basis(q, basis.constants)
    f = q.size
    assert Qc.shape == (f, 2) and Jc.shape == (f, f - 2) and Rc.shape == (2, 2)
    scale = np.abs(C).max()
    np.testing.assert_allclose(C @ Jc, 0.0, atol=1e-13 * scale)
    np.testing.assert_allclose(Jc.T @ Jc, np.eye(f - 2), atol=1e-13)
    np.testing.assert_allclose(Qc.T @ Qc, np.eye(2), atol=1e-13)
    np.testing.assert_allclose(Qc.T @ Jc, 0.0, atol=1e-13)
    np.testing.assert_allclose(Qc @ Rc, C.T, atol=1e-13 * scale)
    assert Rc[1, 0] == 0.0
    assert abs(Rc[0, 0]) > 1e-6 * scale and abs(Rc[1, 1]) > 1e-6 * scale  # C has full rank
    if family == "clamped":  # the projection mixes alpha_1 and q_e
        assert np.max(np.abs(Jc[0])) > 1e-3
