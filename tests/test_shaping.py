"""ZV / ZVD input shaping of the path parameter: impulses, residual vibration, geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from estimator_core.model.kinematics import inverse_kinematics
from estimator_core.model.modes import modal_basis
from estimator_core.motion.shaping import (
    SHAPER_KINDS,
    ShapedTrajectory,
    Shaper,
    model_shaper,
    shaped,
)
from estimator_core.motion.trajectories import (
    CircleTrajectory,
    PointToPointTrajectory,
    default_line,
    feedforward,
    rest_to_rest,
)
from estimator_core.params import HOME_POSE, ParameterError, RigParameters

RIG = RigParameters()
F1, ZETA1 = 2.489, 0.0073  # first bending mode of the reference rig (test oscillator)
LINE = default_line()
CIRCLE = CircleTrajectory(center=(0.45, 0.72), radius=0.05, duration=2.0)
P2P = PointToPointTrajectory(waypoints=((0.40, 0.80), (0.50, 0.75), (0.45, 0.62)), duration=1.5,
                             hold_before=0.5, hold_after=0.25)
BASES = {"line": LINE, "circle": CIRCLE, "p2p": P2P}


@pytest.fixture(scope="module")
def basis():
    return modal_basis(RIG, "pinned", 1)


# ----------------------------------------------------------------------------- impulses


@settings(max_examples=60, deadline=None)
@given(kind=st.sampled_from(SHAPER_KINDS), f=st.floats(0.01, 1e3),
       zeta=st.floats(0.0, 0.99))
def test_impulses_are_normalised_and_ordered(kind: str, f: float, zeta: float) -> None:
    s = Shaper(kind, f, zeta)
    A, t = s.amplitudes, s.times
    assert A.shape == t.shape == ({"none": 1, "zv": 2, "zvd": 3}[kind],)
    assert A.sum() == pytest.approx(1.0, abs=1e-14)
    assert np.all(A >= 0.0)
    assert t[0] == 0.0 and np.all(np.diff(t) > 0.0)
    assert s.delay == t[-1]


def test_undamped_zv_and_zvd() -> None:
    zv, zvd = Shaper("zv", 2.0, 0.0), Shaper("zvd", 2.0, 0.0)
    np.testing.assert_allclose(zv.amplitudes, [0.5, 0.5], rtol=1e-15)
    np.testing.assert_allclose(zv.times, [0.0, 0.25], rtol=1e-15)
    np.testing.assert_allclose(zvd.amplitudes, [0.25, 0.5, 0.25], rtol=1e-15)
    np.testing.assert_allclose(zvd.times, [0.0, 0.25, 0.5], rtol=1e-15)
    assert (zv.delay, zvd.delay) == (0.25, 0.5)


def test_damped_zv_and_zvd() -> None:
    # zeta = 0.1, f = 2 Hz: K = exp(-0.1 pi / sqrt(0.99)) = 0.729248, T_d = 1 / (2 sqrt(0.99))
    zv, zvd = Shaper("zv", 2.0, 0.1), Shaper("zvd", 2.0, 0.1)
    np.testing.assert_allclose(zv.amplitudes, [0.5782861817, 0.4217138183], rtol=1e-9)
    np.testing.assert_allclose(zv.times, [0.0, 0.2512594538], rtol=1e-9)
    np.testing.assert_allclose(zvd.amplitudes, [0.3344149079, 0.4877425475, 0.1778425446],
                               rtol=1e-9)
    np.testing.assert_allclose(zvd.times, [0.0, 0.2512594538, 0.5025189076], rtol=1e-9)
    assert zvd.delay == pytest.approx(0.5025189076, rel=1e-9)


def test_none_is_a_single_unit_impulse() -> None:
    s = Shaper("none", 2.0, 0.3)
    np.testing.assert_array_equal(s.amplitudes, [1.0])
    np.testing.assert_array_equal(s.times, [0.0])
    assert s.delay == 0.0


@pytest.mark.parametrize(("kwargs", "pattern"), [
    ({"kind": "zvdd", "frequency_hz": 2.0}, r"Shaper\.kind must be one of \('none', 'zv', 'zvd'\)"),
    ({"kind": None, "frequency_hz": 2.0}, r"Shaper\.kind must be one of"),
    ({"kind": "zv", "frequency_hz": -1.0}, r"Shaper\.frequency_hz must be > 0 Hz, got -1\.0"),
    ({"kind": "zv", "frequency_hz": 0.0}, r"Shaper\.frequency_hz must be > 0 Hz"),
    ({"kind": "zv", "frequency_hz": math.nan}, r"Shaper\.frequency_hz must be finite"),
    ({"kind": "zv", "frequency_hz": math.inf}, r"Shaper\.frequency_hz must be finite"),
    ({"kind": "zv", "frequency_hz": "2"}, r"Shaper\.frequency_hz must be a real number"),
    ({"kind": "zv", "frequency_hz": True}, r"Shaper\.frequency_hz must be a real number"),
    ({"kind": "zv", "frequency_hz": 2.0, "damping_ratio": 1.0},
     r"Shaper\.damping_ratio must be in \[0, 1\), got 1\.0"),
    ({"kind": "zvd", "frequency_hz": 2.0, "damping_ratio": -0.1},
     r"Shaper\.damping_ratio must be in \[0, 1\)"),
    ({"kind": "zv", "frequency_hz": 2.0, "damping_ratio": math.nan},
     r"Shaper\.damping_ratio must be finite"),
])
def test_shaper_is_validated(kwargs: dict, pattern: str) -> None:
    with pytest.raises(ParameterError, match=pattern):
        Shaper(**kwargs)


def test_shaper_is_frozen_and_shaped_checks_types() -> None:
    s = Shaper("zv", 2, 0)
    assert isinstance(s.frequency_hz, float) and isinstance(s.damping_ratio, float)
    with pytest.raises(AttributeError):
        s.kind = "zvd"  # type: ignore[misc]
    with pytest.raises(TypeError, match="Shaper"):
        shaped(LINE, "zv")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="trajectory"):
        shaped(object(), s)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- model shaper


def test_model_shaper_matches_first_bending_mode(basis) -> None:
    s = model_shaper("zv", basis)
    assert s.kind == "zv"
    assert s.frequency_hz == pytest.approx(2.489, rel=5e-3)
    assert s.damping_ratio == pytest.approx(ZETA1, rel=0.05)
    assert model_shaper("zvd", basis, HOME_POSE).frequency_hz == s.frequency_hz
    end = model_shaper("zvd", basis, LINE.end_point)
    assert end.kind == "zvd" and end.frequency_hz == pytest.approx(2.489, rel=5e-3)


def test_model_shaper_rejects_bad_kind(basis) -> None:
    with pytest.raises(ParameterError, match=r"Shaper\.kind"):
        model_shaper("zz", basis)


# ----------------------------------------------------------------------------- residual vibration


def _residual(trajectory, f_hz: float, zeta: float = ZETA1) -> float:
    """Peak |x - 1| after the motion of x'' + 2 zeta w x' + w^2 x = w^2 p(t), p from the line."""
    dt = 2e-4
    t = np.arange(0.0, trajectory.total_duration + 3.0, dt)
    delta = trajectory.end_point - trajectory.start_point
    p = (trajectory.sample(t)[0] - trajectory.start_point) @ delta / (delta @ delta)
    w = 2.0 * math.pi * f_hz
    _, x, _ = signal.lsim(signal.lti([w * w], [1.0, 2.0 * zeta * w, w * w]), p, t)
    return float(np.abs(x[t >= trajectory.motion_end] - 1.0).max())


