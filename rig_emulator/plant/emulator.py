"""The emulated rig as a block: ``step(command) -> (measurement, truth)`` at the sample time T.

Truth (``EmulatorConfig.truth``): ``linear`` is the flexible FFRF model (default n_e = 6
``pinned`` modes) integrated with classical RK4 and constraint closure after every sample;
``exact`` is the geometrically exact beam of :mod:`rig_emulator.plant.exact` (ANCF cable
elements, generalised-alpha), whose q is its shape seen in the truth basis (monitoring only).
Drives are cascade-controlled servos (or ideal);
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
from estimator_core.model.modes import (
    MAX_MODES,
    MODE_FAMILIES,
    ModalBasis,
    ModelConstants,
    modal_basis,
)
from estimator_core.params import HOME_POSE, ParameterError, RigParameters
from rig_emulator.plant.exact import (
    PRESCRIBED,
    ExactConstants,
    ExactState,
    ExactWork,
    consistent_acceleration,
    exact_constants,
    exact_curvature_into,
    exact_energy,
    exact_sample_into,
    exact_truth_into,
    gather_beam_into,
    joint_residual,
    make_exact_state,
    make_exact_work,
    state_from_modal,
    straight_state,
)
from rig_emulator.plant.faults import (
    GAUGE_KINDS,
    FaultSpec,
    FaultState,
    drive_command_into,
    fault_schedule,
    make_fault_state,
)
from rig_emulator.plant.kernels import (
    DRIVE_COULOMB,
    DRIVE_MASS,
    DRIVE_OMEGA_IDEAL,
    DRIVE_OMEGA_S,
    DRIVE_V_EPS,
    DRIVE_VISCOUS,
    DRIVE_ZETA_IDEAL,
    DRIVE_ZETA_S,
    IDEAL,
    N_DRIVE_PARAMETERS,
    SERVO,
    Workspace,
    make_workspace,
    rk4_step,
)
from rig_emulator.plant.sensors import (
    SensorNoise,
    SensorParameters,
    SensorState,
    sensor_sample,
    sensor_sample_into,
)

DRIVE_MODES = ("servo", "ideal")
TRUTH_MODELS = ("linear", "exact")
EXACT_ELEMENTS = 20  # the shipped mesh (convergence: docs/geometric-nonlinearity.md)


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
    truth: str = "linear"  # "linear" (FFRF, the modes above) or "exact" (geometrically exact)
    exact_elements: int = EXACT_ELEMENTS  # ANCF elements of the exact truth's long link
    exact_rho_inf: float = 0.9  # generalised-alpha spectral radius at infinite frequency
    exact_substeps: int = 1  # generalised-alpha steps per sample
    faults: tuple[FaultSpec, ...] = ()  # injected faults (rig_emulator.plant.faults)

    def __post_init__(self) -> None:
        object.__setattr__(self, "faults", tuple(self.faults))
        for spec in self.faults:
            if not isinstance(spec, FaultSpec):
                raise ParameterError(f"faults must be FaultSpec objects, got "
                                     f"{type(spec).__name__}")
            if spec.kind in GAUGE_KINDS and spec.target_index >= len(self.rig.gauge_positions):
                raise ParameterError(f"the rig has {len(self.rig.gauge_positions)} gauges; "
                                     f"got a fault on {spec.target!r}")
            if spec.kind == "drive-clamp" and abs(spec.param) > self.rig.stroke:
                raise ParameterError(f"a drive-clamp position must lie within the stroke "
                                     f"|s| <= {self.rig.stroke:g} m; got {spec.param:g}")
        if self.truth not in TRUTH_MODELS:
            raise ParameterError(f"truth must be one of {TRUTH_MODELS}, got {self.truth!r}")
        if self.family not in MODE_FAMILIES:
            raise ParameterError(f"family must be one of {MODE_FAMILIES}, got {self.family!r}")
        if not (isinstance(self.n_modes, int) and 1 <= self.n_modes <= MAX_MODES):
            raise ParameterError(f"n_modes must be an integer in [1, {MAX_MODES}], "
                                 f"got {self.n_modes!r}")
        if self.drives not in DRIVE_MODES and not (self.drives == "prescribed"
                                                   and self.truth == "exact"):
            raise ParameterError(f"drives must be one of {DRIVE_MODES}, got {self.drives!r}")
        if self.truth == "exact":
            n_el = self.exact_elements
            if not (isinstance(n_el, int) and 5 <= n_el <= 200):
                raise ParameterError(f"exact_elements must be an integer in [5, 200], "
                                     f"got {n_el!r}")
            if not (isinstance(self.exact_substeps, int) and 1 <= self.exact_substeps <= 16):
                raise ParameterError(f"exact_substeps must be an integer in [1, 16], "
                                     f"got {self.exact_substeps!r}")
            if not (isinstance(self.exact_rho_inf, (int, float))
                    and 0.0 <= self.exact_rho_inf <= 1.0):
                raise ParameterError(f"exact_rho_inf must lie in [0, 1], "
                                     f"got {self.exact_rho_inf!r}")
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


class EmulatorBatch(NamedTuple):
    """Per-sample outputs of :func:`emulate_batch_into` (after each sample). Its truth fields
    (all but the last two) are the one field list of :class:`TruthBatch` and :class:`Truth`."""

    q: np.ndarray  # (N, f) generalised coordinates [alpha_1, alpha_2, q_e]
    qd: np.ndarray  # (N, f)
    s: np.ndarray  # (N, 2) drive positions
    sd: np.ndarray  # (N, 2)
    ee: np.ndarray  # (N, 2) end-effector position
    ee_vel: np.ndarray  # (N, 2)
    kappa: np.ndarray  # (N, n_gauges) true curvature
    drive_acc: np.ndarray  # (N, 2) s'' during the sample (at its start)
    drive_force: np.ndarray  # (N, 2) F_mech during the sample (at its start)
    work: np.ndarray  # (N,) work the drives did on the mechanism since reset [J]
    residual: np.ndarray  # (N,) max constraint residual after closure (position and velocity)
    s_meas: np.ndarray  # (N, 2)
    kappa_meas: np.ndarray  # (N, n_gauges)


TRUTH_FIELDS = EmulatorBatch._fields[:-2]
_TRUTH_SCALARS = ("work", "residual")

TruthBatch = NamedTuple("TruthBatch", [("t", np.ndarray),
                                       *((name, np.ndarray) for name in TRUTH_FIELDS),
                                       ("newton_nonconverged", int)])
TruthBatch.__doc__ = "The truth fields of :class:`EmulatorBatch` with the sample times."

Truth = NamedTuple("Truth", [("t", float),
                             *((name, float if name in _TRUTH_SCALARS else np.ndarray)
                               for name in TRUTH_FIELDS),
                             ("energy", float)])
Truth.__doc__ = ("The emulator's exact state at one instant (monitoring only): a row of "
                 ":class:`TruthBatch` and the mechanical energy (kinetic + elastic) [J].")


class MeasurementBatch(NamedTuple):
    t: np.ndarray
    s: np.ndarray
    kappa: np.ndarray


def allocate_emulator_batch(N: int, f: int, n_gauges: int) -> EmulatorBatch:
    """Uninitialised output arrays of :func:`emulate_batch_into` for N samples."""
    e = np.empty
    return EmulatorBatch(q=e((N, f)), qd=e((N, f)), s=e((N, 2)), sd=e((N, 2)), ee=e((N, 2)),
                         ee_vel=e((N, 2)), kappa=e((N, n_gauges)), drive_acc=e((N, 2)),
                         drive_force=e((N, 2)), work=e(N), residual=e(N), s_meas=e((N, 2)),
                         kappa_meas=e((N, n_gauges)))


class EmulatorState(NamedTuple):
    """Explicit state of the emulated rig block between samples."""

    x: np.ndarray  # (2f + 5,) [q, q', s, s', W] (see rig_emulator.plant.kernels)
    sensors: SensorState
    work: Workspace  # integration scratch; s'' and F_mech at the last sample's start
    faults: FaultState  # the injected faults and the sample clock they run on


class ExactTruth(NamedTuple):
    """The exact truth's part of the block (passed beside the emulator's state and parameters;
    None for the linear truth, so the linear kernels compile without it)."""

    xc: ExactConstants
    state: ExactState
    work: ExactWork


class EmulatorParams(NamedTuple):
    """Parameters of the emulated rig's kernels."""

    c: ModelConstants  # the truth model's constants
    sensor_p: np.ndarray  # (9,) SensorParameters.as_array (indices SP_*)
    drive: np.ndarray  # (8,) drive parameters (indices DRIVE_*)
    drive_mode: int  # SERVO or IDEAL
    h: float  # RK4 sub-step [s]
    n_sub: int  # sub-steps per sample
    newton_iter: int  # Newton iterations of the constraint closure
    tol: float  # closure tolerance


