"""Unscented transform primitives (numba), shared by the actuator filters and the DAE UKF.

The measurement update of both, :func:`kalman_update_into`, is one kernel too.

Sigma points and weights follow Van der Merwe's scaled form, exactly as filterpy's
``MerweScaledSigmaPoints`` (sigma 0 = mean, then mean + columns of the lower Cholesky factor of
(n + lambda) P, then mean minus them), so filterpy can serve as the oracle in the tests.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from estimator_core._jit import njit
from estimator_core.linalg import symmetric_eigen_inplace, symmetrize_into
from estimator_core.params import ParameterError


class SigmaWeights(NamedTuple):
    """Merwe scaled sigma-point weights; ``scale`` = n + lambda."""

    Wm: np.ndarray
    Wc: np.ndarray
    scale: float


def merwe_weights(n: int, alpha: float, beta: float, kappa: float) -> SigmaWeights:
    """Weights of filterpy's MerweScaledSigmaPoints(n, alpha, beta, kappa)."""
    if not (isinstance(n, int) and n >= 1):
        raise ParameterError(f"sigma-point dimension must be an integer >= 1, got {n!r}")
    if not (math.isfinite(alpha) and 0 < alpha <= 1):
        raise ParameterError(f"sigma-point alpha must lie in (0, 1], got {alpha!r}")
    if not (math.isfinite(beta) and beta >= 0):
        raise ParameterError(f"sigma-point beta must be >= 0, got {beta!r}")
    lam = alpha**2 * (n + kappa) - n
    if not n + lam > 0:
        raise ParameterError(f"n + lambda = {n + lam} must be > 0 (alpha={alpha}, kappa={kappa})")
    c = 0.5 / (n + lam)
    Wm = np.full(2 * n + 1, c)
    Wc = np.full(2 * n + 1, c)
    Wm[0] = lam / (n + lam)
    Wc[0] = lam / (n + lam) + (1 - alpha**2 + beta)
    return SigmaWeights(Wm, Wc, float(n + lam))


@njit
def cholesky_into(A, L):
    """Lower Cholesky factor of the symmetric part of A into L; False if A is not PD."""
    n = A.shape[0]
    for i in range(n):
        for j in range(n):
            L[i, j] = 0.0
    for j in range(n):
        s = 0.5 * (A[j, j] + A[j, j])
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            s = 0.5 * (A[i, j] + A[j, i])
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    return True


@njit
def repair_covariance(P, floor, S, V, w):
    """Make P symmetric positive definite: symmetrise, clip eigenvalues below ``floor``.

    S, V (n, n) and w (n,) are scratch (no allocation: this runs inside the estimator loop).
    Returns the number of eigenvalues that were clipped.
    """
    n = P.shape[0]
    symmetrize_into(P, S)
    symmetric_eigen_inplace(S, V, w)
    clipped = 0
    for i in range(n):
        if w[i] < floor:
            w[i] = floor
            clipped += 1
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += V[i, k] * w[k] * V[j, k]
            P[i, j] = acc
    return clipped


@njit
def sigma_points_into(x, P, scale, L, X, floor):
    """Sigma points (2n+1, n) of mean x and covariance P into X; L is scratch (n, n).

    If the Cholesky factorisation fails, P is repaired in place (symmetrised, eigenvalues
    clipped at ``floor``) and the factorisation repeated. Returns 1 if a repair was needed.
    """
    n = x.shape[0]
    repaired = 0
    if not cholesky_into(P, L):
        # X (2n+1, n) is free until the sigma points are written: scratch for the repair
        repair_covariance(P, floor, X[:n], X[n:2 * n], X[2 * n])
        repaired = 1
        if not cholesky_into(P, L):
            for i in range(n):
                for j in range(n):
                    L[i, j] = 0.0
                L[i, i] = np.sqrt(max(P[i, i], floor))
    r = np.sqrt(scale)
    for j in range(n):
        X[0, j] = x[j]
    for i in range(n):
        for j in range(n):
            d = r * L[j, i]
            X[1 + i, j] = x[j] + d
            X[1 + n + i, j] = x[j] - d
    return repaired


