"""DAE UKF (4)-(13): accuracy on the emulated rig against baselines, consistency, robustness."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator_core.estimation.dae_ukf import DaeUkfParameters, make_work, transport_covariance
from estimator_core.estimation.estimator import Estimator, EstimatorParameters
from estimator_core.model.dynamics import tangent_basis
from estimator_core.model.kinematics import rigid_angles
from estimator_core.model.modes import modal_basis
from estimator_core.motion.trajectories import default_line
from estimator_core.params import ParameterError, RigParameters
from rig_emulator.loop.openloop import simulate_open_loop
from rig_emulator.plant.emulator import EmulatorConfig
from server.studies.evaluation import estimate_run

RIG = RigParameters()
SEEDS = range(10)
CLAMPED3 = modal_basis(RIG, "clamped", 3)


@pytest.fixture(scope="module")
def nominal_runs(default_line_open_loop):
    # seed 0 is the shared run of conftest.py (the same computation)
    return [default_line_open_loop if s == 0 else
            simulate_open_loop(default_line(), EmulatorConfig(), np.random.default_rng(s))
            for s in SEEDS]


@pytest.fixture(scope="module")
def nominal_metrics(nominal_runs):
    return [estimate_run(r, EstimatorParameters()).metrics() for r in nominal_runs]


def test_nominal_accuracy_beats_both_baselines_on_every_seed(nominal_metrics):
    for m in nominal_metrics:
        assert m["ee_est_error_rms_mm"] <= 0.8
        assert m["ee_est_error_max_mm"] <= 3.0
        assert m["ee_est_error_rms_mm"] < m["ee_gaugefree_error_rms_mm"]
        assert m["ee_est_error_rms_mm"] < m["ee_static_error_rms_mm"]
        assert m["ee_est_error_rms_mm"] < m["ee_rigid_error_rms_mm"]
        assert m["estimator_residual_max"] <= 1e-10
        assert not m["estimator_diverged"]
        assert m["newton_nonconverged"] == 0


def test_curvature_estimate_removes_offset_noise_and_outliers(nominal_metrics):
    sigma = 1e-3
    for m in nominal_metrics:
        assert abs(m["curvature_bias_est"]) <= 0.2 * sigma
        assert m["curvature_est_noise"] <= 0.3 * sigma
        assert m["curvature_est_max_step"] <= 1.5 * sigma
        assert m["curvature_meas_noise"] == pytest.approx(sigma, rel=0.3)
        assert m["gauge_gated"] > 0  # the outliers were seen and rejected
    assert max(abs(m["curvature_bias_meas"]) for m in nominal_metrics) > 1e-3  # real offsets


def test_nees_is_consistent(nominal_metrics):
    nees = np.array([m["nees_mean"] for m in nominal_metrics])
    assert 1.0 <= nees.mean() <= 3.0
    assert nees.max() <= 6.0


def test_model_mismatch_is_corrected_by_the_gauges():
    for seed in (0, 1, 2):
        run = simulate_open_loop(default_line(), EmulatorConfig(ei_scale=1.03, ee_mass_scale=1.10),
                                 np.random.default_rng(seed))
        m = estimate_run(run, EstimatorParameters()).metrics()
        assert m["ee_est_error_rms_mm"] <= 1.5
        assert m["ee_est_error_rms_mm"] <= 0.25 * m["ee_gaugefree_error_rms_mm"]


def test_static_correction_of_left_out_modes_is_what_keeps_mode_1_honest(nominal_runs):
    run = nominal_runs[0]
    on = estimate_run(run, EstimatorParameters(), baselines=False).metrics()
    off = estimate_run(run, EstimatorParameters(dae=DaeUkfParameters(static_correction=False)),
                       baselines=False).metrics()
    assert off["ee_est_error_rms_mm"] > 3 * on["ee_est_error_rms_mm"]


def test_gate_keeps_outliers_out_of_the_estimate(nominal_runs):
    """A burst of 0.1/m (100 sigma) for 4 samples during the motion: the gate rejects it, so
    the estimate is exactly the one with those samples missing; with the gate open it is not."""
    run = nominal_runs[1]
    K_burst = run.kappa_meas[1:].copy()
    K_burst[4800:4804, 1] += 0.1
    K = run.kappa_meas[1:].copy()
    K[4800:4804, 1] = np.nan

    def estimate(kappa, gate):
        est = Estimator(RIG, EstimatorParameters(dae=DaeUkfParameters(gate=gate)))
        est.reset(run.s_meas[0])
        return est.run(run.s_meas[1:], kappa), est

    clean, _ = estimate(K, 5.0)
    gated, est = estimate(K_burst, 5.0)
    open_, _ = estimate(K_burst, 1e6)
    assert est.counters.gauge_gated >= 4 and est.counters.gauge_missing == 0
    np.testing.assert_array_equal(gated.kappa, clean.kappa)
    np.testing.assert_array_equal(gated.ee, clean.ee)
    assert np.max(np.abs(open_.kappa[:, 1] - clean.kappa[:, 1])) > 1e-3
    assert np.max(np.linalg.norm(open_.ee - clean.ee, axis=1)) > 2e-5


def test_missing_measurements_skip_updates_and_are_counted(nominal_runs):
    run = nominal_runs[2]
    K = run.kappa_meas[1:].copy()
    S = run.s_meas[1:].copy()
    K[3000:3100, 1] = np.nan
    S[5000:5010, 0] = np.nan
    est = Estimator(RIG)
    est.reset(run.s_meas[0])
    out = est.run(S, K)
    c = est.counters
    assert c.gauge_missing == 100
    assert c.encoder_missing == 10
    assert np.all(np.isfinite(out.ee))
    assert np.max(np.linalg.norm(out.ee - run.ee_true[1:], axis=1)) < 3e-3


def test_stepping_equals_batch(nominal_runs):
    run = nominal_runs[3]
    a = Estimator(RIG)
    b = Estimator(RIG)
    a.reset(run.s_meas[0])
    b.reset(run.s_meas[0])
    batch = a.run(run.s_meas[1:301], run.kappa_meas[1:301])
    steps = [b.step(run.s_meas[k], run.kappa_meas[k]) for k in range(1, 301)]
    np.testing.assert_array_equal(batch.ee, np.array([o.ee for o in steps]))
    np.testing.assert_array_equal(batch.ee_cov, np.array([o.ee_cov for o in steps]))


@pytest.mark.parametrize("n_modes,family", [(6, "pinned"), (4, "clamped")])
def test_other_models_run_closed_and_finite(nominal_runs, n_modes, family):
    params = EstimatorParameters(dae=DaeUkfParameters(n_modes=n_modes, family=family))
    m = estimate_run(nominal_runs[0], params).metrics()
    assert m["estimator_residual_max"] <= 1e-10
    assert not m["estimator_diverged"]
    assert m["newton_nonconverged"] == 0
    if family == "pinned":
        assert m["ee_est_error_rms_mm"] <= 0.8


def test_clamped_machinery_is_consistent_on_a_converged_clamped_truth():
    """The general machinery (section 3): clamped modes, whose projection mixes alpha_1 and
    q_e, estimator n_e = 4 against a converged clamped truth (n_e = 10; a 6-mode clamped truth
    is not converged at the gauges), seeds 0-9: closure, no divergence, NEES in [1, 3] on
    average and below 6 on every seed, with the family's default Q fixed before the runs."""
    params = EstimatorParameters(dae=DaeUkfParameters(n_modes=4, family="clamped"))
    nees = []
    for seed in SEEDS:
        run = simulate_open_loop(default_line(), EmulatorConfig(family="clamped", n_modes=10),
                                 np.random.default_rng(seed))
        m = estimate_run(run, params, baselines=False).metrics()
        assert m["estimator_residual_max"] <= 1e-10
        assert not m["estimator_diverged"]
        assert m["newton_nonconverged"] == 0
        assert m["ee_est_error_rms_mm"] < 0.8
        nees.append(m["nees_mean"])
    assert 1.0 <= np.mean(nees) <= 3.0
    assert max(nees) <= 6.0


