"""Emulated rig: energy, work of the drives, constraint closure, free vibration, sensors."""

from __future__ import annotations

import numpy as np
import pytest

from estimator_core.model import dynamics as model
from estimator_core.model.analysis import drives_locked_modes
from estimator_core.model.modes import modal_basis
from estimator_core.motion.trajectories import default_line, feedforward
from estimator_core.params import ParameterError, RigParameters
from rig_emulator.loop.openloop import feedforward_commands, simulate_open_loop
from rig_emulator.plant.emulator import EmulatorConfig, RigEmulator, rest_command
from rig_emulator.plant.faults import make_fault_state
from rig_emulator.plant.sensors import SensorNoise, SensorParameters, SensorState, sensor_sample
from server.studies.figure_groups import free_vibration_fit

UNDAMPED = RigParameters(zeta_1=0.0)
CLEAN = SensorParameters.clean()


def _energy_series(emu, truth):
    return np.array([model.mechanical_energy(truth.q[k], truth.qd[k], truth.s[k], truth.sd[k],
                                             emu.c) for k in range(truth.t.size)])


@pytest.mark.parametrize("family,n", [("pinned", 6), ("clamped", 4)])
def test_energy_is_conserved_with_drives_locked(family, n):
    """Undamped, drives locked, equal energy in every kept mode, RK4 at T/16 for 10 s."""
    cfg = EmulatorConfig(rig=UNDAMPED, n_modes=n, family=family, drives="ideal", sensors=CLEAN,
                         substeps=16)
    emu = RigEmulator(cfg, np.random.default_rng(0))
    x0 = emu.truth()
    modes = drives_locked_modes(emu.basis)
    w = 2 * np.pi * modes.frequencies_hz
    amplitude = 0.05  # sqrt(2 E_i): 1.25 mJ per mode
    dq = modes.shapes @ (amplitude / w)
    emu.reset_state(x0.q + dq, np.zeros(n + 2), x0.s, np.zeros(2))
    E0 = emu.truth().energy
    n_samples = int(round(10.0 / cfg.rig.T))
    _, truth = emu.run(np.repeat(rest_command(x0.s)[None], n_samples, axis=0))
    E = _energy_series(emu, truth)[::400]
    drift = np.max(np.abs(E - E0)) / E0
    assert E0 == pytest.approx(0.5 * n * amplitude**2, rel=0.05)
    assert drift < 1e-6
    assert np.max(truth.residual) < 1e-10


def test_energy_change_equals_work_of_the_drives_on_the_default_line():
    """Undamped, ideal drives: E(t) - E(0) = int F_mech . s' dt (exercises Coriolis terms)."""
    cfg = EmulatorConfig(rig=UNDAMPED, drives="ideal", sensors=CLEAN)
    run = simulate_open_loop(default_line(), cfg, np.random.default_rng(0))
    emu = RigEmulator(cfg, np.random.default_rng(0))
    E = np.array([model.mechanical_energy(run.q[k], run.qd[k], run.s[k], run.sd[k], emu.c)
                  for k in range(run.t.size)])
    E_max = np.max(np.abs(E))
    assert E_max > 0.1  # the motion is real (about 0.5 J of kinetic energy)
    assert np.max(np.abs(E - E[0] - run.work)) < 1e-5 * E_max


@pytest.mark.parametrize("family,n,drives", [("pinned", 6, "servo"), ("clamped", 4, "servo"),
                                             ("pinned", 1, "ideal")])
def test_constraints_closed_after_every_sample(family, n, drives):
    cfg = EmulatorConfig(n_modes=n, family=family, drives=drives)
    run = simulate_open_loop(default_line(), cfg, np.random.default_rng(1))
    assert np.max(run.residual) < 1e-10
    assert run.newton_nonconverged == 0


def test_free_vibration_frequency_matches_first_eigenfrequency():
    # the fit the model figures pin (a damped sinusoid on the middle gauge from q_e1 = 0.01)
    f, zeta, f1 = free_vibration_fit()
    assert abs(f / f1 - 1) < 5e-3
    assert abs(f / 2.489 - 1) < 5e-3
    assert 0.0 < zeta < 0.05


def test_stepping_and_batching_give_identical_runs():
    cfg = EmulatorConfig(n_modes=2)
    ff_cmds = feedforward_commands(feedforward(cfg.rig, default_line(), cfg.rig.T))[3900:4000]
    a = RigEmulator(cfg, np.random.default_rng(42))
    b = RigEmulator(cfg, np.random.default_rng(42))
    c = RigEmulator(cfg, np.random.default_rng(43))
    s0 = ff_cmds[0, 0]
    for e in (a, b, c):
        e.reset_at_rest(s0)
    ma, ta = a.run(ff_cmds)
    kb = [b.step(cmd) for cmd in ff_cmds]
    mc, _ = c.run(ff_cmds)
    np.testing.assert_array_equal(ma.kappa, np.array([m.kappa for m, _ in kb]))
    np.testing.assert_array_equal(ta.q, np.array([t.q for _, t in kb]))
    assert not np.array_equal(ma.kappa, mc.kappa)


