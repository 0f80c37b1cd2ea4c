"""Open-loop runs with the estimator in the loop of measurements, and their figures.

The emulated rig runs the feedforward; the estimator sees only its encoder and gauge readings.
Beside the estimate every figure gets three baselines, because the emulator and the estimator
share one model family and an estimator that ignored its gauges could look good:

* gauge-free: the estimator's model driven by the actuator filters, no gauge update;
* static inversion: middle-gauge curvature / C_kappa -> q_e -> kinematics (no dynamics);
* rigid kinematics of the measured drive positions.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from estimator_core.estimation.estimator import Estimator, EstimatorBatch, EstimatorParameters
from estimator_core.model.dynamics import close_constraints, ee_position, tangent_basis
from estimator_core.model.kinematics import KinematicsError, forward_kinematics, rigid_angles
from estimator_core.model.modes import modal_basis
from estimator_core.motion.trajectories import Trajectory
from rig_emulator.loop.openloop import OpenLoopRun, feedforward_commands, simulate_open_loop
from rig_emulator.plant.emulator import EmulatorConfig

NEES_WINDOW = (1.0, 2.5)  # s, the NEES average of the acceptance figures
MIDDLE_GAUGE = 1


def nees_series(e: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared e_k^T P_k^{-1} e_k per sample of the errors e (N, n)
    with their covariances cov (N, n, n)."""
    return np.einsum("ni,ni->n", e, np.linalg.solve(cov, e[:, :, None])[:, :, 0])