@njit
def unscented_mean_into(X, Wm, mean):
    n = X.shape[1]
    for j in range(n):
        acc = 0.0
        for i in range(X.shape[0]):
            acc += Wm[i] * X[i, j]
        mean[j] = acc


@njit
def unscented_cov_into(X, mean_x, Y, mean_y, Wc, out):
    """sum_i Wc_i (X_i - mean_x)(Y_i - mean_y)^T into out."""
    nx = X.shape[1]
    ny = Y.shape[1]
    for a in range(nx):
        for b in range(ny):
            out[a, b] = 0.0
    for i in range(X.shape[0]):
        w = Wc[i]
        for a in range(nx):
            da = w * (X[i, a] - mean_x[a])
            for b in range(ny):
                out[a, b] += da * (Y[i, b] - mean_y[b])


@njit(inline="always")  # called once per step: inlined, no call cost
def kalman_update_into(x, P, ym, y, S, Pxy, accept, Sa, La, G, e):
    """Kalman measurement update in place over the outputs j with accept[j] != 0:
    x <- x + K (y - ym), P <- P - K S_a K^T with K = Pxy_a S_a^{-1} (the UKF update with the
    unscented predicted output ym, innovation covariance S = Pyy + R and cross covariance Pxy;
    for a linear model, Pxy = P H^T and S = H P H^T + R, the textbook Kalman update).

    x (n,), P (n, n): predicted mean and covariance in, posterior out. ym, y, accept (ny,):
    predicted output, measurement (read only where accepted: NaN elsewhere is fine), gating
    decision; S (ny, ny), Pxy (n, ny). Work, overwritten: Sa, La (ny, ny), G (n, ny), e (ny,);
    the compaction runs in index order, so Sa may be S, G may be Pxy and e may be y (all then
    overwritten). K is applied through the Cholesky factor L of S_a (S_a must be positive
    definite): whitened innovation e = L^{-1} nu, G = Pxy_a L^{-T}, x += G e, P -= G G^T.

    Returns (number of outputs used, NIS nu^T S_a^{-1} nu); (0, NaN) and x, P unchanged if
    none is accepted or S_a is not positive definite.
    """
    ny = ym.shape[0]
    n = x.shape[0]
    na = 0
    for gi in range(ny):  # the accepted outputs, compacted: nu, S_a, Pxy_a
        if accept[gi] == 0.0:
            continue
        e[na] = y[gi] - ym[gi]
        ja = 0
        for gj in range(ny):
            if accept[gj] == 0.0:
                continue
            Sa[na, ja] = S[gi, gj]
            ja += 1
        for r in range(n):
            G[r, na] = Pxy[r, gi]
        na += 1
    if na == 0:
        return 0, np.nan
    if na == 1:  # the 1 x 1 factor without the call (the actuator filters, n_e = 1)
        if not Sa[0, 0] > 0.0:
            return 0, np.nan
        La[0, 0] = np.sqrt(Sa[0, 0])
    elif not cholesky_into(Sa[:na, :na], La[:na, :na]):
        return 0, np.nan
    Lc = La[:na, :na]
    # whitened innovation e = L^{-1} nu (forward substitution in place); NIS = e . e
    nis = 0.0
    for i in range(na):
        s = e[i]
        for k in range(i):
            s -= Lc[i, k] * e[k]
        e[i] = s / Lc[i, i]
        nis += e[i] * e[i]
    # G = Pxy_a L^{-T}: solve G L^T = Pxy_a row by row (in place)
    for r in range(n):
        for i in range(na):
            s = G[r, i]
            for k in range(i):
                s -= G[r, k] * Lc[i, k]
            G[r, i] = s / Lc[i, i]
    for r in range(n):  # x+ = x + G e
        acc = 0.0
        for i in range(na):
            acc += G[r, i] * e[i]
        x[r] += acc
    for r in range(n):  # P+ = P - G G^T
        for s_ in range(n):
            acc = 0.0
            for i in range(na):
                acc += G[r, i] * G[s_, i]
            P[r, s_] -= acc
    return na, nis
