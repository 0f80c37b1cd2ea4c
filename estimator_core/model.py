"""Equations of motion (1) of the flexible parallel manipulator, as numba kernels.

Coordinates q = [alpha_1, alpha_2, q_e] (f = 2 + n_e); the drives s = [s_1, s_2] are rheonomic
constraints with inputs u = s''. Floating frame of reference for the long link: a point at l has
r = P_1 + l e_1 + w e_2 with w = phi(l)^T q_e, e_1 = (cos alpha_1, sin alpha_1),
e_2 = (-sin alpha_1, cos alpha_1). Geometrically linear elasticity, no gravity (horizontal plane).

All kernels take the :class:`~estimator_core.modes.ModelConstants` tuple ``c`` and plain arrays.
"""

from __future__ import annotations

import numpy as np

from ._jit import njit
from .linalg import householder_qr, solve_linear, solve_upper_transposed


@njit
def _dot(a, b):
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * b[i]
    return s


@njit
def _matvec(A, x):
    n, m = A.shape
    y = np.zeros(n)
    for i in range(n):
        s = 0.0
        for j in range(m):
            s += A[i, j] * x[j]
        y[i] = s
    return y


@njit
def mass_matrix(q, c):
    """Symmetric positive definite M(q) of (1a)."""
    n = c.phi_J.shape[0]
    f = n + 2
    qe = q[2:]
    M = np.zeros((f, f))
    Mq = _matvec(c.M_ww, qe)
    M[0, 0] = c.J_xx + _dot(qe, Mq) + c.J_E
    for i in range(n):
        M[0, 2 + i] = c.m_ae[i]
        M[2 + i, 0] = c.m_ae[i]
        for j in range(n):
            M[2 + i, 2 + j] = c.M_ee[i, j]
    M[1, 1] = c.I_2
    return M


@njit
def solve_mass(q, r, c):
    """M(q)^{-1} r by the Schur complement of the constant elastic block M_ee (O(n^2))."""
    n = c.phi_J.shape[0]
    qe = q[2:]
    m_aa = c.J_xx + c.J_E + _dot(qe, _matvec(c.M_ww, qe))
    ye = _matvec(c.M_ee_inv, r[2:])
    u = _matvec(c.M_ee_inv, c.m_ae)
    ya = (r[0] - _dot(c.m_ae, ye)) / (m_aa - _dot(c.m_ae, u))
    y = np.empty(n + 2)
    y[0] = ya
    y[1] = r[1] / c.I_2
    for i in range(n):
        y[2 + i] = ye[i] - u[i] * ya
    return y


@njit
def force_vector(q, qd, c):
    """f of (1a): Coriolis/centrifugal terms, elastic stiffness and Kelvin-Voigt damping."""
    n = c.phi_J.shape[0]
    f = np.zeros(n + 2)
    qe = q[2:]
    qed = qd[2:]
    ad = qd[0]
    Mq = _matvec(c.M_ww, qe)
    f[0] = -2.0 * ad * _dot(Mq, qed)
    Kq = _matvec(c.K_ee, qe)
    Dq = _matvec(c.D_ee, qed)
    for i in range(n):
        f[2 + i] = ad * ad * Mq[i] - Kq[i] - Dq[i]
    return f


@njit
def input_matrix(q, c):
    """B(q) of (1a): generalised forces from the drive accelerations u = s''."""
    n = c.phi_J.shape[0]
    B = np.zeros((n + 2, 2))
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    B[0, 0] = sa * c.S_x + ca * _dot(c.S_phi, q[2:])
    for i in range(n):
        B[2 + i, 0] = sa * c.S_phi[i]
    B[1, 1] = c.S_2 * np.sin(q[1])
    return B