def test_model_mismatch_acts_on_the_truth_only():
    cfg = EmulatorConfig(ei_scale=1.03, ee_mass_scale=1.10)
    emu = RigEmulator(cfg, np.random.default_rng(0))
    nominal = modal_basis(cfg.rig, "pinned", 6)
    f_truth = drives_locked_modes(emu.basis).frequencies_hz[0]
    f_nom = drives_locked_modes(nominal).frequencies_hz[0]
    assert f_truth != pytest.approx(f_nom, rel=1e-3)
    assert cfg.rig.E == RigParameters().E
    with pytest.raises(ParameterError, match="ei_scale"):
        EmulatorConfig(ei_scale=float("nan"))
    with pytest.raises(ParameterError, match="drives"):
        EmulatorConfig(drives="magic")


def test_servo_drives_lag_and_carry_the_mechanism_load():
    servo = simulate_open_loop(default_line(), EmulatorConfig(sensors=CLEAN),
                               np.random.default_rng(0))
    ideal = simulate_open_loop(default_line(), EmulatorConfig(sensors=CLEAN, drives="ideal"),
                               np.random.default_rng(0))
    lag_servo = np.max(np.abs(servo.s - servo.s_cmd))
    lag_ideal = np.max(np.abs(ideal.s - ideal.s_cmd))
    assert 1e-5 < lag_servo < 5e-3  # friction and load: tens to hundreds of micrometres
    assert lag_ideal < 1e-7  # ideal: follows the command
    # the sled-1 load while accelerating is about the mechanism's effective mass times s''
    k = int(np.argmax(np.abs(ideal.ff.sdd_d[:, 0])))
    F = ideal.drive_force[k + 1, 0]
    assert np.sign(F) == np.sign(ideal.ff.sdd_d[k, 0])
    assert 0.2 < abs(F / ideal.ff.sdd_d[k, 0]) < 2.0  # kg


def test_clean_sensors_return_the_truth():
    run = simulate_open_loop(default_line(), EmulatorConfig(sensors=CLEAN, n_modes=1),
                             np.random.default_rng(0))
    np.testing.assert_array_equal(run.s_meas, run.s)
    np.testing.assert_array_equal(run.kappa_meas, run.kappa_true)


def test_sensor_statistics_follow_the_parameters():
    p = SensorParameters()
    T = 0.25e-3
    arr = p.as_array(T)
    noise = SensorNoise(np.random.default_rng(7))
    offset = noise.initial_offsets(3, p.offset_initial)
    assert np.all(np.abs(offset) <= p.offset_initial)
    off0 = offset.copy()
    left = np.zeros(3, dtype=np.int64)
    val = np.zeros(3)
    state = SensorState(offset, left, val)
    faults = make_fault_state(np.zeros((0, 5)), 3)
    n = 200_000  # 50 s
    normals, uniforms = noise.take(n)
    s = np.array([0.1234567891, -0.05])
    S = np.empty((n, 2))
    K = np.empty((n, 3))
    OFF = np.empty((n, 3))
    for k in range(n):
        S[k], K[k] = sensor_sample(s, np.zeros(3), state, faults, normals[k], uniforms[k],
                                   arr)
        OFF[k] = offset
    # encoders: 1 um quantisation, ~1 um noise
    assert np.allclose(S / 1e-6, np.round(S / 1e-6), atol=1e-6)
    assert np.std(S[:, 0] - s[0]) == pytest.approx(np.sqrt(1e-12 + 1e-12 / 12), rel=0.05)
    # gauges: white noise of sigma_kappa around the offset, outliers aside
    resid = K - OFF
    inlier = np.abs(resid) < 5 * p.sigma_kappa
    assert np.std(resid[inlier]) == pytest.approx(p.sigma_kappa, rel=0.03)
    # offset random walk: increments of 1e-3 / sqrt(s)
    inc = np.diff(OFF, axis=0)
    assert np.std(inc) == pytest.approx(p.offset_walk * np.sqrt(T), rel=0.02)
    assert not np.allclose(OFF[-1], off0)
    # outliers: Poisson, 2 per second per gauge, 10-30 sigma, 1-4 samples long
    big = np.abs(resid) > 8 * p.sigma_kappa
    starts = np.sum(big[1:] & ~big[:-1], axis=0) + big[0]
    rate = starts / (n * T)
    assert np.all(np.abs(rate - 2.0) < 0.6)
    amps = np.abs(resid[big]) / p.sigma_kappa
    assert amps.min() > 8 and amps.max() < 35
    runs = []
    for g in range(3):
        r = 0
        for b in big[:, g]:
            if b:
                r += 1
            elif r:
                runs.append(r)
                r = 0
    assert min(runs) >= 1 and max(runs) <= 4 + 1  # an adjacent start may merge two


def test_rejects_bad_commands_without_changing_state():
    emu = RigEmulator(EmulatorConfig(n_modes=1), np.random.default_rng(0))
    before = emu.truth()
    bad = rest_command(before.s)
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        emu.step(bad)
    with pytest.raises(ValueError, match="shape"):
        emu.run(np.zeros((4, 2, 2)))
    after = emu.truth()
    np.testing.assert_array_equal(before.q, after.q)
    assert emu.sample_index == 0
