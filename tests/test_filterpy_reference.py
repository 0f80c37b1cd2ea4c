"""The filterpy build of the estimator gives the compiled estimator's end-effector estimate:
`pinned` modes (n_e = 1, 2) and `clamped` modes (n_e = 1, 3: constraints that depend on q_e, a
tangent basis that turns, covariance transport that is not the identity), at rest and through
the motion. ``flexrig figures --only filterpy`` runs all four over the whole line."""

from __future__ import annotations

import numpy as np
import pytest

from estimator_core.estimation.dae_ukf import DaeUkfParameters
from estimator_core.estimation.estimator import Estimator, EstimatorParameters
from estimator_core.estimation.fault_detection import FaultDetectionParameters
from estimator_core.estimation.filterpy_reference import FilterpyEstimator

SAMPLES = 2000  # of the default line's 10000 (the bench runs the whole line)
TOL_M = 1e-6

PARAMS = {
    "n_e=1": EstimatorParameters(),
    "n_e=2": EstimatorParameters(dae=DaeUkfParameters(n_modes=2)),
}
# the clamped builds restart mid-motion at rest (a wrong start on purpose): the compiled
# estimator's fault detectors would answer it, the filterpy build has none, so the filters are
# compared alone (the default-line comparisons above keep the detectors on: none fires there)
_NO_DETECTORS = FaultDetectionParameters(enabled=False)
CLAMPED = {
    "clamped n_e=1": EstimatorParameters(dae=DaeUkfParameters(n_modes=1, family="clamped"),
                                         faults=_NO_DETECTORS),
    "clamped n_e=3": EstimatorParameters(dae=DaeUkfParameters(n_modes=3, family="clamped"),
                                         faults=_NO_DETECTORS),
}
# (reset sample, samples) for the clamped builds: the first 400 samples at rest, and through
# the motion -- n_e = 1 restarted at rest just before it (the whole line), n_e = 3 (filterpy
# takes ~15 ms a step there) restarted at the measured drive positions in the middle of it,
# t = 1.1 ... 1.25 s, where the sleds move fastest and the estimate starts out of step
CLAMPED_WINDOWS = {
    "clamped n_e=1": {"start": (0, 400), "motion": (3999, 2000)},
    "clamped n_e=3": {"start": (0, 400), "motion": (4400, 600)},
}


@pytest.fixture(scope="module")
def line_run(default_line_open_loop):
    return default_line_open_loop  # the open-loop default line, seed 0 (conftest.py)


# (reset sample, samples): the first 2000 samples (rest, then the estimator settles) and a
# restart just before the motion (t = 1.0 ... 1.5 s) through all of it
WINDOWS = {"start": (0, SAMPLES), "motion": (3999, SAMPLES)}


def _both(run, params, k0, S, K):
    est = Estimator(run.config.rig, params)
    est.reset(run.s_meas[k0])
    batch = est.run(S, K)
    ref = FilterpyEstimator(run.config.rig, params, basis=est.basis)
    ref.reset(run.s_meas[k0])
    ee_ref = np.array([ref.step(S[k], K[k]) for k in range(S.shape[0])])
    return est, batch, ee_ref


def test_parameter_sets_are_the_ones_meant():
    p1, p2 = PARAMS["n_e=1"].dae, PARAMS["n_e=2"].dae
    assert (p1.n_modes, p1.used_integrator, p1.used_gauges) == (1, "euler", (1,))
    assert (p2.n_modes, p2.used_integrator, p2.used_gauges) == (2, "rk4", (0, 1, 2))
    c1, c3 = CLAMPED["clamped n_e=1"].dae, CLAMPED["clamped n_e=3"].dae
    assert (c1.family, c1.n_modes, c1.used_integrator, c1.used_gauges) == ("clamped", 1,
                                                                          "euler", (1,))
    assert (c3.family, c3.n_modes, c3.used_integrator, c3.used_gauges) == ("clamped", 3, "rk4",
                                                                          (0, 1, 2))


@pytest.mark.parametrize("name", list(PARAMS) + list(CLAMPED))
def test_reset_is_the_estimators(line_run, name):
    params = {**PARAMS, **CLAMPED}[name]
    est = Estimator(line_run.config.rig, params)
    est.reset(line_run.s_meas[0])
    ref = FilterpyEstimator(line_run.config.rig, params, basis=est.basis)
    ref.reset(line_run.s_meas[0])
    f = est.f
    np.testing.assert_array_equal(ref.q_hat, est.x[:f])
    np.testing.assert_array_equal(ref.qd_hat, est.x[f:])
    np.testing.assert_array_equal(ref.P, est.P)
    np.testing.assert_array_equal(ref.J_prev, est.J)
    for d in range(2):
        np.testing.assert_array_equal(ref.actuators[d].x, est.xa[d])
        np.testing.assert_array_equal(ref.actuators[d].P, est.Pa[d])