def test_zv_cancels_residual_vibration_at_design_frequency() -> None:
    unshaped = _residual(LINE, F1)
    assert unshaped > 0.1  # the plain profile rings
    for kind in ("zv", "zvd"):
        assert _residual(shaped(LINE, Shaper(kind, F1, ZETA1)), F1) < 0.01 * unshaped


@pytest.mark.parametrize("error", [-0.15, 0.15])
def test_zvd_is_more_robust_than_zv(error: float) -> None:
    f = F1 * (1.0 + error)
    unshaped = _residual(LINE, f)
    zv = _residual(shaped(LINE, Shaper("zv", F1, ZETA1)), f)
    zvd = _residual(shaped(LINE, Shaper("zvd", F1, ZETA1)), f)
    assert zvd < 0.5 * zv < 0.5 * unshaped


# ----------------------------------------------------------------------------- shaped geometry


def test_line_profile_is_the_impulse_sum() -> None:
    s = Shaper("zvd", F1, ZETA1)
    tr = shaped(LINE, s)
    t = np.linspace(0.0, tr.total_duration, 3001)
    p = sum(a * np.array(rest_to_rest(t - LINE.motion_start - ti, LINE.duration)[:3])
            for a, ti in zip(s.amplitudes, s.times, strict=True))
    delta = LINE.end_point - LINE.start_point
    pos, vel, acc = tr.sample(t)
    np.testing.assert_allclose(pos, LINE.start_point + p[0][:, None] * delta, atol=1e-14)
    np.testing.assert_allclose(vel, p[1][:, None] * delta, atol=1e-13)
    np.testing.assert_allclose(acc, p[2][:, None] * delta, atol=1e-11)


