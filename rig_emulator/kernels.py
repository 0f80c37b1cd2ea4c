"""Truth integration kernels of the emulated rig (numba).

State x = [q (f), q' (f), s (2), s' (2), W (1)] with W the work the drives did on the mechanism.
Within one sample the drive command is held as its Taylor polynomial
s_cmd(tau) = s + s' tau + s'' tau^2 / 2 (a third-order hold, as a drive's interpolator does).

Drive models (``drive_mode``):
0 ``servo``: s'' = w^2 (s_cmd - s) + 2 zeta w (s'_cmd - s') + s''_cmd
                - (F_c tanh(s'/v_eps) + b_v s' + F_mech) / m_s,
   solved together with the DAE (1) because F_mech depends on s'' and q''.
1 ``ideal``: the same tracking law without friction and load at a bandwidth far above the
   rig's modes, so s follows the command (to well below the encoder resolution) while s, s'
   stay continuous states of the integration.
"""

from __future__ import annotations

import numpy as np

from estimator_core._jit import njit
from estimator_core.linalg import solve_linear
from estimator_core.model import (
    close_constraints,
    constraint_jacobian,
    constraint_velocity_terms,
    drive_reaction_forces,
    force_vector,
    input_matrix,
    solve_mass,
    tangent_basis,
    velocity_forces_on_drives,
)

SERVO = 0
IDEAL = 1


@njit
def _servo_acceleration(tau, s, sd, cmd, omega, zeta):
    a = np.empty(2)
    for i in range(2):
        s_cmd = cmd[0, i] + cmd[1, i] * tau + 0.5 * cmd[2, i] * tau * tau
        sd_cmd = cmd[1, i] + cmd[2, i] * tau
        a[i] = omega * omega * (s_cmd - s[i]) + 2.0 * zeta * omega * (sd_cmd - sd[i]) + cmd[2, i]
    return a


@njit
def rig_rhs(x, tau, cmd, drive_mode, drive, c):
    """Time derivative of the emulator state; also returns q'', s'', lambda and F_mech.

    ``drive`` = [omega_s, zeta_s, m_s, F_c, b_v, v_eps, omega_ideal, zeta_ideal].
    q'' = M^{-1}(f + B s'' + C^T lambda) is eliminated (O(n^2) through the constant M_ee), which
    leaves a 4x4 system in (s'', lambda) for servo drives and a 2x2 one for ideal drives.
    """
    n = c.phi_J.shape[0]
    f = n + 2
    q = x[:f]
    qd = x[f:2 * f]
    s = x[2 * f:2 * f + 2]
    sd = x[2 * f + 2:2 * f + 4]
    C = constraint_jacobian(q, c)
    B = input_matrix(q, c)
    g = constraint_velocity_terms(q, qd, c)
    a0 = solve_mass(q, force_vector(q, qd, c), c)
    As0 = solve_mass(q, B[:, 0].copy(), c)
    As1 = np.zeros(f)
    As1[1] = B[1, 1] / c.I_2
    Al0 = solve_mass(q, C[0].copy(), c)
    Al1 = solve_mass(q, C[1].copy(), c)
    # C-products (2 x 2 each) and C a0
    CAs = np.zeros((2, 2))
    CAl = np.zeros((2, 2))
    Ca0 = np.zeros(2)
    for k in range(2):
        for i in range(f):
            CAs[k, 0] += C[k, i] * As0[i]
            CAs[k, 1] += C[k, i] * As1[i]
            CAl[k, 0] += C[k, i] * Al0[i]
            CAl[k, 1] += C[k, i] * Al1[i]
            Ca0[k] += C[k, i] * a0[i]
    CAs[0, 0] += 1.0  # + c_s, c_s = [[1, -1], [0, 0]]
    CAs[0, 1] -= 1.0
    sdd = np.empty(2)
    lam = np.empty(2)
    if drive_mode == SERVO:
        a_servo = _servo_acceleration(tau, s, sd, cmd, drive[0], drive[1])
        fs = velocity_forces_on_drives(q, qd, c)
        m_s = drive[2]
        BAs = np.zeros((2, 2))
        BAl = np.zeros((2, 2))
        Ba0 = np.zeros(2)
        for i in range(f):
            BAs[0, 0] += B[i, 0] * As0[i]
            BAs[0, 1] += B[i, 0] * As1[i]
            BAs[1, 0] += B[i, 1] * As0[i]
            BAs[1, 1] += B[i, 1] * As1[i]
            BAl[0, 0] += B[i, 0] * Al0[i]
            BAl[0, 1] += B[i, 0] * Al1[i]
            BAl[1, 0] += B[i, 1] * Al0[i]
            BAl[1, 1] += B[i, 1] * Al1[i]
            Ba0[0] += B[i, 0] * a0[i]
            Ba0[1] += B[i, 1] * a0[i]
        A = np.zeros((4, 4))
        b = np.zeros(4)
        # drive rows: (M_ss + m_s - B^T A_s) s'' - (B^T A_l + c_s^T) lambda = rhs_s + B^T a0
        A[0, 0] = c.m_long + m_s
        A[1, 1] = c.m_short + m_s
        for k in range(2):
            for j in range(2):
                A[k, j] -= BAs[k, j]
                A[k, 2 + j] = -BAl[k, j]
            fric = drive[3] * np.tanh(sd[k] / drive[5]) + drive[4] * sd[k]
            b[k] = m_s * a_servo[k] - fric + fs[k] + Ba0[k]
        A[0, 2] -= 1.0
        A[1, 2] += 1.0
        # constraint rows: (C A_s + c_s) s'' + C A_l lambda = -g - C a0
        for k in range(2):
            for j in range(2):
                A[2 + k, j] = CAs[k, j]
                A[2 + k, 2 + j] = CAl[k, j]
            b[2 + k] = -g[k] - Ca0[k]
        sol = solve_linear(A, b)
        sdd[0] = sol[0]
        sdd[1] = sol[1]
        lam[0] = sol[2]
        lam[1] = sol[3]
    else:
        a_id = _servo_acceleration(tau, s, sd, cmd, drive[6], drive[7])
        sdd[0] = a_id[0]
        sdd[1] = a_id[1]
        r0 = -g[0] - Ca0[0] - CAs[0, 0] * sdd[0] - CAs[0, 1] * sdd[1]
        r1 = -g[1] - Ca0[1] - CAs[1, 0] * sdd[0] - CAs[1, 1] * sdd[1]
        det = CAl[0, 0] * CAl[1, 1] - CAl[0, 1] * CAl[1, 0]
        lam[0] = (CAl[1, 1] * r0 - CAl[0, 1] * r1) / det
        lam[1] = (CAl[0, 0] * r1 - CAl[1, 0] * r0) / det
    qdd = np.empty(f)
    for i in range(f):
        qdd[i] = a0[i] + As0[i] * sdd[0] + As1[i] * sdd[1] + Al0[i] * lam[0] + Al1[i] * lam[1]
    F = drive_reaction_forces(q, qd, qdd, sdd, lam, c)
    xd = np.empty(x.shape[0])
    for i in range(f):
        xd[i] = qd[i]
        xd[f + i] = qdd[i]
    xd[2 * f] = sd[0]
    xd[2 * f + 1] = sd[1]
    xd[2 * f + 2] = sdd[0]
    xd[2 * f + 3] = sdd[1]
    xd[2 * f + 4] = F[0] * sd[0] + F[1] * sd[1]
    return xd, qdd, sdd, lam, F