@pytest.mark.parametrize("window", list(WINDOWS))
@pytest.mark.parametrize("name", list(PARAMS))
def test_same_end_effector_estimate_on_the_default_line(line_run, name, window):
    k0, n = WINDOWS[window]
    S = line_run.s_meas[k0 + 1:k0 + n + 1]
    K = line_run.kappa_meas[k0 + 1:k0 + n + 1]
    est, batch, ee_ref = _both(line_run, PARAMS[name], k0, S, K)
    diff = np.linalg.norm(ee_ref - batch.ee, axis=1)
    assert np.all(np.isfinite(ee_ref))
    assert np.max(diff) <= TOL_M, (int(np.argmax(diff)), float(np.max(diff)))
    assert est.counters.newton_nonconverged == 0
    if window == "motion":  # the whole 0.18 m line, not a comparison at rest
        assert np.ptp(batch.ee[:, 0]) > 0.14


@pytest.mark.parametrize("window", ["start", "motion"])
@pytest.mark.parametrize("name", list(CLAMPED))
def test_same_end_effector_estimate_with_clamped_modes(line_run, name, window):
    k0, n = CLAMPED_WINDOWS[name][window]
    S = line_run.s_meas[k0 + 1:k0 + n + 1]
    K = line_run.kappa_meas[k0 + 1:k0 + n + 1]
    est, batch, ee_ref = _both(line_run, CLAMPED[name], k0, S, K)
    assert np.max(np.abs(est.c.phi_J)) > 0.1  # the constraints depend on q_e
    diff = np.linalg.norm(ee_ref - batch.ee, axis=1)
    assert np.all(np.isfinite(ee_ref))
    assert np.max(diff) <= TOL_M, (int(np.argmax(diff)), float(np.max(diff)))
    assert est.counters.newton_nonconverged == 0
    if window == "motion":
        assert np.ptp(batch.ee[:, 0]) > (0.14 if n >= 2000 else 0.04)  # of the 0.15 m in x
        # the tangent basis turned with the frame: the transport was not the identity
        J0 = _both(line_run, CLAMPED[name], k0, S[:1], K[:1])[0].J
        assert np.max(np.abs(est.J - J0)) > 1e-4


def test_same_estimate_with_missing_readings_and_outliers(line_run):
    """The branches of the update: NaN gauges (skipped), outliers (gated), NaN encoder
    readings (no actuator update), all gauges rejected (no DAE update)."""
    lo, n = 3000, 400  # during the motion
    S = line_run.s_meas[lo:lo + n].copy()
    K = line_run.kappa_meas[lo:lo + n].copy()
    K[50:60, 0] = np.nan
    K[100, 1] += 0.5
    K[150:155, :] = np.nan
    K[200, :] += np.array([-0.4, 0.4, 0.3])
    K[250, 2] = np.nan
    K[250, 0] += 0.3
    S[300, 0] = np.nan
    S[320:323, 1] = np.nan
    # the estimators start at rest at sample lo - 1 (a restart in the middle of the line)
    run = line_run
    params = PARAMS["n_e=2"]
    est = Estimator(run.config.rig, params)
    est.reset(run.s_meas[lo - 1])
    batch = est.run(S, K)
    ref = FilterpyEstimator(run.config.rig, params, basis=est.basis)
    ref.reset(run.s_meas[lo - 1])
    ee_ref = np.array([ref.step(S[k], K[k]) for k in range(n)])
    counters = est.counters
    assert counters.gauge_missing >= 10 + 15 + 1
    assert counters.gauge_gated >= 4
    assert counters.encoder_missing == 4
    assert np.any(batch.n_accepted == 0)
    diff = np.linalg.norm(ee_ref - batch.ee, axis=1)
    assert np.max(diff) <= TOL_M, (int(np.argmax(diff)), float(np.max(diff)))


def test_bench_functions_run():
    from server.studies.bench import BENCH_PARTS, bench_estimator, bench_filterpy_reference

    assert {"emulator1", "emulator6", "estimator1", "estimator6"} <= set(BENCH_PARTS)
    r = bench_estimator(1, batches=3, batch=40, warmup=1)
    assert r["us_per_step"] > 0 and r["steps"] == 120
    fp = bench_filterpy_reference(1, samples=60)
    assert fp["us_per_step"] > 0 and fp["steps"] == 60
    assert fp["max_ee_difference_m"] <= TOL_M
    with pytest.raises(ValueError):
        bench_filterpy_reference(1, samples=0)