def test_shaped_line_stays_on_the_segment() -> None:
    tr = shaped(LINE, Shaper("zvd", F1, ZETA1))
    pos, vel, _ = tr.sample(np.linspace(0.0, tr.total_duration, 4001))
    delta = LINE.end_point - LINE.start_point
    rel = pos - LINE.start_point
    np.testing.assert_allclose(rel[:, 0] * delta[1] - rel[:, 1] * delta[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(vel[:, 0] * delta[1] - vel[:, 1] * delta[0], 0.0, atol=1e-15)
    p = rel @ delta / (delta @ delta)
    assert p.min() >= -1e-15 and p.max() <= 1.0 + 1e-15
    assert np.all(np.diff(p) >= -1e-15)  # non-negative impulses: no backing up


@pytest.mark.parametrize("kind", ["zv", "zvd"])
def test_shaped_circle_stays_on_the_circle(kind: str) -> None:
    tr = shaped(CIRCLE, Shaper(kind, F1, ZETA1))
    pos, vel, _ = tr.sample(np.linspace(0.0, tr.total_duration, 4001))
    rel = pos - CIRCLE.center
    np.testing.assert_allclose(np.linalg.norm(rel, axis=1), CIRCLE.radius, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", rel, vel), 0.0, atol=1e-12)
    assert np.linalg.norm(vel, axis=1).max() > 0.05  # it does move
    np.testing.assert_allclose(tr.path_point(0.25), CIRCLE.path_point(0.25), atol=0)


def _polyline_distance(points: np.ndarray, waypoints: np.ndarray) -> np.ndarray:
    a, b = waypoints[:-1], waypoints[1:]
    d = b - a
    u = np.clip(np.einsum("nkj,kj->nk", points[:, None] - a, d) / np.sum(d * d, axis=1), 0, 1)
    closest = a + u[..., None] * d
    return np.linalg.norm(points[:, None] - closest, axis=2).min(axis=1)


@pytest.mark.parametrize("kind", ["zv", "zvd"])
def test_shaped_point_to_point_stops_at_every_waypoint(kind: str) -> None:
    s = Shaper(kind, F1, ZETA1)
    tr = shaped(P2P, s)
    np.testing.assert_allclose(tr.segment_durations, P2P.segment_durations + s.delay)
    np.testing.assert_allclose(np.diff(tr.segment_starts), tr.segment_durations[:-1])
    assert tr.segment_starts[0] == P2P.motion_start
    assert tr.motion_end == pytest.approx(tr.segment_starts[-1] + tr.segment_durations[-1])
    boundaries = np.append(tr.segment_starts, tr.motion_end)
    pos, vel, acc = tr.sample(boundaries)
    np.testing.assert_allclose(pos, P2P.waypoints, atol=1e-12)
    np.testing.assert_allclose(vel, 0.0, atol=1e-12)
    np.testing.assert_allclose(acc, 0.0, atol=1e-9)
    wps = np.array(P2P.waypoints)
    t = np.linspace(0.0, tr.total_duration, 6001)
    pts = tr.sample(t)[0]
    assert _polyline_distance(pts, wps).max() < 1e-12
    # stronger: each sample lies on the segment it belongs to (no corner is cut)
    for i, (start, dur) in enumerate(tr.segments):
        inside = (t >= start) & (t <= start + dur)
        assert _polyline_distance(pts[inside], wps[i:i + 2]).max() < 1e-12


@pytest.mark.parametrize("kind", ["zv", "zvd"])
@pytest.mark.parametrize("name", list(BASES))
def test_shaped_holds_timing_and_continuity(name: str, kind: str) -> None:
    base = BASES[name]
    s = Shaper(kind, F1, ZETA1)
    tr = shaped(base, s)
    assert isinstance(tr, ShapedTrajectory) and tr.base is base and tr.shaper is s
    n_seg = len(base.segments)
    assert tr.total_duration == pytest.approx(base.total_duration + n_seg * s.delay)
    assert tr.motion_start == base.motion_start
    assert tr.motion_end == pytest.approx(base.motion_end + n_seg * s.delay)
    assert (tr.hold_before, tr.hold_after) == (base.hold_before, base.hold_after)
    np.testing.assert_array_equal(tr.start_point, base.start_point)
    np.testing.assert_array_equal(tr.end_point, base.end_point)
    dt = 1e-3
    t = np.arange(0.0, tr.total_duration + dt / 2, dt)
    pos, vel, acc = tr.sample(t)
    assert pos.shape == vel.shape == acc.shape == (t.size, 2)
    hold = (t <= tr.motion_start) | (t >= tr.motion_end)
    np.testing.assert_allclose(vel[hold], 0.0, atol=1e-12)
    np.testing.assert_allclose(acc[hold], 0.0, atol=1e-9)
    np.testing.assert_allclose(pos[t <= tr.motion_start] - base.start_point, 0.0, atol=1e-12)
    np.testing.assert_allclose(pos[t >= tr.motion_end] - base.end_point, 0.0, atol=1e-12)
    speed, peak_acc = np.linalg.norm(vel, axis=1).max(), np.abs(acc).max()
    np.testing.assert_allclose((pos[2:] - pos[:-2]) / (2 * dt), vel[1:-1], atol=1e-4 * speed)
    np.testing.assert_allclose((vel[2:] - vel[:-2]) / (2 * dt), acc[1:-1], atol=1e-3 * peak_acc)
    # a convex combination of shifted copies: never faster or harder than the base motion
    tb = np.arange(0.0, base.total_duration + dt / 2, dt)
    _, vel_b, acc_b = base.sample(tb)
    assert speed <= np.linalg.norm(vel_b, axis=1).max() * (1 + 1e-9)
    if name != "circle":  # centripetal terms are not linear in p
        assert peak_acc <= np.abs(acc_b).max() * (1 + 1e-9)


@pytest.mark.parametrize("name", list(BASES))
def test_kind_none_reproduces_the_base_exactly(name: str) -> None:
    base = BASES[name]
    tr = shaped(base, Shaper("none", F1, ZETA1))
    assert tr.total_duration == base.total_duration and tr.motion_end == base.motion_end
    assert tr.segments == base.segments
    t = np.concatenate([np.linspace(-0.5, base.total_duration + 0.5, 20001),
                        [s for s, _ in base.segments], [base.motion_end]])
    for got, want in zip(tr.sample(t), base.sample(t), strict=True):
        np.testing.assert_array_equal(got, want)
    ff, ff_b = feedforward(RIG, tr, T=1e-3), feedforward(RIG, base, T=1e-3)
    np.testing.assert_array_equal(ff.s_d, ff_b.s_d)
    np.testing.assert_array_equal(ff.sdd_d, ff_b.sdd_d)


def test_shaping_composes() -> None:
    # ZV convolved with itself is ZVD (any damping ratio)
    zv, zvd = Shaper("zv", F1, 0.05), Shaper("zvd", F1, 0.05)
    twice, once = shaped(shaped(P2P, zv), zv), shaped(P2P, zvd)
    assert twice.total_duration == pytest.approx(once.total_duration)
    t = np.linspace(0.0, once.total_duration, 5001)
    for a, b in zip(twice.sample(t), once.sample(t), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-9)


# ----------------------------------------------------------------------------- feedforward


def test_feedforward_of_model_shaped_line(basis) -> None:
    shaper = model_shaper("zv", basis, LINE.end_point)
    tr = shaped(LINE, shaper)
    assert tr.total_duration == pytest.approx(LINE.total_duration + shaper.delay)
    assert shaper.delay == pytest.approx(0.5 / 2.489, rel=5e-3)
    ff, ff_b = feedforward(RIG, tr), feedforward(RIG, LINE)
    assert abs(ff.t[-1] - tr.total_duration) <= RIG.T / 2
    np.testing.assert_allclose(ff.s_d[-1], inverse_kinematics(RIG, LINE.end), atol=1e-12)
    np.testing.assert_allclose(ff.s_d[0], inverse_kinematics(RIG, LINE.start), atol=1e-12)
    rest = (ff.t < tr.motion_start) | (ff.t > tr.motion_end)
    np.testing.assert_allclose(ff.sd_d[rest], 0.0, atol=1e-12)
    # C^2-smooth: acceleration steps per sample are small, and no larger than unshaped
    steps = np.abs(np.diff(ff.sdd_d, axis=0)).max()
    assert steps < 2e-3 * RIG.a_max
    assert steps <= 1.05 * np.abs(np.diff(ff_b.sdd_d, axis=0)).max()
    assert np.abs(np.diff(ff.ee_acc_des, axis=0)).max() <= (
        np.abs(np.diff(ff_b.ee_acc_des, axis=0)).max() * (1 + 1e-9))
    assert np.abs(ff.sdd_d).max() < np.abs(ff_b.sdd_d).max()  # gentler, not only longer


@pytest.mark.parametrize("trajectory", [CIRCLE, P2P])
def test_feedforward_of_other_shaped_trajectories(trajectory) -> None:
    tr = shaped(trajectory, Shaper("zvd", F1, ZETA1))
    ff = feedforward(RIG, tr, T=1e-3)
    np.testing.assert_allclose(ff.s_d[-1], inverse_kinematics(RIG, trajectory.end_point),
                               atol=1e-12)
