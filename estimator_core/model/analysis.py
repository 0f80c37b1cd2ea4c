"""Linear analyses of the reduced model: drives-locked modes and static response.

With the drives locked (s fixed) the mechanism keeps f - 2 degrees of freedom; linearised at
rest and undeformed, they span the null space of the constraint Jacobian C.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg as sla

from estimator_core.model.dynamics import constraint_jacobian, ee_position, mass_matrix
from estimator_core.model.kinematics import inverse_kinematics, rigid_angles
from estimator_core.model.modes import ModalBasis
from estimator_core.params import HOME_POSE


class LockedModes(NamedTuple):
    frequencies_hz: np.ndarray  # undamped natural frequencies
    damping_ratios: np.ndarray
    shapes: np.ndarray  # (f, f-2) in q coordinates, columns mass-normalised


def rest_state(basis: ModalBasis, ee=HOME_POSE) -> tuple[np.ndarray, np.ndarray]:
    """Undeformed configuration q at rest for an end-effector pose, and its drive positions."""
    s = np.asarray(inverse_kinematics(basis.rig, ee), dtype=float)
    a1, a2 = rigid_angles(basis.rig, s)
    q = np.zeros(basis.n_modes + 2)
    q[0], q[1] = float(a1), float(a2)
    return q, s


def locked_matrices(basis: ModalBasis, q: np.ndarray):
    """Mass, stiffness and damping of the drives-locked mechanism linearised at rest at q,
    reduced to the null space N of C. Returns (M_r, K_r, D_r, N)."""
    c = basis.constants
    n = basis.n_modes
    M = mass_matrix(q, c)
    K = np.zeros_like(M)
    D = np.zeros_like(M)
    K[2:, 2:] = c.K_ee
    D[2:, 2:] = c.D_ee
    N = sla.null_space(constraint_jacobian(q, c))
    assert N.shape[1] == n
    return N.T @ M @ N, N.T @ K @ N, N.T @ D @ N, N


def drives_locked_modes(basis: ModalBasis, ee=HOME_POSE) -> LockedModes:
    """Natural frequencies and modal damping ratios of the drives-locked mechanism.

    The damping is stiffness-proportional, so the undamped modes decouple it exactly and
    zeta_i = phi_i^T D phi_i / (2 omega_i) (above 1 for overdamped high modes).
    """
    q, _ = rest_state(basis, ee)
    Mr, Kr, Dr, N = locked_matrices(basis, q)
    w2, V = sla.eigh(Kr, Mr)
    wn = np.sqrt(np.clip(w2, 0.0, None))
    zeta = np.einsum("ij,jk,ki->i", V.T, Dr, V) / (2 * wn)
    return LockedModes(wn / (2 * np.pi), zeta, N @ V)


def ee_jacobian(basis: ModalBasis, q: np.ndarray, s: np.ndarray, eps: float = 1e-7):
    """d(end-effector)/dq by central differences (used for generalised tip forces)."""
    c = basis.constants
    J = np.zeros((2, q.size))
    for i in range(q.size):
        dq = np.zeros_like(q)
        dq[i] = eps
        J[:, i] = (ee_position(q + dq, s, c) - ee_position(q - dq, s, c)) / (2 * eps)
    return J


def static_tip_load(basis: ModalBasis, force: np.ndarray, ee=HOME_POSE):
    """Static deflection of the drives-locked mechanism under a tip force (2,) in the plane.

    Returns (q_e, curvature at the gauges)."""
    q, s = rest_state(basis, ee)
    _, Kr, _, N = locked_matrices(basis, q)
    Q = ee_jacobian(basis, q, s).T @ np.asarray(force, dtype=float)
    dq = N @ np.linalg.solve(Kr, N.T @ Q)
    qe = dq[2:]
    return qe, basis.constants.C_kappa @ qe
