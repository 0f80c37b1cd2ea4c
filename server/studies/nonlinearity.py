"""Geometric nonlinearity: the fixed trajectory set of issue 12 and the estimator on either
truth with either kinematics (docs/geometric-nonlinearity.md).

Each case's truth is integrated once (:func:`case_run`, seed 0's sensors) and read again by the
sensors of every other seed (:func:`rig_emulator.loop.openloop.remeasure`): the seeds only vary
the sensor noise, so the model error is the same in every seed.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np

from estimator_core.estimation.dae_ukf import DaeUkfParameters
from estimator_core.estimation.estimator import EstimatorParameters
from estimator_core.motion.trajectories import (
    CircleTrajectory,
    LineTrajectory,
    PointToPointTrajectory,
    TrajectoryError,
    default_line,
    validate_trajectory,
)
from estimator_core.params import RigParameters
from rig_emulator.loop.openloop import OpenLoopRun, remeasure, simulate_open_loop
from rig_emulator.plant.emulator import EmulatorConfig

LINE_START, LINE_END = (0.40, 0.80), (0.55, 0.70)


def fastest_line_duration(rig: RigParameters | None = None, tol: float = 1e-3) -> float:
    """Shortest duration [s] (to ``tol``) of the default line's rest-to-rest profile that the
    drives' stroke, velocity and acceleration limits admit."""
    rig = rig or RigParameters()
    lo, hi = 0.01, 0.5
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        try:
            validate_trajectory(rig, LineTrajectory(start=LINE_START, end=LINE_END,
                                                    duration=mid))
            hi = mid
        except TrajectoryError:
            lo = mid
        if hi - lo < tol:
            break
    return float(np.ceil(hi / tol) * tol)


@functools.lru_cache(maxsize=1)
def trajectory_cases() -> dict[str, tuple[object, dict]]:
    """name -> (trajectory, truth mismatch) of the fixed set: the default line, the same line
    reversed, the fastest line between the same points, a 5 cm circle in 2 s, the default
    p2p, and the default line with EI x 1.03 and end-effector mass x 1.10 in the truth."""
    return {
        "line": (default_line(), {}),
        "line_reversed": (LineTrajectory(start=LINE_END, end=LINE_START, duration=0.5), {}),
        "line_fastest": (LineTrajectory(start=LINE_START, end=LINE_END,
                                        duration=fastest_line_duration()), {}),
        "circle": (CircleTrajectory(center=(0.40, 0.75), radius=0.05, duration=2.0), {}),
        "p2p": (PointToPointTrajectory(waypoints=((0.40, 0.80), (0.50, 0.75), (0.45, 0.70)),
                                       duration=1.5), {}),
        "line_mismatch": (default_line(), {"ei_scale": 1.03, "ee_mass_scale": 1.10}),
    }


CASES = tuple(trajectory_cases())  # the order of every table

# the trajectories of the Exudyn reference files (tests/data/exudyn, scripts/exudyn_reference.py):
# server.planning.TrajectorySpec fields, the CLI's defaults
EXUDYN_TRAJECTORIES = {
    "line": dict(type="line", start=(0.40, 0.80), end=(0.55, 0.70), duration=0.5, hold=1.0),
    "p2p": dict(type="p2p", waypoints=((0.40, 0.80), (0.50, 0.75), (0.45, 0.70)),
                duration=1.5, hold=1.0),
    "circle": dict(type="circle", center=(0.40, 0.75), radius=0.05, duration=2.0, turns=1.0,
                   hold=1.0),
}


def case_run(case: str, truth: str, family: str = "pinned") -> OpenLoopRun:
    """Open-loop feedforward of the case on the ``truth`` (servo drives, default sensors, seed
    0's noise); ``family``: the truth's modal basis (its dynamics for the linear truth, its
    monitoring projection for the exact one)."""
    trajectory, mismatch = trajectory_cases()[case]
    config = replace(EmulatorConfig(truth=truth, family=family), **mismatch)
    return simulate_open_loop(trajectory, config, np.random.default_rng(0))


def estimator_parameters(kinematics: str, n_modes: int = 1, family: str = "pinned",
                         **tuning) -> EstimatorParameters:
    """The estimator of the tables: its defaults (one Q and R for every case) with the given
    kinematics, modes and family."""
    return EstimatorParameters(dae=DaeUkfParameters(n_modes=n_modes, family=family,
                                                    kinematics=kinematics, **tuning))


def case_metrics(run: OpenLoopRun, seed: int, params: EstimatorParameters,
                 baselines: bool = False) -> dict:
    """The estimator's figures on the case's truth read with seed ``seed``'s sensors, and
    ``nees_trajectory_mean``: NEES (dim 2) averaged from the motion's start to the run's end
    (the case's own window; ``nees_mean`` keeps the default line's 1.0-2.5 s)."""
    from server.studies.evaluation import estimate_run, nees_series

    measured = run if seed == 0 else remeasure(run, np.random.default_rng(seed))
    er = estimate_run(measured, params, baselines)
    out = er.metrics()
    t = run.t[1:]
    sel = t >= run.trajectory.motion_start - 1e-12
    e = (er.est.ee - run.ee_true[1:])[sel]
    cov = er.est.ee_cov[sel][:, :2, :2]
    nees = nees_series(e, cov)
    out["nees_trajectory_mean"] = float(np.mean(nees))
    return out


def spin_up_linear(n_modes: int = 4, t_end: float = 20.0, dt_out: float = 0.01,
                   omega_s: float = 6.0, T_s: float = 15.0) -> np.ndarray:
    """The spin-up beam on a geometrically linear model without geometric stiffening: the
    cantilever's clamped modes in the rotating frame, q'' + (Omega^2 - theta'^2 M_ww) q =
    -theta'' L_phi (centrifugal softening only). Rows (t, tip deflection across the rotating
    axis) every dt_out; it diverges once theta' passes omega_1."""
    from scipy.integrate import solve_ivp

    from estimator_core.model.modes import modal_basis
    from rig_emulator.plant.exact import spin_up_angle, spin_up_rig

    c = modal_basis(spin_up_rig(), "clamped", n_modes).constants
    K, M_ww, L_phi, phi_L = c.K_ee, c.M_ww, c.L_phi, c.phi_L
    M_inv = np.linalg.inv(c.M_ee)

    def rhs(t, y):
        _, thd, thdd = spin_up_angle(t, omega_s, T_s)
        q, qd = y[:n_modes], y[n_modes:]
        qdd = M_inv @ (-(K - thd * thd * M_ww) @ q - thdd * L_phi)
        return np.concatenate([qd, qdd])

    t_eval = np.arange(0.0, t_end + 0.5 * dt_out, dt_out)
    sol = solve_ivp(rhs, (0.0, t_end), np.zeros(2 * n_modes), t_eval=t_eval, rtol=1e-9,
                    atol=1e-12, method="LSODA")
    tip = np.full(t_eval.shape, np.nan)
    tip[:sol.y.shape[1]] = phi_L @ sol.y[:n_modes]
    return np.column_stack([t_eval, tip])
