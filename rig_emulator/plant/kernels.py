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

The hot loop allocates nothing per sample: every kernel writes into the work arrays of
:func:`make_workspace`, allocated once per emulator (an allocation costs about as much as a
whole constraint evaluation at these sizes). The batch entry point runs without reference
counting (:func:`estimator_core._jit.njit_borrowing`), so no kernel here returns an array.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from estimator_core._jit import njit
from estimator_core.linalg import solve_linear_inplace
from estimator_core.model.dynamics import (
    close_constraints_inplace,
    constraint_jacobian_into,
    constraint_velocity_residual_into,
    constraint_velocity_terms_into,
    constraints_into,
    drive_reaction_forces_from_terms,
    force_vector_into,
    input_matrix_into,
    solve_mass_columns_into,
    tangent_basis_into,
    velocity_forces_on_drives_into,
)

SERVO = 0
IDEAL = 1

# indices into the drive parameter vector (``drive``) of :func:`rig_rhs`
(DRIVE_OMEGA_S, DRIVE_ZETA_S, DRIVE_MASS, DRIVE_COULOMB, DRIVE_VISCOUS, DRIVE_V_EPS,
 DRIVE_OMEGA_IDEAL, DRIVE_ZETA_IDEAL) = range(8)
N_DRIVE_PARAMETERS = 8


class Workspace(NamedTuple):
    C: np.ndarray  # (2, f)
    B: np.ndarray  # (f, 2)
    g: np.ndarray  # (2,)
    fv: np.ndarray  # (f,)
    R: np.ndarray  # (f, 4) right-hand sides [f, B[:, 0], C^T]
    Y: np.ndarray  # (f, 4) M^{-1} R
    fs: np.ndarray  # (2,)
    A: np.ndarray  # (4, 4)
    b: np.ndarray  # (4,)
    qdd: np.ndarray  # (f,)
    sdd: np.ndarray  # (2,)
    lam: np.ndarray  # (2,)
    F: np.ndarray  # (2,)
    k1: np.ndarray  # (nx,) RK4 stages
    k2: np.ndarray
    k3: np.ndarray
    k4: np.ndarray
    xt: np.ndarray  # (nx,) stage state
    r2: np.ndarray  # (2,) residual scratch
    sdd0: np.ndarray  # (2,) s'' at the start of the last sample
    F0: np.ndarray  # (2,) F_mech at the start of the last sample
    Ct: np.ndarray  # (f, 2) closure: QR work of C^T
    Qf: np.ndarray  # (f, f) [Q_c J_c]
    Rq: np.ndarray  # (2, 2) R_c
    vf: np.ndarray  # (f,)


@njit
def make_workspace(f):
    nx = 2 * f + 5
    return Workspace(np.zeros((2, f)), np.zeros((f, 2)), np.zeros(2), np.zeros(f),
                     np.zeros((f, 4)), np.zeros((f, 4)), np.zeros(2), np.zeros((4, 4)),
                     np.zeros(4), np.zeros(f), np.zeros(2), np.zeros(2), np.zeros(2),
                     np.zeros(nx), np.zeros(nx), np.zeros(nx), np.zeros(nx), np.zeros(nx),
                     np.zeros(2), np.zeros(2), np.zeros(2), np.zeros((f, 2)), np.zeros((f, f)),
                     np.zeros((2, 2)), np.zeros(f))


@njit
def _tracking_acceleration(tau, x, f, cmd, omega, zeta, out):
    for i in range(2):
        s_cmd = cmd[0, i] + cmd[1, i] * tau + 0.5 * cmd[2, i] * tau * tau
        sd_cmd = cmd[1, i] + cmd[2, i] * tau
        out[i] = (omega * omega * (s_cmd - x[2 * f + i])
                  + 2.0 * zeta * omega * (sd_cmd - x[2 * f + 2 + i]) + cmd[2, i])


