"""Euler-Bernoulli finite elements of the long link (Hermite cubics, transverse deflection only).

Nodal degrees of freedom per node: deflection w along e_2 and slope w'. Element matrices are the
classical consistent ones; the 200-element model plays the role of the paper's 200 BEAM188
elements before modal reduction (section 3).
"""

from __future__ import annotations

import numpy as np

from estimator_core.params import RigParameters


def element_stiffness(EI: float, h: float) -> np.ndarray:
    """4x4 bending stiffness of one Hermite element of length h."""
    return EI / h**3 * np.array([
        [12.0, 6 * h, -12.0, 6 * h],
        [6 * h, 4 * h * h, -6 * h, 2 * h * h],
        [-12.0, -6 * h, 12.0, -6 * h],
        [6 * h, 2 * h * h, -6 * h, 4 * h * h],
    ])


def element_mass(rhoA: float, h: float) -> np.ndarray:
    """4x4 consistent translational mass of one Hermite element of length h."""
    return rhoA * h / 420.0 * np.array([
        [156.0, 22 * h, 54.0, -13 * h],
        [22 * h, 4 * h * h, 13 * h, -3 * h * h],
        [54.0, 13 * h, 156.0, -22 * h],
        [-13 * h, -3 * h * h, -22 * h, 4 * h * h],
    ])


def hermite_shape(xi: np.ndarray, h: float, derivative: int) -> np.ndarray:
    """Hermite shape functions (or their l-derivatives) at local xi in [0, 1]; (len(xi), 4)."""
    xi = np.asarray(xi, dtype=float)
    if derivative == 0:
        cols = [1 - 3 * xi**2 + 2 * xi**3, h * (xi - 2 * xi**2 + xi**3),
                3 * xi**2 - 2 * xi**3, h * (-(xi**2) + xi**3)]
    elif derivative == 1:
        cols = [(-6 * xi + 6 * xi**2) / h, 1 - 4 * xi + 3 * xi**2,
                (6 * xi - 6 * xi**2) / h, -2 * xi + 3 * xi**2]
    elif derivative == 2:
        cols = [(-6 + 12 * xi) / h**2, (-4 + 6 * xi) / h,
                (6 - 12 * xi) / h**2, (-2 + 6 * xi) / h]
    else:
        raise ValueError(f"derivative must be 0, 1 or 2, got {derivative}")
    return np.stack(cols, axis=-1)


class BeamModel:
    """Assembled FE matrices of the long link including the tip body (m_E, J_E)."""

    def __init__(self, rig: RigParameters):
        self.rig = rig
        n = rig.n_elements
        self.h = rig.L / n
        self.n_dof = 2 * (n + 1)
        K = np.zeros((self.n_dof, self.n_dof))
        M_beam = np.zeros((self.n_dof, self.n_dof))
        ke = element_stiffness(rig.EI, self.h)
        me = element_mass(rig.rhoA, self.h)
        for e in range(n):
            sl = slice(2 * e, 2 * e + 4)
            K[sl, sl] += ke
            M_beam[sl, sl] += me
        self.K = K
        self.M_beam = M_beam  # distributed beam mass only
        tip = 2 * n
        M_trans = M_beam.copy()
        M_trans[tip, tip] += rig.m_E
        self.M_translational = M_trans  # int w^2 dm including the tip point mass
        M = M_trans.copy()
        M[tip + 1, tip + 1] += rig.J_E
        self.M = M  # full generalised mass including the tip rotary inertia

    def node_dof(self, node: int, slope: bool = False) -> int:
        return 2 * node + (1 if slope else 0)

    def field_matrix(self, positions, derivative: int) -> np.ndarray:
        """Matrix mapping nodal DOFs to w^(derivative)(l) at the given positions; (len, n_dof).

        At an interior node the curvature (derivative 2) is discontinuous between elements;
        the mean of both sides is used there.
        """
        positions = np.atleast_1d(np.asarray(positions, dtype=float))
        L, n, h = self.rig.L, self.rig.n_elements, self.h
        if np.any(positions < -1e-12) or np.any(positions > L + 1e-12):
            raise ValueError(f"positions must lie in [0, L={L}] m, got {positions}")
        out = np.zeros((positions.size, self.n_dof))
        for row, ell in enumerate(positions):
            x = ell / h
            node = round(x)
            if abs(x - node) < 1e-9 and 0 < node < n and derivative == 2:
                left = hermite_shape([1.0], h, 2)[0]
                right = hermite_shape([0.0], h, 2)[0]
                out[row, 2 * (node - 1):2 * node + 2] += 0.5 * left
                out[row, 2 * node:2 * node + 4] += 0.5 * right
                continue
            e = min(int(np.floor(x + 1e-12)), n - 1)
            xi = x - e
            out[row, 2 * e:2 * e + 4] = hermite_shape([xi], h, derivative)[0]
        return out

    def moment_vectors(self) -> tuple[float, float, float, np.ndarray, np.ndarray]:
        """Inertia integrals of the undeformed beam plus tip mass.

        Returns (m, S_x, J_xx, s_w, l_w) with m = int dm, S_x = int l dm, J_xx = int l^2 dm,
        and the nodal row vectors s_w = int N dm, l_w = int l N dm (so int w dm = s_w . u).
        """
        rig, n, h = self.rig, self.rig.n_elements, self.h
        gx, gw = np.polynomial.legendre.leggauss(4)  # exact for degree <= 7
        xi = 0.5 * (gx + 1.0)
        wq = 0.5 * gw
        N = hermite_shape(xi, h, 0)  # (4, 4)
        s_w = np.zeros(self.n_dof)
        l_w = np.zeros(self.n_dof)
        for e in range(n):
            ell = (e + xi) * h
            sl = slice(2 * e, 2 * e + 4)
            s_w[sl] += rig.rhoA * h * (wq @ N)
            l_w[sl] += rig.rhoA * h * ((wq * ell) @ N)
        tip = 2 * n
        s_w[tip] += rig.m_E
        l_w[tip] += rig.m_E * rig.L
        m = rig.rhoA * rig.L + rig.m_E
        S_x = rig.rhoA * rig.L**2 / 2 + rig.m_E * rig.L
        J_xx = rig.rhoA * rig.L**3 / 3 + rig.m_E * rig.L**2
        return m, S_x, J_xx, s_w, l_w