@dataclass(frozen=True, eq=False)
class EstimatedRun:
    run: OpenLoopRun
    params: EstimatorParameters
    est: EstimatorBatch  # samples 1..N
    gaugefree: EstimatorBatch | None
    static_ee: np.ndarray | None  # (N+1, 2)
    rigid_ee: np.ndarray | None  # (N+1, 2)
    estimator_wall_s: float
    counters: dict
    kappa_true_mode1: np.ndarray  # (N+1, n_gauges) first-mode part of the true curvature
    kappa_est_mode1: np.ndarray  # (N, n_gauges) C_kappa q_e of the estimate (no residual modes)
    initial_ee: np.ndarray  # (2,) estimate at the reset (sample 0)
    initial_cov: np.ndarray  # (4, 4)

    def metrics(self) -> dict:
        run, est = self.run, self.est
        truth = run.ee_true[1:]
        err = np.linalg.norm(est.ee - truth, axis=1)
        out = dict(run.metrics())
        out["emulator_newton_nonconverged"] = out.get("newton_nonconverged", 0)

        def rms_mm(e):
            return 1e3 * float(np.sqrt(np.mean(np.sum((e - truth) ** 2, axis=1))))

        out["ee_est_error_rms_mm"] = 1e3 * float(np.sqrt(np.mean(err**2)))
        out["ee_est_error_max_mm"] = 1e3 * float(np.max(err))
        out["ee_rigid_error_rms_mm"] = (rms_mm(self.rigid_ee[1:]) if self.rigid_ee is not None
                                        else None)
        out["ee_gaugefree_error_rms_mm"] = (rms_mm(self.gaugefree.ee)
                                            if self.gaugefree is not None else None)
        out["ee_static_error_rms_mm"] = (rms_mm(self.static_ee[1:])
                                         if self.static_ee is not None else None)
        g = MIDDLE_GAUGE
        k_true = run.kappa_true[1:, g]
        d_est = est.kappa[:, g] - k_true
        d_meas = run.kappa_meas[1:, g] - k_true
        step = np.diff(d_est)
        out["curvature_est_error_rms"] = float(np.sqrt(np.mean(d_est**2)))
        out["curvature_meas_error_rms"] = float(np.sqrt(np.mean(d_meas**2)))
        out["curvature_mode1_est_error_rms"] = float(np.sqrt(np.mean(
            (self.kappa_est_mode1[:, g] - self.kappa_true_mode1[1:, g]) ** 2)))
        out["curvature_est_vs_mode1_error_rms"] = float(np.sqrt(np.mean(
            (est.kappa[:, g] - self.kappa_true_mode1[1:, g]) ** 2)))
        out["curvature_bias_est"] = float(np.mean(d_est))
        out["curvature_bias_meas"] = float(np.mean(d_meas))
        out["curvature_est_noise"] = float(np.std(step) / np.sqrt(2.0))
        out["curvature_meas_noise"] = float(np.std(np.diff(d_meas)) / np.sqrt(2.0))
        out["curvature_est_max_step"] = float(np.max(np.abs(step)))
        t = run.t[1:]
        sel = (t >= NEES_WINDOW[0]) & (t <= NEES_WINDOW[1])
        e = (est.ee - truth)[sel]
        cov = est.ee_cov[sel][:, :2, :2]
        nees = nees_series(e, cov)
        out["nees_mean"] = float(np.mean(nees)) if nees.size else None  # window not in the run
        out["nees_dim"] = 2
        nis = est.nis[np.isfinite(est.nis)]
        out["nis_mean"] = float(np.mean(nis)) if nis.size else None
        out["nis_dim"] = len(self.params.dae.used_gauges)
        out["estimator_residual_max"] = float(np.max(est.residual))
        out["newton_nonconverged"] = int(self.counters["newton_nonconverged"])
        out["newton_iterations_max"] = int(np.max(est.newton_iterations))
        out["gauge_gated"] = int(self.counters["gauge_gated"])
        out["gauge_missing"] = int(self.counters["gauge_missing"])
        out["cholesky_repairs"] = int(self.counters["cholesky_repairs"])
        out["estimator_us_per_step"] = 1e6 * self.estimator_wall_s / max(len(t), 1)
        out["estimator_diverged"] = bool(not np.all(np.isfinite(est.ee))
                                         or out["ee_est_error_max_mm"] > 1e3)
        return out

    def record_columns(self) -> dict[str, np.ndarray]:
        cols = self.run.record_columns()
        est = self.est
        first = self.initial_estimate

        def col(values, k0):
            return np.concatenate([[k0], values])

        cols["ee_x_est"] = col(est.ee[:, 0], first[0])
        cols["ee_y_est"] = col(est.ee[:, 1], first[1])
        for g in range(est.kappa.shape[1]):
            cols[f"kappa{g + 1}_est"] = col(est.kappa[:, g], 0.0)
        cols["s1_est"] = col(est.drives[:, 0, 0], self.run.s_meas[0, 0])
        cols["s2_est"] = col(est.drives[:, 1, 0], self.run.s_meas[0, 1])
        cols["ee_x_est_std"] = col(np.sqrt(est.ee_cov[:, 0, 0]), np.sqrt(self.initial_cov[0, 0]))
        cols["ee_y_est_std"] = col(np.sqrt(est.ee_cov[:, 1, 1]), np.sqrt(self.initial_cov[1, 1]))
        cols["nis"] = col(est.nis, np.nan)
        if self.gaugefree is not None:
            cols["ee_x_gaugefree"] = col(self.gaugefree.ee[:, 0], first[0])
            cols["ee_y_gaugefree"] = col(self.gaugefree.ee[:, 1], first[1])
        return cols

    @property
    def initial_estimate(self) -> np.ndarray:
        return self.initial_ee