@njit
def constraints(q, s, c):
    """Loop-closing constraints c(q, s) of (1b): joint on the long link minus joint on the short."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    wJ = _dot(c.phi_J, q[2:])
    r = np.empty(2)
    r[0] = (c.x_10 + s[0] + c.l_J * ca - wJ * sa) - (c.x_20 + s[1] + c.l_2 * np.cos(q[1]))
    r[1] = (c.l_J * sa + wJ * ca) - c.l_2 * np.sin(q[1])
    return r


@njit
def constraint_jacobian(q, c):
    """C = dc/dq (2 x f)."""
    n = c.phi_J.shape[0]
    C = np.zeros((2, n + 2))
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    wJ = _dot(c.phi_J, q[2:])
    C[0, 0] = -c.l_J * sa - wJ * ca
    C[1, 0] = c.l_J * ca - wJ * sa
    C[0, 1] = c.l_2 * np.sin(q[1])
    C[1, 1] = -c.l_2 * np.cos(q[1])
    for i in range(n):
        C[0, 2 + i] = -sa * c.phi_J[i]
        C[1, 2 + i] = ca * c.phi_J[i]
    return C


@njit
def constraint_rate(sd):
    """c' = dc/dt of (5a) from the drive velocities."""
    r = np.zeros(2)
    r[0] = sd[0] - sd[1]
    return r


@njit
def constraint_velocity_terms(q, qd, c):
    """dC/dt q' (the velocity part of c'' in (5b))."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    wJ = _dot(c.phi_J, q[2:])
    wJd = _dot(c.phi_J, qd[2:])
    ad = qd[0]
    bd = qd[1]
    g = np.empty(2)
    g[0] = -ad * ad * (c.l_J * ca - wJ * sa) - 2.0 * ad * wJd * ca + bd * bd * c.l_2 * np.cos(q[1])
    g[1] = -ad * ad * (c.l_J * sa + wJ * ca) - 2.0 * ad * wJd * sa + bd * bd * c.l_2 * np.sin(q[1])
    return g


@njit
def constraint_acceleration_terms(q, qd, sdd, c):
    """c'' of (5b): c'' = C q'' + c'' = 0 with c'' = dC/dt q' + dc/ds s''."""
    g = constraint_velocity_terms(q, qd, c)
    g[0] += sdd[0] - sdd[1]
    return g


@njit
def constraint_velocity_residual(q, qd, sd, c):
    """c-dot of (5a)."""
    C = constraint_jacobian(q, c)
    r = _matvec(C, qd)
    r[0] += sd[0] - sd[1]
    return r


@njit
def ee_position(q, s, c):
    """End-effector (tip, l = L) position including the elastic tip deflection."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    wL = _dot(c.phi_L, q[2:])
    p = np.empty(2)
    p[0] = c.x_10 + s[0] + c.L * ca - wL * sa
    p[1] = c.L * sa + wL * ca
    return p


@njit
def ee_velocity(q, qd, s, sd, c):
    """End-effector velocity."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    wL = _dot(c.phi_L, q[2:])
    wLd = _dot(c.phi_L, qd[2:])
    ad = qd[0]
    v = np.empty(2)
    v[0] = sd[0] + ad * (-c.L * sa - wL * ca) - wLd * sa
    v[1] = ad * (c.L * ca - wL * sa) + wLd * ca
    return v


@njit
def curvature(q, c):
    """Curvature at the strain gauges, kappa = C_kappa q_e, eqs. (2)-(3)."""
    return _matvec(c.C_kappa, q[2:])