def drive_parameters(config: EmulatorConfig) -> np.ndarray:
    """The drive parameter vector of :func:`rig_emulator.plant.kernels.rig_rhs`."""
    servo, rig = config.servo, config.rig
    drive = np.empty(N_DRIVE_PARAMETERS)
    drive[DRIVE_OMEGA_S] = servo.omega_s
    drive[DRIVE_ZETA_S] = servo.zeta_s
    drive[DRIVE_MASS] = rig.m_s
    drive[DRIVE_COULOMB] = rig.F_c
    drive[DRIVE_VISCOUS] = rig.b_v
    drive[DRIVE_V_EPS] = servo.v_eps
    drive[DRIVE_OMEGA_IDEAL] = servo.omega_ideal
    drive[DRIVE_ZETA_IDEAL] = servo.zeta_ideal
    return drive


@njit
def emulate_sample_into(state, params, exact, cmd, normals_k, uniforms_k, k, out):
    """One sample of :func:`emulate_batch_into`: integrate ``state`` with command ``cmd``
    (3, 2), then write the state and the sensor readings after the sample into row k of
    ``out`` (an :class:`EmulatorBatch`). ``exact``: None (the linear truth; numba prunes the
    other branch at compile time) or the :class:`ExactTruth`. Returns True if the constraint
    closure converged."""
    c = params.c
    x = state.x
    w = state.work
    n = c.phi_J.shape[0]
    f = n + 2
    fs = state.faults
    fs.clock[0] += 1  # the sample this call produces
    if fs.schedule.shape[0] > 0:
        drive_command_into(fs, fs.clock[0], x[2 * f:2 * f + 2], cmd)
        cmd = fs.cmd
    if exact is not None:
        return _exact_sample_into(state, params, exact, cmd, normals_k, uniforms_k, k, out, f)
    rp, rv, _, ok = rk4_step(x, cmd, params.h, params.n_sub, params.drive_mode, params.drive, c,
                             params.newton_iter, params.tol, w)
    q = x[:f]
    qd = x[f:2 * f]
    s = x[2 * f:2 * f + 2]
    sd = x[2 * f + 2:2 * f + 4]
    for i in range(f):
        out.q[k, i] = q[i]
        out.qd[k, i] = qd[i]
    for i in range(2):
        out.s[k, i] = s[i]
        out.sd[k, i] = sd[i]
        out.drive_acc[k, i] = w.sdd0[i]
        out.drive_force[k, i] = w.F0[i]
    ee_position_into(q, s, c, out.ee[k])
    ee_velocity_into(q, qd, s, sd, c, out.ee_vel[k])
    curvature_into(q, c, out.kappa[k])
    out.work[k] = x[2 * f + 4]
    out.residual[k] = max(rp, rv)
    sensor_sample_into(s, out.kappa[k], state.sensors, fs, normals_k, uniforms_k,
                       params.sensor_p, out.s_meas[k], out.kappa_meas[k])
    return ok