def static_inversion(basis, s_meas: np.ndarray, kappa_meas: np.ndarray,
                     gauge: int = MIDDLE_GAUGE) -> np.ndarray:
    """Baseline: q_e from one gauge through C_kappa (first mode only), angles by closing the
    constraints at the measured drive positions, then the end-effector."""
    c = basis.constants
    rig = basis.rig
    n = basis.n_modes
    out = np.full((s_meas.shape[0], 2), np.nan)
    a1, a2 = rigid_angles(rig, s_meas)
    for k in range(s_meas.shape[0]):
        q = np.zeros(n + 2)
        q[0], q[1] = a1[k], a2[k]
        q[2] = kappa_meas[k, gauge] / c.C_kappa[gauge, 0]
        if np.any(c.phi_J != 0):
            Qc, _, Rc = tangent_basis(q, c)
            q, _, _, _, _, _ = close_constraints(q, np.zeros(n + 2), s_meas[k], np.zeros(2),
                                                 Qc, Rc, c, 8, 1e-12)
        out[k] = ee_position(q, s_meas[k], c)
    return out


def estimate_run(run: OpenLoopRun, params: EstimatorParameters,
                 baselines: bool = True) -> EstimatedRun:
    """Run the estimator over the measurements of an open-loop run (samples 1..N)."""
    rig = run.config.rig
    est = Estimator(rig, params)
    est.reset(run.s_meas[0])
    est_initial = (est.initial_ee.copy(), est.initial_ee_cov.copy())
    t0 = time.perf_counter()
    batch = est.run(run.s_meas[1:], run.kappa_meas[1:], feedforward_commands(run.ff))
    wall = time.perf_counter() - t0
    return _evaluated(run, params, est, batch, wall, est.counters._asdict(), est_initial,
                      baselines)


def evaluate_closed_loop(run, params: EstimatorParameters,
                         baselines: bool = True) -> EstimatedRun:
    """The figures of a closed-loop run (``rig_emulator.loop.closedloop.ClosedLoopRun``): the
    in-loop estimates over the trajectory, with the same baselines (re-run on the same
    measurements)."""
    ol = run.open_run
    est = Estimator(ol.config.rig, params)
    est.reset(ol.s_meas[0])  # replayed on the same readings only to time it on its own
    t0 = time.perf_counter()
    est.run(ol.s_meas[1:], ol.kappa_meas[1:], run.cmd[:ol.s_meas.shape[0] - 1])
    wall = time.perf_counter() - t0
    return _evaluated(ol, params, est, run.estimates, wall, run.estimator_counters,
                      (run.initial_ee, run.initial_cov), baselines)


def _evaluated(run: OpenLoopRun, params: EstimatorParameters, est: Estimator,
               batch: EstimatorBatch, wall: float, counters: dict, est_initial,
               baselines: bool) -> EstimatedRun:
    rig = run.config.rig
    gf = st = rg = None
    if baselines:
        gfe = Estimator(rig, params, basis=est.basis)
        gfe.reset(run.s_meas[0])
        gf = gfe.run(run.s_meas[1:], np.full_like(run.kappa_meas[1:], np.nan))
        st = static_inversion(modal_basis(rig, "pinned", 1), run.s_meas, run.kappa_meas)
        try:
            rg = forward_kinematics(rig, run.s_meas)
        except KinematicsError:
            rg = None
    truth_basis = modal_basis(run.config.truth_rig, run.config.family, run.config.n_modes)
    k_true_1 = np.outer(run.q[:, 2], truth_basis.constants.C_kappa[:, 0])
    k_est_1 = batch.q[:, 2:] @ est.c.C_kappa.T
    return EstimatedRun(run=run, params=params, est=batch, gaugefree=gf, static_ee=st,
                        rigid_ee=rg, estimator_wall_s=wall, counters=counters,
                        kappa_true_mode1=k_true_1, kappa_est_mode1=k_est_1,
                        initial_ee=est_initial[0], initial_cov=est_initial[1])


def simulate_with_estimator(trajectory: Trajectory, config: EmulatorConfig,
                            params: EstimatorParameters, rng: np.random.Generator,
                            baselines: bool = True) -> EstimatedRun:
    """Open-loop feedforward on the emulated rig, estimator on its measurements."""
    return estimate_run(simulate_open_loop(trajectory, config, rng), params, baselines)
