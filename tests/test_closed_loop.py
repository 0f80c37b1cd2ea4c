"""Closed loop of Fig. 6 on the default line (issue 4, section 4): truth n_e = 6, default
sensors, servo drives, estimator n_e = 1 in the loop.

Runs are cached per configuration for the whole module (a 60 s hold takes a few seconds); only
light summaries are kept.
"""

from __future__ import annotations

import math
import types

import numpy as np
import pytest

from estimator_core.control.controller import ControllerParameters
from estimator_core.motion.trajectories import default_line, feedforward
from estimator_core.params import RigParameters
from rig_emulator.loop.closedloop import (
    GROWTH_TOLERANCE,
    ClosedLoop,
    ClosedLoopConfig,
    post_motion_growth,
    simulate_closed_loop,
)
from rig_emulator.loop.openloop import held_commands
from rig_emulator.plant.emulator import EmulatorConfig

RIG = RigParameters()
LINE = default_line()
LONG_HOLD = 60.0  # s, long enough for the settling time of the controller-off rig
SHORT_HOLD = 5.0  # s, where no settling time is needed
SEEDS = tuple(range(10))

_RUNS: dict[tuple, types.SimpleNamespace] = {}


def _commands_with_corrections(run) -> tuple[np.ndarray, np.ndarray]:
    """(feedforward + correction, applied command) per sample of the run, (N, 3, 2) each."""
    ff = feedforward(RIG, run.trajectory, RIG.T)
    cmds = held_commands(ff)
    n = run.t.size - 1
    ff_k = cmds[np.minimum(np.arange(n), cmds.shape[0] - 1)]
    return ff_k + run.corr[:n], run.cmd[:n]


def closed(mode: str, seed: int = 0, shaper: str = "none", ee_mass_scale: float = 1.0,
           hold: float = LONG_HOLD) -> types.SimpleNamespace:
    """Summary of one closed-loop run of the default line with the documented defaults of
    ``mode`` (ControllerParameters.for_mode)."""
    key = (mode, seed, shaper, ee_mass_scale, hold)
    if key not in _RUNS:
        cfg = ClosedLoopConfig(emulator=EmulatorConfig(ee_mass_scale=ee_mass_scale),
                               controller=ControllerParameters.for_mode(mode), mode=mode,
                               shaper=shaper)
        run = simulate_closed_loop(LINE, cfg, np.random.default_rng(seed), extra_hold=hold)
        total, applied = _commands_with_corrections(run)
        err = np.linalg.norm(run.ee_true - run.ee_des, axis=1)
        t_end = float(run.trajectory.motion_end)
        _RUNS[key] = types.SimpleNamespace(
            key=key, m=run.metrics(), n_trajectory=run.n_trajectory,
            ee_true=run.ee_true.copy() if mode == "off" else None,
            finite=bool(all(np.all(np.isfinite(a)) for a in
                            (run.ee_true, run.ee_est, run.corr, run.cmd))),
            corr_zero=not np.any(run.corr),
            total_max=np.abs(total).max(axis=(0, 2)),  # (s, s', s'') of feedforward + correction
            clamp_error=float(np.abs(applied - total).max()),
            growth=post_motion_growth(run),
            err_first_s=float(np.max(err[(run.t >= t_end) & (run.t < t_end + 1.0)])),
            err_last_s=float(np.max(err[run.t >= run.t[-1] - 1.0])))
        m = _RUNS[key].m
        print(f"\n{key}: tracking_rms {m['tracking_rms_mm']:.3f} mm, settling "
              f"{m['settling_time_s']} s, residual {m['residual_mm']:.3f} mm, overshoot "
              f"{m['overshoot_mm']:.3f} mm, correction max {m['correction_max_mm']:.3f} mm / "
              f"{m['correction_velocity_max']:.4f} m/s / {m['correction_acceleration_max']:.3f} "
              f"m/s^2, saturated {m['command_saturated_samples']}, singular "
              f"{m['feedthrough_singular_samples']}, faults {m['fault_samples']}, est. error "
              f"{m['ee_est_error_rms_mm']:.3f} mm, wall {m['wall_s']:.1f} s")
    return _RUNS[key]


