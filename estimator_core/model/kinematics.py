"""Rigid-equivalent kinematics of the planar two-drive manipulator.

Geometry (SI units): sled i sits at P_i = (x_i0 + s_i, 0) on the x axis.  The long link
(length L, rigid here) leaves P_1 at angle alpha_1; the revolute joint J sits on it at distance
l_J; the short link (length l_2) joins P_2 and J at angle alpha_2; the end-effector (EE) is the
long link's tip.  Assembly mode: alpha_1 in (0, 90) deg, alpha_2 in (90, 180) deg, i.e. the
joint is above the rails and sled 2 lies to the right of the joint.

Validity margins (module constants, read at call time):

* ``ANGLE_MARGIN_DEG``: each link must stay at least this far from the rails and from the
  vertical, i.e. alpha_1 in [m, 90 - m] and alpha_2 in [90 + m, 180 - m] deg.  alpha_1 -> 0 or
  alpha_2 -> 180 (joint on the rails, both links collinear) is the direct singularity where
  D_r blows up; alpha_1 -> 90 or alpha_2 -> 90 (a link vertical) is the inverse singularity
  where det D_r -> 0.  Since alpha_2 - alpha_1 lies in [2m, 180 - 2m], the links are then also
  never collinear with each other.
* ``COND_MAX``: the 2-norm condition number of D_r (eq. (17)) must not exceed this bound.  For
  the reference rig the angle margin is the binding limit (cond(D_r) <= 39 inside the stroke
  box); the bound guards other parameter sets.
* ``STROKE_TOL``: |s_i| <= stroke is checked with this round-off allowance (1e-12 m), so a
  forward/inverse round trip at the stroke end does not fail.

All functions accept one pose of shape (2,) or N poses of shape (N, 2) and raise
:class:`KinematicsError` naming the first offending sample, its pose and the violated limit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator_core.params import RigParameters

ANGLE_MARGIN_DEG: float = 2.0  # deg, distance of each link from the rails and the vertical
COND_MAX: float = 100.0  # upper bound on cond_2(D_r)
STROKE_TOL: float = 1e-12  # m, round-off allowance on |s_i| <= stroke

Array = NDArray[np.float64]
Check = tuple[NDArray[np.bool_], Callable[[int], str]]  # (failing samples, message for sample i)


class KinematicsError(ValueError):
    """A pose is unreachable, singular, ill-conditioned or outside the stroke.

    ``index`` is the offending sample (``None`` for a single pose) and ``detail`` the message
    without the ``"sample k: "`` prefix.
    """

    def __init__(self, message: str, *, index: int | None = None, detail: str | None = None):
        super().__init__(message)
        self.index = index
        self.detail = message if detail is None else detail


class PathLike(Protocol):
    """Anything with a path parameterisation p in [0, 1] -> EE position (N, 2)."""

    def path_point(self, p: ArrayLike) -> Array: ...


class _Geometry(NamedTuple):
    """Rigid-model configuration per sample (all arrays of shape (N,))."""

    p1x: Array  # sled 1 x position
    p2x: Array  # sled 2 x position
    jx: Array  # joint
    jy: Array
    c1: Array  # Jx - P1x = l_J cos(alpha_1)
    c2: Array  # Jx - P2x = l_2 cos(alpha_2)


# ----------------------------------------------------------------------------- helpers


def _as_points(value: ArrayLike, name: str) -> tuple[Array, bool]:
    """Return ``value`` as an (N, 2) float array and whether a single (2,) point was given."""
    arr = np.asarray(value, dtype=float)
    if arr.shape == (2,):
        return arr[None, :], True
    if arr.ndim == 2 and arr.shape[1] == 2:
        return arr, False
    raise KinematicsError(f"{name} must have shape (2,) or (N, 2), got shape {arr.shape}")


def _num(value: float, decimals: int = 3) -> str:
    """Fixed-point metres for sane magnitudes, scientific otherwise."""
    return f"{value:.{decimals}f}" if abs(value) < 1e4 else f"{value:.{decimals}e}"


def _ee_text(ee: Array, i: int) -> str:
    return f"end-effector ({_num(ee[i, 0])}, {_num(ee[i, 1])}) m"


def _s_text(s: Array, i: int) -> str:
    return f"configuration s = ({_num(s[i, 0])}, {_num(s[i, 1])}) m"




def _raise_first(checks: Sequence[Check], single: bool) -> None:
    """Raise for the lowest sample index failing any check, with that sample's first failure."""
    firsts = [int(np.argmax(mask)) for mask, _ in checks if mask.any()]
    if not firsts:
        return
    index = min(firsts)
    for mask, describe in checks:
        if mask[index]:
            detail = describe(index)
            break
    if single:
        raise KinematicsError(detail, index=None, detail=detail)
    raise KinematicsError(f"sample {index}: {detail}", index=index, detail=detail)


