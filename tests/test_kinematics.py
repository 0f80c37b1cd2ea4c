"""Rigid-equivalent kinematics: home pose, round trips, analytic Jacobians and error paths."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from estimator_core.model import kinematics as kin
from estimator_core.model.kinematics import (
    KinematicsError,
    ee_velocity_rigid,
    feedthrough_matrix,
    feedthrough_table,
    forward_kinematics,
    inverse_kinematics,
    inverse_kinematics_derivatives,
    rigid_angles,
)
from estimator_core.motion.trajectories import CircleTrajectory, default_line
from estimator_core.params import HOME_POSE, RigParameters

RIG = RigParameters()
HOME_S = np.array([0.0, -0.10])

drive = st.floats(-RIG.stroke, RIG.stroke, allow_nan=False)
ee_x = st.floats(0.15, 0.76, allow_nan=False)
ee_y = st.floats(0.04, 0.84, allow_nan=False)


def _valid_s(s: np.ndarray) -> np.ndarray:
    try:
        forward_kinematics(RIG, s)
    except KinematicsError:
        assume(False)
    return s


# ----------------------------------------------------------------------------- home pose


def test_home_pose_inverse() -> None:
    np.testing.assert_allclose(inverse_kinematics(RIG, HOME_POSE), HOME_S, atol=1e-12)


def test_home_pose_forward() -> None:
    np.testing.assert_allclose(forward_kinematics(RIG, HOME_S), HOME_POSE, atol=1e-12)


def test_home_pose_joint_from_both_links() -> None:
    a1, a2 = rigid_angles(RIG, HOME_S)
    from_sled1 = np.array([RIG.x_10 + HOME_S[0], 0.0]) + RIG.l_J * np.array(
        [np.cos(a1), np.sin(a1)])
    from_sled2 = np.array([RIG.x_20 + HOME_S[1], 0.0]) + RIG.l_2 * np.array(
        [np.cos(a2), np.sin(a2)])
    np.testing.assert_allclose(from_sled1, [0.16, 0.48], atol=1e-12)
    np.testing.assert_allclose(from_sled2, [0.16, 0.48], atol=1e-12)
    assert 0 < a1 < np.pi / 2 < a2 < np.pi
    np.testing.assert_allclose(a1, np.arctan2(0.8, 0.6), atol=1e-12)


def test_home_feedthrough_hand_values() -> None:
    # c1 = 0.36, c2 = -0.14, Jy = 0.48, d = 0.5, k = L / l_J = 5/3
    expected = np.array([[1 - 5 / 3 + 5 / 3 * 0.72, 5 / 3 * 0.28], [0.35, -0.35]])
    np.testing.assert_allclose(feedthrough_matrix(RIG, HOME_S), expected, rtol=1e-12)


# ----------------------------------------------------------------------------- round trips


@settings(max_examples=300, deadline=None)
@given(drive, drive)
def test_inverse_of_forward_is_identity(s1: float, s2: float) -> None:
    s = _valid_s(np.array([s1, s2]))
    ee = forward_kinematics(RIG, s)
    np.testing.assert_allclose(inverse_kinematics(RIG, ee), s, atol=1e-10)


@settings(max_examples=300, deadline=None)
@given(ee_x, ee_y)
def test_forward_of_inverse_is_identity(x: float, y: float) -> None:
    try:
        s = inverse_kinematics(RIG, (x, y))
    except KinematicsError:
        assume(False)
    assert np.all(np.abs(s) <= RIG.stroke)
    np.testing.assert_allclose(forward_kinematics(RIG, s), [x, y], atol=1e-10)


def test_vectorised_maps_match_single_samples() -> None:
    s_grid = np.array([[0.0, -0.1], [0.05, 0.02], [-0.1, -0.15], [0.2, 0.25]])
    ee = forward_kinematics(RIG, s_grid)
    assert ee.shape == (4, 2)
    for i, s in enumerate(s_grid):
        np.testing.assert_allclose(ee[i], forward_kinematics(RIG, s), atol=1e-14)
    np.testing.assert_allclose(inverse_kinematics(RIG, ee), s_grid, atol=1e-10)
    a1, a2 = rigid_angles(RIG, s_grid)
    assert a1.shape == a2.shape == (4,)
    assert feedthrough_matrix(RIG, s_grid).shape == (4, 2, 2)


# ----------------------------------------------------------------------------- derivatives


@settings(max_examples=200, deadline=None)
@given(st.floats(-0.25, 0.25), st.floats(-0.25, 0.25))
def test_feedthrough_matches_central_differences(s1: float, s2: float) -> None:
    s = _valid_s(np.array([s1, s2]))
    h = 1e-6
    try:
        fd = np.column_stack([
            (forward_kinematics(RIG, s + h * e) - forward_kinematics(RIG, s - h * e)) / (2 * h)
            for e in np.eye(2)])
    except KinematicsError:
        assume(False)
    D = feedthrough_matrix(RIG, s)
    np.testing.assert_allclose(D, fd, rtol=1e-6, atol=1e-6 * np.abs(D).max())


@pytest.mark.parametrize("trajectory", [default_line(), CircleTrajectory((0.45, 0.72), 0.05, 2.0)])
def test_inverse_derivatives_match_finite_differences(trajectory) -> None:
    t = trajectory.motion_start + np.linspace(0.05, 0.95, 13) * trajectory.duration
    pos, vel, acc = trajectory.sample(t)
    s, sd, sdd = inverse_kinematics_derivatives(RIG, pos, vel, acc)
    np.testing.assert_allclose(s, inverse_kinematics(RIG, pos), atol=1e-14)

    def ik_at(times: np.ndarray) -> np.ndarray:
        return inverse_kinematics(RIG, trajectory.sample(times)[0])

    h1, h2 = 1e-6, 1e-4
    sd_fd = (ik_at(t + h1) - ik_at(t - h1)) / (2 * h1)
    sdd_fd = (ik_at(t + h2) - 2 * ik_at(t) + ik_at(t - h2)) / h2**2
    np.testing.assert_allclose(sd, sd_fd, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(sdd, sdd_fd, rtol=1e-4, atol=1e-4)
    assert np.abs(sd).max() > 0.05 and np.abs(sdd).max() > 0.5  # not a trivial check


def test_inverse_derivatives_single_sample_and_rest() -> None:
    s, sd, sdd = inverse_kinematics_derivatives(RIG, HOME_POSE, (0.0, 0.0), (0.0, 0.0))
    np.testing.assert_allclose(s, HOME_S, atol=1e-12)
    assert sd.shape == sdd.shape == (2,)
    np.testing.assert_array_equal(sd, 0.0)
    np.testing.assert_array_equal(sdd, 0.0)


def test_rigid_ee_velocity_consistent_with_inverse_derivatives() -> None:
    line = default_line()
    t = line.motion_start + np.linspace(0.1, 0.9, 9) * line.duration
    pos, vel, acc = line.sample(t)
    s, sd, _ = inverse_kinematics_derivatives(RIG, pos, vel, acc)
    np.testing.assert_allclose(ee_velocity_rigid(RIG, s, sd), vel, atol=1e-12)
    np.testing.assert_allclose(ee_velocity_rigid(RIG, s[3], sd[3]), vel[3], atol=1e-12)


def test_inverse_derivative_at_rest_uses_feedthrough_inverse() -> None:
    # zero velocity: EE acceleration = D_r s'' (eq. (17)), so s'' = D_r^-1 EE''
    acc = np.array([0.3, -0.2])
    s, _, sdd = inverse_kinematics_derivatives(RIG, HOME_POSE, (0.0, 0.0), acc)
    np.testing.assert_allclose(feedthrough_matrix(RIG, s) @ sdd, acc, atol=1e-12)


def test_feedthrough_table_shape() -> None:
    s_points, D = feedthrough_table(RIG, default_line())
    assert s_points.shape == (101, 2) and D.shape == (101, 2, 2)
    np.testing.assert_allclose(s_points[0], HOME_S, atol=1e-12)
    np.testing.assert_allclose(D[0], feedthrough_matrix(RIG, HOME_S), atol=1e-12)
    np.testing.assert_allclose(s_points[-1], inverse_kinematics(RIG, (0.55, 0.70)), atol=1e-12)
    assert feedthrough_table(RIG, default_line(), n=11)[1].shape == (11, 2, 2)
    with pytest.raises(ValueError, match="n >= 2"):
        feedthrough_table(RIG, default_line(), n=1)


# ----------------------------------------------------------------------------- error paths


@pytest.mark.parametrize(("ee", "pattern"), [
    ((0.40, 1.20), r"end-effector \(0\.400, 1\.200\) m is unreachable: \|y\| = 1\.200 m "
                   r"exceeds L = 1\.000 m"),
    ((0.40, -0.10), r"unreachable: y = -0\.100 m must be > 0"),
    ((0.40, 0.90), r"unreachable: joint height J_y .* = 0\.540 m exceeds l_2 = 0\.500 m"),
    ((0.45, 0.833), r"\(0\.450, 0\.833\) m is too close to a singularity .*alpha2"),
    ((0.90, 0.60), r"stroke limit: drive 2 position s2 = 0\.5270 m .* by 0\.2270 m"),
    ((np.nan, 0.5), r"not finite"),
])
def test_inverse_errors_name_pose_and_limit(ee: tuple[float, float], pattern: str) -> None:
    with pytest.raises(KinematicsError, match=pattern):
        inverse_kinematics(RIG, ee)


def test_inverse_error_names_first_offending_sample() -> None:
    ee = np.array([HOME_POSE, HOME_POSE, (0.45, 0.833), (0.40, 1.20)])
    with pytest.raises(KinematicsError, match=r"^sample 2: end-effector \(0\.450") as info:
        inverse_kinematics(RIG, ee)
    assert info.value.index == 2
    assert info.value.detail.startswith("end-effector (0.450, 0.833) m")


def test_ill_conditioned_pose_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(kin, "COND_MAX", 1.1)
    with pytest.raises(KinematicsError, match=r"ill-conditioned: cond\(D_r\) = 1\.4.* COND_MAX"):
        feedthrough_matrix(RIG, HOME_S)
    with pytest.raises(KinematicsError, match="ill-conditioned"):
        inverse_kinematics(RIG, HOME_POSE)


@pytest.mark.parametrize(("s", "pattern"), [
    ((0.40, 0.0), r"s = \(0\.400, 0\.000\) m violates the stroke limit: drive 1 .* by 0\.1000 m"),
    ((-0.30, 0.30), r"no joint position: circles .* do not intersect"),
    ((0.30, -0.10), r"wrong assembly mode: alpha2 = .* not in \(90, 180\) deg"),
    ((0.0, -0.265), r"too close to a singularity .*alpha2 = 90\.\d+ deg"),
    ((0.0, np.inf), r"not finite"),
])
def test_forward_errors(s: tuple[float, float], pattern: str) -> None:
    with pytest.raises(KinematicsError, match=pattern):
        forward_kinematics(RIG, s)


def test_feedthrough_singular_pose_raises() -> None:
    with pytest.raises(KinematicsError, match="singularity"):
        feedthrough_matrix(RIG, (0.0, -0.265))


def test_bad_shapes_raise() -> None:
    with pytest.raises(KinematicsError, match="shape"):
        inverse_kinematics(RIG, [0.4, 0.8, 0.1])
    with pytest.raises(KinematicsError, match="equal shapes"):
        inverse_kinematics_derivatives(RIG, [HOME_POSE] * 2, [(0.0, 0.0)], [(0.0, 0.0)] * 2)


def test_kinematics_error_is_value_error() -> None:
    assert issubclass(KinematicsError, ValueError)