def _assert_inside_limits(r: types.SimpleNamespace) -> None:
    """Feedforward + correction within stroke, v_max, a_max, and the loop never had to clamp
    the command (the controller respected the limits itself)."""
    s_max, v_max, a_max = r.total_max
    assert s_max <= RIG.stroke + 1e-12, r.key
    assert v_max <= RIG.v_max + 1e-12, r.key
    assert a_max <= RIG.a_max + 1e-12, r.key
    assert r.clamp_error <= 1e-12, r.key
    assert r.m["fault_samples"] == 0, r.key
    assert r.m["feedthrough_singular_samples"] == 0, r.key


def _assert_stable(r: types.SimpleNamespace) -> None:
    assert r.finite and not r.m["diverged"], r.key
    assert r.m["newton_nonconverged"] == 0, r.key
    _assert_inside_limits(r)


# ----------------------------------------------------------------------------- controller off


def test_off_truth_does_not_depend_on_the_seed():
    """Controller off: the command is the feedforward, the truth sees no sensor noise, so the
    'off' reference of every seed is the run of seed 0."""
    a, b = closed("off", 0), closed("off", 1)
    assert a.corr_zero and b.corr_zero
    np.testing.assert_array_equal(a.ee_true, b.ee_true)
    assert a.m["tracking_rms_mm"] == b.m["tracking_rms_mm"]
    assert a.m["settling_time_s"] == b.m["settling_time_s"]
    _assert_stable(a)


def test_off_reproduces_the_open_loop(default_line_open_loop):
    r = closed("off", 0)
    ol = default_line_open_loop  # simulate_open_loop(LINE, EmulatorConfig(), rng(0)), shared
    n = ol.ee_true.shape[0]
    assert n == r.n_trajectory + 1
    assert np.max(np.abs(r.ee_true[:n] - ol.ee_true)) <= 1e-12


# ----------------------------------------------------------------------------- paper gains


def test_paper_gains_are_stable():
    r = closed("paper", 0, hold=SHORT_HOLD)
    _assert_stable(r)
    assert r.m["command_saturated_samples"] == 0
    assert not r.corr_zero
    # the response after the motion does not grow
    print(f"paper: max error first 1 s after the motion {r.err_first_s * 1e3:.2f} mm, "
          f"last 1 s {r.err_last_s * 1e3:.2f} mm")
    assert r.err_last_s < r.err_first_s
    # and it does not grow back: no 2 s-window maximum above 0.5 mm exceeds an earlier one by
    # more than 5 % (the paper's own D 20 decayed from its overshoot into a limit cycle)
    assert r.growth <= 1.0 + GROWTH_TOLERANCE, r.growth


# ----------------------------------------------------------------------------- paper + damping


@pytest.mark.parametrize("seed", SEEDS)
def test_paper_damping_beats_off(seed):
    off = closed("off", 0)  # seed-independent, see test_off_truth_does_not_depend_on_the_seed
    on = closed("paper+damping", seed)
    _assert_stable(on)
    rms_off, rms_on = off.m["tracking_rms_mm"], on.m["tracking_rms_mm"]
    ts_off, ts_on = off.m["settling_time_s"], on.m["settling_time_s"]
    print(f"seed {seed}: tracking_rms off {rms_off:.3f} mm, on {rms_on:.3f} mm "
          f"({100 * (1 - rms_on / rms_off):.1f} % lower); settling off {ts_off} s, on {ts_on} s")
    assert rms_on <= 0.8 * rms_off
    assert ts_on is not None
    if ts_off is not None:
        assert ts_on <= ts_off / 5.0


# ----------------------------------------------------------------------------- input shaping


def test_zv_shaper_leaves_less_than_1_mm_residual():
    r = closed("off", 0, shaper="zv", hold=SHORT_HOLD)
    _assert_stable(r)
    assert r.m["residual_mm"] <= 1.0


def test_heavier_end_effector_zv_with_paper_damping_beats_zv_alone():
    """Truth end-effector mass +30 %, estimator and shaper nominal."""
    zv = closed("off", 0, shaper="zv", ee_mass_scale=1.3)
    both = closed("paper+damping", 0, shaper="zv", ee_mass_scale=1.3)
    _assert_stable(zv)
    _assert_stable(both)
    print(f"mass x1.3: residual zv {zv.m['residual_mm']:.3f} mm, zv+paper+damping "
          f"{both.m['residual_mm']:.3f} mm; settling zv {zv.m['settling_time_s']} s, "
          f"zv+paper+damping {both.m['settling_time_s']} s")
    assert both.m["settling_time_s"] is not None
    if zv.m["settling_time_s"] is not None:
        assert both.m["settling_time_s"] < zv.m["settling_time_s"]
    assert both.m["residual_mm"] < zv.m["residual_mm"]


