"""Trajectories, the C^3 rest-to-rest profile and the drive feedforward with its limit checks."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from estimator_core.model.kinematics import inverse_kinematics
from estimator_core.motion.trajectories import (
    CircleTrajectory,
    Feedforward,
    LineTrajectory,
    PointToPointTrajectory,
    TrajectoryError,
    default_line,
    feedforward,
    profile,
    rest_to_rest,
    validate_trajectory,
)
from estimator_core.params import HOME_POSE, RigParameters

RIG = RigParameters()
CIRCLE = CircleTrajectory(center=(0.45, 0.72), radius=0.05, duration=2.0)
P2P = PointToPointTrajectory(waypoints=((0.40, 0.80), (0.50, 0.75), (0.45, 0.62)), duration=1.5,
                             hold_before=0.5, hold_after=0.25)


# ----------------------------------------------------------------------------- profile


def test_profile_boundary_values() -> None:
    p, dp, ddp, dddp = profile(np.array([0.0, 1.0]))
    np.testing.assert_array_equal(p, [0.0, 1.0])
    for d in (dp, ddp, dddp):
        np.testing.assert_allclose(d, 0.0, atol=1e-12)
    np.testing.assert_allclose(profile(0.5)[0], 0.5, atol=1e-15)
    np.testing.assert_allclose(profile(0.5)[1], 140 / 64, atol=1e-12)  # peak velocity factor


def test_profile_is_clipped_and_monotone() -> None:
    p, dp, ddp, dddp = profile(np.array([-0.5, 1.5]))
    np.testing.assert_array_equal(p, [0.0, 1.0])
    for d in (dp, ddp, dddp):
        np.testing.assert_array_equal(d, 0.0)
    tau = np.linspace(0, 1, 1001)
    assert np.all(np.diff(profile(tau)[0]) > 0)


def test_profile_derivatives_match_finite_differences() -> None:
    tau = np.linspace(0.02, 0.98, 49)
    h = 1e-6
    for order in range(3):
        fd = (profile(tau + h)[order] - profile(tau - h)[order]) / (2 * h)
        np.testing.assert_allclose(profile(tau)[order + 1], fd, rtol=1e-7, atol=1e-6)


def test_time_profile_derivatives_match_finite_differences() -> None:
    duration = 0.7
    t = np.linspace(0.01, 0.69, 35)
    h = 1e-6
    values = rest_to_rest(t, duration)
    for order in range(3):
        fd = (rest_to_rest(t + h, duration)[order] - rest_to_rest(t - h, duration)[order]) / (2 * h)
        np.testing.assert_allclose(values[order + 1], fd, rtol=1e-6, atol=1e-5)


# ----------------------------------------------------------------------------- trajectories


@pytest.mark.parametrize("trajectory", [default_line(), CIRCLE, P2P])
def test_sample_shapes_holds_and_continuity(trajectory) -> None:
    dt = 1e-3
    t = np.arange(0.0, trajectory.total_duration + dt / 2, dt)
    pos, vel, acc = trajectory.sample(t)
    assert pos.shape == vel.shape == acc.shape == (t.size, 2)
    assert trajectory.total_duration == pytest.approx(
        trajectory.motion_start + trajectory.duration + trajectory.hold_after)
    assert trajectory.motion_end == pytest.approx(trajectory.motion_start + trajectory.duration)
    hold = (t <= trajectory.motion_start) | (t >= trajectory.motion_end)
    np.testing.assert_allclose(vel[hold], 0.0, atol=1e-12)
    np.testing.assert_allclose(acc[hold], 0.0, atol=1e-9)
    np.testing.assert_allclose(pos[t <= trajectory.motion_start] - trajectory.start_point, 0.0,
                               atol=1e-12)
    np.testing.assert_allclose(pos[t >= trajectory.motion_end] - trajectory.end_point, 0.0,
                               atol=1e-12)
    # continuity: steps bounded by the peak speed / acceleration, velocity = d(pos)/dt
    speed = np.linalg.norm(vel, axis=1).max()
    assert np.linalg.norm(np.diff(pos, axis=0), axis=1).max() <= 1.01 * speed * dt
    assert np.linalg.norm(np.diff(vel, axis=0), axis=1).max() <= 1.01 * np.abs(acc).max() * 2 * dt
    np.testing.assert_allclose((pos[2:] - pos[:-2]) / (2 * dt), vel[1:-1], atol=1e-4 * speed)
    np.testing.assert_allclose((vel[2:] - vel[:-2]) / (2 * dt), acc[1:-1],
                               atol=1e-3 * np.abs(acc).max())


def test_scalar_time_gives_one_row() -> None:
    pos, vel, acc = default_line().sample(0.0)
    assert pos.shape == vel.shape == acc.shape == (1, 2)
    np.testing.assert_allclose(pos[0], HOME_POSE)


def test_default_line() -> None:
    line = default_line()
    assert line.start == (0.40, 0.80) and line.end == (0.55, 0.70)
    assert (line.duration, line.hold_before, line.hold_after) == (0.5, 1.0, 1.0)
    assert line.total_duration == 2.5 and line.motion_start == 1.0 and line.motion_end == 1.5
    np.testing.assert_allclose(line.path_point(0.5), [0.475, 0.75])
    assert line.path_point(np.linspace(0, 1, 5)).shape == (5, 2)


def test_circle_geometry() -> None:
    t = np.linspace(0, CIRCLE.total_duration, 2001)
    pos, vel, _ = CIRCLE.sample(t)
    np.testing.assert_allclose(np.linalg.norm(pos - CIRCLE.center, axis=1), CIRCLE.radius)
    np.testing.assert_allclose(np.einsum("ij,ij->i", pos - CIRCLE.center, vel), 0.0, atol=1e-12)
    np.testing.assert_allclose(CIRCLE.start_point, [0.45, 0.77])
    np.testing.assert_allclose(CIRCLE.end_point, CIRCLE.start_point, atol=1e-12)
    np.testing.assert_allclose(CIRCLE.path_point(0.25), [0.40, 0.72], atol=1e-12)
    half = CircleTrajectory((0.45, 0.72), 0.05, 1.0, turns=0.5, start_angle=0.0)
    np.testing.assert_allclose(half.end_point, [0.40, 0.72], atol=1e-12)


def test_point_to_point_stops_at_waypoints() -> None:
    lengths = np.hypot(*np.diff(np.array(P2P.waypoints), axis=0).T)
    np.testing.assert_allclose(P2P.segment_durations, P2P.duration * lengths / lengths.sum())
    assert P2P.segment_durations.sum() == pytest.approx(P2P.duration)
    boundaries = np.append(P2P.segment_starts, P2P.motion_end)
    pos, vel, acc = P2P.sample(boundaries)
    np.testing.assert_allclose(pos, P2P.waypoints, atol=1e-12)
    np.testing.assert_allclose(vel, 0.0, atol=1e-12)
    np.testing.assert_allclose(acc, 0.0, atol=1e-9)
    np.testing.assert_allclose(P2P.path_point(0.0), P2P.waypoints[0])
    np.testing.assert_allclose(P2P.path_point(1.0), P2P.waypoints[-1])
    mid = P2P.sample(P2P.segment_starts[1] + 0.5 * P2P.segment_durations[1])[0][0]
    np.testing.assert_allclose(mid, np.mean(P2P.waypoints[1:], axis=0), atol=1e-12)


@pytest.mark.parametrize(("make", "pattern"), [
    (lambda: LineTrajectory((0.4, 0.8), (0.5, 0.7), duration=0.0), r"duration must be > 0"),
    (lambda: LineTrajectory((0.4, 0.8), (0.5, 0.7), duration=math.nan), r"duration must be fin"),
    (lambda: LineTrajectory((0.4, 0.8), (0.5, 0.7), 0.5, hold_before=-1.0),
     r"hold_before must be >= 0"),
    (lambda: LineTrajectory((0.4, math.inf), (0.5, 0.7), 0.5), r"start must be finite"),
    (lambda: LineTrajectory((0.4, 0.8, 0.1), (0.5, 0.7), 0.5), r"start must be a point"),
    (lambda: LineTrajectory((0.4, 0.8), (0.4, 0.8), 0.5),
     r"^a line needs an end point different from its start: start and end are both "
     r"\(0\.4, 0\.8\) m"),
    (lambda: LineTrajectory((0.4, 0.8), (0.5, 0.7), "1"), r"duration must be a real number"),
    (lambda: CircleTrajectory((0.45, 0.72), 0.0, 1.0), r"radius must be > 0"),
    (lambda: CircleTrajectory((0.45, 0.72), 0.05, 1.0, turns=0.0), r"turns must be > 0"),
    (lambda: PointToPointTrajectory(((0.4, 0.8),), 1.0),
     r"^a point-to-point motion needs at least 2 waypoints, got 1"),
    (lambda: PointToPointTrajectory(((0.4, 0.8), (0.5, 0.7), (0.5, 0.7)), 1.0),
     r"^waypoints 2 and 3 \(counting from 1\) are the same point \(0\.5, 0\.7\) m: "
     r"consecutive waypoints must differ"),
])
def test_construction_is_validated(make, pattern: str) -> None:
    with pytest.raises(TrajectoryError, match=pattern) as info:
        make()
    # the messages reach the CLI and the API: plain words, no class names (issue 10)
    assert not re.search(r"\b[A-Z][a-z]+(?:[A-Z][a-z]*)+\b", str(info.value)), info.value


def test_path_parameter_outside_unit_interval_raises() -> None:
    with pytest.raises(TrajectoryError, match=r"\[0, 1\]"):
        default_line().path_point(1.5)


def test_trajectories_are_frozen() -> None:
    with pytest.raises(AttributeError):
        default_line().duration = 1.0  # type: ignore[misc]


# ----------------------------------------------------------------------------- feedforward


def test_default_line_feedforward_within_limits() -> None:
    line = default_line()
    ff = feedforward(RIG, line)
    n = round(line.total_duration / RIG.T) + 1
    assert isinstance(ff, Feedforward)
    assert ff.t.shape == (n,) and ff.s_d.shape == ff.sd_d.shape == ff.sdd_d.shape == (n, 2)
    np.testing.assert_allclose(ff.t[[0, -1]], [0.0, line.total_duration])
    np.testing.assert_allclose(ff.t[1] - ff.t[0], RIG.T)
    assert np.abs(ff.s_d).max() <= RIG.stroke
    assert np.abs(ff.sd_d).max() <= RIG.v_max
    assert np.abs(ff.sdd_d).max() <= RIG.a_max
    np.testing.assert_allclose(ff.s_d[0], inverse_kinematics(RIG, line.start), atol=1e-12)
    np.testing.assert_allclose(ff.s_d[-1], inverse_kinematics(RIG, line.end), atol=1e-12)
    np.testing.assert_allclose(ff.s_d[0], [0.0, -0.10], atol=1e-12)
    np.testing.assert_allclose(ff.ee_des[-1], line.end, atol=1e-12)
    rest = (ff.t < line.motion_start) | (ff.t > line.motion_end)
    np.testing.assert_allclose(ff.sd_d[rest], 0.0, atol=1e-12)
    assert np.abs(ff.sd_d).max() > 0.5  # it does move
    with pytest.raises(ValueError):
        ff.s_d[0, 0] = 1.0  # read-only


@pytest.mark.parametrize("trajectory", [CIRCLE, P2P])
def test_other_trajectories_feasible(trajectory) -> None:
    ff = feedforward(RIG, trajectory, T=1e-3)
    assert ff.ee_des.shape == ff.s_d.shape
    np.testing.assert_allclose(ff.s_d[-1], inverse_kinematics(RIG, trajectory.end_point),
                               atol=1e-12)
    validate_trajectory(RIG, trajectory)


@pytest.mark.parametrize(("trajectory", "pattern"), [
    (LineTrajectory((0.40, 0.80), (0.55, 0.70), duration=0.01),
     r"velocity limit: drive 2 at t = 1\.\d{4} s has \|ds2/dt\| = [\d.]+ m/s > 2\.000 m/s"),
    (LineTrajectory((0.40, 0.80), (0.42, 0.78), duration=0.10),
     r"acceleration limit: drive 2 at t = 1\.\d{4} s has \|d2s2/dt2\| = [\d.]+ m/s\^2 > 30\.000"),
    (LineTrajectory((0.40, 0.80), (0.75, 0.50), duration=0.5),
     r"at t = 1\.\d{4} s: end-effector \(.*\) m violates the stroke limit: drive 2 position s2"),
    (LineTrajectory((0.40, 0.80), (0.40, 1.20), duration=0.5),
     r"at t = 1\.\d{4} s: end-effector \(0\.400, 0\.83\d\) m is too close to a singularity"),
    (LineTrajectory((0.40, 1.20), (0.40, 0.80), duration=0.5),
     r"at t = 0\.0000 s: end-effector \(0\.400, 1\.200\) m is unreachable: \|y\| = 1\.200 m"),
])
def test_infeasible_trajectories_are_rejected(trajectory, pattern: str) -> None:
    with pytest.raises(TrajectoryError, match=pattern):
        feedforward(RIG, trajectory, T=1e-3)
    with pytest.raises(TrajectoryError):
        validate_trajectory(RIG, trajectory)


def test_feedforward_rejects_bad_sample_time() -> None:
    with pytest.raises(TrajectoryError, match="T must be > 0"):
        feedforward(RIG, default_line(), T=0.0)


def test_error_classes_are_value_errors() -> None:
    assert issubclass(TrajectoryError, ValueError)
