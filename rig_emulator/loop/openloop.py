"""Open-loop runs: the rigid-model feedforward (section 4.1) drives the emulated rig.

Also the paper's Fig. 3 comparison of the 1-mode and the 6-mode model under the same
feedforward, and the CSV recording of a run.
"""

from __future__ import annotations

import csv
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from estimator_core.motion.trajectories import Feedforward, Trajectory, feedforward
from rig_emulator.plant.emulator import EmulatorConfig, RigEmulator
from rig_emulator.plant.faults import fault_schedule, make_fault_state
from rig_emulator.plant.sensors import (
    SensorNoise,
    SensorParameters,
    SensorState,
    sensor_batch_into,
)


@dataclass(frozen=True, eq=False)
class OpenLoopRun:
    """Samples k = 0..N of one run (index 0 is the rest state before the first command)."""

    config: EmulatorConfig
    trajectory: Trajectory
    ff: Feedforward
    t: np.ndarray
    s_cmd: np.ndarray  # (N+1, 2)
    s: np.ndarray  # true drive positions
    sd: np.ndarray  # true drive velocities
    s_meas: np.ndarray
    ee_true: np.ndarray
    ee_vel_true: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    kappa_true: np.ndarray
    kappa_meas: np.ndarray
    residual: np.ndarray
    newton_nonconverged: int
    work: np.ndarray
    drive_force: np.ndarray
    wall_s: float

    @property
    def ee_des(self) -> np.ndarray:
        return self.ff.ee_des

    def metrics(self) -> dict:
        """The figures of ``flexrig simulate --json`` (lengths in mm)."""
        err = np.linalg.norm(self.ee_true - self.ee_des, axis=1)
        hold = self.t >= self.trajectory.motion_end - 1e-12
        p_end = np.asarray(self.trajectory.end_point, dtype=float)
        overshoot = (float(np.max(np.linalg.norm(self.ee_true[hold] - p_end, axis=1)))
                     if np.any(hold) else 0.0)
        duration = float(self.t[-1] - self.t[0])
        steps = int(self.t.size - 1)
        return {
            "duration_s": duration,
            "steps": steps,
            "tracking_error_rms_mm": 1e3 * float(np.sqrt(np.mean(err**2))),
            "tracking_error_max_mm": 1e3 * float(np.max(err)),
            "overshoot_mm": 1e3 * overshoot,
            "constraint_residual_max": float(np.max(self.residual)),
            "newton_nonconverged": int(self.newton_nonconverged),
            "wall_s": self.wall_s,
            "real_time_factor": duration / self.wall_s if self.wall_s > 0 else float("inf"),
        }

    def record_columns(self) -> dict[str, np.ndarray]:
        cols = {
            "t": self.t,
            "s1_cmd": self.s_cmd[:, 0], "s2_cmd": self.s_cmd[:, 1],
            "s1": self.s[:, 0], "s2": self.s[:, 1],
            "s1_meas": self.s_meas[:, 0], "s2_meas": self.s_meas[:, 1],
            "ee_x_des": self.ee_des[:, 0], "ee_y_des": self.ee_des[:, 1],
            "ee_x_true": self.ee_true[:, 0], "ee_y_true": self.ee_true[:, 1],
        }
        for g in range(self.kappa_true.shape[1]):
            cols[f"kappa{g + 1}_true"] = self.kappa_true[:, g]
        for g in range(self.kappa_meas.shape[1]):
            cols[f"kappa{g + 1}_meas"] = self.kappa_meas[:, g]
        cols["F1_mech"] = self.drive_force[:, 0]
        cols["F2_mech"] = self.drive_force[:, 1]
        cols["constraint_residual"] = self.residual
        return cols


def write_csv(path: str | Path, columns: dict[str, np.ndarray]) -> None:
    """One row per sample; writes to a temporary file first so a failed run leaves nothing."""
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    names = list(columns)
    data = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    with tmp.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for row in data:
            w.writerow([repr(float(v)) for v in row])
    tmp.replace(path)


def feedforward_commands(ff: Feedforward) -> np.ndarray:
    """Drive commands (N, 3, 2) = (s_d, s_d', s_d'') at samples 0..N-1."""
    return np.ascontiguousarray(np.stack([ff.s_d, ff.sd_d, ff.sdd_d], axis=1)[:-1])


def held_commands(ff: Feedforward) -> np.ndarray:
    """Drive commands (N+1, 3, 2) for samples 0..N: the feedforward, then its last pose at rest
    (what a loop holds once the trajectory is over)."""
    cmds = np.ascontiguousarray(np.stack([ff.s_d, ff.sd_d, ff.sdd_d], axis=1))
    cmds[-1, 1:] = 0.0
    return cmds


