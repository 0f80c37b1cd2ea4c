"""Unscented transform primitives (numba), shared by the actuator filters and the DAE UKF.

Sigma points and weights follow Van der Merwe's scaled form, exactly as filterpy's
``MerweScaledSigmaPoints`` (sigma 0 = mean, then mean + columns of the lower Cholesky factor of
(n + lambda) P, then mean minus them), so filterpy can serve as the oracle in the tests.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from estimator_core._jit import njit
from estimator_core.linalg import symmetric_eigen_inplace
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
    for i in range(n):
        for j in range(n):
            S[i, j] = 0.5 * (P[i, j] + P[j, i])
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
