"""Issue 13: faults injected into the emulated rig, the estimator's detectors, recovery, the
wrong start (docs/faults.md). The one-seed versions of the ``faults`` figures group: the fault
table's bounds on seed 0, the false alarms on seeds 0-2 with settle hold 0, the wrong start
and the reset in motion on seed 0."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from estimator_core.estimation.fault_detection import (
    DETECTORS,
    G_ARMED,
    GAUGE_BLOCK,
    FaultDetectionParameters,
    flag_names,
    stuck_samples,
)
from estimator_core.params import ParameterError
from rig_emulator.plant.emulator import EmulatorConfig, RigEmulator, rest_command
from rig_emulator.plant.faults import FAULT_SIGMA_KAPPA, FaultSpec, parse_fault
from rig_emulator.plant.sensors import SensorParameters
from server.cli import main
from server.studies import faults as fs

T = 0.25e-3


# ----------------------------------------------------------------------------- the spec


@pytest.mark.parametrize("text, words", [
    ("gauge-drift:gauge2:1:1", ["KIND must be one of", "gauge-nan", "'gauge-drift'"]),
    ("gauge-offset:drive1:1:1:2", ["target of a gauge-offset", "gauge1, gauge2, gauge3",
                                   "'drive1'"]),
    ("encoder-glitch:gauge1:1:0:1e-3", ["target of a encoder-glitch", "drive1, drive2"]),
    ("gauge-nan:gauge2:soon:1", ["T0 must be a number", "'soon'"]),
    ("gauge-nan:gauge2:-1:1", ["t0 must be a number of seconds in [0, 1e+06]"]),
    ("gauge-nan:gauge2:1e308:1", ["t0 must be a number of seconds in [0, 1e+06]"]),
    ("gauge-nan:gauge2:1:1e308", ["duration must be a number of seconds in [0, 1e+06] or inf"]),
    ("gauge-nan:gauge2:1:x", ["DURATION must be a number", "'x'"]),
    ("gauge-nan:gauge2:1:0", ["needs a duration > 0"]),
    ("gauge-nan:gauge2:1:1:3", ["takes no PARAM"]),
    ("gauge-offset:gauge2:1:1", ["needs PARAM (sigma_kappa)"]),
    ("gauge-offset:gauge2:1:1:0", ["nonzero", "sigma_kappa"]),
    ("drive-clamp:drive1:1:1:0.5", ["within the stroke", "0.3 m"]),
    ("gauge-nan:gauge2:1", ["KIND:TARGET:T0:DURATION[:PARAM]", "4 or 5 parts"]),
])
def test_a_bad_fault_names_the_part_that_is_wrong(text, words):
    with pytest.raises(ParameterError) as err:
        parse_fault(text)
    for w in words:
        assert w in str(err.value), str(err.value)


def test_fault_samples_and_units():
    f = parse_fault("gauge-offset:gauge2:1.2:inf:20")
    assert f == FaultSpec("gauge-offset", "gauge2", 1.2, math.inf, 20.0)
    assert f.samples(T)[0] == 4800 and f.param_si() == pytest.approx(20 * FAULT_SIGMA_KAPPA)
    assert parse_fault("encoder-glitch:drive1:0.5:0:1e-3").samples(T) == (2000, 2001)
    assert parse_fault("gauge-burst:gauge1:0.5:0.005:30").samples(T) == (2000, 2020)


def test_stuck_samples_follow_from_the_noise_and_the_quantum():
    """N = 8 for 1e-3 1/m noise and a 1e-5 1/m step (at half the noise: 7 equal readings
    would give 1.4e-6 false alarms per gauge-hour, over the 1e-6 allowed); no noise or no
    ADC: the detector is off."""
    assert FaultDetectionParameters().stuck_samples == 8
    assert stuck_samples(1e-3, 1e-5, 1.5e-6, T, 0.5) == 7
    assert stuck_samples(0.0, 1e-5, 1e-6, T, 0.5) == 0
    assert stuck_samples(1e-3, 0.0, 1e-6, T, 0.5) == 0
    assert "latched" in flag_names(1 << 14) and flag_names(0) == []


# ----------------------------------------------------------------------------- the emulated rig


def _readings(faults, n=2000, sensors=None, cmds=None, seed=3):
    config = EmulatorConfig(faults=tuple(faults), sensors=sensors or SensorParameters())
    emu = RigEmulator(config, np.random.default_rng(seed))
    s0 = emu.truth().s
    if cmds is None:
        cmds = np.repeat(rest_command(s0)[None], n, axis=0)
    meas, truth = emu.run(cmds)
    return meas, truth


def test_each_gauge_fault_acts_on_exactly_its_samples():
    base, _ = _readings(())
    k0, k1 = 400, 800  # t0 = 0.1 s, 0.1 s long; row j-1 holds the reading of sample j
    for text in ("gauge-nan:gauge2:0.1:0.1", "gauge-stuck:gauge2:0.1:0.1",
                 "gauge-offset:gauge2:0.1:0.1:20"):
        meas, _ = _readings((parse_fault(text),))
        g = meas.kappa[:, 1]
        window = slice(k0 - 1, k1 - 1)
        outside = np.r_[0:k0 - 1, k1 - 1:g.size]
        np.testing.assert_array_equal(g[outside], base.kappa[outside, 1])
        np.testing.assert_array_equal(meas.kappa[:, [0, 2]], base.kappa[:, [0, 2]])
        if text.startswith("gauge-nan"):
            assert np.all(np.isnan(g[window]))
        elif text.startswith("gauge-stuck"):
            assert np.all(g[window] == base.kappa[k0 - 2, 1])  # the reading before t0
        else:
            step = g[window] - base.kappa[window, 1]
            assert np.all(np.abs(step - 20 * FAULT_SIGMA_KAPPA) <= 1e-5 + 1e-12)  # one ADC step


def test_encoder_faults_and_the_gauge_adc():
    base, _ = _readings(())
    q = SensorParameters().gauge_resolution
    assert np.allclose(base.kappa / q, np.round(base.kappa / q), atol=1e-6)  # quantised
    clean, truth = _readings((), sensors=SensorParameters.clean())
    np.testing.assert_array_equal(clean.kappa, truth.kappa)  # clean: exact readings
    meas, _ = _readings((parse_fault("encoder-glitch:drive1:0.1:0:1e-3"),))
    d = meas.s[:, 0] - base.s[:, 0]
    assert np.count_nonzero(d) == 1 and d[399] == pytest.approx(1e-3, abs=1e-6)
    meas, _ = _readings((parse_fault("encoder-frozen:drive2:0.1:0.1"),))
    assert np.all(meas.s[399:799, 1] == base.s[398, 1])
    np.testing.assert_array_equal(meas.s[799:, 1], base.s[799:, 1])


def test_a_clamped_drive_stops_at_the_position_and_follows_again_after():
    """The command ramps drive 1 to 0.02 m; a clamp at 0.01 m from 0.05 s for 0.2 s holds it
    there (the servo's own deceleration: it overshoots a little and settles), then it
    follows to 0.02 m."""
    n = 4000
    cmds = np.zeros((n, 3, 2))
    emu0 = RigEmulator(EmulatorConfig(), np.random.default_rng(0))
    s0 = emu0.truth().s
    ramp = np.clip(np.arange(n) * T / 0.1, 0.0, 1.0)
    cmds[:, 0, 0] = s0[0] + 0.02 * ramp
    cmds[:, 0, 1] = s0[1]
    cmds[:, 1, 0] = np.where(ramp < 1.0, 0.2, 0.0)
    _, truth = _readings((parse_fault(f"drive-clamp:drive1:0.05:0.2:{s0[0] + 0.01}"),),
                         cmds=cmds, seed=0)
    s1 = truth.s[:, 0] - s0[0]
    during = slice(int(0.15 / T), int(0.25 / T) - 1)
    # the servo stops it at the clamp (from 0.2 m/s its 30 Hz loop overshoots by 0.4 mm)
    assert 0.01 < np.max(s1[:int(0.25 / T)]) <= 0.01 + 0.6e-3
    assert np.all(np.abs(s1[during] - 0.01) < 2e-4)
    assert abs(s1[-1] - 0.02) < 1e-4  # and follows the command once the fault is over


def test_faults_added_at_run_time_act_from_their_sample_and_clear():
    config = EmulatorConfig()
    emu = RigEmulator(config, np.random.default_rng(1))
    hold = np.repeat(rest_command(emu.truth().s)[None], 100, axis=0)
    emu.run(hold)
    (k0, k1), = emu.add_faults((parse_fault("gauge-nan:gauge1:0.03:0.01"),))
    assert (k0, k1) == (120, 160)
    meas, _ = emu.run(np.repeat(hold[:1], 100, axis=0))
    nan = np.isnan(meas.kappa[:, 0])
    assert np.flatnonzero(nan).tolist() == list(range(19, 59))
    assert emu.clear_faults() == 1 and emu.faults == ()
    with pytest.raises(ParameterError, match="target"):
        emu.add_faults((FaultSpec("gauge-nan", "drive1", 0.1, 0.1),))
    assert emu.faults == ()


# ----------------------------------------------------------------------------- detectors


@pytest.mark.parametrize("sensors", ["default", "clean"])
def test_no_false_alarm_at_rest(sensors):
    """10 s at rest, controller off: quantised noisy readings arm the stuck detector and never
    repeat 8 times; exact readings repeat for ever and never arm it."""
    from estimator_core.motion.trajectories import HoldTrajectory
    from estimator_core.params import HOME_POSE
    from rig_emulator.loop.closedloop import ClosedLoop, ClosedLoopConfig

    cfg = ClosedLoopConfig(emulator=EmulatorConfig(sensors=SensorParameters.profile(sensors)))
    loop = ClosedLoop(cfg, np.random.default_rng(0), HOME_POSE)
    loop.start(HoldTrajectory(HOME_POSE))
    e, *_ = loop.advance(40000)
    mon = loop.estimator.kernel_state.monitor
    armed = [bool(mon[g * GAUGE_BLOCK + G_ARMED]) for g in range(3)]
    if sensors == "clean":
        assert np.all(np.diff(e.kappa_meas[:, 1]) == 0.0)  # exact readings do repeat
        assert armed == [False] * 3
    else:
        assert armed == [True] * 3  # the noise arms the stuck detector, and it stays quiet
    assert fs.detection_counts(loop.estimator.counters._asdict()) == dict.fromkeys(DETECTORS, 0)


@pytest.mark.parametrize("name", list(fs.FAULT_TABLE))
def test_fault_table_bounds_on_seed_0(name):
    """Each kind on the default line, seed 0, controller off and paper+damping: detected
    where a detector must answer (a 2 sigma_kappa step is absorbed without one), no
    divergence, the latch only where the drive cannot follow, the estimate back under 0.5 mm
    within 2 s of the fault's end; offset steps: the curvature bias back under 0.2 sigma_kappa
    within 2 s; the 20 sigma_kappa step detected after the documented 100 gated samples."""
    for mode in fs.TABLE_MODES:
        r = fs.table_row(name, mode)
        what = f"{name} {mode}: {r}"
        assert r["detected"] == fs.TABLE_DETECTED[name], what
        assert r["divergences"] == 0, what
        assert r["latched"] == fs.TABLE_LATCH[name], what
        assert r["recovery_s"] is not None and r["recovery_s"] <= 2.0, what
        if "bias_recovery_s" in r:
            assert r["bias_recovery_s"] is not None and r["bias_recovery_s"] <= 2.0, what
        if name == "gauge-offset-20":
            assert r["detection_delay_s"] == pytest.approx(100 * T, abs=3 * T), what
        if name == "gauge-stuck":
            assert r["detection_delay_s"] <= 8 * T, what


def test_fault_table_matches_its_pinned_figures():
    """Seed 0 of the fault table against docs/figures.json (group faults), each figure within
    its tolerance: the table the docs render is the one the code computes."""
    from server.studies.figure_groups import within
    from server.studies.figures import FIGURES_PATH

    figures = json.loads(FIGURES_PATH.read_text())["figures"]
    pins = {k: v for k, v in figures.items() if k.startswith("faults.table.")}
    assert len(pins) >= 6 * len(fs.FAULT_TABLE) * len(fs.TABLE_MODES), "faults group missing"
    moved = []
    for name in fs.FAULT_TABLE:
        for mode in fs.TABLE_MODES:
            r = fs.table_row(name, mode)
            for key in ("detected", "detection_delay_s", "peak_ee_est_error_mm", "recovery_s",
                        "divergences", "latched", "bias_recovery_s"):
                pin = pins.get(f"faults.table.{name}.{mode}.{key}")
                if pin is None:
                    continue
                if not within(pin["tolerance"], pin["value"], r[key]):
                    moved.append((name, mode, key, pin["value"], r[key]))
    assert not moved, moved


def test_no_false_alarms_on_seeds_0_to_2():
    """Nominal and mismatched truth, default line, circle and p2p, both modes, settle hold 0:
    no detection and no re-initialisation (seeds 0-9 with a 20 s hold: flexrig figures)."""
    alarms = {}
    for tname, traj in fs.trajectories().items():
        for mismatch in (None, fs.FALSE_ALARM_MISMATCH):
            for mode in fs.TABLE_MODES:
                for seed in (0, 1, 2):
                    run = fs.run_case(traj, mode, seed, 0.0, mismatch=mismatch)
                    n = fs.false_alarms(run)
                    if n:
                        alarms[(tname, bool(mismatch), mode, seed)] = run.estimator_counters
    assert not alarms, alarms


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_wrong_start_converges_within_half_a_second(sign):
    """--estimator-start-error +-5,+-1 at rest (before the line's motion), seeds 0-2."""
    err = (sign * fs.WRONG_START[0], sign * fs.WRONG_START[1])
    for mode in fs.TABLE_MODES:
        for seed in (0, 1, 2):
            m = fs.run_case(fs.trajectories()["line"], mode, seed, 0.0,
                            start_error=err).metrics()
            conv = m["convergence_time_s"]
            assert conv is not None and 0.0 < conv <= 0.5, (mode, seed, conv)


@pytest.mark.parametrize("tname", list(fs.RESET_AT))
def test_an_estimator_reset_in_motion_converges_within_half_a_second(tname):
    for mode in fs.TABLE_MODES:
        for seed in (0, 1, 2):
            r = fs.reset_mid_motion(fs.trajectories()[tname], mode, seed, fs.RESET_AT[tname])
            assert r["convergence_s"] is not None and r["convergence_s"] <= 0.5, (mode, seed, r)
            assert r["latched"]  # the controller is off while it re-converges


# ----------------------------------------------------------------------------- the CLI


def test_simulate_reports_each_fault(capsys):
    code = main(["simulate", "--json", "--settle-hold", "1", "--fault",
                 "gauge-stuck:gauge2:1.2:0.2", "--fault", "encoder-glitch:drive1:2:0:1e-3"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    stuck, glitch = out["faults"]
    assert (stuck["kind"], stuck["sample"], stuck["detected"]) == ("gauge-stuck", 4800, True)
    assert stuck["detection_delay_s"] <= 8 * T and stuck["recovery_s"] is not None
    assert glitch["detected"] and glitch["detection_delay_s"] == 0.0 and glitch["duration"] == 0
    assert out["fault_detections"]["gauge_stuck"] == 1
    assert out["fault_detections"]["encoder_glitch"] == 1
    assert out["estimator_reinitialisations"] == 0 and out["estimator_fault_latched"] is False
    assert out["config"]["faults"][0]["kind"] == "gauge-stuck"
    assert out["estimator_start_error_mm"] == [0.0, 0.0]


@pytest.mark.parametrize("args, words", [
    (["--fault", "gauge-stuck:gauge9:1:1"], ["--fault", "gauge1, gauge2, gauge3", "gauge9"]),
    (["--fault", "gauge-offset:gauge2:1:1"], ["--fault", "needs PARAM"]),
    (["--estimator-start-error", "5"], ["TIP_MM,DRIVE_MM"]),
    (["--estimator-start-error", "80,1"], ["|TIP_MM| <= 50 mm"]),
])
def test_bad_fault_options_are_refused_before_anything_runs(capsys, args, words):
    assert main(["simulate", "--json", *args]) == 2
    out = capsys.readouterr()
    assert out.out == ""  # nothing ran
    err = out.err
    for w in words:
        assert w in err, err


def test_no_false_alarm_on_the_exact_truth_with_the_second_order_estimator():
    """The geometrically exact truth with the variant issue 12 recommends (second-order
    kinematics, n_e = 3) on the default line's readings, seed 0, controller off (the open
    loop: the closed-loop kernel of that pairing compiles for minutes on a cold cache; both
    modes on every trajectory with a 5 s hold: flexrig figures)."""
    from server.studies.evaluation import estimate_run
    from server.studies.nonlinearity import case_run, estimator_parameters

    est = estimate_run(case_run("line", "exact"), estimator_parameters("second-order", 3),
                       baselines=False)
    assert fs.detection_counts(est.counters) == dict.fromkeys(DETECTORS, 0), est.counters