def simulate_open_loop(trajectory: Trajectory, config: EmulatorConfig,
                       rng: np.random.Generator) -> OpenLoopRun:
    """Start at rest at the trajectory's first point and apply the rigid feedforward."""
    rig = config.rig
    ff = feedforward(rig, trajectory, rig.T)
    cmds = feedforward_commands(ff)
    emu = RigEmulator(config, rng, ee_start=tuple(np.asarray(trajectory.start_point)))
    truth0 = emu.truth()
    meas0 = emu.measure()
    t0 = time.perf_counter()
    meas, truth = emu.run(cmds)
    wall = time.perf_counter() - t0

    def stack(first, rest):
        return np.concatenate([np.asarray(first, dtype=float)[None], rest], axis=0)

    return OpenLoopRun(
        config=config, trajectory=trajectory, ff=ff, t=ff.t.copy(), s_cmd=np.asarray(ff.s_d),
        s=stack(truth0.s, truth.s), sd=stack(truth0.sd, truth.sd), s_meas=stack(meas0.s, meas.s),
        ee_true=stack(truth0.ee, truth.ee), ee_vel_true=stack(truth0.ee_vel, truth.ee_vel),
        q=stack(truth0.q, truth.q), qd=stack(truth0.qd, truth.qd),
        kappa_true=stack(truth0.kappa, truth.kappa), kappa_meas=stack(meas0.kappa, meas.kappa),
        residual=np.concatenate([[truth0.residual], truth.residual]),
        newton_nonconverged=truth.newton_nonconverged,
        work=np.concatenate([[0.0], truth.work]),
        drive_force=stack(truth.drive_force[0] if len(truth.t) else np.zeros(2),
                          truth.drive_force),
        wall_s=wall,
    )


def remeasure(run: OpenLoopRun, rng: np.random.Generator) -> OpenLoopRun:
    """The run's truth read again by its sensors with the noise of ``rng``: bit for bit the
    measurements :func:`simulate_open_loop` gives for that generator (the sensor noise is
    drawn in the same order), without integrating the truth again (seed tables share one
    truth per case)."""
    sp = run.config.sensors
    noise = SensorNoise(rng)
    ng = run.kappa_true.shape[1]
    state = SensorState(noise.initial_offsets(ng, sp.offset_initial),
                        np.zeros(ng, dtype=np.int64), np.zeros(ng))
    n = run.t.size
    normals, uniforms = noise.take(n)  # the reading at rest, then one per sample
    s_meas, k_meas = np.empty((n, 2)), np.empty((n, ng))
    T = run.config.rig.T
    faults = make_fault_state(fault_schedule(run.config.faults, T, ng), ng)
    sensor_batch_into(np.ascontiguousarray(run.s), np.ascontiguousarray(run.kappa_true), state,
                      faults, normals, uniforms, sp.as_array(T), s_meas, k_meas)
    return replace(run, s_meas=s_meas, kappa_meas=k_meas)


def compare_models(trajectory: Trajectory, config: EmulatorConfig | None = None,
                   low_modes: int = 1, high_modes: int = 6) -> dict:
    """Fig. 3: end-effector deviation between the low- and high-mode model, same feedforward.

    Clean sensors; the drive model of ``config`` (ideal by default) so both see the same s(t).
    Also the rms curvature that the modes beyond ``low_modes`` put into each gauge.
    """
    base = config or EmulatorConfig(drives="ideal")
    base = replace(base, sensors=SensorParameters.clean(), family="pinned")
    rng = np.random.default_rng(0)
    lo = simulate_open_loop(trajectory, replace(base, n_modes=low_modes), rng)
    hi = simulate_open_loop(trajectory, replace(base, n_modes=high_modes), rng)
    dev = np.linalg.norm(hi.ee_true - lo.ee_true, axis=1)
    from estimator_core.model.modes import modal_basis

    basis = modal_basis(base.truth_rig, "pinned", high_modes)
    higher = hi.q[:, 2 + low_modes:] @ basis.constants.C_kappa[:, low_modes:].T
    kappa_dev = hi.kappa_true - lo.kappa_true
    return {
        "ee_deviation_rms_mm": 1e3 * float(np.sqrt(np.mean(dev**2))),
        "ee_deviation_max_mm": 1e3 * float(np.max(dev)),
        "higher_mode_curvature_rms": [float(v) for v in np.sqrt(np.mean(higher**2, axis=0))],
        "curvature_deviation_rms": [float(v) for v in np.sqrt(np.mean(kappa_dev**2, axis=0))],
        "tracking_error_rms_mm": {"low": lo.metrics()["tracking_error_rms_mm"],
                                  "high": hi.metrics()["tracking_error_rms_mm"]},
        "low_modes": low_modes,
        "high_modes": high_modes,
        "drives": base.drives,
    }


def compare_truths(trajectory: Trajectory, truth_a: str = "linear", truth_b: str = "exact",
                   config: EmulatorConfig | None = None) -> dict:
    """The end-effector path of truth B minus truth A under the same feedforward (the
    config's drives, ideal by default; clean sensors): rms, max and the mean shift (lengths
    in mm)."""
    base = replace(config or EmulatorConfig(drives="ideal"), sensors=SensorParameters.clean())
    rng = np.random.default_rng(0)
    a = simulate_open_loop(trajectory, replace(base, truth=truth_a), rng)
    b = simulate_open_loop(trajectory, replace(base, truth=truth_b), rng)
    diff = b.ee_true - a.ee_true
    dev = np.linalg.norm(diff, axis=1)
    shift = diff.mean(axis=0)
    return {
        "truth_a": truth_a,
        "truth_b": truth_b,
        "drives": base.drives,
        "ee_deviation_rms_mm": 1e3 * float(np.sqrt(np.mean(dev**2))),
        "ee_deviation_max_mm": 1e3 * float(np.max(dev)),
        "mean_tip_shift_mm": [1e3 * float(v) for v in shift],
        "mean_tip_shift_norm_mm": 1e3 * float(np.linalg.norm(shift)),
        "tracking_error_rms_mm": {"a": a.metrics()["tracking_error_rms_mm"],
                                  "b": b.metrics()["tracking_error_rms_mm"]},
    }