@njit
def _exact_sample_into(state, params, exact, cmd, normals_k, uniforms_k, k, out, f):
    xc = exact.xc
    st = exact.state
    rp, rv, _, ok = exact_sample_into(xc, st, cmd, params.drive_mode, params.drive, exact.work)
    exact_truth_into(xc, st, exact.work, out.q[k], out.qd[k], out.ee[k], out.ee_vel[k],
                     out.kappa[k])
    x = state.x
    for i in range(f):
        x[i] = out.q[k, i]
        x[f + i] = out.qd[k, i]
    for d in range(2):
        i = xc.i_s1 if d == 0 else xc.i_s2
        x[2 * f + d] = st.p[i]
        x[2 * f + 2 + d] = st.v[i]
        out.s[k, d] = st.p[i]
        out.sd[k, d] = st.v[i]
        out.drive_acc[k, d] = st.qdd[i]
        out.drive_force[k, d] = st.scal[2 + d]
        state.work.sdd0[d] = st.qdd[i]
        state.work.F0[d] = st.scal[2 + d]
    x[2 * f + 4] = st.scal[1]
    out.work[k] = st.scal[1]
    out.residual[k] = max(rp, rv)
    sensor_sample_into(out.s[k], out.kappa[k], state.sensors, state.faults, normals_k,
                       uniforms_k, params.sensor_p, out.s_meas[k], out.kappa_meas[k])
    return ok


