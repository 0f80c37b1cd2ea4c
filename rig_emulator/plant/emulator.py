"""The emulated rig as a block: ``step(command) -> (measurement, truth)`` at the sample time T.

Truth is the flexible model (default n_e = 6 ``pinned`` modes) integrated with classical RK4 and
constraint closure after every sample; drives are cascade-controlled servos (or ideal);
sensors are encoders and strain gauges with the imperfections of :class:`SensorParameters`.
The truth is returned beside every measurement for monitoring only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from estimator_core._jit import njit, njit_borrowing
from estimator_core.model.analysis import locked_matrices, rest_state
from estimator_core.model.dynamics import (
    close_constraints,
    constraints,
    curvature,
    curvature_into,
    ee_position,
    ee_position_into,
    ee_velocity,
    ee_velocity_into,
    mechanical_energy,
    tangent_basis,
)
from estimator_core.model.kinematics import inverse_kinematics, rigid_angles
from estimator_core.model.modes import MAX_MODES, MODE_FAMILIES, ModalBasis, modal_basis
from estimator_core.params import HOME_POSE, ParameterError, RigParameters
from rig_emulator.plant.kernels import IDEAL, SERVO, make_workspace, rk4_step
from rig_emulator.plant.sensors import (
    SensorNoise,
    SensorParameters,
    sensor_sample,
    sensor_sample_into,
)

DRIVE_MODES = ("servo", "ideal")


@dataclass(frozen=True)
class ServoParameters:
    """Cascade-controlled drive servo (position + velocity loop with acceleration feedforward)."""

    omega_s: float = 2 * math.pi * 30.0  # rad/s
    zeta_s: float = 0.8
    v_eps: float = 1e-3  # m/s, regularisation of the Coulomb friction
    omega_ideal: float = 2 * math.pi * 300.0  # rad/s, tracking bandwidth of the 'ideal' drive
    zeta_ideal: float = 1.0

    def __post_init__(self) -> None:
        for name in ("omega_s", "zeta_s", "v_eps", "omega_ideal", "zeta_ideal"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ParameterError(f"ServoParameters.{name} must be finite and > 0, got {v!r}")


@dataclass(frozen=True)
class EmulatorConfig:
    """What the emulated rig is made of. Mismatch scales act on the truth only."""

    rig: RigParameters = field(default_factory=RigParameters)
    n_modes: int = 6
    family: str = "pinned"
    drives: str = "servo"
    sensors: SensorParameters = field(default_factory=SensorParameters)
    servo: ServoParameters = field(default_factory=ServoParameters)
    ei_scale: float = 1.0
    ee_mass_scale: float = 1.0
    substeps: int | None = None  # RK4 sub-steps per sample; None: the fewest that keep
    # every kept mode inside RK4's stability region (|lambda h| <= 2.5)
    newton_iterations: int = 6
    closure_tolerance: float = 1e-11  # closed when the residual exceeds it (< 1e-10 asked)

    def __post_init__(self) -> None:
        if self.family not in MODE_FAMILIES:
            raise ParameterError(f"family must be one of {MODE_FAMILIES}, got {self.family!r}")
        if not (isinstance(self.n_modes, int) and 1 <= self.n_modes <= MAX_MODES):
            raise ParameterError(f"n_modes must be an integer in [1, {MAX_MODES}], "
                                 f"got {self.n_modes!r}")
        if self.drives not in DRIVE_MODES:
            raise ParameterError(f"drives must be one of {DRIVE_MODES}, got {self.drives!r}")
        if self.substeps is not None and not (isinstance(self.substeps, int)
                                              and 1 <= self.substeps <= 64):
            raise ParameterError(f"substeps must be None or an integer in [1, 64], "
                                 f"got {self.substeps!r}")
        _ = self.truth_rig  # validates the scales

    @property
    def truth_rig(self) -> RigParameters:
        return self.rig.with_mismatch(self.ei_scale, self.ee_mass_scale)


class Measurement(NamedTuple):
    """What the real rig would deliver: encoder positions [m] and gauge curvatures [1/m]."""

    t: float
    s: np.ndarray  # (2,)
    kappa: np.ndarray  # (n_gauges,)


class Truth(NamedTuple):
    """The emulator's exact state at the same instant (monitoring only)."""

    t: float
    q: np.ndarray
    qd: np.ndarray
    s: np.ndarray
    sd: np.ndarray
    ee: np.ndarray
    ee_vel: np.ndarray
    kappa: np.ndarray
    drive_acc: np.ndarray  # s'' during the last sample (at its start)
    drive_force: np.ndarray  # F_mech during the last sample (at its start)
    work: float  # work the drives did on the mechanism since reset [J]
    energy: float  # mechanical energy (kinetic + elastic) [J]
    residual: float  # max constraint residual after closure (position and velocity)