@njit
def velocity_forces_on_drives(q, qd, c):
    """Velocity-dependent inertial forces of the mechanism along the rails, f_s."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    ad = qd[0]
    w1 = _dot(c.S_phi, q[2:])
    w1d = _dot(c.S_phi, qd[2:])
    fs = np.empty(2)
    fs[0] = ad * ad * (c.S_x * ca - w1 * sa) + 2.0 * ad * w1d * ca
    fs[1] = qd[1] * qd[1] * c.S_2 * np.cos(q[1])
    return fs


@njit
def drive_reaction_forces(q, qd, qdd, sdd, lam, c):
    """Force each drive exerts on the mechanism along its rail (the load the drive carries).

    From the rows of the extended system p = [s, q]: F = M_ss s'' - B^T q'' - f_s - c_s^T lambda.
    """
    B = input_matrix(q, c)
    fs = velocity_forces_on_drives(q, qd, c)
    F = np.empty(2)
    F[0] = c.m_long * sdd[0] - fs[0] - lam[0]
    F[1] = c.m_short * sdd[1] - fs[1] + lam[0]
    for i in range(qdd.shape[0]):
        F[0] -= B[i, 0] * qdd[i]
        F[1] -= B[i, 1] * qdd[i]
    return F


@njit
def mechanical_energy(q, qd, s, sd, c):
    """Kinetic plus elastic energy of the mechanism (sled masses excluded)."""
    M = mass_matrix(q, c)
    B = input_matrix(q, c)
    T = 0.5 * _dot(qd, _matvec(M, qd))
    Bs = _matvec(B, sd)
    T -= _dot(qd, Bs)
    T += 0.5 * (c.m_long * sd[0] * sd[0] + c.m_short * sd[1] * sd[1])
    V = 0.5 * _dot(q[2:], _matvec(c.K_ee, q[2:]))
    return T + V


@njit
def accelerations_prescribed(q, qd, sdd, c):
    """q'' and lambda of the DAE (1) for prescribed drive accelerations (index-1 KKT form)."""
    n = c.phi_J.shape[0]
    f = n + 2
    M = mass_matrix(q, c)
    C = constraint_jacobian(q, c)
    rhs0 = force_vector(q, qd, c)
    B = input_matrix(q, c)
    g = constraint_acceleration_terms(q, qd, sdd, c)
    A = np.zeros((f + 2, f + 2))
    b = np.zeros(f + 2)
    for i in range(f):
        for j in range(f):
            A[i, j] = M[i, j]
        for k in range(2):
            A[i, f + k] = -C[k, i]
            A[f + k, i] = C[k, i]
        b[i] = rhs0[i] + B[i, 0] * sdd[0] + B[i, 1] * sdd[1]
    b[f] = -g[0]
    b[f + 1] = -g[1]
    x = solve_linear(A, b)
    return x[:f].copy(), x[f:].copy()


@njit
def tangent_basis(q, c):
    """QR of C^T, eq. (4): returns Q_c (f x 2), J_c (f x f-2), R_c (2 x 2)."""
    C = constraint_jacobian(q, c)
    Q, R = householder_qr(C.T.copy())
    return Q[:, :2].copy(), Q[:, 2:].copy(), R


@njit
def close_constraints(q, qd, s, sd, Qc, Rc, c, max_iter, tol):
    """Newton-Raphson closure of position (1b) and velocity (5a) constraints, eqs. (12)-(13).

    Q_c, R_c are held fixed over the iterations (from (4) at the expansion point). Returns
    (q, q', iterations, position residual, velocity residual, converged).
    """
    q = q.copy()
    qd = qd.copy()
    f = q.shape[0]
    it = 0
    rp = constraints(q, s, c)
    rv = constraint_velocity_residual(q, qd, sd, c)
    res_p = max(abs(rp[0]), abs(rp[1]))
    res_v = max(abs(rv[0]), abs(rv[1]))
    while it < max_iter and (res_p > tol or res_v > tol):
        eta = solve_upper_transposed(Rc, rp)
        eta_d = solve_upper_transposed(Rc, rv)
        for i in range(f):
            q[i] -= Qc[i, 0] * eta[0] + Qc[i, 1] * eta[1]
            qd[i] -= Qc[i, 0] * eta_d[0] + Qc[i, 1] * eta_d[1]
        it += 1
        rp = constraints(q, s, c)
        rv = constraint_velocity_residual(q, qd, sd, c)
        res_p = max(abs(rp[0]), abs(rp[1]))
        res_v = max(abs(rv[0]), abs(rv[1]))
    return q, qd, it, res_p, res_v, (res_p <= tol and res_v <= tol)