@njit
def rig_rhs(x, tau, cmd, drive_mode, drive, c, w, xd):
    """Write the emulator state derivative into xd; q'', s'', lambda, F_mech land in w.

    ``drive`` = [omega_s, zeta_s, m_s, F_c, b_v, v_eps, omega_ideal, zeta_ideal] (indices
    ``DRIVE_*``).
    q'' = M^{-1}(f + B s'' + C^T lambda) is eliminated (O(n^2) through the constant M_ee), which
    leaves a 4x4 system in (s'', lambda) for servo drives and a 2x2 one for ideal drives.
    """
    n = c.phi_J.shape[0]
    f = n + 2
    q = x[:f]
    qd = x[f:2 * f]
    C = w.C
    constraint_jacobian_into(q, c, C)
    B = w.B
    input_matrix_into(q, c, B)
    g = w.g
    constraint_velocity_terms_into(q, qd, c, g)
    fv = w.fv
    force_vector_into(q, qd, c, fv)
    fs = w.fs
    velocity_forces_on_drives_into(q, qd, c, fs)
    R = w.R
    for i in range(f):
        R[i, 0] = fv[i]
        R[i, 1] = B[i, 0]
        R[i, 2] = C[0, i]
        R[i, 3] = C[1, i]
    Y = w.Y
    solve_mass_columns_into(q, R, c, Y)
    # M^{-1} B[:, 1] has the single entry B[1, 1] / I_2 (the short link is decoupled)
    as1 = B[1, 1] / c.I_2
    cas00 = 1.0  # C A_s + c_s, c_s = [[1, -1], [0, 0]]
    cas01 = -1.0 + C[0, 1] * as1
    cas10 = 0.0
    cas11 = C[1, 1] * as1
    cal00 = 0.0
    cal01 = 0.0
    cal10 = 0.0
    cal11 = 0.0
    ca0 = 0.0
    ca1 = 0.0
    for i in range(f):
        cas00 += C[0, i] * Y[i, 1]
        cas10 += C[1, i] * Y[i, 1]
        cal00 += C[0, i] * Y[i, 2]
        cal01 += C[0, i] * Y[i, 3]
        cal10 += C[1, i] * Y[i, 2]
        cal11 += C[1, i] * Y[i, 3]
        ca0 += C[0, i] * Y[i, 0]
        ca1 += C[1, i] * Y[i, 0]
    sdd = w.sdd
    lam = w.lam
    if drive_mode == SERVO:
        a = w.b
        _tracking_acceleration(tau, x, f, cmd, drive[DRIVE_OMEGA_S], drive[DRIVE_ZETA_S], a)
        m_s = drive[DRIVE_MASS]
        bas00 = 0.0
        bas10 = 0.0
        bal00 = 0.0
        bal01 = 0.0
        ba0 = 0.0
        for i in range(f):
            bas00 += B[i, 0] * Y[i, 1]
            bas10 += B[i, 1] * Y[i, 1]
            bal00 += B[i, 0] * Y[i, 2]
            bal01 += B[i, 0] * Y[i, 3]
            ba0 += B[i, 0] * Y[i, 0]
        bas01 = B[1, 0] * as1
        bas11 = B[1, 1] * as1
        bal10 = B[1, 1] * Y[1, 2]
        bal11 = B[1, 1] * Y[1, 3]
        ba1 = B[1, 1] * Y[1, 0]
        A = w.A
        b = w.b
        # drive rows: (M_ss + m_s - B^T A_s) s'' - (B^T A_l + c_s^T) lambda = rhs_s + B^T a0
        f_c = drive[DRIVE_COULOMB]
        v_eps = drive[DRIVE_V_EPS]
        b_v = drive[DRIVE_VISCOUS]
        fr0 = f_c * np.tanh(x[2 * f + 2] / v_eps) + b_v * x[2 * f + 2]
        fr1 = f_c * np.tanh(x[2 * f + 3] / v_eps) + b_v * x[2 * f + 3]
        b0 = m_s * a[0] - fr0 + fs[0] + ba0
        b1 = m_s * a[1] - fr1 + fs[1] + ba1
        A[0, 0] = c.m_long + m_s - bas00
        A[0, 1] = -bas01
        A[0, 2] = -bal00 - 1.0
        A[0, 3] = -bal01
        A[1, 0] = -bas10
        A[1, 1] = c.m_short + m_s - bas11
        A[1, 2] = -bal10 + 1.0
        A[1, 3] = -bal11
        # constraint rows: (C A_s + c_s) s'' + C A_l lambda = -g - C a0
        A[2, 0] = cas00
        A[2, 1] = cas01
        A[2, 2] = cal00
        A[2, 3] = cal01
        A[3, 0] = cas10
        A[3, 1] = cas11
        A[3, 2] = cal10
        A[3, 3] = cal11
        b[0] = b0
        b[1] = b1
        b[2] = -g[0] - ca0
        b[3] = -g[1] - ca1
        solve_linear_inplace(A, b)
        sdd[0] = b[0]
        sdd[1] = b[1]
        lam[0] = b[2]
        lam[1] = b[3]
    else:
        _tracking_acceleration(tau, x, f, cmd, drive[DRIVE_OMEGA_IDEAL], drive[DRIVE_ZETA_IDEAL],
                               sdd)
        r0 = -g[0] - ca0 - cas00 * sdd[0] - cas01 * sdd[1]
        r1 = -g[1] - ca1 - cas10 * sdd[0] - cas11 * sdd[1]
        det = cal00 * cal11 - cal01 * cal10
        lam[0] = (cal11 * r0 - cal01 * r1) / det
        lam[1] = (cal00 * r1 - cal10 * r0) / det
    qdd = w.qdd
    for i in range(f):
        qdd[i] = Y[i, 0] + Y[i, 1] * sdd[0] + Y[i, 2] * lam[0] + Y[i, 3] * lam[1]
    qdd[1] += as1 * sdd[1]
    F = w.F
    drive_reaction_forces_from_terms(B, fs, qdd, sdd, lam, c, F)
    for i in range(f):
        xd[i] = qd[i]
        xd[f + i] = qdd[i]
    xd[2 * f] = x[2 * f + 2]
    xd[2 * f + 1] = x[2 * f + 3]
    xd[2 * f + 2] = sdd[0]
    xd[2 * f + 3] = sdd[1]
    xd[2 * f + 4] = F[0] * x[2 * f + 2] + F[1] * x[2 * f + 3]


