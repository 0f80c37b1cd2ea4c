"""Points of the rig's links for drawing: the deformed long link, the short link, the sleds.

Pure kernel (numpy only, no I/O): arrays in, arrays out. Geometry and notation as in
:mod:`estimator_core.model.dynamics` (floating frame of reference of the long link), with
q = [alpha_1, alpha_2, q_e] (length 2 + n_modes) and s = [s_1, s_2]:

* sled i at P_i = (x_i0 + s_i, 0) on its rail (y = 0);
* long link, arc position 0 <= l <= L from the pin on sled 1, deflection
  w(l) = phi(l)^T q_e with phi(l) = ``ModalBasis.shape([l], 0)``,
  e_1 = (cos alpha_1, sin alpha_1), e_2 = (-sin alpha_1, cos alpha_1)::

      r(l) = P_1 + l e_1 + g w(l) e_2
           = (x_10 + s_1 + l cos alpha_1 - g w(l) sin alpha_1,
              l sin alpha_1 + g w(l) cos alpha_1)

  where g is the drawing's deformation exaggeration (g = 1: true scale). With g = 1, r(L) is
  :func:`estimator_core.model.dynamics.ee_position_into` (the tip model without the estimator's
  quasi-static correction of the left-out modes);
* short (rigid) link from P_2 to P_2 + l_2 (cos alpha_2, sin alpha_2). In a closed
  configuration (loop constraint (1b)) its end is the joint r(l_J) of the long link (g = 1).

Usage: build a :class:`LinkSampling` once per modal basis (:func:`link_sampling`; it evaluates
the mode shapes at the drawing's points), then call :func:`long_link_points` /
:func:`short_link_points` / :func:`sled_points` per frame (no mode-shape evaluation there; an
``out`` array may be passed to avoid allocation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DEFAULT_POINTS = 101  # points along the long link (plus l_J if it is not among them)


@dataclass(frozen=True, eq=False)
class LinkSampling:
    """The long link's drawing points and the rig geometry the kernels need.

    ``positions`` (m,) arc positions from 0 to L, ascending, with l_J among them at
    ``joint_index``; ``shape`` (m, n_modes) the mode shapes phi(positions)."""

    positions: np.ndarray
    shape: np.ndarray
    joint_index: int
    x_10: float
    x_20: float
    l_J: float
    l_2: float
    L: float

    @property
    def n_modes(self) -> int:
        return int(self.shape.shape[1])

    @property
    def n_points(self) -> int:
        return int(self.positions.shape[0])


def link_sampling(basis, n_points: int = DEFAULT_POINTS) -> LinkSampling:
    """Sample the long link of ``basis`` (an :class:`estimator_core.model.modes.ModalBasis`, or
    anything with ``.rig`` and ``.shape(positions, 0)``) at ``n_points`` equidistant arc
    positions 0..L, plus the joint position l_J when it is not one of them."""
    if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) \
            or not 2 <= n_points <= 10_000:
        raise ValueError(f"n_points must be an integer in [2, 10000], got {n_points!r}")
    rig = basis.rig
    L, l_J = float(rig.L), float(rig.l_J)
    pos = np.linspace(0.0, L, int(n_points))
    j = int(np.argmin(np.abs(pos - l_J)))
    if abs(pos[j] - l_J) <= 1e-12 * L:
        pos[j] = l_J
    else:
        pos = np.sort(np.append(pos, l_J))
        j = int(np.searchsorted(pos, l_J))
    shape = np.ascontiguousarray(np.asarray(basis.shape(pos, 0), dtype=np.float64))
    if shape.ndim != 2 or shape.shape[0] != pos.shape[0]:
        raise ValueError(f"basis.shape returned shape {shape.shape}, expected "
                         f"({pos.shape[0]}, n_modes)")
    pos.setflags(write=False)
    shape.setflags(write=False)
    return LinkSampling(positions=pos, shape=shape, joint_index=j, x_10=float(rig.x_10),
                        x_20=float(rig.x_20), l_J=l_J, l_2=float(rig.l_2), L=L)


def _pose(sampling: LinkSampling, q, s) -> tuple[np.ndarray, np.ndarray]:
    q = np.asarray(q, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    f = 2 + sampling.n_modes
    if q.shape != (f,):
        raise ValueError(f"q must be [alpha_1, alpha_2, q_e] with 2 + n_modes = {f} entries, "
                         f"got shape {q.shape}")
    if s.shape != (2,):
        raise ValueError(f"s must be [s_1, s_2] (shape (2,)), got shape {s.shape}")
    return q, s


def long_link_points(sampling: LinkSampling, q, s, exaggeration: float = 1.0,
                     out: np.ndarray | None = None) -> np.ndarray:
    """Points r(l) of the long link at ``sampling.positions`` (m, 2), deflection scaled by
    ``exaggeration`` (>= 0; 1 = true scale). Non-finite inputs give non-finite points."""
    q, s = _pose(sampling, q, s)
    g = float(exaggeration)
    if not (math.isfinite(g) and g >= 0.0):
        raise ValueError(f"exaggeration must be a finite number >= 0, got {exaggeration!r}")
    m = sampling.n_points
    if out is None:
        out = np.empty((m, 2))
    elif out.shape != (m, 2) or out.dtype != np.float64:
        raise ValueError(f"out must be a float64 array of shape ({m}, 2), got "
                         f"{out.dtype} {out.shape}")
    sa, ca = math.sin(q[0]), math.cos(q[0])
    w = sampling.shape @ q[2:]
    if g != 1.0:
        w *= g
    lpos = sampling.positions
    np.multiply(lpos, ca, out=out[:, 0])
    out[:, 0] -= w * sa
    out[:, 0] += sampling.x_10 + s[0]
    np.multiply(lpos, sa, out=out[:, 1])
    out[:, 1] += w * ca
    return out


def joint_point(sampling: LinkSampling, q, s, exaggeration: float = 1.0) -> np.ndarray:
    """r(l_J), the joint on the long link (2,)."""
    q, s = _pose(sampling, q, s)
    sa, ca = math.sin(q[0]), math.cos(q[0])
    w = float(exaggeration) * float(sampling.shape[sampling.joint_index] @ q[2:])
    return np.array([sampling.x_10 + s[0] + sampling.l_J * ca - w * sa,
                     sampling.l_J * sa + w * ca])


def short_link_points(sampling: LinkSampling, q, s) -> np.ndarray:
    """The short link's end points (2, 2): row 0 the pin on sled 2, row 1 its free end (the
    joint in a closed configuration)."""
    q, s = _pose(sampling, q, s)
    x2 = sampling.x_20 + s[1]
    return np.array([[x2, 0.0],
                     [x2 + sampling.l_2 * math.cos(q[1]), sampling.l_2 * math.sin(q[1])]])


def sled_points(sampling: LinkSampling, s) -> np.ndarray:
    """Pin positions of the sleds (2, 2): row i = (x_i0 + s_i, 0)."""
    s = np.asarray(s, dtype=np.float64)
    if s.shape != (2,):
        raise ValueError(f"s must be [s_1, s_2] (shape (2,)), got shape {s.shape}")
    return np.array([[sampling.x_10 + s[0], 0.0], [sampling.x_20 + s[1], 0.0]])
