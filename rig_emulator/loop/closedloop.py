"""The closed loop of Fig. 6, wired in one place: emulated rig -> actuator filters -> DAE UKF
-> end-effector controller -> drive commands.

Per sample k (t_k -> t_{k+1}):
1. command = feedforward(k) + the controller's correction from the previous sample, held
   within the stroke and the drive limits (a non-finite command is replaced by the
   feedforward and flagged as a fault);
2. the emulator integrates the sample and reads its sensors at t_{k+1};
3. the estimator (both filters) processes that reading;
4. the controller compares the estimate with the desired motion at t_{k+1} and computes the
   correction of command k+1.
The controller sees the estimator's outputs only (the truth stays in the emulator's arrays).

:func:`closed_loop_batch_into` runs N samples of this in one compiled call (no reference
counting, preallocated outputs); :class:`ClosedLoop` is the block the offline CLI and the
real-time service drive with the same kernels.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np

from estimator_core._jit import njit_borrowing
from estimator_core.control.controller import (
    KP_ALIM,
    KP_STROKE,
    KP_VLIM,
    SW_ENABLED,
    ControllerParameters,
    controller_step,
    kernel_params,
    make_controller_state,
    mode_switches,
)
from estimator_core.control.filters import first_order_step, model_compensator
from estimator_core.estimation.estimator import (
    Estimator,
    EstimatorBatch,
    EstimatorParameters,
    estimator_monitor_into,
    estimator_sample_into,
    first_mode_input_influence,
)
from estimator_core.estimation.fault_detection import M_LATCH
from estimator_core.model.kinematics import feedthrough_table
from estimator_core.motion.shaping import SHAPER_KINDS, Shaper, model_shaper, shaped
from estimator_core.motion.trajectories import StoppingTrajectory, Trajectory, feedforward
from estimator_core.tunables import (
    FLAG_ESTIMATOR_FAULT,
    FLAG_FAULT,
    FLAG_NONFINITE,
    FLAG_SATURATED,
    FLAG_SINGULAR,
)
from rig_emulator.loop.openloop import OpenLoopRun, feedforward_commands, held_commands
from rig_emulator.plant.emulator import (
    EmulatorBatch,
    EmulatorConfig,
    RigEmulator,
    emulate_sample_into,
)
from rig_emulator.plant.sensors import SensorParameters


class LoopWork(NamedTuple):
    """Scratch of the closed-loop kernel, and the state of the high-pass of the gauge
    readings the estimator gets (its coefficients are the controller's ``kp.hp_gauge``)."""

    M: np.ndarray  # (f, f)
    B: np.ndarray  # (f, 2)
    W: np.ndarray  # (f, 2) Q_c R_c^{-T} E
    G: np.ndarray  # (m, 2)
    gamma: np.ndarray  # (2,) input influence on the first elastic coordinate
    cmd: np.ndarray  # (3, 2) command of the sample
    kappa: np.ndarray  # (n_gauges,) gauge readings after the gauge high-pass
    gauge_state: np.ndarray  # (n_gauges, 1)
    s_meas: np.ndarray  # (2,) encoder readings after the fault detectors
    kappa_checked: np.ndarray  # (n_gauges,) gauge readings after the fault detectors


class LoopReference(NamedTuple):
    """What the loop follows over a batch of N samples."""

    ff_cmd: np.ndarray  # (N, 3, 2) feedforward command of sample k
    ff_next: np.ndarray  # (N, 3, 2) ... of sample k + 1 (the controller's limits)
    p_des: np.ndarray  # (N, 2) desired end-effector position at t_{k+1}
    v_des: np.ndarray  # (N, 2) ... velocity
    xi_ref: np.ndarray  # (N,) planned first elastic velocity (zero without a shaper)


class ControlBatch(NamedTuple):
    """Per-sample outputs of the controller part of :func:`closed_loop_batch_into`."""

    cmd: np.ndarray  # (N, 3, 2) command applied in sample k (s, s', s'')
    corr: np.ndarray  # (N, 3, 2) correction computed after sample k (for command k+1)
    flags: np.ndarray  # (N,) int64 status bits (saturated 1, singular 2, non-finite 4, fault 8,
    #                    estimator fault latched 16)
    xi_dot: np.ndarray  # (N,) estimated first elastic velocity the damping acts on


def allocate_control_batch(N: int) -> ControlBatch:
    return ControlBatch(np.empty((N, 3, 2)), np.empty((N, 3, 2)), np.empty(N, dtype=np.int64),
                        np.empty(N))


@njit_borrowing
def closed_loop_batch_into(emu, emu_p, emu_x, est, est_p, cs, kp, lw, ref, normals, uniforms,
                           emu_out, est_out, ctl_out):
    """N = len(ref.ff_cmd) closed-loop samples (see the module docstring) on the blocks'
    states, advanced in place: ``emu`` (:class:`EmulatorState`, parameters ``emu_p``, the
    exact truth ``emu_x`` or None: :attr:`RigEmulator.kernel_exact`), ``est``
    (:class:`EstimatorState`, ``est_p``), ``cs`` (:class:`ControllerState`, ``kp``), the loop's
    own ``lw`` (:class:`LoopWork`); ``ref`` the :class:`LoopReference`, ``normals``,
    ``uniforms`` the sensor noise rows. Outputs: emulator, estimator and controller batches.
    Returns the number of unconverged emulator closures."""
    dae = est.dae
    uw = dae.work
    xe = dae.x
    J = dae.J
    f = J.shape[0]
    bad = 0
    cmd = lw.cmd
    limits_a = kp.values[KP_ALIM]
    limits_v = kp.values[KP_VLIM]
    stroke = kp.values[KP_STROKE]
    ff_cmd = ref.ff_cmd
    for k in range(ff_cmd.shape[0]):
        fault = 0
        for i in range(2):
            for r in range(3):
                v = ff_cmd[k, r, i] + cs.corr[r, i]
                if not np.isfinite(v):
                    v = ff_cmd[k, r, i]
                    fault = FLAG_FAULT
                cmd[r, i] = v
            cmd[0, i] = min(max(cmd[0, i], -stroke), stroke)
            cmd[1, i] = min(max(cmd[1, i], -limits_v), limits_v)
            cmd[2, i] = min(max(cmd[2, i], -limits_a), limits_a)
        for r in range(3):
            for i in range(2):
                ctl_out.cmd[k, r, i] = cmd[r, i]
        if not emulate_sample_into(emu, emu_p, emu_x, cmd, normals[k], uniforms[k], k, emu_out):
            bad += 1
        # the raw readings through the fault detectors (stuck gauges, frozen encoders), then
        # the gauge high-pass
        estimator_monitor_into(est, est_p, emu_out.s_meas[k], emu_out.kappa_meas[k], cmd,
                               lw.s_meas, lw.kappa_checked)
        kap = lw.kappa
        for g in range(kap.shape[0]):
            y = lw.kappa_checked[g]
            # a missing (NaN) reading passes as missing and leaves the high-pass's state alone
            # (fed through, it made the state NaN: that gauge was lost for the rest of the run)
            kap[g] = first_order_step(kp.hp_gauge, lw.gauge_state[g], y) if np.isfinite(y) \
                else y
        estimator_sample_into(k, est, est_p, lw.s_meas, kap, cmd, est_out)
        if est.monitor[M_LATCH] > 0.0:  # an estimator fault: the controller off, bumpless
            kp.switches[SW_ENABLED] = 0
            fault |= FLAG_ESTIMATOR_FAULT
        first_mode_input_influence(xe[:f], J, uw.Qf[:, :2], uw.Rc, uw.rw.Ainv, est_p.c, lw.M,
                                   lw.B, lw.W, lw.G, lw.gamma)
        xi_dot = xe[f + 2] - ref.xi_ref[k]
        ctl_out.xi_dot[k] = xi_dot
        flags = controller_step(kp, cs, est_out.ee[k], est_out.ee_vel[k], ref.p_des[k],
                                ref.v_des[k], est.actuator.x[:, 0], xi_dot, lw.gamma,
                                ref.ff_next[k])
        for r in range(3):
            for i in range(2):
                ctl_out.corr[k, r, i] = cs.corr[r, i]
        ctl_out.flags[k] = flags | fault
    return bad


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Everything one closed-loop run needs (the blocks' own parameter objects)."""

    emulator: EmulatorConfig = field(default_factory=EmulatorConfig)
    estimator: EstimatorParameters = field(default_factory=EstimatorParameters)
    controller: ControllerParameters = field(default_factory=ControllerParameters)
    mode: str = "off"
    shaper: str = "none"
    # a wrong start (m): the truth released at t = 0 from a static tip deflection of
    # start_error[0] along e_2 while the estimator starts at rest undeformed, its drive states
    # start_error[1] off the truth (both drives)
    start_error: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        mode_switches(self.mode, True, self.controller)  # validates the mode
        if self.shaper not in SHAPER_KINDS:
            raise ValueError(f"shaper must be one of {SHAPER_KINDS}, got {self.shaper!r}")
        err = tuple(self.start_error)
        tip, drive = START_ERROR_LIMITS
        if not (len(err) == 2 and all(isinstance(v, (int, float)) and np.isfinite(v)
                                      for v in err)
                and abs(err[0]) <= tip and abs(err[1]) <= drive):
            raise ValueError(f"start_error must be (tip, drive) in m with |tip| <= {tip:g} m "
                             f"and |drive| <= {drive:g} m, got {self.start_error!r}")
        object.__setattr__(self, "start_error", (float(err[0]), float(err[1])))


@dataclass(frozen=True, eq=False)
class TrajectoryPlan:
    """A trajectory ready to be committed to a :class:`ClosedLoop`: the trajectory as asked,
    the one commanded (shaped, or the same), its sampled feedforward, the D_r table and the
    planned response the controller tracks (None: track the rigid path). Picklable, so a
    server process can prepare it and send it to the loop process."""

    trajectory: Trajectory
    commanded: Trajectory
    ff: object  # estimator_core.motion.trajectories.Feedforward
    table: tuple[np.ndarray, np.ndarray]
    reference: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    shaper: str

    @property
    def duration(self) -> float:
        return float(self.commanded.total_duration)

    @property
    def n_samples(self) -> int:
        return int(self.ff.t.size - 1)


START_ERROR_LIMITS = (0.05, 0.01)  # m: |tip deflection|, |drive offset| of a wrong start


def static_tip_deflection(basis, tip: float) -> np.ndarray:
    """The elastic coordinates q_e of the static deflection under a force at the tip across
    the link (e_2) with the drives locked, scaled to a tip deflection ``tip`` [m]:
    K_ee^{-1} phi(L), scaled (the truth's modes; the joint does not move for pinned modes)."""
    c = basis.constants
    qe = np.linalg.solve(c.K_ee, c.phi_L)
    return qe * (tip / float(c.phi_L @ qe))


def _simulate_model(config: ClosedLoopConfig, basis, ee_start, cmds: np.ndarray):
    """The estimator's own model (nominal rig, clean sensors, the same drive model) at rest at
    ``ee_start`` under the drive commands ``cmds`` (N, 3, 2): (ee, ee', q_e1') at samples
    0..N."""
    rig = config.emulator.rig
    cfg = replace(config.emulator, rig=rig, n_modes=basis.n_modes, family=basis.family,
                  ei_scale=1.0, ee_mass_scale=1.0, sensors=SensorParameters.clean())
    model = RigEmulator(cfg, np.random.default_rng(0), ee_start=tuple(ee_start), basis=basis)
    t0 = model.truth()
    _, truth = model.run(cmds)
    ee = np.concatenate([t0.ee[None], truth.ee])
    ev = np.concatenate([t0.ee_vel[None], truth.ee_vel])
    xi = np.concatenate([[t0.qd[2]], truth.qd[:, 2]])
    return ee, ev, xi


def planned_response(config: ClosedLoopConfig, basis, traj: Trajectory, ff):
    """With a shaper the planned end-effector motion is not the rigid path: the shaped
    feedforward deflects the link on purpose and lets the deflection cancel at the end. The
    reference the controller tracks is then the estimator's own model under the shaped
    commands: (ee, ee', q_e1') per sample, so the feedback acts only on what the model did not
    plan."""
    return _simulate_model(config, basis, np.asarray(traj.start_point, dtype=float),
                           feedforward_commands(ff))


def plan_trajectory(config: ClosedLoopConfig, basis, trajectory: Trajectory,
                    shaper: str | None = None) -> TrajectoryPlan:
    """Shape (``shaper``: one of SHAPER_KINDS, None: the config's), sample and validate
    ``trajectory`` (raises TrajectoryError before anything changes), and simulate the planned
    response when shaped. Touches no loop state; ~30 ms with a shaper (the model run)."""
    kind = config.shaper if shaper is None else shaper
    if kind not in SHAPER_KINDS:
        raise ValueError(f"shaper must be one of {SHAPER_KINDS}, got {kind!r}")
    rig = config.emulator.rig
    traj = trajectory
    if kind != "none":
        end = tuple(np.asarray(trajectory.end_point, dtype=float))
        traj = shaped(trajectory, model_shaper(kind, basis, end))
    ff = feedforward(rig, traj, rig.T)
    table = feedthrough_table(rig, traj)
    reference = planned_response(config, basis, traj, ff) if kind != "none" else None
    return TrajectoryPlan(trajectory=trajectory, commanded=traj, ff=ff, table=table,
                          reference=reference, shaper=kind)


class ClosedLoop:
    """Block diagram of Fig. 6 with explicit state: emulator, estimator, controller.

    Drive it with :meth:`start` (a trajectory), then :meth:`advance` (N samples); switch the
    controller with :meth:`set_controller` and retune it with :meth:`set_parameters` between
    calls (they take effect at the next sample boundary).
    """

    def __init__(self, config: ClosedLoopConfig, rng: np.random.Generator,
                 ee_start: tuple[float, float]):
        self.config = config
        self.rig = config.emulator.rig
        self.emulator = RigEmulator(config.emulator, rng, ee_start=ee_start)
        self.estimator = Estimator(self.rig, config.estimator)
        tip, drive = config.start_error
        if tip != 0.0:  # released from a static deflection
            emu = self.emulator
            t0 = emu.truth()
            q = t0.q.copy()
            q[2:] = static_tip_deflection(emu.basis, tip)
            emu.reset_state(q, np.zeros_like(q), t0.s, t0.sd)
        self.initial_measurement = self.emulator.measure()
        self.estimator.reset(self.initial_measurement.s + drive)
        self.compensator = (config.controller.compensator
                            or model_compensator(self.estimator.basis))
        self.params = config.controller
        self.mode = config.mode
        self.enabled = config.mode != "off"
        self.state = make_controller_state()
        self._table = None
        self._kp = kernel_params(self.params, self.rig, self.compensator, None,
                                 mode_switches(self.mode, self.enabled, self.params))
        f, m = self.estimator.f, self.estimator.f - 2
        ng = self.estimator.c.C_kappa.shape[0]
        self._lw = LoopWork(np.zeros((f, f)), np.zeros((f, 2)), np.zeros((f, 2)),
                            np.zeros((m, 2)), np.zeros(2), np.zeros((3, 2)), np.zeros(ng),
                            np.zeros((ng, 1)), np.zeros(2), np.zeros(ng))
        self._ff = None
        self._ref = None
        self._k_ff = 0
        self._plan: TrajectoryPlan | None = None
        self.newton_nonconverged = 0  # emulator closures that did not converge

    # -- commands ------------------------------------------------------------------------
    def set_controller(self, enabled: bool, mode: str | None = None) -> None:
        """Switch on/off (bumpless) and optionally change the mode; validated first. Switching
        on acknowledges a latched estimator fault."""
        mode = self.mode if mode is None else mode
        sw = mode_switches(mode, enabled, self.params)
        if enabled:
            self.estimator.clear_fault_latch()
        self._kp.switches[:] = sw
        self.mode, self.enabled = mode, bool(enabled) and mode != "off"

    def set_parameters(self, params: ControllerParameters) -> None:
        """New gains/corners (validated by ControllerParameters); the filter states carry on."""
        if not isinstance(params, ControllerParameters):
            raise TypeError(f"params must be a ControllerParameters (validated), got "
                            f"{type(params).__name__}")
        comp = params.compensator or self.compensator
        kp = kernel_params(params, self.rig, comp, self._table,
                           mode_switches(self.mode, self.enabled, params))
        for old, new in zip(self._kp, kp, strict=True):
            if old.shape != new.shape:
                self._kp = kp
                break
            old[...] = new
        self.params, self.compensator = params, comp

    def shaper_for(self, trajectory: Trajectory, kind: str | None = None) -> Shaper:
        """The configured shaper for the model's first mode at the trajectory's end pose (the
        feedback then tracks the model's planned response, see :func:`planned_response`, so
        the open-loop mode is the one to shape for)."""
        end = tuple(np.asarray(trajectory.end_point, dtype=float))
        return model_shaper(self.config.shaper if kind is None else kind,
                            self.estimator.basis, end)

    def prepare(self, trajectory: Trajectory, shaper: str | None = None) -> TrajectoryPlan:
        """Everything :meth:`commit` needs, computed without touching the loop's state (see
        :func:`plan_trajectory`)."""
        return plan_trajectory(self.config, self.estimator.basis, trajectory, shaper)

    def commit(self, plan: TrajectoryPlan) -> Trajectory:
        """Use a prepared plan from the next sample on (cheap: no simulation, no validation
        beyond the plan's type). Returns the trajectory actually commanded."""
        if not isinstance(plan, TrajectoryPlan):
            raise TypeError(f"commit needs a TrajectoryPlan, got {type(plan).__name__}")
        self._table = plan.table
        self._ref = plan.reference
        self.set_parameters(self.params)
        self._ff = plan.ff
        self._cmds = held_commands(plan.ff)
        self._k_ff = 0
        self._plan = plan
        return plan.commanded

    def start(self, trajectory: Trajectory) -> Trajectory:
        """Use ``trajectory`` (shaped by the configured shaper) from the next sample on.
        Returns the trajectory actually commanded."""
        return self.commit(self.prepare(trajectory))

    @property
    def plan(self) -> TrajectoryPlan | None:
        """The committed plan (None before :meth:`start` or :meth:`commit`)."""
        return self._plan

    @property
    def feedforward(self):
        """The committed plan's sampled feedforward (``Feedforward``; None before a start)."""
        return self._ff

    @property
    def controller_kernel_params(self):
        """The controller block's parameter tuple (``ControllerKernelParams``) as the kernel
        reads it; :meth:`set_parameters` and :meth:`set_controller` update it in place."""
        return self._kp

    @property
    def work(self) -> LoopWork:
        """The loop's own work arrays (the last sample's first-mode input influence ``gamma``
        among them)."""
        return self._lw

    @property
    def feedforward_time(self) -> float:
        """Time [s] into the committed plan's feedforward of the next sample."""
        return self._k_ff * self.rig.T

    def plan_stop(self, duration: float) -> TrajectoryPlan:
        """A smooth stop along the committed path from the next sample on: the path's time
        runs on with rate 1 - smoothstep(t / duration), so position, velocity and acceleration
        stay continuous and the drives come to rest after ``duration`` s, half of it further
        along the path (see :class:`StoppingTrajectory`). With a planned response the
        reference is re-simulated for the commands actually given."""
        if self._ff is None:
            raise RuntimeError("call start() with a trajectory first")
        plan = self._plan
        t0 = min(self.feedforward_time, plan.commanded.total_duration)
        stopping = StoppingTrajectory(plan.commanded, t0, duration)
        ff = feedforward(self.rig, stopping, self.rig.T)  # stays on the validated path
        reference = None
        if plan.reference is not None:
            done = plan.ff.t.size if self._k_ff >= plan.ff.t.size else self._k_ff
            cmds = np.concatenate([feedforward_commands(plan.ff)[:done],
                                   feedforward_commands(ff)])
            start = tuple(np.asarray(plan.commanded.start_point, dtype=float))
            ee, ev, xi = _simulate_model(self.config, self.estimator.basis, start, cmds)
            reference = (ee[done:], ev[done:], xi[done:])
        return TrajectoryPlan(trajectory=stopping, commanded=stopping, ff=ff,
                              table=feedthrough_table(self.rig, stopping), reference=reference,
                              shaper="none")

    # -- stepping ------------------------------------------------------------------------
    def advance(self, n: int) -> tuple[EmulatorBatch, EstimatorBatch, ControlBatch, np.ndarray,
                                       np.ndarray]:
        """Run n samples. Past the end of the trajectory the last pose is held. Returns the
        three batches and the desired position and velocity (n, 2) at t_{k+1}."""
        if self._ff is None:
            raise RuntimeError("call start() with a trajectory first")
        ff = self._ff
        last = ff.t.size - 1
        idx = np.minimum(self._k_ff + np.arange(n + 1), last)
        cmds = self._cmds[np.minimum(idx, self._cmds.shape[0] - 1)]
        ff_cmd = np.ascontiguousarray(cmds[:-1])
        ff_next = np.ascontiguousarray(cmds[1:])
        p_des = np.ascontiguousarray(ff.ee_des[idx[1:]])
        v_des = np.ascontiguousarray(ff.ee_vel_des[idx[1:]])
        if self._ref is None:
            p_ref, v_ref, xi_ref = p_des, v_des, np.zeros(n)
        else:
            # the planned response while the trajectory lasts, then the end pose at rest
            ee, ev, xi = self._ref
            within = (self._k_ff + 1 + np.arange(n)) <= last
            p_ref = np.ascontiguousarray(np.where(within[:, None], ee[idx[1:]], p_des))
            v_ref = np.ascontiguousarray(np.where(within[:, None], ev[idx[1:]], 0.0))
            xi_ref = np.ascontiguousarray(np.where(within, xi[idx[1:]], 0.0))
        emu, est = self.emulator, self.estimator
        normals, uniforms = emu.take_noise(n)
        emu_out = emu.allocate_batch(n)
        est_out = est.allocate_batch(n)
        ctl_out = allocate_control_batch(n)
        ref = LoopReference(ff_cmd, ff_next, p_ref, v_ref, xi_ref)
        bad = closed_loop_batch_into(emu.kernel_state, emu.kernel_params, emu.kernel_exact,
                                     est.kernel_state,
                                     est.kernel_params, self.state, self._kp, self._lw, ref,
                                     normals, uniforms, emu_out, est_out, ctl_out)
        emu.commit_batch(n)
        if self.estimator.fault_latched:  # the kernel switched the controller off
            self.enabled = False
        self.newton_nonconverged += int(bad)
        self._k_ff += n
        return emu_out, est_out, ctl_out, p_des, v_des


CONVERGED_M = 0.5e-3  # end-effector estimate error under which the estimate has converged


def convergence_time(t: np.ndarray, est_err: np.ndarray, bound: float = CONVERGED_M,
                     until: float | None = None):
    """The first time [s] after which the end-effector estimate error stays under ``bound``
    up to ``until`` (the motion's start: the estimator's convergence from its start, not its
    accuracy in motion; None or <= t[0]: the whole run). 0 if it always is, None if it is not
    under the bound at the window's end."""
    if until is not None and until > t[0]:
        keep = t < until
        t, est_err = t[keep], est_err[keep]
    above = np.nonzero(~(est_err < bound))[0]
    if above.size == 0:
        return 0.0
    if above[-1] == t.size - 1:
        return None
    return float(t[above[-1] + 1] - t[0])


SETTLE_HOLD_S = 60.0  # hold appended for the settling time
SETTLE_BAND = 1e-3  # m


@dataclass(frozen=True, eq=False)
class ClosedLoopRun:
    """One closed-loop run: the trajectory part as an :class:`OpenLoopRun` (samples 0..N, the
    same fields as an open-loop run, ``s_cmd`` the commands actually applied) with the in-loop
    estimates, and light arrays over the trajectory plus the extra hold (index 0: at rest
    before the first command)."""

    config: ClosedLoopConfig
    trajectory: Trajectory  # as commanded (shaped if a shaper is on)
    base_trajectory: Trajectory
    open_run: OpenLoopRun  # samples 0..n_trajectory
    estimates: EstimatorBatch  # in-loop estimates of samples 1..n_trajectory
    estimator_counters: dict
    initial_ee: np.ndarray
    initial_cov: np.ndarray
    t: np.ndarray  # (N+1,) trajectory and extra hold
    n_trajectory: int
    ee_des: np.ndarray
    ee_true: np.ndarray
    ee_est: np.ndarray
    cmd: np.ndarray  # (N+1, 3, 2) command applied from t_k (last row repeated)
    corr: np.ndarray  # (N+1, 3, 2) correction in the command of sample k
    flags: np.ndarray  # (N+1,)
    residual: np.ndarray
    estimator_residual: np.ndarray
    newton_nonconverged: int
    wall_s: float
    estimator_flags: np.ndarray  # (N+1,) the estimator's fault flags (fault_detection.FF_*)
    events: tuple  # the estimator's detections: (sample, detector, target, value) each
    kappa_true: np.ndarray  # (N+1, n_gauges) true curvature
    kappa_est: np.ndarray  # (N+1, n_gauges) estimated curvature (offsets not included)

    def metrics(self) -> dict:
        traj = self.base_trajectory
        t_end = float(self.trajectory.motion_end)  # includes the shaper's delay
        t_end_base = float(traj.motion_end)
        err = np.linalg.norm(self.ee_true - self.ee_des, axis=1)
        in_traj = slice(0, self.n_trajectory + 1)
        win = self.t <= t_end_base + 1.0 + 1e-12
        p_end = np.asarray(traj.end_point, dtype=float)
        dev_end = np.linalg.norm(self.ee_true - p_end, axis=1)
        after = self.t >= t_end - 1e-12
        residual = float(np.max(dev_end[after])) if np.any(after) else 0.0
        after_base = self.t >= t_end_base - 1e-12
        outside = np.nonzero(after_base & (err > SETTLE_BAND))[0]
        if outside.size == 0:
            settling = 0.0
        elif outside[-1] == self.t.size - 1:
            settling = None
        else:
            settling = float(self.t[outside[-1] + 1] - t_end_base)
        finite = bool(np.all(np.isfinite(self.ee_true)) and np.all(np.isfinite(self.ee_est)))
        diverged = (not finite) or float(np.max(err)) > 0.5
        est_err = np.linalg.norm(self.ee_est - self.ee_true, axis=1)
        duration = float(self.t[self.n_trajectory] - self.t[0])
        return {
            "duration_s": duration,
            "steps": int(self.n_trajectory),
            "tracking_error_rms_mm": 1e3 * float(np.sqrt(np.mean(err[in_traj] ** 2))),
            "tracking_error_max_mm": 1e3 * float(np.max(err[in_traj])),
            "tracking_rms_mm": 1e3 * float(np.sqrt(np.mean(err[win] ** 2))),
            "overshoot_mm": 1e3 * float(np.max(dev_end[in_traj][after_base[in_traj]]))
            if np.any(after_base[in_traj]) else 0.0,
            "settling_time_s": settling,
            "residual_mm": 1e3 * residual,
            "correction_max_mm": 1e3 * float(np.max(np.abs(self.corr[:, 0, :]))),
            "correction_velocity_max": float(np.max(np.abs(self.corr[:, 1, :]))),
            "correction_acceleration_max": float(np.max(np.abs(self.corr[:, 2, :]))),
            "command_saturated_samples": int(np.count_nonzero(self.flags & FLAG_SATURATED)),
            "feedthrough_singular_samples": int(np.count_nonzero(self.flags & FLAG_SINGULAR)),
            "fault_samples": int(np.count_nonzero(self.flags & (FLAG_FAULT | FLAG_NONFINITE))),
            "estimator_fault_samples": int(np.count_nonzero(self.flags & FLAG_ESTIMATOR_FAULT)),
            "diverged": bool(diverged),
            "ee_est_error_rms_mm": 1e3 * float(np.sqrt(np.mean(est_err[in_traj] ** 2))),
            "convergence_time_s": convergence_time(
                self.t, est_err, until=float(self.trajectory.motion_start)),
            "constraint_residual_max": float(np.max(self.residual)),
            "estimator_residual_max": float(np.max(self.estimator_residual)),
            "newton_nonconverged": int(self.newton_nonconverged),
            "wall_s": self.wall_s,
            "real_time_factor": (float(self.t[-1] - self.t[0]) / self.wall_s
                                 if self.wall_s > 0 else float("inf")),
        }


def simulate_closed_loop(trajectory: Trajectory, config: ClosedLoopConfig,
                         rng: np.random.Generator, extra_hold: float = SETTLE_HOLD_S,
                         chunk: int = 8000) -> ClosedLoopRun:
    """Start at rest at the trajectory's first point, run the closed loop over the trajectory
    and ``extra_hold`` seconds of holding its end."""
    if not (np.isfinite(extra_hold) and extra_hold >= 0):
        raise ValueError(f"extra_hold must be finite and >= 0 s, got {extra_hold!r}")
    loop = ClosedLoop(config, rng, tuple(np.asarray(trajectory.start_point, dtype=float)))
    traj = loop.start(trajectory)
    ff = loop.plan.ff
    n_traj = ff.t.size - 1
    n_total = n_traj + int(round(extra_hold / loop.rig.T))
    emu, est = loop.emulator, loop.estimator
    truth0, meas0 = emu.truth(), loop.initial_measurement
    t0 = time.perf_counter()
    light: dict[str, list] = {k: [] for k in ("ee_true", "ee_est", "cmd", "corr", "flags", "res",
                                              "eres", "p_des", "eflags", "k_true", "k_est")}
    events: list = []

    def keep(e, s, c, p):
        for k, v in zip(light, (e.ee, s.ee, c.cmd, c.corr, c.flags, e.residual, s.residual, p,
                                s.fault_flags, e.kappa, s.kappa), strict=True):
            light[k].append(v)
        events.extend(est.drain_events())

    est.drain_events()  # (none before the first sample)
    e, s, c, p_des, _ = loop.advance(n_traj)
    keep(e, s, c, p_des)
    done = n_traj
    while done < n_total:
        n = min(chunk, n_total - done)
        keep(*loop.advance(n)[:4])
        done += n
    wall = time.perf_counter() - t0
    cat = {k: np.concatenate(v) for k, v in light.items()}

    def first(a0, a):
        return np.concatenate([np.asarray(a0, dtype=float)[None], a], axis=0)

    open_run = OpenLoopRun(
        config=config.emulator, trajectory=traj, ff=ff, t=ff.t.copy(),
        s_cmd=first(ff.s_d[0], c.cmd[:, 0, :]), s=first(truth0.s, e.s),
        sd=first(truth0.sd, e.sd), s_meas=first(meas0.s, e.s_meas),
        ee_true=first(truth0.ee, e.ee), ee_vel_true=first(truth0.ee_vel, e.ee_vel),
        q=first(truth0.q, e.q), qd=first(truth0.qd, e.qd), kappa_true=first(truth0.kappa, e.kappa),
        kappa_meas=first(meas0.kappa, e.kappa_meas),
        residual=np.concatenate([[truth0.residual], e.residual]),
        newton_nonconverged=loop.newton_nonconverged,
        work=np.concatenate([[0.0], e.work]),
        drive_force=first(e.drive_force[0] if n_traj else np.zeros(2), e.drive_force),
        wall_s=wall)
    return ClosedLoopRun(
        config=config, trajectory=traj, base_trajectory=trajectory, open_run=open_run,
        estimates=s, estimator_counters=est.counters._asdict(),
        initial_ee=est.initial_ee.copy(), initial_cov=est.initial_ee_cov.copy(),
        t=np.arange(n_total + 1) * loop.rig.T, n_trajectory=n_traj,
        ee_des=first(ff.ee_des[0], cat["p_des"]), ee_true=first(truth0.ee, cat["ee_true"]),
        ee_est=first(est.initial_ee, cat["ee_est"]),
        cmd=np.concatenate([cat["cmd"], cat["cmd"][-1:]]),
        corr=first(np.zeros((3, 2)), cat["corr"]),
        flags=first(0, cat["flags"]).astype(np.int64),
        residual=first(truth0.residual, cat["res"]),
        estimator_residual=first(0.0, cat["eres"]),
        newton_nonconverged=loop.newton_nonconverged, wall_s=wall,
        estimator_flags=first(0, cat["eflags"]).astype(np.int64), events=tuple(events),
        kappa_true=first(truth0.kappa, cat["k_true"]),
        kappa_est=first(np.full(len(truth0.kappa), np.nan), cat["k_est"]))


STABILITY_P = (1.0, 5.0, 10.0, 20.0)  # s^-2, the grid
STABILITY_D = (5.0, 10.0, 12.5, 15.0, 20.0, 40.0)  # s^-1 (12.5 and 15 resolve the boundary)
STABILITY_WINDOW_S = 2.0  # window of the decay and growth tests
REST_BAND = 0.5e-3  # m: at rest the tip must stay within this; growth above it is unstable
REST_DURATION_S = 60.0  # s of the at-rest check
REST_SEEDS = (0, 1, 2, 3, 4)
GROWTH_TOLERANCE = 0.05  # a 2 s-window maximum may exceed an earlier one by at most 5 %


def decay_ratio(run: ClosedLoopRun, window_s: float = STABILITY_WINDOW_S) -> float:
    """Largest tracking error over the last ``window_s`` of the run divided by the largest over
    the first ``window_s`` after the motion (< 1: the response decays)."""
    err = np.linalg.norm(run.ee_true - run.ee_des, axis=1)
    t_end = float(run.trajectory.motion_end)
    early = (run.t >= t_end) & (run.t < t_end + window_s)
    late = run.t >= run.t[-1] - window_s
    if not (np.any(early) and np.any(late)) or not np.all(np.isfinite(err)):
        return float("inf")
    return float(np.max(err[late]) / max(float(np.max(err[early])), 1e-12))


def window_maxima(err: np.ndarray, t: np.ndarray, t_from: float,
                  window_s: float = STABILITY_WINDOW_S, T: float | None = None) -> np.ndarray:
    """Largest ``err`` in each whole ``window_s`` window from ``t_from`` on (a trailing partial
    window is left out); ``t`` the sample times, uniformly spaced by ``T`` (default: from
    ``t``)."""
    k0 = int(np.searchsorted(t, t_from - 1e-12))
    if T is None:
        if t.size < 2:
            return np.zeros(0)
        T = float(t[1] - t[0])
    n = max(int(round(window_s / T)), 1)
    count = (t.size - k0) // n
    if count <= 0:
        return np.zeros(0)
    return np.max(np.asarray(err[k0:k0 + count * n]).reshape(count, n), axis=1)


def growth_ratio(maxima: np.ndarray, band: float = REST_BAND) -> float:
    """Largest rise of a window maximum above ``band`` over the smallest earlier one, that
    one taken as at least ``band`` (0: no window after the first is above the band; <= 1:
    never rose). Against the running minimum, not the previous window, so slow creeping
    growth into a limit cycle (1 % per window) is caught as well as a jump; the floor at the
    band keeps noise below it out (0.45 -> 0.52 mm is a rise of 4 % above the band, not
    16 %)."""
    worst = 0.0
    lowest = np.inf
    for w in np.asarray(maxima, dtype=float):
        if not np.isfinite(w):
            return float("inf")
        if w > band and np.isfinite(lowest):
            worst = max(worst, w / max(lowest, band))
        lowest = min(lowest, w)
    return float(worst)


def post_motion_growth(run: ClosedLoopRun, window_s: float = STABILITY_WINDOW_S,
                       band: float = REST_BAND) -> float:
    """:func:`growth_ratio` of the 2 s-window maxima of the tracking error after the motion."""
    err = np.linalg.norm(run.ee_true - run.ee_des, axis=1)
    if not np.all(np.isfinite(err)):
        return float("inf")
    return growth_ratio(window_maxima(err, run.t, float(run.trajectory.motion_end), window_s),
                        band)


@dataclass(frozen=True)
class RestCheck:
    """The closed loop switched on at rest (no motion, only the feedback acts) for
    ``duration_s``: the largest tip error, its growth over 2 s windows and the flags."""

    seed: int
    duration_s: float
    max_error_mm: float
    growth_ratio: float
    window_maxima_mm: tuple[float, ...]
    saturated_samples: int
    fault_samples: int
    estimator_fault_samples: int = 0  # samples with the estimator's fault latched

    @property
    def stable(self) -> bool:
        """Within 0.5 mm, never saturated or faulted, and the estimator's fault latch never
        had to switch the controller off."""
        return bool(np.isfinite(self.max_error_mm) and self.max_error_mm <= 1e3 * REST_BAND
                    and not self.saturated_samples and not self.fault_samples
                    and not self.estimator_fault_samples)


def rest_check(config: ClosedLoopConfig, seed: int, duration_s: float = REST_DURATION_S,
               pose: tuple[float, float] | None = None, chunk: int = 8000) -> RestCheck:
    """Start the closed loop at rest at ``pose`` (default: home) with the controller on in
    ``config.mode`` and hold it for ``duration_s`` on sensor seed ``seed``: a self-exciting
    gain point grows from the sensor noise alone (issue 10)."""
    from estimator_core.motion.trajectories import HoldTrajectory
    from estimator_core.params import HOME_POSE

    if not (np.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be finite and > 0, got {duration_s!r}")
    pose = tuple(HOME_POSE) if pose is None else tuple(float(v) for v in pose)
    loop = ClosedLoop(config, np.random.default_rng(seed), pose)
    loop.start(HoldTrajectory(pose))
    n_total = int(round(duration_s / loop.rig.T))
    errs, flags = [], []
    done = 0
    while done < n_total:
        n = min(chunk, n_total - done)
        e, _, c, p_des, _ = loop.advance(n)
        errs.append(np.linalg.norm(e.ee - p_des, axis=1))
        flags.append(c.flags)
        done += n
    err = np.concatenate(errs)
    fl = np.concatenate(flags)
    t = (np.arange(err.size) + 1) * loop.rig.T
    maxima = window_maxima(err, t, 0.0)
    finite = bool(np.all(np.isfinite(err)))
    return RestCheck(seed=int(seed), duration_s=float(duration_s),
                     max_error_mm=1e3 * float(np.max(err)) if finite else float("inf"),
                     growth_ratio=growth_ratio(maxima) if finite else float("inf"),
                     window_maxima_mm=tuple(float(1e3 * w) for w in maxima),
                     saturated_samples=int(np.count_nonzero(fl & FLAG_SATURATED)),
                     fault_samples=int(np.count_nonzero(fl & (FLAG_FAULT | FLAG_NONFINITE))),
                     estimator_fault_samples=int(np.count_nonzero(fl & FLAG_ESTIMATOR_FAULT)))


def is_stable(run: ClosedLoopRun, window_s: float = STABILITY_WINDOW_S,
              rest: tuple[RestCheck, ...] = ()) -> bool:
    """Stable: finite, never saturated or faulted (the estimator's fault latch, which switches
    the controller off, included: a loop it had to rescue is not stable); the tracking error
    over the last
    ``window_s`` of the run is below 1 mm or below its level in the first ``window_s`` after
    the motion (a decaying response; the open loop, with its 0.7 % damped mode, passes); after
    the motion no ``window_s``-window maximum above 0.5 mm exceeds an earlier one by more than
    5 % (growth after the motion); and every at-rest check in ``rest`` stayed within 0.5 mm
    (growth from rest)."""
    m = run.metrics()
    if (m["diverged"] or m["fault_samples"] or m["command_saturated_samples"]
            or m["estimator_fault_samples"]):
        return False
    err = np.linalg.norm(run.ee_true - run.ee_des, axis=1)
    late = run.t >= run.t[-1] - window_s
    decays = float(np.max(err[late])) < SETTLE_BAND or decay_ratio(run, window_s) < 1.0
    grows = post_motion_growth(run, window_s) > 1.0 + GROWTH_TOLERANCE
    return decays and not grows and all(r.stable for r in rest)


def stability_point(trajectory: Trajectory, config: ClosedLoopConfig,
                    params: ControllerParameters, seed: int = 0, hold: float = 20.0,
                    rest_seeds=REST_SEEDS, rest_s: float = REST_DURATION_S) -> dict:
    """One gain point of the stability map: the motion run (``seed``) and the at-rest checks
    (``rest_seeds``, ``rest_s`` each, up to the first that fails; an empty tuple leaves them
    out). ``rest_seeds`` in the row lists the seeds actually run."""
    cfg = ClosedLoopConfig(emulator=config.emulator, estimator=config.estimator,
                           controller=params, mode=config.mode, shaper=config.shaper)
    run = simulate_closed_loop(trajectory, cfg, np.random.default_rng(seed), extra_hold=hold)
    rest: list[RestCheck] = []
    for s in rest_seeds:  # the first seed that fails decides: the others are not run
        rest.append(rest_check(cfg, s, rest_s))
        if not rest[-1].stable:
            break
    m = run.metrics()
    return {"P": params.P, "D": params.D, "K": params.K,
            "compensation": params.compensation, "stable": is_stable(run, rest=tuple(rest)),
            "decay_ratio": decay_ratio(run), "growth_ratio": post_motion_growth(run),
            "window_maxima_mm": [1e3 * float(w) for w in window_maxima(
                np.linalg.norm(run.ee_true - run.ee_des, axis=1), run.t,
                float(run.trajectory.motion_end))],
            "rest_window_maxima_mm": [list(r.window_maxima_mm) for r in rest],
            "rest_max_mm": max((r.max_error_mm for r in rest), default=None),
            "rest_growth_ratio": max((r.growth_ratio for r in rest), default=None),
            "rest_seeds": [r.seed for r in rest], "rest_s": rest_s if rest else 0.0,
            "tracking_rms_mm": m["tracking_rms_mm"], "residual_mm": m["residual_mm"],
            "settling_time_s": m["settling_time_s"],
            "correction_max_mm": m["correction_max_mm"],
            "correction_acceleration_max": m["correction_acceleration_max"],
            "command_saturated_samples": m["command_saturated_samples"]}


def stability_map(trajectory: Trajectory, config: ClosedLoopConfig, seed: int = 0,
                  P_values=STABILITY_P, D_values=STABILITY_D, hold: float = 20.0,
                  rest_seeds=REST_SEEDS, rest_s: float = REST_DURATION_S,
                  progress=None) -> dict:
    """The PD gain map (issues 4 and 10): for every (P, D), stable or not (:func:`is_stable`
    with the motion run on ``seed`` and the at-rest checks on ``rest_seeds``), tracking_rms_mm,
    residual_mm and the largest corrections, plus the default gains without G_c (the paper:
    "it destabilizes the system"; no at-rest check there)."""
    rows = []
    base = config.controller
    for P in P_values:
        for D in D_values:
            rows.append(stability_point(trajectory, config,
                                        replace(base, P=P, D=D, allow_unstable=True), seed,
                                        hold, rest_seeds, rest_s))
            if progress is not None:
                progress(rows[-1])
    no_gc = stability_point(trajectory, config, replace(base, compensation=False), seed, hold,
                            (), rest_s)
    return {"mode": config.mode, "seed": seed, "hold_s": hold, "rest_seeds": list(rest_seeds),
            "rest_s": rest_s, "grid": rows, "without_compensation": no_gc}


def gain_box_points(mode: str) -> list[ControllerParameters]:
    """The gain points the at-rest check covers for ``mode`` (issue 10): the validated box's
    corners, edge midpoints and centre in (P, D) at the mode's default K for `paper` and
    `paper+damping`, plus K at its bounds at the default (P, D) for `paper+damping`; K at
    its bounds and centre for `damping` (P and D do not act there)."""
    from estimator_core.control.controller import D_BOUNDS, K_BOUNDS, P_BOUNDS

    if mode not in ("paper", "damping", "paper+damping"):
        raise ValueError(f"mode must be paper, damping or paper+damping, got {mode!r}")
    base = ControllerParameters.for_mode(mode)
    k_values = (K_BOUNDS[0], 0.5 * (K_BOUNDS[0] + K_BOUNDS[1]), K_BOUNDS[1])
    if mode == "damping":
        return [replace(base, K=k) for k in k_values]
    p_values = (P_BOUNDS[0], 0.5 * (P_BOUNDS[0] + P_BOUNDS[1]), P_BOUNDS[1])
    d_values = (D_BOUNDS[0], 0.5 * (D_BOUNDS[0] + D_BOUNDS[1]), D_BOUNDS[1])
    points = [replace(base, P=p, D=d) for p in p_values for d in d_values]
    if mode == "paper+damping":
        points += [replace(base, K=k) for k in (K_BOUNDS[0], K_BOUNDS[1])]
    return points