def test_rejects_bad_parameters():
    with pytest.raises(ParameterError, match="n_modes"):
        DaeUkfParameters(n_modes=0)
    with pytest.raises(ParameterError, match="integrator"):
        DaeUkfParameters(integrator="leapfrog")
    with pytest.raises(ParameterError, match="q_velocity"):
        DaeUkfParameters(q_velocity=-1.0)
    with pytest.raises(ParameterError, match="gauge"):
        Estimator(RIG, EstimatorParameters(dae=DaeUkfParameters(gauges=(5,))))
    est = Estimator(RIG)
    with pytest.raises(RuntimeError, match="reset"):
        est.step(np.zeros(2), np.zeros(3))


def _state(basis, s1, s2, rng):
    a1, a2 = rigid_angles(RIG, np.array([s1, s2]))
    q = np.zeros(basis.n_modes + 2)
    q[0], q[1] = float(a1), float(a2)
    q[2:] = 0.01 * rng.standard_normal(basis.n_modes)
    return q


def test_covariance_transport_is_identity_for_pinned_modes():
    b = modal_basis(RIG, "pinned", 3)
    rng = np.random.default_rng(0)
    J1 = tangent_basis(_state(b, 0.0, -0.1, rng), b.constants)[1]
    J2 = tangent_basis(_state(b, 0.1, 0.05, rng), b.constants)[1]
    np.testing.assert_array_equal(J1, J2)
    np.testing.assert_allclose(J1[2:], np.eye(3), atol=0)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), ds=st.floats(-0.02, 0.02))