@njit
def rk4_step(x, cmd, h, n_sub, drive_mode, drive, c, newton_iter, tol, w):
    """Advance x in place by one sample (n_sub classical RK4 sub-steps of h), then close the
    constraints where their residual exceeds tol.

    Returns (position residual, velocity residual, Newton iterations, converged); s'' and F_mech
    at the start of the sample are left in w.sdd0 and w.F0.
    """
    nx = x.shape[0]
    f = (nx - 5) // 2
    tau = 0.0
    xt = w.xt
    for sub in range(n_sub):
        rig_rhs(x, tau, cmd, drive_mode, drive, c, w, w.k1)
        if sub == 0:
            w.sdd0[0] = w.sdd[0]
            w.sdd0[1] = w.sdd[1]
            w.F0[0] = w.F[0]
            w.F0[1] = w.F[1]
        for i in range(nx):
            xt[i] = x[i] + 0.5 * h * w.k1[i]
        rig_rhs(xt, tau + 0.5 * h, cmd, drive_mode, drive, c, w, w.k2)
        for i in range(nx):
            xt[i] = x[i] + 0.5 * h * w.k2[i]
        rig_rhs(xt, tau + 0.5 * h, cmd, drive_mode, drive, c, w, w.k3)
        for i in range(nx):
            xt[i] = x[i] + h * w.k3[i]
        rig_rhs(xt, tau + h, cmd, drive_mode, drive, c, w, w.k4)
        for i in range(nx):
            x[i] += (h / 6.0) * (w.k1[i] + 2.0 * w.k2[i] + 2.0 * w.k3[i] + w.k4[i])
        tau += h
    q = x[:f]
    qd = x[f:2 * f]
    s = x[2 * f:2 * f + 2]
    sd = x[2 * f + 2:2 * f + 4]
    r = w.r2
    constraints_into(q, s, c, r)
    rp = max(abs(r[0]), abs(r[1]))
    constraint_velocity_residual_into(q, qd, sd, c, r)
    rv = max(abs(r[0]), abs(r[1]))
    if rp <= tol and rv <= tol:
        return rp, rv, 0, True
    tangent_basis_into(q, c, w.Ct, w.Qf, w.Rq, w.vf)
    it, rp, rv, ok = close_constraints_inplace(q, qd, s, sd, w.Qf[:, :2], w.Rq, c, newton_iter,
                                               tol, w.r2)
    return rp, rv, it, ok