# ----------------------------------------------------------------------------- all runs


def test_corrections_inside_the_limits_in_all_runs():
    """Every run above (in any order: missing ones are run here)."""
    keys = [("off", 0, "none", 1.0, LONG_HOLD), ("paper", 0, "none", 1.0, SHORT_HOLD),
            *[("paper+damping", s, "none", 1.0, LONG_HOLD) for s in SEEDS],
            ("off", 0, "zv", 1.0, SHORT_HOLD), ("off", 0, "zv", 1.3, LONG_HOLD),
            ("paper+damping", 0, "zv", 1.3, LONG_HOLD)]
    rows = [closed(*k) for k in keys]
    for r in rows:
        _assert_inside_limits(r)
    worst = max(rows, key=lambda r: r.m["correction_max_mm"])
    peak = np.max([r.total_max for r in rows], axis=0)
    print(f"\nlargest correction {worst.m['correction_max_mm']:.3f} mm ({worst.key}); "
          f"largest |s_c'| {max(r.m['correction_velocity_max'] for r in rows):.4f} m/s, "
          f"|a_c| {max(r.m['correction_acceleration_max'] for r in rows):.3f} m/s^2; "
          f"largest feedforward + correction |s| {peak[0]:.4f} m, |s'| {peak[1]:.4f} m/s, "
          f"|s''| {peak[2]:.3f} m/s^2; saturated samples "
          f"{sum(r.m['command_saturated_samples'] for r in rows)}")
    assert math.isfinite(worst.m["correction_max_mm"])


def test_without_compensation_the_paper_loop_is_unstable():
    """The paper: the end-effector PD 'destabilizes the system' without G_c. Confirmed on the
    emulator at the paper's gains (and stable with G_c, by the same criterion)."""
    from rig_emulator.loop.closedloop import is_stable

    runs = {}
    for compensation in (True, False):
        cfg = ClosedLoopConfig(controller=ControllerParameters.for_mode(
            "paper", compensation=compensation), mode="paper")
        runs[compensation] = simulate_closed_loop(LINE, cfg, np.random.default_rng(0),
                                                  extra_hold=8.0)
    assert is_stable(runs[True])
    assert not is_stable(runs[False])
    m = runs[False].metrics()
    assert m["command_saturated_samples"] > 0 or m["diverged"]
    assert np.all(np.isfinite(runs[False].cmd))  # saturated, never a non-finite command


def test_a_new_gauge_corner_reaches_the_loop_kernel():
    """The gauge high-pass runs in the closed-loop kernel ahead of the estimator: a corner set
    while running (PUT /api/gains gauge_hz) must filter like one the loop was built with (it
    kept the corner of the start before)."""
    from estimator_core.control.filters import HighPassParameters

    def loop_with(gauge_hz: float) -> ClosedLoop:
        params = ControllerParameters.for_mode("paper+damping",
                                               highpass=HighPassParameters(gauge_hz=gauge_hz))
        loop = ClosedLoop(ClosedLoopConfig(controller=params, mode="paper+damping"),
                          np.random.default_rng(5), (0.40, 0.80))
        loop.start(default_line())
        return loop

    built = loop_with(1.5)
    retuned = loop_with(0.0)
    retuned.set_parameters(built.params)
    np.testing.assert_array_equal(retuned.controller_kernel_params.hp_gauge,
                                  built.controller_kernel_params.hp_gauge)
    _, est_a, ctl_a, _, _ = built.advance(400)
    _, est_b, ctl_b, _, _ = retuned.advance(400)
    np.testing.assert_array_equal(est_a.ee, est_b.ee)
    np.testing.assert_array_equal(ctl_a.corr, ctl_b.corr)
    assert not np.array_equal(built.controller_kernel_params.hp_gauge,
                              loop_with(0.0).controller_kernel_params.hp_gauge)