def test_covariance_transport_projects_the_tangent_covariance(seed, ds):
    """Clamped modes: J_new P_new J_new^T equals the old tangent covariance J P J^T projected
    onto the new tangent space, and P stays symmetric positive semi-definite."""
    b = CLAMPED3
    rng = np.random.default_rng(seed)
    q_old = _state(b, 0.0, -0.1, rng)
    q_new = _state(b, ds, -0.1 + ds, rng)
    J_old = tangent_basis(q_old, b.constants)[1]
    J_new = tangent_basis(q_new, b.constants)[1]
    m = b.n_modes
    nb = 1
    A = rng.standard_normal((2 * m + nb, 2 * m + nb))
    P = A @ A.T
    P_new = P.copy()
    w = make_work(m + 2, nb, 3)
    transport_covariance(P_new, J_new, J_old, m, w.T2, w.tmpNN)
    for blk in (slice(0, m), slice(m, 2 * m)):
        old_q = J_old @ P[blk, blk] @ J_old.T
        proj = J_new @ J_new.T
        np.testing.assert_allclose(J_new @ P_new[blk, blk] @ J_new.T, proj @ old_q @ proj,
                                   atol=1e-10 * np.abs(P).max())
    np.testing.assert_allclose(P_new, P_new.T, atol=1e-12 * np.abs(P).max())
    assert np.min(np.linalg.eigvalsh(P_new)) > -1e-10 * np.abs(P).max()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(1e-3, 1e2))
def test_posterior_covariance_stays_symmetric_positive_definite(seed, scale):
    rng = np.random.default_rng(seed)
    est = Estimator(RIG, EstimatorParameters(dae=DaeUkfParameters(n_modes=2)))
    est.reset(np.array([0.0, -0.1]))
    A = rng.standard_normal((est.P.shape[0],) * 2)
    est.P[:] = (A @ A.T + 1e-3 * np.eye(A.shape[0])) * 1e-8 * scale
    for _ in range(20):
        est.step(np.array([0.0, -0.1]) + 1e-6 * rng.standard_normal(2),
                 1e-3 * rng.standard_normal(3))
    np.testing.assert_allclose(est.P, est.P.T, rtol=0, atol=1e-15 * np.abs(est.P).max())
    assert np.min(np.linalg.eigvalsh(est.P)) > 0