@njit
def rk4_step(x, cmd, h, n_sub, drive_mode, drive, c, newton_iter, tol):
    """Advance one sample (n_sub classical RK4 sub-steps of h) and close the constraints.

    Returns (x_new, position residual, velocity residual, Newton iterations, converged,
    s'' at the start of the sample, F_mech at the start of the sample).
    """
    n = c.phi_J.shape[0]
    f = n + 2
    sdd0 = np.zeros(2)
    F0 = np.zeros(2)
    tau = 0.0
    for sub in range(n_sub):
        k1, _, sdd_a, _, F_a = rig_rhs(x, tau, cmd, drive_mode, drive, c)
        if sub == 0:
            sdd0 = sdd_a
            F0 = F_a
        k2 = rig_rhs(x + 0.5 * h * k1, tau + 0.5 * h, cmd, drive_mode, drive, c)[0]
        k3 = rig_rhs(x + 0.5 * h * k2, tau + 0.5 * h, cmd, drive_mode, drive, c)[0]
        k4 = rig_rhs(x + h * k3, tau + h, cmd, drive_mode, drive, c)[0]
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        tau += h
    q = x[:f]
    qd = x[f:2 * f]
    s = x[2 * f:2 * f + 2]
    sd = x[2 * f + 2:2 * f + 4]
    Qc, _, Rc = tangent_basis(q, c)
    q2, qd2, it, rp, rv, ok = close_constraints(q, qd, s, sd, Qc, Rc, c, newton_iter, tol)
    xn = x.copy()
    xn[:f] = q2
    xn[f:2 * f] = qd2
    return xn, rp, rv, it, ok, sdd0, F0


@njit
def rk4_run(x0, cmds, h, n_sub, drive_mode, drive, c, newton_iter, tol):
    """Integrate len(cmds) samples; cmds has shape (N, 3, 2). Returns the states after each
    sample (N, len(x0)) and per-sample residual maxima (N,)."""
    N = cmds.shape[0]
    X = np.empty((N, x0.shape[0]))
    R = np.empty(N)
    x = x0.copy()
    for k in range(N):
        x, rp, rv, _, _, _, _ = rk4_step(x, cmds[k], h, n_sub, drive_mode, drive, c,
                                         newton_iter, tol)
        X[k] = x
        R[k] = max(rp, rv)
    return X, R