def _feedthrough(rig: RigParameters, g: _Geometry) -> Array:
    """D_r = d(EE)/d(s) from the joint geometry, eq. (17); shape (N, 2, 2).

    From (J - P_1)^2 = l_J^2 and (J - P_2)^2 = l_2^2 with d = P2x - P1x = c1 - c2:
    dJx = (c1 dP1x - c2 dP2x) / d, dJy = c1 c2 (dP2x - dP1x) / (Jy d), EE = P_1 + k (J - P_1),
    k = L / l_J; hence det D_r = k c1 c2 / (Jy d).
    """
    k = rig.L / rig.l_J
    d = g.c1 - g.c2
    with np.errstate(divide="ignore", invalid="ignore"):
        cross = k * g.c1 * g.c2 / (g.jy * d)
        D = np.empty(g.c1.shape + (2, 2))
        D[:, 0, 0] = 1.0 - k + k * g.c1 / d
        D[:, 0, 1] = -k * g.c2 / d
        D[:, 1, 0] = -cross
        D[:, 1, 1] = cross
    return D


def _condition(D: Array) -> Array:
    """2-norm condition numbers of stacked 2x2 matrices (inf where singular or non-finite)."""
    frob2 = np.sum(D * D, axis=(1, 2))
    det = np.abs(D[:, 0, 0] * D[:, 1, 1] - D[:, 0, 1] * D[:, 1, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = (frob2 + np.sqrt(np.maximum(frob2**2 - 4.0 * det**2, 0.0))) / (2.0 * det)
    return np.where(np.isfinite(cond), cond, np.inf)


def _conditioning_checks(
    rig: RigParameters, g: _Geometry, pose: Callable[[int], str]
) -> tuple[list[Check], Array]:
    """Angle-margin and condition-number checks shared by the forward and inverse maps."""
    margin = ANGLE_MARGIN_DEG
    cond_max = COND_MAX
    with np.errstate(invalid="ignore"):
        a1 = np.degrees(np.arctan2(g.jy, g.c1))
        a2 = np.degrees(np.arctan2(g.jy, g.c2))
    D = _feedthrough(rig, g)
    cond = _condition(D)
    sing = f"is too close to a singularity (margin {margin:g} deg): "
    checks: list[Check] = [
        (a1 < margin, lambda i: f"{pose(i)} {sing}alpha1 = {a1[i]:.2f} deg is near 0 deg "
                                "(long link on the rails, direct singularity: D_r unbounded)"),
        (a1 > 90.0 - margin, lambda i: f"{pose(i)} {sing}alpha1 = {a1[i]:.2f} deg is near 90 deg "
                                       "(long link vertical, det D_r -> 0)"),
        (a2 < 90.0 + margin, lambda i: f"{pose(i)} {sing}alpha2 = {a2[i]:.2f} deg is near 90 deg "
                                       "(short link vertical, det D_r -> 0)"),
        (a2 > 180.0 - margin, lambda i: f"{pose(i)} {sing}alpha2 = {a2[i]:.2f} deg is near "
                                        "180 deg (short link on the rails, direct singularity: "
                                        "D_r unbounded)"),
        (cond > cond_max, lambda i: f"{pose(i)} is ill-conditioned: cond(D_r) = {cond[i]:.3g} "
                                    f"exceeds COND_MAX = {cond_max:.3g}"),
    ]
    return checks, D


def _stroke_checks(rig: RigParameters, s: Array, pose: Callable[[int], str]) -> list[Check]:
    checks: list[Check] = []
    for j in (0, 1):
        over = np.abs(s[:, j]) > rig.stroke + STROKE_TOL
        checks.append((over, lambda i, j=j: (
            f"{pose(i)} violates the stroke limit: drive {j + 1} position s{j + 1} = "
            f"{_num(s[i, j], 4)} m exceeds |s{j + 1}| <= {rig.stroke:.3f} m by "
            f"{_num(abs(s[i, j]) - rig.stroke, 4)} m")))
    return checks


# ----------------------------------------------------------------------------- inverse map


def _inverse_geometry(
    rig: RigParameters, ee: Array, single: bool, extra: Sequence[Check] = ()
) -> tuple[_Geometry, Array]:
    """Checked inverse kinematics; returns the geometry and s (N, 2).

    All checks are evaluated first, so the error names the earliest offending sample.
    """
    x, y = ee[:, 0], ee[:, 1]
    k = rig.l_J / rig.L
    pose = partial(_ee_text, ee)
    jy = k * y
    with np.errstate(invalid="ignore", over="ignore"):
        r1 = np.sqrt(rig.L**2 - y**2)
        r2 = np.sqrt(rig.l_2**2 - jy**2)
        p1x = x - r1
        jx = p1x + k * r1
        p2x = jx + r2
        g = _Geometry(p1x=p1x, p2x=p2x, jx=jx, jy=jy, c1=k * r1, c2=-r2)
        s = np.column_stack((p1x - rig.x_10, p2x - rig.x_20))
        conditioning, _ = _conditioning_checks(rig, g, pose)
        checks: list[Check] = [
            (~np.isfinite(ee).all(axis=1), lambda i: f"{pose(i)} is not finite"),
            *extra,
            (y <= 0.0, lambda i: f"{pose(i)} is unreachable: y = {_num(y[i])} m must be > 0 "
                                 "(joint above the rails)"),
            (y >= rig.L, lambda i: f"{pose(i)} is unreachable: |y| = {_num(abs(y[i]))} m "
                                   f"{'exceeds' if y[i] > rig.L else 'reaches'} "
                                   f"L = {rig.L:.3f} m"),
            (jy >= rig.l_2, lambda i: f"{pose(i)} is unreachable: joint height J_y = (l_J/L) y "
                                      f"= {_num(jy[i])} m exceeds l_2 = {rig.l_2:.3f} m"),
            *conditioning,
            *_stroke_checks(rig, s, pose),
        ]
    _raise_first(checks, single)
    return g, s


def inverse_kinematics(rig: RigParameters, ee: ArrayLike) -> Array:
    """Drive positions s = [s1, s2] for EE position(s) (x, y), shape (2,) or (N, 2).

    P1x = x - sqrt(L^2 - y^2), J = P_1 + (l_J/L)(EE - P_1), P2x = Jx + sqrt(l_2^2 - Jy^2),
    s_i = P_ix - x_i0.  Raises :class:`KinematicsError` if unreachable (y <= 0, y >= L,
    Jy >= l_2), singular/ill-conditioned (see module docstring) or outside the stroke.
    """
    pts, single = _as_points(ee, "ee")
    _, s = _inverse_geometry(rig, pts, single)
    return s[0] if single else s


def _sqrt_derivatives(u: Array, ud: Array, udd: Array) -> tuple[Array, Array, Array]:
    """r = sqrt(u) with rd = ud / (2 r), rdd = (udd - 2 rd^2) / (2 r)."""
    r = np.sqrt(u)
    rd = ud / (2.0 * r)
    rdd = (udd - 2.0 * rd**2) / (2.0 * r)
    return r, rd, rdd


def inverse_kinematics_derivatives(
    rig: RigParameters, p: ArrayLike, pd: ArrayLike, pdd: ArrayLike
) -> tuple[Array, Array, Array]:
    """Drive position, velocity and acceleration (s, sd, sdd) for EE (p, pd, pdd).

    Exact analytic differentiation of :func:`inverse_kinematics` (values, first and second time
    derivatives propagated through both square roots); same checks as the inverse map.
    Shapes (2,) or (N, 2), all three equal.
    """
    pts, single = _as_points(p, "p")
    vel, _ = _as_points(pd, "pd")
    acc, _ = _as_points(pdd, "pdd")
    if vel.shape != pts.shape or acc.shape != pts.shape:
        raise KinematicsError(
            f"p, pd, pdd must have equal shapes, got {np.shape(p)}, {np.shape(pd)}, "
            f"{np.shape(pdd)}")
    bad = ~(np.isfinite(vel).all(axis=1) & np.isfinite(acc).all(axis=1))
    extra = [(bad, lambda i: f"{_ee_text(pts, i)} has non-finite velocity or acceleration")]
    _, s = _inverse_geometry(rig, pts, single, extra)

    k = rig.l_J / rig.L
    y = pts[:, 1]
    xd, yd = vel[:, 0], vel[:, 1]
    xdd, ydd = acc[:, 0], acc[:, 1]
    # long link: P1x = x - sqrt(L^2 - y^2)
    _, r1d, r1dd = _sqrt_derivatives(rig.L**2 - y**2, -2.0 * y * yd, -2.0 * (yd**2 + y * ydd))
    p1d, p1dd = xd - r1d, xdd - r1dd
    # joint J = (1 - k) P1 + k EE, k = l_J / L
    jy, jyd, jydd = k * y, k * yd, k * ydd
    jxd, jxdd = (1.0 - k) * p1d + k * xd, (1.0 - k) * p1dd + k * xdd
    # short link: P2x = Jx + sqrt(l_2^2 - Jy^2)
    _, r2d, r2dd = _sqrt_derivatives(rig.l_2**2 - jy**2, -2.0 * jy * jyd,
                                     -2.0 * (jyd**2 + jy * jydd))
    sd = np.column_stack((p1d, jxd + r2d))
    sdd = np.column_stack((p1dd, jxdd + r2dd))
    if single:
        return s[0], sd[0], sdd[0]
    return s, sd, sdd


# ----------------------------------------------------------------------------- forward map


def _forward_geometry(
    rig: RigParameters, s: Array, single: bool, check_stroke: bool
) -> tuple[_Geometry, Array]:
    """Checked forward geometry; returns the geometry and D_r (N, 2, 2).

    All checks are evaluated first, so the error names the earliest offending sample.
    """
    pose = partial(_s_text, s)
    p1x = rig.x_10 + s[:, 0]
    p2x = rig.x_20 + s[:, 1]
    d = p2x - p1x
    lo, hi = abs(rig.l_J - rig.l_2), rig.l_J + rig.l_2
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        a = (d**2 + rig.l_J**2 - rig.l_2**2) / (2.0 * np.where(d == 0.0, np.nan, d))
        jy2 = rig.l_J**2 - a**2
        jy = np.sqrt(np.where(jy2 > 0.0, jy2, np.nan))
        c1, c2 = a, a - d
        g = _Geometry(p1x=p1x, p2x=p2x, jx=p1x + a, jy=jy, c1=c1, c2=c2)
        a1 = np.degrees(np.arctan2(jy, c1))
        a2 = np.degrees(np.arctan2(jy, c2))
        conditioning, D = _conditioning_checks(rig, g, pose)
        checks: list[Check] = [
            (~np.isfinite(s).all(axis=1), lambda i: f"{pose(i)} is not finite"),
            *(_stroke_checks(rig, s, pose) if check_stroke else []),
            (~(jy2 > 0.0), lambda i: (
                f"{pose(i)} has no joint position: circles of radius l_J = {rig.l_J:.3f} m "
                f"around sled 1 and l_2 = {rig.l_2:.3f} m around sled 2 do not intersect above "
                f"the rails (sled distance {_num(d[i])} m, need {lo:.3f} m < distance < "
                f"{hi:.3f} m)")),
            (c1 <= 0.0, lambda i: f"{pose(i)} gives the wrong assembly mode: alpha1 = "
                                  f"{a1[i]:.2f} deg is not in (0, 90) deg (joint left of sled 1)"),
            (c2 >= 0.0, lambda i: f"{pose(i)} gives the wrong assembly mode: alpha2 = "
                                  f"{a2[i]:.2f} deg is not in (90, 180) deg "
                                  "(joint right of sled 2)"),
            *conditioning,
        ]
    _raise_first(checks, single)
    return g, D


def forward_kinematics(rig: RigParameters, s: ArrayLike) -> Array:
    """EE position(s) for drive positions s, shape (2,) or (N, 2).

    The joint is the intersection (y > 0) of the circles of radius l_J around P_1 and l_2 around
    P_2; EE = P_1 + (L/l_J)(J - P_1).  Raises :class:`KinematicsError` outside the stroke, if the
    circles do not intersect, for the wrong assembly mode, or near a singularity.
    """
    pts, single = _as_points(s, "s")
    g, _ = _forward_geometry(rig, pts, single, check_stroke=True)
    k = rig.L / rig.l_J
    ee = np.column_stack((g.p1x + k * g.c1, k * g.jy))
    return ee[0] if single else ee


def rigid_angles(rig: RigParameters, s: ArrayLike) -> tuple[Array, Array]:
    """Link angles (alpha1, alpha2) in rad of the rigid model at drive positions s.

    Scalars (0-d arrays) for s of shape (2,), arrays (N,) for (N, 2).  Same geometric and
    singularity checks as :func:`forward_kinematics`, but no stroke check (pure geometry).
    """
    pts, single = _as_points(s, "s")
    g, _ = _forward_geometry(rig, pts, single, check_stroke=False)
    a1 = np.arctan2(g.jy, g.c1)
    a2 = np.arctan2(g.jy, g.c2)
    return (a1[0], a2[0]) if single else (a1, a2)


def feedthrough_matrix(rig: RigParameters, s: ArrayLike) -> Array:
    """Rigid feedthrough matrix D_r(s) = d(EE)/d(s), eq. (17); (2, 2) or (N, 2, 2).

    EE acceleration = D_r s'' at zero drive velocity.  Analytic (see ``_feedthrough``).  Raises
    :class:`KinematicsError` at singular poses (angle margin) or if cond_2(D_r) > COND_MAX; no
    stroke check.
    """
    pts, single = _as_points(s, "s")
    _, D = _forward_geometry(rig, pts, single, check_stroke=False)
    return D[0] if single else D


def feedthrough_table(
    rig: RigParameters, trajectory: PathLike, n: int = 101
) -> tuple[Array, Array]:
    """D_r at n poses, uniform in the path parameter p = 0..1 (the paper's 101 linearisations).

    Returns (s_points (n, 2), D (n, 2, 2)).
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"feedthrough_table needs an integer n >= 2, got {n!r}")
    p = np.linspace(0.0, 1.0, int(n))
    s_points = inverse_kinematics(rig, np.asarray(trajectory.path_point(p), dtype=float))
    return s_points, feedthrough_matrix(rig, s_points)


def ee_velocity_rigid(rig: RigParameters, s: ArrayLike, sd: ArrayLike) -> Array:
    """Rigid EE velocity D_r(s) sd; shapes (2,) or (N, 2)."""
    D = feedthrough_matrix(rig, s)
    vel, _ = _as_points(sd, "sd")
    if D.ndim == 2:
        if np.shape(sd) != (2,):
            raise KinematicsError(f"sd must have shape (2,) like s, got {np.shape(sd)}")
        return D @ vel[0]
    if vel.shape[0] != D.shape[0] or np.ndim(sd) != 2:
        raise KinematicsError(f"sd must have shape {(D.shape[0], 2)} like s, got {np.shape(sd)}")
    return np.einsum("nij,nj->ni", D, vel)