class TruthBatch(NamedTuple):
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    s: np.ndarray
    sd: np.ndarray
    ee: np.ndarray
    ee_vel: np.ndarray
    kappa: np.ndarray
    drive_acc: np.ndarray
    drive_force: np.ndarray
    work: np.ndarray
    residual: np.ndarray
    newton_nonconverged: int


class MeasurementBatch(NamedTuple):
    t: np.ndarray
    s: np.ndarray
    kappa: np.ndarray


class EmulatorBatch(NamedTuple):
    """Per-sample outputs of :func:`emulate_batch_into` (after each sample)."""

    q: np.ndarray  # (N, f)
    qd: np.ndarray  # (N, f)
    s: np.ndarray  # (N, 2)
    sd: np.ndarray  # (N, 2)
    sdd: np.ndarray  # (N, 2) drive acceleration at the start of the sample
    force: np.ndarray  # (N, 2) F_mech at the start of the sample
    ee: np.ndarray  # (N, 2)
    ee_vel: np.ndarray  # (N, 2)
    kappa: np.ndarray  # (N, n_gauges) true curvature
    work: np.ndarray  # (N,) drive work so far
    residual: np.ndarray  # (N,) constraint residual after closure
    s_meas: np.ndarray  # (N, 2)
    kappa_meas: np.ndarray  # (N, n_gauges)


def allocate_emulator_batch(N: int, f: int, n_gauges: int) -> EmulatorBatch:
    return EmulatorBatch(np.empty((N, f)), np.empty((N, f)), np.empty((N, 2)), np.empty((N, 2)),
                         np.empty((N, 2)), np.empty((N, 2)), np.empty((N, 2)), np.empty((N, 2)),
                         np.empty((N, n_gauges)), np.empty(N), np.empty(N), np.empty((N, 2)),
                         np.empty((N, n_gauges)))


@njit
def emulate_sample_into(x, cmd, normals_k, uniforms_k, offset, out_left, out_val, sensor_p, h,
                        n_sub, drive_mode, drive, c, newton_iter, tol, w, k, Q, QD, S, SD, SDD,
                        F, EE, EEV, K, W, R, SM, KM):
    """One sample of :func:`emulate_batch_into`: integrate with command ``cmd`` (3, 2), then
    write the state and the sensor readings after the sample into row k of the outputs.
    Returns True if the constraint closure converged."""
    n = c.phi_J.shape[0]
    f = n + 2
    rp, rv, _, ok = rk4_step(x, cmd, h, n_sub, drive_mode, drive, c, newton_iter, tol, w)
    q = x[:f]
    qd = x[f:2 * f]
    s = x[2 * f:2 * f + 2]
    sd = x[2 * f + 2:2 * f + 4]
    for i in range(f):
        Q[k, i] = q[i]
        QD[k, i] = qd[i]
    for i in range(2):
        S[k, i] = s[i]
        SD[k, i] = sd[i]
        SDD[k, i] = w.sdd0[i]
        F[k, i] = w.F0[i]
    ee_position_into(q, s, c, EE[k])
    ee_velocity_into(q, qd, s, sd, c, EEV[k])
    curvature_into(q, c, K[k])
    W[k] = x[2 * f + 4]
    R[k] = max(rp, rv)
    sensor_sample_into(s, K[k], offset, out_left, out_val, normals_k, uniforms_k, sensor_p,
                       SM[k], KM[k])
    return ok


@njit_borrowing
def emulate_batch_into(x, cmds, normals, uniforms, offset, out_left, out_val, sensor_p, h,
                       n_sub, drive_mode, drive, c, newton_iter, tol, w, Q, QD, S, SD, SDD, F,
                       EE, EEV, K, W, R, SM, KM):
    """Integrate and measure len(cmds) samples; x is advanced in place, w is the
    :func:`~rig_emulator.plant.kernels.make_workspace` scratch, the outputs (the fields of
    :class:`EmulatorBatch`, preallocated) receive the state after each sample. Allocation-free
    and without reference counting. Returns the count of unconverged closures."""
    bad = 0
    for k in range(cmds.shape[0]):
        if not emulate_sample_into(x, cmds[k], normals[k], uniforms[k], offset, out_left,
                                   out_val, sensor_p, h, n_sub, drive_mode, drive, c,
                                   newton_iter, tol, w, k, Q, QD, S, SD, SDD, F, EE, EEV, K, W,
                                   R, SM, KM):
            bad += 1
    return bad


