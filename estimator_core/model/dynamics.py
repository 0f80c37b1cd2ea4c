"""Equations of motion (1) of the flexible parallel manipulator, as numba kernels.

Coordinates q = [alpha_1, alpha_2, q_e] (f = 2 + n_e); the drives s = [s_1, s_2] are rheonomic
constraints with inputs u = s''. Floating frame of reference for the long link: a point at l has
r = P_1 + (l + u) e_1 + w e_2 with w = phi(l)^T q_e, e_1 = (cos alpha_1, sin alpha_1),
e_2 = (-sin alpha_1, cos alpha_1); no gravity (horizontal plane). Geometrically linear
(the paper's model): u = 0, ``c.second_order`` None. With ``c.second_order`` = 1.0 the joint
and the end-effector carry the axial shortening of the centre line, u(l) = -1/2 q_e^T G(l) q_e
(the foreshortening a deflection causes), in the constraint (c, C, c', c'') and in the
end-effector output.

All kernels take the :class:`~estimator_core.model.modes.ModelConstants` tuple ``c`` and plain
arrays.
The ``*_into`` / ``*_inplace`` kernels write into the arrays they are given and return no array:
they run below reference-count-free entry points (:func:`~estimator_core._jit.njit_borrowing`,
checked by ``tests/test_borrowing.py``); the allocating forms without the suffix are for Python
callers and tests.
"""

from __future__ import annotations

import numpy as np

from estimator_core._jit import njit
from estimator_core.linalg import householder_qr_into, inner, solve_linear


@njit
def _matvec(A, x):
    n, m = A.shape
    y = np.empty(n)
    for i in range(n):
        s = 0.0
        for j in range(m):
            s += A[i, j] * x[j]
        y[i] = s
    return y


@njit
def _qe_dot(vec, q):
    """vec . q_e for q = [alpha_1, alpha_2, q_e] without slicing."""
    s = 0.0
    for i in range(vec.shape[0]):
        s += vec[i] * q[2 + i]
    return s


@njit
def _qe_quadratic(A, q):
    """q_e^T A q_e for q = [alpha_1, alpha_2, q_e]."""
    n = A.shape[0]
    s = 0.0
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += A[i, j] * q[2 + j]
        s += q[2 + i] * acc
    return s


# --- second order (c.second_order = 1): the axial shortening u(l) = -1/2 q_e^T G(l) q_e ------
# Each kernel below is the paper's linear kernel followed by one test, ``c.second_order is not
# None``, that calls the correction kernel adding the shortening's terms. For the linear model
# the field is None, so numba types the test as a constant and compiles the linear kernels
# exactly as without the option (a run-time test there cost the estimator 10-20 %).

@njit
def _shortening(G, q):
    """u = -1/2 q_e^T G q_e."""
    return -0.5 * _qe_quadratic(G, q)


@njit
def _shortening_rate(G, q, qd):
    """u' = -q_e^T G q_e'."""
    n = G.shape[0]
    s = 0.0
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += G[i, j] * qd[2 + j]
        s += q[2 + i] * acc
    return -s


@njit
def _g_row(G, q, i):
    """(G q_e)_i."""
    acc = 0.0
    for j in range(G.shape[0]):
        acc += G[i, j] * q[2 + j]
    return acc


@njit
def _input_matrix_second_order(q, G, B):
    """B's axial inertia of the shortening, int u dm = -1/2 q_e^T G q_e."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    B[0, 0] += sa * _shortening(G, q)
    for i in range(G.shape[0]):
        B[2 + i, 0] += ca * _g_row(G, q, i)


@njit
def _axial_shift_into(q, G, r):
    """The shortening u(l) = -1/2 q_e^T G(l) q_e along e_1 added to a point's position r (2,):
    the joint's (G = G_so[0]) in c, the tip's (G = G_so[1]) in the end-effector position."""
    u = _shortening(G, q)
    r[0] += u * np.cos(q[0])
    r[1] += u * np.sin(q[0])


@njit
def _axial_shift_rate_into(q, qd, G, v):
    """d/dt of :func:`_axial_shift_into`'s term added to v (2,): in c-dot = C q' + c_s s' (the
    joint) and in the end-effector velocity (the tip)."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    u = _shortening(G, q)
    ud = _shortening_rate(G, q, qd)
    v[0] += -u * sa * qd[0] + ca * ud
    v[1] += u * ca * qd[0] + sa * ud


