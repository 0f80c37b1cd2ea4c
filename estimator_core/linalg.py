"""Small dense linear algebra kernels (numba), sized for f <= 12 coordinates.

Hand-written so that the hot loops avoid LAPACK call overhead on 2x2 ... 16x16 matrices.
"""

from __future__ import annotations

import numpy as np

from ._jit import njit


@njit
def solve_linear(A, b):
    """Solve A x = b by Gaussian elimination with partial pivoting (A, b are not modified)."""
    return solve_linear_inplace(A.copy(), b.copy())


@njit
def solve_linear_inplace(M, x):
    """Solve M y = x in place: M is overwritten by its factors and x by the solution y."""
    n = M.shape[0]
    for k in range(n):
        p = k
        best = abs(M[k, k])
        for i in range(k + 1, n):
            v = abs(M[i, k])
            if v > best:
                best = v
                p = i
        if p != k:
            for j in range(n):
                t = M[k, j]
                M[k, j] = M[p, j]
                M[p, j] = t
            t = x[k]
            x[k] = x[p]
            x[p] = t
        piv = M[k, k]
        for i in range(k + 1, n):
            fac = M[i, k] / piv
            if fac != 0.0:
                for j in range(k + 1, n):
                    M[i, j] -= fac * M[k, j]
                x[i] -= fac * x[k]
    for k in range(n - 1, -1, -1):
        s = x[k]
        for j in range(k + 1, n):
            s -= M[k, j] * x[j]
        x[k] = s / M[k, k]
    return x


@njit
def invert_into(A, Ainv):
    """Ainv = A^{-1} by Gauss-Jordan elimination with partial pivoting; A is overwritten."""
    m = A.shape[0]
    for i in range(m):
        for j in range(m):
            Ainv[i, j] = 1.0 if i == j else 0.0
    for col in range(m):
        p = col
        for r in range(col + 1, m):
            if abs(A[r, col]) > abs(A[p, col]):
                p = r
        if p != col:
            for j in range(m):
                A[col, j], A[p, j] = A[p, j], A[col, j]
                Ainv[col, j], Ainv[p, j] = Ainv[p, j], Ainv[col, j]
        piv = A[col, col]
        for j in range(m):
            A[col, j] /= piv
            Ainv[col, j] /= piv
        for r in range(m):
            if r != col:
                fac = A[r, col]
                if fac != 0.0:
                    for j in range(m):
                        A[r, j] -= fac * A[col, j]
                        Ainv[r, j] -= fac * Ainv[col, j]
    return Ainv


@njit
def householder_qr_into(W, Q, R, v):
    """Full Householder QR of a tall W (m x k) without allocation: W = Q[:, :k] R for the W
    given; W is overwritten (work), Q (m x m) orthogonal and R (k x k) upper triangular are the
    results, v (m,) is scratch. Used on C^T for eq. (4): Q = [Q_c J_c]."""
    m, k = W.shape
    for i in range(m):
        for j in range(m):
            Q[i, j] = 1.0 if i == j else 0.0
    for j in range(k):
        normx = 0.0
        for i in range(j, m):
            normx += W[i, j] * W[i, j]
        normx = np.sqrt(normx)
        if normx == 0.0:
            continue
        alpha = -normx if W[j, j] >= 0.0 else normx
        for i in range(m):
            v[i] = 0.0
        for i in range(j, m):
            v[i] = W[i, j]
        v[j] -= alpha
        vn2 = 0.0
        for i in range(j, m):
            vn2 += v[i] * v[i]
        if vn2 == 0.0:
            continue
        for col in range(k):
            s = 0.0
            for i in range(j, m):
                s += v[i] * W[i, col]
            s *= 2.0 / vn2
            for i in range(j, m):
                W[i, col] -= s * v[i]
        for r in range(m):
            s = 0.0
            for i in range(j, m):
                s += Q[r, i] * v[i]
            s *= 2.0 / vn2
            for i in range(j, m):
                Q[r, i] -= s * v[i]
    for i in range(k):
        for col in range(k):
            R[i, col] = W[i, col] if col >= i else 0.0