@njit_borrowing
def emulate_batch_into(state, params, exact, cmds, normals, uniforms, out):
    """Integrate and measure len(cmds) samples: ``state`` (:class:`EmulatorState`) is advanced
    in place, ``out`` (:class:`EmulatorBatch`, preallocated) receives the state after each
    sample; ``exact`` None or the :class:`ExactTruth`; ``normals``, ``uniforms`` the sensor
    noise rows of the samples. Allocation-free and
    without reference counting. Returns the count of unconverged closures."""
    bad = 0
    for k in range(cmds.shape[0]):
        if not emulate_sample_into(state, params, exact, cmds[k], normals[k], uniforms[k], k,
                                   out):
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
    and truth after each sample. Deterministic for a seed.

    Its kernel tuples (:attr:`kernel_state`, :attr:`kernel_params`) are what
    :func:`emulate_batch_into` and the closed loop's kernel advance; a caller running them
    takes the sensor noise with :meth:`take_noise` and books the samples with
    :meth:`commit_batch`."""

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
        self.exact = config.truth == "exact"
        if self.exact:
            self.substeps = config.exact_substeps
            xc = exact_constants(config.truth_rig, config.exact_elements, self.basis,
                                 drives=config.drives, rho_inf=config.exact_rho_inf,
                                 T=self.T, n_sub=config.exact_substeps)
            self._exact = ExactTruth(xc, make_exact_state(xc), make_exact_work(xc))
        else:
            self.substeps = config.substeps or stable_substeps(self.basis, self.T)
            xc = None
            self._exact = None
        self.xc = xc
        self._noise = SensorNoise(rng)
        sp = config.sensors
        drive_mode = {"servo": SERVO, "ideal": IDEAL, "prescribed": PRESCRIBED}[config.drives]
        self._params = EmulatorParams(
            c=self.c, sensor_p=sp.as_array(self.T), drive=drive_parameters(config),
            drive_mode=drive_mode, h=self.T / self.substeps, n_sub=self.substeps,
            newton_iter=config.newton_iterations, tol=config.closure_tolerance)
        ng = len(config.rig.gauge_positions)
        sensors = SensorState(self._noise.initial_offsets(ng, sp.offset_initial),
                              np.zeros(ng, dtype=np.int64), np.zeros(ng))
        faults = make_fault_state(fault_schedule(config.faults, self.T, ng), ng)
        self._faults = tuple(config.faults)
        self._state = EmulatorState(np.zeros(2 * self.f + 5), sensors, make_workspace(self.f),
                                    faults)
        self.reset_at_rest(np.asarray(inverse_kinematics(config.rig, ee_start), dtype=float))

    # -- kernel interface ----------------------------------------------------------------
    @property
    def kernel_state(self) -> EmulatorState:
        """The state the kernels advance in place (the same arrays for the block's life, but
        for the faults' part, which :meth:`add_faults` and :meth:`clear_faults` replace: read
        it again before every kernel call)."""
        return self._state

    @property
    def kernel_params(self) -> EmulatorParams:
        return self._params

    @property
    def kernel_exact(self) -> ExactTruth | None:
        """The exact truth's kernel tuple (None for the linear truth): the third argument of
        :func:`emulate_batch_into` and of the closed loop's kernel."""
        return self._exact

    def take_noise(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The sensor noise rows (normals (n, 8), uniforms (n, 12)) of the next n samples,
        consumed."""
        return self._noise.take(n)

    def allocate_batch(self, n: int) -> EmulatorBatch:
        return allocate_emulator_batch(n, self.f, self.c.C_kappa.shape[0])

    def commit_batch(self, n: int) -> None:
        """Book n samples a kernel ran on :attr:`kernel_state` (the clock moves on)."""
        self._k += n

    # -- faults --------------------------------------------------------------------------
    @property
    def faults(self) -> tuple[FaultSpec, ...]:
        """The injected faults, in order (the configuration's, then :meth:`add_faults`')."""
        return self._faults

    def add_faults(self, specs) -> list[tuple[int, int]]:
        """Inject more faults (validated like EmulatorConfig.faults before anything changes);
        those already injected keep what they hold. Returns each new fault's (k0, k1): the
        samples j with k0 <= j < k1 it acts on (on this emulator's clock)."""
        specs = tuple(specs)
        EmulatorConfig(rig=self.config.rig, faults=specs)  # validates
        ng = len(self.rig.gauge_positions)
        rows = fault_schedule(specs, self.T, ng)
        old = self._state.faults
        fs = FaultState(np.ascontiguousarray(np.vstack([old.schedule, rows])),
                        np.concatenate([old.hold, np.full(len(specs), np.nan)]), old.clock,
                        old.last, old.cmd)
        self._state = self._state._replace(faults=fs)
        self._faults = self._faults + specs
        return [(int(r[2]), int(r[3])) for r in rows]

    def clear_faults(self) -> int:
        """Remove every injected fault from the next sample on (the rig's state stays: a
        clamped drive follows its command again). Returns how many were removed."""
        n = len(self._faults)
        old = self._state.faults
        fs = FaultState(np.zeros((0, 5)), np.zeros(0), old.clock, old.last, old.cmd)
        self._state = self._state._replace(faults=fs)
        self._faults = ()
        return n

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
        self._set_state(q, np.zeros(self.f), s0, np.zeros(2))
        if self.exact:
            straight_state(self.xc, self.config.truth_rig, s0, float(a1), self._exact.state)

    def reset_state(self, q: np.ndarray, qd: np.ndarray, s: np.ndarray, sd: np.ndarray) -> None:
        """Set an arbitrary state; it is projected onto the constraints (12)-(13) first (the
        exact truth lays the modal shape out inextensibly and closes the loop, see
        :func:`rig_emulator.plant.exact.state_from_modal`)."""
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
        self._set_state(q2, qd2, s, sd)
        if self.exact:
            st, w = self._exact.state, self._exact.work
            state_from_modal(self.xc, self.config.truth_rig, self.basis, q2, qd2, s, sd, st, w)
            consistent_acceleration(self.xc, st, w, rest_command(s), self._params.drive_mode,
                                    self._params.drive)
            self._sync_exact()

    def _sync_exact(self) -> None:
        """The linear state vector x (what Python readers see) from the exact state."""
        f, x, xc, st = self.f, self._state.x, self.xc, self._exact.state
        tmp = np.zeros(2), np.zeros(2), np.zeros(len(self.rig.gauge_positions))
        exact_truth_into(xc, st, self._exact.work, x[:f], x[f:2 * f], *tmp)
        for d, i in enumerate((xc.i_s1, xc.i_s2)):
            x[2 * f + d] = st.p[i]
            x[2 * f + 2 + d] = st.v[i]
        x[2 * f + 4] = st.scal[1]

    def _set_state(self, q, qd, s, sd) -> None:
        st = self._state
        st.x[:] = np.concatenate([q, qd, s, sd, [0.0]])
        st.work.sdd0[:] = 0.0  # no sample yet: no drive acceleration and force to report
        st.work.F0[:] = 0.0
        st.faults.clock[0] = 0
        self._k = 0

    @property
    def sample_index(self) -> int:
        return self._k

    @property
    def t(self) -> float:
        return self._k * self.T

    def truth(self) -> Truth:
        f, c, x = self.f, self.c, self._state.x
        q, qd, s, sd = x[:f], x[f:2 * f], x[2 * f:2 * f + 2], x[2 * f + 2:2 * f + 4]
        if self.exact:
            xc, st, w = self.xc, self._exact.state, self._exact.work
            q, qd = np.zeros(f), np.zeros(f)
            ee, ev, kap = np.zeros(2), np.zeros(2), np.zeros(len(self.rig.gauge_positions))
            exact_truth_into(xc, st, w, q, qd, ee, ev, kap)
            res = joint_residual(xc, st.p)
            return Truth(t=self.t, q=q, qd=qd, s=s.copy(), sd=sd.copy(), ee=ee, ee_vel=ev,
                         kappa=kap, drive_acc=self._state.work.sdd0.copy(),
                         drive_force=self._state.work.F0.copy(), work=float(st.scal[1]),
                         residual=float(res), energy=float(exact_energy(xc, st, w)))
        res = np.max(np.abs(constraints(q, s, c)))
        return Truth(t=self.t, q=q.copy(), qd=qd.copy(), s=s.copy(), sd=sd.copy(),
                     ee=ee_position(q, s, c), ee_vel=ee_velocity(q, qd, s, sd, c),
                     kappa=curvature(q, c), drive_acc=self._state.work.sdd0.copy(),
                     drive_force=self._state.work.F0.copy(), work=float(x[2 * f + 4]),
                     residual=float(res), energy=float(mechanical_energy(q, qd, s, sd, c)))

    def _true_curvature(self) -> np.ndarray:
        if self.exact:
            w = self._exact.work
            gather_beam_into(self.xc, self._exact.state.p, self._exact.state.v,
                             self._exact.state.qdd, w)
            kap = np.zeros(len(self.rig.gauge_positions))
            exact_curvature_into(self.xc, w, kap)
            return kap
        return curvature(self._state.x[:self.f], self.c)

    def measure(self) -> Measurement:
        """A reading at the current instant (consumes one sample of sensor noise)."""
        f, x = self.f, self._state.x
        normals, uniforms = self._noise.take(1)
        sm, km = sensor_sample(x[2 * f:2 * f + 2], self._true_curvature(), self._state.sensors,
                               self._state.faults, normals[0], uniforms[0],
                               self._params.sensor_p)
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
        normals, uniforms = self.take_noise(N)
        out = self.allocate_batch(N)
        bad = emulate_batch_into(self._state, self._params, self._exact, cmds, normals, uniforms,
                                 out)
        t = (self._k + 1 + np.arange(N)) * self.T
        self.commit_batch(N)
        return (MeasurementBatch(t, out.s_meas, out.kappa_meas),
                TruthBatch(t, *out[:len(TRUTH_FIELDS)], int(bad)))

    def step(self, command: np.ndarray) -> tuple[Measurement, Truth]:
        """Apply one command [[s1, s2], [s1', s2'], [s1'', s2'']] for one sample T."""
        meas, truth = self.run(np.asarray(command, dtype=float)[None])
        row = {name: getattr(truth, name)[0] for name in TRUTH_FIELDS}
        for name in _TRUTH_SCALARS:
            row[name] = float(row[name])
        if self.exact:
            energy = exact_energy(self.xc, self._exact.state, self._exact.work)
        else:
            energy = mechanical_energy(row["q"], row["qd"], row["s"], row["sd"], self.c)
        tr = Truth(t=float(truth.t[0]), **row, energy=float(energy))
        return Measurement(float(meas.t[0]), meas.s[0], meas.kappa[0]), tr


def rest_command(s: np.ndarray) -> np.ndarray:
    """Command holding the drives at s."""
    cmd = np.zeros((3, 2))
    cmd[0] = s
    return cmd