@njit
def _axial_shift_jacobian_into(q, G, J):
    """d/dq of :func:`_axial_shift_into`'s term added to J (2, f): in C (the joint) and in the
    end-effector's d p / d q (the tip)."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    u = _shortening(G, q)
    J[0, 0] -= u * sa
    J[1, 0] += u * ca
    for i in range(G.shape[0]):
        gq = _g_row(G, q, i)
        J[0, 2 + i] -= ca * gq
        J[1, 2 + i] -= sa * gq


@njit
def _constraint_velocity_terms_second_order(q, qd, G, g):
    """-alpha'^2 R (u, 0) + 2 alpha' R J (u', 0) + R (-q_e'^T G q_e', 0) in c''."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    ad = qd[0]
    uJ = _shortening(G, q)
    ud = _shortening_rate(G, q, qd)
    q2 = -2.0 * _shortening(G, qd)  # q_e'^T G q_e'
    g[0] += -ad * ad * uJ * ca - 2.0 * ad * sa * ud - ca * q2
    g[1] += -ad * ad * uJ * sa + 2.0 * ad * ca * ud - sa * q2


@njit
def _ee_velocity_jacobian_second_order(q, qd, G, Gvq):
    """The tip's shortening terms in d v / d q (d p / d q: :func:`_axial_shift_jacobian_into`)."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    ad = qd[0]
    uL = _shortening(G, q)
    ud = _shortening_rate(G, q, qd)
    Gvq[0, 0] += -ad * uL * ca - ud * sa
    Gvq[1, 0] += -ad * uL * sa + ud * ca
    for i in range(G.shape[0]):
        gq = _g_row(G, q, i)
        gqd = _g_row(G, qd, i)
        Gvq[0, 2 + i] += ad * sa * gq - ca * gqd
        Gvq[1, 2 + i] += -ad * ca * gq - sa * gqd


@njit
def mass_matrix(q, c):
    """Symmetric positive definite M(q) of (1a)."""
    out = np.empty((q.shape[0], q.shape[0]))
    mass_matrix_into(q, c, out)
    return out


@njit
def mass_matrix_into(q, c, M):
    """M(q) of (1a) written into M (f x f)."""
    n = c.phi_J.shape[0]
    M_ww = c.M_ww  # tuple fields hoisted: numba re-extracts (and refcounts) them in loops
    M_ee = c.M_ee
    m_ae = c.m_ae
    for i in range(n + 2):
        for j in range(n + 2):
            M[i, j] = 0.0
    qMq = _qe_quadratic(M_ww, q)
    M[0, 0] = c.J_xx + qMq + c.J_E
    for i in range(n):
        M[0, 2 + i] = m_ae[i]
        M[2 + i, 0] = m_ae[i]
        for j in range(n):
            M[2 + i, 2 + j] = M_ee[i, j]
    M[1, 1] = c.I_2


@njit
def solve_mass_columns_into(q, R, c, Y):
    """Y = M(q)^{-1} R for a block of right-hand sides R (f x k), written into Y.

    Schur complement on the constant elastic block: only M[alpha_1, alpha_1] depends on q, so
    one n x n product per column is all the work.
    """
    n = c.phi_J.shape[0]
    k = R.shape[1]
    M_ww = c.M_ww
    u_ae = c.u_ae
    M_ee_inv = c.M_ee_inv
    I_2 = c.I_2
    qMq = _qe_quadratic(M_ww, q)
    schur = c.m_aa_rigid_schur + qMq
    for col in range(k):
        ya = R[0, col]
        for i in range(n):
            ya -= u_ae[i] * R[2 + i, col]
        ya /= schur
        Y[0, col] = ya
        Y[1, col] = R[1, col] / I_2
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += M_ee_inv[i, j] * R[2 + j, col]
            Y[2 + i, col] = acc - u_ae[i] * ya


@njit
def force_vector_into(q, qd, c, out):
    """f of (1a): Coriolis/centrifugal terms, elastic stiffness and Kelvin-Voigt damping."""
    n = c.phi_J.shape[0]
    M_ww = c.M_ww
    K_ee = c.K_ee
    D_ee = c.D_ee
    ad = qd[0]
    fa = 0.0
    for i in range(n):
        mq = 0.0
        kq = 0.0
        dq = 0.0
        for j in range(n):
            mq += M_ww[i, j] * q[2 + j]
            kq += K_ee[i, j] * q[2 + j]
            dq += D_ee[i, j] * qd[2 + j]
        fa += mq * qd[2 + i]
        out[2 + i] = ad * ad * mq - kq - dq
    out[0] = -2.0 * ad * fa
    out[1] = 0.0


@njit
def force_vector(q, qd, c):
    out = np.empty(q.shape[0])
    force_vector_into(q, qd, c, out)
    return out


@njit
def input_matrix_into(q, c, B):
    """B(q) of (1a): generalised forces from the drive accelerations u = s'' (second order:
    with the axial inertia of the shortening, int u dm = -1/2 q_e^T G_m q_e)."""
    n = c.phi_J.shape[0]
    S_phi = c.S_phi
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    B[0, 0] = sa * c.S_x + ca * _qe_dot(S_phi, q)
    B[0, 1] = 0.0
    B[1, 0] = 0.0
    B[1, 1] = c.S_2 * np.sin(q[1])
    for i in range(n):
        B[2 + i, 0] = sa * S_phi[i]
        B[2 + i, 1] = 0.0
    if c.second_order is not None:
        _input_matrix_second_order(q, c.G_so[2], B)


@njit
def input_matrix(q, c):
    out = np.empty((q.shape[0], 2))
    input_matrix_into(q, c, out)
    return out


@njit
def constraints_into(q, s, c, r):
    """Loop-closing constraints c(q, s) of (1b): joint on the long link minus joint on the short."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    wJ = _qe_dot(c.phi_J, q)
    r[0] = (c.x_10 + s[0] + c.l_J * ca - wJ * sa) - (c.x_20 + s[1] + c.l_2 * np.cos(q[1]))
    r[1] = (c.l_J * sa + wJ * ca) - c.l_2 * np.sin(q[1])
    if c.second_order is not None:
        _axial_shift_into(q, c.G_so[0], r)


@njit
def constraints(q, s, c):
    out = np.empty(2)
    constraints_into(q, s, c, out)
    return out


@njit
def constraint_jacobian_into(q, c, C):
    """C = dc/dq (2 x f)."""
    phi_J = c.phi_J
    n = phi_J.shape[0]
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    wJ = _qe_dot(phi_J, q)
    C[0, 0] = -c.l_J * sa - wJ * ca
    C[1, 0] = c.l_J * ca - wJ * sa
    C[0, 1] = c.l_2 * np.sin(q[1])
    C[1, 1] = -c.l_2 * np.cos(q[1])
    for i in range(n):
        C[0, 2 + i] = -sa * phi_J[i]
        C[1, 2 + i] = ca * phi_J[i]
    if c.second_order is not None:
        _axial_shift_jacobian_into(q, c.G_so[0], C)


@njit
def constraint_jacobian(q, c):
    out = np.empty((2, q.shape[0]))
    constraint_jacobian_into(q, c, out)
    return out


@njit
def constraint_rate(sd):
    """c' = dc/dt of (5a) from the drive velocities."""
    r = np.zeros(2)
    r[0] = sd[0] - sd[1]
    return r


@njit
def constraint_velocity_terms_into(q, qd, c, g):
    """dC/dt q' (the velocity part of c'' in (5b))."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    wJ = _qe_dot(c.phi_J, q)
    wJd = _qe_dot(c.phi_J, qd)
    ad = qd[0]
    bd = qd[1]
    g[0] = -ad * ad * (c.l_J * ca - wJ * sa) - 2.0 * ad * wJd * ca + bd * bd * c.l_2 * np.cos(q[1])
    g[1] = -ad * ad * (c.l_J * sa + wJ * ca) - 2.0 * ad * wJd * sa + bd * bd * c.l_2 * np.sin(q[1])
    if c.second_order is not None:
        _constraint_velocity_terms_second_order(q, qd, c.G_so[0], g)


@njit
def constraint_velocity_terms(q, qd, c):
    out = np.empty(2)
    constraint_velocity_terms_into(q, qd, c, out)
    return out


@njit
def constraint_acceleration_terms(q, qd, sdd, c):
    """c'' of (5b): c'' = C q'' + c'' = 0 with c'' = dC/dt q' + dc/ds s''."""
    g = constraint_velocity_terms(q, qd, c)
    g[0] += sdd[0] - sdd[1]
    return g


@njit
def constraint_velocity_residual_into(q, qd, sd, c, r):
    """c-dot of (5a): C q' + c'."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    wJ = _qe_dot(c.phi_J, q)
    wJd = _qe_dot(c.phi_J, qd)
    r[0] = ((-c.l_J * sa - wJ * ca) * qd[0] + c.l_2 * np.sin(q[1]) * qd[1] - sa * wJd
            + sd[0] - sd[1])
    r[1] = (c.l_J * ca - wJ * sa) * qd[0] - c.l_2 * np.cos(q[1]) * qd[1] + ca * wJd
    if c.second_order is not None:
        _axial_shift_rate_into(q, qd, c.G_so[0], r)


@njit
def constraint_velocity_residual(q, qd, sd, c):
    out = np.empty(2)
    constraint_velocity_residual_into(q, qd, sd, c, out)
    return out


@njit
def ee_position_into(q, s, c, p):
    """End-effector (tip, l = L) position including the elastic tip deflection (and, second
    order, the tip's axial shortening)."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    wL = _qe_dot(c.phi_L, q)
    p[0] = c.x_10 + s[0] + c.L * ca - wL * sa
    p[1] = c.L * sa + wL * ca
    if c.second_order is not None:
        _axial_shift_into(q, c.G_so[1], p)


@njit
def ee_position(q, s, c):
    out = np.empty(2)
    ee_position_into(q, s, c, out)
    return out


@njit
def ee_velocity_into(q, qd, s, sd, c, v):
    """End-effector velocity."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    wL = _qe_dot(c.phi_L, q)
    wLd = _qe_dot(c.phi_L, qd)
    ad = qd[0]
    v[0] = sd[0] + ad * (-c.L * sa - wL * ca) - wLd * sa
    v[1] = ad * (c.L * ca - wL * sa) + wLd * ca
    if c.second_order is not None:
        _axial_shift_rate_into(q, qd, c.G_so[1], v)


@njit
def ee_velocity(q, qd, s, sd, c):
    out = np.empty(2)
    ee_velocity_into(q, qd, s, sd, c, out)
    return out


@njit
def ee_position_jacobian_into(q, qd, c, Gq, Gvq):
    """d(end-effector position)/dq into Gq (2 x f) and d(end-effector velocity)/dq into Gvq.

    d(velocity)/dq' equals d(position)/dq, and d(position)/ds = [e_x, 0].
    """
    phi_L = c.phi_L
    n = phi_L.shape[0]
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    wL = _qe_dot(phi_L, q)
    wLd = _qe_dot(phi_L, qd)
    ad = qd[0]
    Gq[0, 0] = -c.L * sa - wL * ca
    Gq[1, 0] = c.L * ca - wL * sa
    Gq[0, 1] = 0.0
    Gq[1, 1] = 0.0
    Gvq[0, 0] = ad * (-c.L * ca + wL * sa) - wLd * ca
    Gvq[1, 0] = ad * (-c.L * sa - wL * ca) - wLd * sa
    Gvq[0, 1] = 0.0
    Gvq[1, 1] = 0.0
    for i in range(n):
        Gq[0, 2 + i] = -sa * phi_L[i]
        Gq[1, 2 + i] = ca * phi_L[i]
        Gvq[0, 2 + i] = -ad * ca * phi_L[i]
        Gvq[1, 2 + i] = -ad * sa * phi_L[i]
    if c.second_order is not None:
        _axial_shift_jacobian_into(q, c.G_so[1], Gq)
        _ee_velocity_jacobian_second_order(q, qd, c.G_so[1], Gvq)


@njit
def curvature_into(q, c, out):
    """Curvature at the strain gauges, kappa = C_kappa q_e, eqs. (2)-(3)."""
    C_kappa = c.C_kappa
    for g in range(C_kappa.shape[0]):
        out[g] = _qe_dot(C_kappa[g], q)


@njit
def curvature(q, c):
    out = np.empty(c.C_kappa.shape[0])
    curvature_into(q, c, out)
    return out


@njit
def velocity_forces_on_drives_into(q, qd, c, fs):
    """Velocity-dependent inertial forces of the mechanism along the rails, f_s."""
    sa = np.sin(q[0])
    ca = np.cos(q[0])
    ad = qd[0]
    w1 = _qe_dot(c.S_phi, q)
    w1d = _qe_dot(c.S_phi, qd)
    fs[0] = ad * ad * (c.S_x * ca - w1 * sa) + 2.0 * ad * w1d * ca
    fs[1] = qd[1] * qd[1] * c.S_2 * np.cos(q[1])


@njit
def velocity_forces_on_drives(q, qd, c):
    out = np.empty(2)
    velocity_forces_on_drives_into(q, qd, c, out)
    return out


@njit
def drive_reaction_forces_from_terms(B, fs, qdd, sdd, lam, c, F):
    """F = M_ss s'' - B^T q'' - f_s - c_s^T lambda with B and f_s already evaluated."""
    F[0] = c.m_long * sdd[0] - fs[0] - lam[0]
    F[1] = c.m_short * sdd[1] - fs[1] + lam[0]
    for i in range(qdd.shape[0]):
        F[0] -= B[i, 0] * qdd[i]
        F[1] -= B[i, 1] * qdd[i]


@njit
def drive_reaction_forces(q, qd, qdd, sdd, lam, c):
    """Force each drive exerts on the mechanism along its rail (the load the drive carries).

    From the rows of the extended system p = [s, q]: F = M_ss s'' - B^T q'' - f_s - c_s^T lambda.
    """
    F = np.empty(2)
    drive_reaction_forces_from_terms(input_matrix(q, c), velocity_forces_on_drives(q, qd, c), qdd,
                                     sdd, lam, c, F)
    return F


@njit
def mechanical_energy(q, qd, s, sd, c):
    """Kinetic plus elastic energy of the mechanism (sled masses excluded)."""
    M = mass_matrix(q, c)
    B = input_matrix(q, c)
    T = 0.5 * inner(qd, _matvec(M, qd))
    Bs = _matvec(B, sd)
    T -= inner(qd, Bs)
    T += 0.5 * (c.m_long * sd[0] * sd[0] + c.m_short * sd[1] * sd[1])
    V = 0.5 * inner(q[2:], _matvec(c.K_ee, q[2:]))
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
def rigid_angles_into(s, c, q):
    """The rigid model's link angles at drive positions s (2,) into q[0], q[1] (the joint where
    the circles of radius l_J around sled 1 and l_2 around sled 2 meet above the rails, as
    :func:`estimator_core.model.kinematics.rigid_angles`, without its checks). Returns False
    where the circles do not meet (q unchanged)."""
    p1x = c.x_10 + s[0]
    d = c.x_20 + s[1] - p1x
    if not d != 0.0:
        return False
    a = (d * d + c.l_J * c.l_J - c.l_2 * c.l_2) / (2.0 * d)
    jy2 = c.l_J * c.l_J - a * a
    if not jy2 > 0.0:
        return False
    jy = np.sqrt(jy2)
    q[0] = np.arctan2(jy, a)
    q[1] = np.arctan2(jy, a - d)
    return True


@njit
def tangent_basis(q, c):
    """QR of C^T, eq. (4): returns Q_c (f x 2), J_c (f x f-2), R_c (2 x 2)."""
    f = q.shape[0]
    Q = np.empty((f, f))
    R = np.empty((2, 2))
    tangent_basis_into(q, c, np.empty((f, 2)), Q, R, np.empty(f))
    return Q[:, :2].copy(), Q[:, 2:].copy(), R


@njit
def tangent_basis_into(q, c, Ct, Q, R, v):
    """(4) without allocation: Q (f x f) = [Q_c J_c], R (2 x 2) = R_c; Ct (f x 2), v (f,)
    are scratch."""
    constraint_jacobian_into(q, c, Ct.T)
    householder_qr_into(Ct, Q, R, v)


@njit
def close_constraints(q, qd, s, sd, Qc, Rc, c, max_iter, tol):
    """Newton-Raphson closure of position (1b) and velocity (5a) constraints, eqs. (12)-(13).

    Q_c, R_c are held fixed over the iterations (from (4) at the expansion point). Returns
    (q, q', iterations, position residual, velocity residual, converged).
    """
    q = q.copy()
    qd = qd.copy()
    it, res_p, res_v, ok = close_constraints_inplace(q, qd, s, sd, Qc, Rc, c, max_iter, tol,
                                                     np.empty(2))
    return q, qd, it, res_p, res_v, ok


@njit
def close_constraints_inplace(q, qd, s, sd, Qc, Rc, c, max_iter, tol, r):
    """(12)-(13) on q, q' in place; r (2,) is scratch. Returns (iterations, position residual,
    velocity residual, converged)."""
    f = q.shape[0]
    it = 0
    while True:
        constraints_into(q, s, c, r)
        rp0 = r[0]
        rp1 = r[1]
        constraint_velocity_residual_into(q, qd, sd, c, r)
        rv0 = r[0]
        rv1 = r[1]
        res_p = max(abs(rp0), abs(rp1))
        res_v = max(abs(rv0), abs(rv1))
        if it >= max_iter or (res_p <= tol and res_v <= tol):
            break
        # eta = R^{-T} c, eta' = R^{-T} c-dot (forward substitution, R upper triangular)
        e0 = rp0 / Rc[0, 0]
        e1 = (rp1 - Rc[0, 1] * e0) / Rc[1, 1]
        d0 = rv0 / Rc[0, 0]
        d1 = (rv1 - Rc[0, 1] * d0) / Rc[1, 1]
        for i in range(f):
            q[i] -= Qc[i, 0] * e0 + Qc[i, 1] * e1
            qd[i] -= Qc[i, 0] * d0 + Qc[i, 1] * d1
        it += 1
    return it, res_p, res_v, (res_p <= tol and res_v <= tol)
