"""The stability criterion of the controller (issue 10): growth after the motion or from rest is
unstable, the validated gain box holds at rest, and gains outside it need an explicit opt-in.

The paper's own gains (P 5, D 20) self-excite on this rig from rest (the 1-mode estimator's
model of the left-out modes, through D and G_c; README "The controller"); the old decay test
called them stable. The full map (4 x 6 points, seeds 0-4, 60 s at rest) is in ``flexrig
figures``; here one seed per check.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from estimator_core.control.controller import D_BOUNDS, K_BOUNDS, P_BOUNDS, ControllerParameters
from estimator_core.motion.trajectories import default_line
from estimator_core.params import ParameterError
from rig_emulator.loop.closedloop import (
    GROWTH_TOLERANCE,
    REST_BAND,
    ClosedLoopConfig,
    gain_box_points,
    growth_ratio,
    is_stable,
    post_motion_growth,
    rest_check,
    simulate_closed_loop,
    window_maxima,
)

# ----------------------------------------------------------------------------- pure parts


@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=300),
       st.integers(1, 17), st.floats(0.0, 0.3))
def test_window_maxima_are_the_maxima_of_whole_windows(values, n, t_from):
    err = np.array(values)
    T = 0.01
    t = np.arange(err.size) * T
    got = window_maxima(err, t, t_from, window_s=n * T, T=T)
    k0 = int(np.searchsorted(t, t_from - 1e-12))
    expected = [max(err[i:i + n]) for i in range(k0, err.size - n + 1, n)]
    assert got.tolist() == expected


@given(st.lists(st.floats(1e-4, 0.1), min_size=1, max_size=50))
def test_a_non_increasing_sequence_never_grows(values):
    maxima = sorted(values, reverse=True)
    assert growth_ratio(np.array(maxima)) <= 1.0


@given(st.lists(st.floats(0.0, REST_BAND), min_size=1, max_size=50))
def test_growth_below_the_band_does_not_count(values):
    assert growth_ratio(np.array(values)) == 0.0


def test_slow_creep_into_a_limit_cycle_is_growth():
    # 1 % per window never rises 5 % over the previous window, but does over the minimum
    maxima = 0.6e-3 * 1.01 ** np.arange(12)
    assert np.all(maxima[1:] / maxima[:-1] < 1.0 + GROWTH_TOLERANCE)
    assert growth_ratio(maxima) > 1.0 + GROWTH_TOLERANCE
    # a decay that bottoms out and comes back (the self-excitation after the motion)
    assert growth_ratio(np.array([66e-3, 30e-3, 12e-3, 20e-3, 25e-3])) == pytest.approx(25 / 12)
    assert growth_ratio(np.array([1.0, np.nan])) == float("inf")
    # noise around the band is measured against the band, not against the quiet windows
    assert growth_ratio(np.array([0.30e-3, 0.45e-3, 0.52e-3])) == pytest.approx(1.04)


# ----------------------------------------------------------------------------- the gain box


def test_gains_outside_the_box_need_allow_unstable():
    with pytest.raises(ParameterError, match="allow_unstable") as info:
        ControllerParameters(P=5.0, D=20.0)
    assert f"[{D_BOUNDS[0]:g}, {D_BOUNDS[1]:g}]" in str(info.value)
    p = ControllerParameters(P=5.0, D=20.0, allow_unstable=True)
    assert not p.within_box and "outside the validated box" in p.warning
    assert ControllerParameters().warning is None
    with pytest.raises(ParameterError, match=r"\[0, 200\]"):
        ControllerParameters(P=5.0, D=500.0, allow_unstable=True)
    with pytest.raises(ParameterError, match="allow_unstable must be True or False"):
        ControllerParameters(allow_unstable="yes")


@pytest.mark.parametrize("mode", ["paper", "paper+damping"])
def test_every_mode_default_lies_inside_the_box(mode):
    p = ControllerParameters.for_mode(mode)
    assert P_BOUNDS[0] <= p.P <= P_BOUNDS[1] and D_BOUNDS[0] <= p.D <= D_BOUNDS[1]
    assert p.warning is None


def test_box_points_are_corners_edge_midpoints_and_centre():
    pts = {(p.P, p.D) for p in gain_box_points("paper")}
    ps = (P_BOUNDS[0], 0.5 * sum(P_BOUNDS), P_BOUNDS[1])
    ds = (D_BOUNDS[0], 0.5 * sum(D_BOUNDS), D_BOUNDS[1])
    assert pts == {(a, b) for a in ps for b in ds}
    assert len(gain_box_points("paper+damping")) == 11
    assert [p.K for p in gain_box_points("damping")] == [K_BOUNDS[0], 0.5 * sum(K_BOUNDS),
                                                         K_BOUNDS[1]]
    with pytest.raises(ValueError, match="mode must be"):
        gain_box_points("off")


# ----------------------------------------------------------------------------- closed loop


def _paper(P, D):
    return ClosedLoopConfig(controller=ControllerParameters(P=P, D=D, allow_unstable=True),
                            mode="paper")


def test_the_papers_own_gains_self_excite_from_rest():
    """The defect of issue 10: at rest at home with (5, 20) the tip's error grew to 39 mm
    within 5 s in the service. The at-rest check sees it from the sensor noise alone."""
    r = rest_check(_paper(5.0, 20.0), seed=0, duration_s=15.0)
    assert not r.stable
    assert r.max_error_mm > 10.0  # measured 53 mm in 10 s (seed 0)
    assert r.growth_ratio > 1.0 + GROWTH_TOLERANCE
    assert r.saturated_samples == 0  # a limit cycle, not a saturation: only the new test sees it


def test_the_stability_criterion_rejects_what_the_decay_test_passed():
    """After the paper's line the (5, 20) error decays from the 66 mm overshoot to a limit
    cycle: the old decay ratio passed it, the growth test does not."""
    run = simulate_closed_loop(default_line(), _paper(5.0, 20.0), np.random.default_rng(0),
                               extra_hold=20.0)
    assert post_motion_growth(run) > 1.0 + GROWTH_TOLERANCE
    assert not is_stable(run)


# the suite's version of the at-rest box check: 3 points per mode on seed 0 (the figures run
# all corners, edge midpoints and the centre on seeds 0-4)
_P_LO, _P_HI = P_BOUNDS
_D_LO, _D_HI = D_BOUNDS
REST_POINTS = [("paper", {"P": _P_LO, "D": _D_HI}), ("paper", {"P": _P_HI, "D": _D_HI}),
               ("paper", {"P": _P_HI, "D": _D_LO}),
               ("paper+damping", {"P": _P_LO, "D": _D_HI}),
               ("paper+damping", {"P": _P_HI, "D": _D_HI}),
               ("paper+damping", {"K": K_BOUNDS[1]}),
               ("damping", {"K": K_BOUNDS[0]}), ("damping", {"K": 0.5 * sum(K_BOUNDS)}),
               ("damping", {"K": K_BOUNDS[1]})]


@pytest.mark.parametrize(("mode", "gains"), REST_POINTS,
                         ids=[f"{m}-{'-'.join(f'{k}{v:g}' for k, v in g.items())}"
                              for m, g in REST_POINTS])
def test_the_box_holds_at_rest(mode, gains):
    cfg = ClosedLoopConfig(controller=ControllerParameters.for_mode(mode, **gains), mode=mode)
    r = rest_check(cfg, seed=0, duration_s=60.0)
    assert r.stable, (f"{mode} {gains}: {r.max_error_mm:.3f} mm max at rest over 60 s "
                      f"(bound {1e3 * REST_BAND:g} mm), window maxima {r.window_maxima_mm}")
    assert r.growth_ratio <= 1.0 + GROWTH_TOLERANCE