def stable_substeps(basis: ModalBasis, T: float, limit: float = 2.5) -> int:
    """Fewest RK4 sub-steps per sample with |lambda| h <= limit for every eigenvalue lambda of
    the drives-locked mechanism (undamped or overdamped alike; RK4's region reaches 2.78)."""
    q, _ = rest_state(basis)
    Mr, Kr, Dr, _ = locked_matrices(basis, q)
    m = Mr.shape[0]
    lam = np.linalg.eigvals(np.block([[np.zeros((m, m)), np.eye(m)],
                                      [-np.linalg.solve(Mr, Kr), -np.linalg.solve(Mr, Dr)]]))
    return max(1, int(np.ceil(np.max(np.abs(lam)) * T / limit)))


class RigEmulator:
    """Emulated rig block. Inputs: drive commands (s, s', s'') per sample. Outputs: measurements
    and truth after each sample. Deterministic for a seed."""

    def __init__(self, config: EmulatorConfig, rng: np.random.Generator,
                 ee_start: tuple[float, float] = HOME_POSE, basis: ModalBasis | None = None):
        if not isinstance(rng, np.random.Generator):
            raise TypeError("RigEmulator needs an explicit numpy.random.Generator")
        self.config = config
        self.rig = config.rig
        self.basis = basis or modal_basis(config.truth_rig, config.family, config.n_modes)
        self.c = self.basis.constants
        self.f = config.n_modes + 2
        self.T = config.rig.T
        self.substeps = config.substeps or stable_substeps(self.basis, self.T)
        self._noise = SensorNoise(rng)
        sp = config.sensors
        self._sensor_p = sp.as_array(self.T)
        s = config.servo
        self._drive = np.array([s.omega_s, s.zeta_s, config.rig.m_s, config.rig.F_c,
                                config.rig.b_v, s.v_eps, s.omega_ideal, s.zeta_ideal])
        self._drive_mode = SERVO if config.drives == "servo" else IDEAL
        ng = len(config.rig.gauge_positions)
        self._offset = self._noise.initial_offsets(ng, sp.offset_initial)
        self._out_left = np.zeros(ng, dtype=np.int64)
        self._out_val = np.zeros(ng)
        self._work = make_workspace(self.f)
        self.reset_at_rest(np.asarray(inverse_kinematics(config.rig, ee_start), dtype=float))

    # -- state ---------------------------------------------------------------------------
    def reset_at_rest(self, s0: np.ndarray) -> None:
        """Put the rig at rest, undeformed, at drive positions s0 (sensor state is kept)."""
        s0 = np.asarray(s0, dtype=float).reshape(2)
        a1, a2 = rigid_angles(self.rig, s0)
        q = np.zeros(self.f)
        q[0], q[1] = a1, a2
        res = constraints(q, s0, self.c)
        if np.max(np.abs(res)) > 1e-9:
            raise ParameterError(f"rigid start pose does not close the loop (residual {res})")
        self._x = np.concatenate([q, np.zeros(self.f), s0, np.zeros(2), [0.0]])
        self._k = 0
        self._last_acc = np.zeros(2)
        self._last_force = np.zeros(2)

    def reset_state(self, q: np.ndarray, qd: np.ndarray, s: np.ndarray, sd: np.ndarray) -> None:
        """Set an arbitrary state; it is projected onto the constraints (12)-(13) first."""
        q = np.asarray(q, dtype=float).reshape(self.f)
        qd = np.asarray(qd, dtype=float).reshape(self.f)
        s = np.asarray(s, dtype=float).reshape(2)
        sd = np.asarray(sd, dtype=float).reshape(2)
        if not all(np.all(np.isfinite(v)) for v in (q, qd, s, sd)):
            raise ValueError("state must be finite")
        q2, qd2 = q, qd
        for _ in range(3):  # fresh QR each round: quadratic convergence
            Qc, _, Rc = tangent_basis(q2, self.c)
            q2, qd2, _, rp, rv, ok = close_constraints(q2, qd2, s, sd, Qc, Rc, self.c, 20,
                                                       self.config.closure_tolerance)
            if ok:
                break
        if not ok:
            raise ValueError(f"state cannot be closed onto the constraints (residual {rp:.3g} m, "
                             f"{rv:.3g} m/s)")
        self._x = np.concatenate([q2, qd2, s, sd, [0.0]])
        self._k = 0
        self._last_acc = np.zeros(2)
        self._last_force = np.zeros(2)

    @property
    def sample_index(self) -> int:
        return self._k

    @property
    def t(self) -> float:
        return self._k * self.T

    def truth(self) -> Truth:
        f, c, x = self.f, self.c, self._x
        q, qd, s, sd = x[:f], x[f:2 * f], x[2 * f:2 * f + 2], x[2 * f + 2:2 * f + 4]
        res = np.max(np.abs(constraints(q, s, c)))
        return Truth(t=self.t, q=q.copy(), qd=qd.copy(), s=s.copy(), sd=sd.copy(),
                     ee=ee_position(q, s, c), ee_vel=ee_velocity(q, qd, s, sd, c),
                     kappa=curvature(q, c), drive_acc=self._last_acc.copy(),
                     drive_force=self._last_force.copy(), work=float(x[2 * f + 4]),
                     energy=float(mechanical_energy(q, qd, s, sd, c)), residual=float(res))

    def measure(self) -> Measurement:
        """A reading at the current instant (consumes one sample of sensor noise)."""
        f, x = self.f, self._x
        normals, uniforms = self._noise.take(1)
        sm, km = sensor_sample(x[2 * f:2 * f + 2], curvature(x[:f], self.c), self._offset,
                               self._out_left, self._out_val, normals[0], uniforms[0],
                               self._sensor_p)
        return Measurement(self.t, sm, km)

    # -- stepping ------------------------------------------------------------------------
    def _check_commands(self, cmds: np.ndarray) -> np.ndarray:
        cmds = np.ascontiguousarray(cmds, dtype=float)
        if cmds.ndim != 3 or cmds.shape[1:] != (3, 2):
            raise ValueError(f"commands must have shape (N, 3, 2) = (s, s', s'') per drive, "
                             f"got {cmds.shape}")
        if not np.all(np.isfinite(cmds)):
            raise ValueError("drive commands must be finite")
        return cmds

    def run(self, cmds: np.ndarray) -> tuple[MeasurementBatch, TruthBatch]:
        """Apply N commands (N, 3, 2); returns measurements and truth after each sample."""
        cmds = self._check_commands(cmds)
        N = cmds.shape[0]
        normals, uniforms = self._noise.take(N)
        cfg = self.config
        x = self._x.copy()
        out = allocate_emulator_batch(N, self.c.phi_J.shape[0] + 2, self.c.C_kappa.shape[0])
        bad = emulate_batch_into(
            x, cmds, normals, uniforms, self._offset, self._out_left, self._out_val,
            self._sensor_p, self.T / self.substeps, self.substeps, self._drive_mode, self._drive,
            self.c, cfg.newton_iterations, cfg.closure_tolerance, self._work, *out)
        Q, QD, S, SD, SDD, F, EE, EEV, K, W, R, SM, KM = out
        t = (self._k + 1 + np.arange(N)) * self.T
        self._x = x
        self._k += N
        if N:
            self._last_acc = SDD[-1].copy()
            self._last_force = F[-1].copy()
        return (MeasurementBatch(t, SM, KM),
                TruthBatch(t, Q, QD, S, SD, EE, EEV, K, SDD, F, W, R, int(bad)))

    def step(self, command: np.ndarray) -> tuple[Measurement, Truth]:
        """Apply one command [[s1, s2], [s1', s2'], [s1'', s2'']] for one sample T."""
        meas, truth = self.run(np.asarray(command, dtype=float)[None])
        tr = Truth(t=float(truth.t[0]), q=truth.q[0], qd=truth.qd[0], s=truth.s[0],
                   sd=truth.sd[0], ee=truth.ee[0], ee_vel=truth.ee_vel[0], kappa=truth.kappa[0],
                   drive_acc=truth.drive_acc[0], drive_force=truth.drive_force[0],
                   work=float(truth.work[0]),
                   energy=float(mechanical_energy(truth.q[0], truth.qd[0], truth.s[0],
                                                  truth.sd[0], self.c)),
                   residual=float(truth.residual[0]))
        return Measurement(float(meas.t[0]), meas.s[0], meas.kappa[0]), tr


def rest_command(s: np.ndarray) -> np.ndarray:
    """Command holding the drives at s."""
    cmd = np.zeros((3, 2))
    cmd[0] = s
    return cmd
