"""The loop core: the closed loop with its commands, motion queue, events and telemetry rows,
without pacing (:mod:`server.loop.pacing` drives it in the loop process; tests may drive it
in-process), and the pure helpers it uses.

Commands are applied between batches (a sample boundary) one at a time; a handler validates
everything before it changes anything, so a command that raises (ParameterError, ValueError,
TypeError, ...) changes nothing and its reply carries the message. A reply of an applied
command carries ``k``, the index of the first sample computed with it in effect.

Faults: a sample whose command was non-finite (control flags 4 or 8) latches ``fault``,
switches the controller off (the kernel already replaced the command by the feedforward) and
refuses switching it on again until ``clear_fault``; saturated samples (flag 1) are counted.
An exception in the loop step halts stepping (``halted``) but the process keeps its heartbeat
and keeps answering commands; nothing crashes the process short of a kill.

The hold trajectory the core rests on is :class:`estimator_core.motion.trajectories.HoldTrajectory`;
the smooth stop is planned by :meth:`rig_emulator.loop.closedloop.ClosedLoop.plan_stop`.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import math
import traceback

import numpy as np

from estimator_core.motion.trajectories import STOP_MAX_S, STOP_MIN_S, HoldTrajectory
from estimator_core.params import HOME_POSE, ParameterError
from estimator_core.tunables import (
    BOX_GAINS,
    CONTROLLER_MODES,
    FLAG_FAULT,
    FLAG_NONFINITE,
    FLAG_SATURATED,
    TUNABLES,
    check,
)
from server.protocol import (
    QUERIES,
    STOP_DURATION_S,
    ClearFault,
    ClearFaults,
    Command,
    ControllerState,
    ControllerStatus,
    EstimatorHealth,
    EstimatorReset,
    EstimatorStatus,
    EstimatorTuning,
    Event,
    FaultCleared,
    FaultsState,
    Gains,
    GetFaults,
    GetGains,
    GetState,
    InjectedFault,
    InjectFault,
    LoopState,
    MotionSummary,
    PartSummary,
    Reply,
    ResetEstimator,
    SetController,
    SetEstimator,
    SetGains,
    StartTrajectory,
    Stop,
    Stopping,
    TrajectoryStarted,
    Untyped,
    command_from,
)
from server.telemetry import (
    CHANNEL_INDEX,
    LOOP_MODES,
    MAX_DRAWN_MODES,
    TELEMETRY_CHANNELS,
    RingWriter,
)

BATCH = 40  # samples per batch
FAULT_BITS = FLAG_NONFINITE | FLAG_FAULT | FLAG_SATURATED  # clamped commands latch a fault


class CommandError(ValueError):
    """A command that cannot be applied in the loop's current state."""


def _in_block(block: str) -> frozenset[str]:
    """The tunables that live in the parameter dataclass ``block`` (estimator_core.tunables)."""
    return frozenset(name for name, t in TUNABLES.items() if t.block == block)


_HIGHPASS_GAINS = _in_block("HighPassParameters")
_ACTUATOR_SETTINGS = _in_block("ActuatorFilterParameters")


class LoopCore:
    """The closed loop with its commands, motion queue, events and telemetry rows, without
    pacing (the loop process drives it; tests may drive it in-process).

    Motions arrive planned (:class:`server.planning.PlannedMotion`, prepared in the server
    process) and are committed here at a sample boundary; a motion's parts and any queued
    motions run back to back, the next one committed at the exact sample the previous ends."""

    def __init__(self, config=None, seed: int = 0, ee_start: tuple[float, float] = HOME_POSE,
                 writer: RingWriter | None = None, batch: int = BATCH,
                 controller_mode: str | None = None):
        from rig_emulator.loop.closedloop import ClosedLoop, ClosedLoopConfig  # numba lives here

        config = ClosedLoopConfig() if config is None else config
        self.config = config
        self.loop = ClosedLoop(config, np.random.default_rng(seed), tuple(ee_start))
        if controller_mode is not None:  # start in this mode, switched off (a toggle without
            self.loop.set_controller(False, checked_start_mode(controller_mode))  # a mode uses it)
        self.T = float(self.loop.rig.T)
        self.writer = writer
        self.k = 0  # next sample index (= samples done)
        self.commanded_pose = (float(ee_start[0]), float(ee_start[1]))
        self.loop.start(HoldTrajectory(self.commanded_pose))
        self.current: dict | None = None  # the running part: plan, summary, start_k, end_k
        self.queue: collections.deque = collections.deque()  # (plan, PartSummary) parts
        self._rows = np.zeros((batch, len(TELEMETRY_CHANNELS)))
        self._last_s_meas = np.asarray(self.loop.initial_measurement.s, dtype=float).copy()
        self.fault = False
        self.flags_latched = 0
        self.fault_samples = 0
        self.saturated_samples = 0
        self.halted = False
        self.error: str | None = None
        self.commands_applied = 0
        self.commands_rejected = 0
        self.event_seq = 0
        self.pending_events: list[Event] = []
        self._motion_ids = itertools.count(1)
        self._handlers = {
            GetState: self._get_state,
            GetGains: self._get_gains,
            SetGains: self._set_gains,
            SetController: self._set_controller,
            StartTrajectory: self._start_trajectory,
            Stop: self._stop,
            SetEstimator: self._set_estimator,
            ResetEstimator: self._reset_estimator,
            ClearFault: self._clear_fault,
            InjectFault: self._inject_fault,
            GetFaults: self._get_faults,
            ClearFaults: self._clear_faults,
        }
        self._injected: list[InjectedFault] = []

    @property
    def truth(self) -> str:
        """The truth model of the emulated rig ("linear" or "exact"), fixed at construction."""
        return str(self.loop.emulator.config.truth)

    @property
    def commands(self) -> tuple[str, ...]:
        return tuple(c.name for c in self._handlers)

    @property
    def trajectory_active(self) -> bool:
        return self.current is not None or bool(self.queue)

    @property
    def trajectory_end_k(self) -> int:
        """Sample at which the running part ends (k when idle)."""
        return self.current["end_k"] if self.current is not None else self.k

    @property
    def tail_pose(self) -> tuple[float, float]:
        """Where the rig rests once the running and queued motions are over."""
        if self.queue:
            return self.queue[-1][1].end
        if self.current is not None:
            return self.current["summary"].end
        return self.commanded_pose

    @property
    def mode(self) -> str:
        return "fault" if self.fault else ("running" if self.trajectory_active else "idle")

    def _event(self, kind: str, **info) -> Event:
        self.event_seq += 1
        ev = Event.create(self.event_seq, self.k, kind, **info)
        self.pending_events.append(ev)
        return ev

    def take_events(self) -> list[Event]:
        ev, self.pending_events = self.pending_events, []
        return ev

    # -- stepping ----------------------------------------------------------------------------
    def _commit_next(self) -> None:
        plan, summary = self.queue.popleft()
        self.loop.commit(plan)
        n = plan.n_samples
        summary = dataclasses.replace(summary, start_k=self.k, end_k=self.k + n)
        self.current = {"plan": plan, "summary": summary, "start_k": self.k,
                        "end_k": self.k + n}
        self._event("trajectory_started", trajectory=summary)

    def step(self, n: int) -> None:
        """Run n samples (committing queued parts at their exact start sample), account the
        flags and append the telemetry rows (no-op if halted)."""
        left = int(n)
        while left > 0 and not self.halted:
            if self.current is not None and self.k >= self.current["end_k"]:
                done = self.current["summary"]
                self.current = None
                self.commanded_pose = tuple(done.end)
                self._event("trajectory_finished", trajectory=done)
            if self.current is None and self.queue:
                self._commit_next()
            m = left if self.current is None else max(1, min(left,
                                                             self.current["end_k"] - self.k))
            self._advance(m)
            left -= m
        if self.current is not None and self.k >= self.current["end_k"] and not self.queue:
            done = self.current["summary"]
            self.current = None
            self.commanded_pose = tuple(done.end)
            self._event("trajectory_finished", trajectory=done)

    def _advance(self, n: int) -> None:
        try:
            emu, est, ctl, p_des, _ = self.loop.advance(n)
        except Exception:  # never crash the loop process: halt and report
            self.halted, self.fault = True, True
            self.error = traceback.format_exc()
            self._event("fault", reason="halted", error=self.error.splitlines()[-1])
            return
        k0 = self.k
        self.k += n
        for sample, detector, target, value in self.loop.estimator.drain_events():
            self._event("estimator_detection", sample=sample, detector=detector,
                        target=target, value=value, onset=value != 0.0)
        if np.all(np.isfinite(emu.s_meas[-1])):
            self._last_s_meas[:] = emu.s_meas[-1]
        self.commanded_pose = (float(p_des[-1, 0]), float(p_des[-1, 1]))
        self._account(ctl.flags, est.ee, emu.ee)
        if self.writer is not None:
            self.writer.append(self._fill_rows(k0, n, emu, est, ctl, p_des))

    def _account(self, flags: np.ndarray, ee_est: np.ndarray, ee_true: np.ndarray) -> None:
        bits = int(np.bitwise_or.reduce(flags)) if flags.size else 0
        n_fault = int(np.count_nonzero(flags & FAULT_BITS))
        if not (np.all(np.isfinite(ee_est)) and np.all(np.isfinite(ee_true))):
            bits |= FLAG_NONFINITE
            n_fault = max(n_fault, 1)
        self.flags_latched |= bits
        self.saturated_samples += int(np.count_nonzero(flags & FLAG_SATURATED))
        if n_fault:
            if not self.fault:
                why = ("non-finite command or estimate" if bits & (FLAG_NONFINITE | FLAG_FAULT)
                       else "saturated command (clamped to the correction limits)")
                self._event("fault", reason=why, flags=bits)
            self.fault = True
            self.fault_samples += n_fault
            if self.loop.enabled:
                self.loop.set_controller(False)

    def _fill_rows(self, k0, n, emu, est, ctl, p_des) -> np.ndarray:
        r = self._rows[:n] if n <= self._rows.shape[0] else np.zeros((n, self._rows.shape[1]))
        ci = CHANNEL_INDEX
        ks = np.arange(k0, k0 + n, dtype=np.float64)
        r[:, ci["k"]] = ks
        r[:, ci["t"]] = (ks + 1.0) * self.T
        r[:, ci["ee_des_x"]:ci["ee_des_x"] + 2] = p_des
        r[:, ci["ee_est_x"]:ci["ee_est_x"] + 2] = est.ee
        r[:, ci["ee_true_x"]:ci["ee_true_x"] + 2] = emu.ee
        r[:, ci["err_est"]] = np.hypot(est.ee[:, 0] - p_des[:, 0], est.ee[:, 1] - p_des[:, 1])
        r[:, ci["err_true"]] = np.hypot(emu.ee[:, 0] - p_des[:, 0], emu.ee[:, 1] - p_des[:, 1])
        for name, src in (("kappa_meas_1", emu.kappa_meas), ("kappa_est_1", est.kappa),
                          ("kappa_true_1", emu.kappa)):
            i, g = ci[name], min(3, src.shape[1])
            r[:, i:i + g] = src[:, :g]
            r[:, i + g:i + 3] = np.nan
        r[:, ci["s1_meas"]:ci["s1_meas"] + 2] = emu.s_meas
        r[:, ci["s1_est"]:ci["s1_est"] + 2] = est.drives[:, :, 0]
        r[:, ci["s1_corr"]:ci["s1_corr"] + 2] = ctl.corr[:, 0, :]
        r[:, ci["controller_enabled"]] = float(self.loop.enabled)
        r[:, ci["controller_mode_code"]] = float(CONTROLLER_MODES.index(self.loop.mode))
        r[:, ci["flags"]] = ctl.flags
        r[:, ci["nis"]] = est.nis
        r[:, ci["nees"]] = _nees2(est.ee - emu.ee, est.ee_cov)
        r[:, ci["estimator_flags"]] = est.fault_flags
        r[:, ci["loop_mode_code"]] = float(LOOP_MODES.index(self.mode))
        r[:, ci["s1_true"]:ci["s1_true"] + 2] = emu.s
        for prefix, q in (("true", emu.q), ("est", est.q)):
            i = ci[f"alpha1_{prefix}"]
            r[:, i:i + 2] = q[:, :2]
            j, m = ci[f"qe_{prefix}_1"], min(q.shape[1] - 2, MAX_DRAWN_MODES)
            r[:, j:j + m] = q[:, 2:2 + m]
            r[:, j + m:j + MAX_DRAWN_MODES] = np.nan
        return r

    # -- commands ----------------------------------------------------------------------------
    def command(self, cmd: Command) -> Reply:
        """Apply one command (:mod:`server.protocol`) now (between samples); never raises.
        Reply: ``ok``, ``k`` (the first sample with the command in effect), ``result``; or
        ``error`` with ``kind`` ("invalid": bad arguments, "conflict": not possible in this
        state, "internal"). An :class:`~server.protocol.Untyped` command is decoded first."""
        try:
            if isinstance(cmd, Untyped):
                cmd = command_from(cmd.command, cmd.kwargs)
            handler = self._handlers.get(type(cmd))
            if handler is None:
                raise ValueError(f"unknown command {cmd!r}; known: {', '.join(self.commands)}")
            result = handler(cmd)
        except CommandError as exc:
            self.commands_rejected += 1
            return Reply.rejected("conflict", str(exc))
        except (ParameterError, ValueError, TypeError) as exc:
            self.commands_rejected += 1
            return Reply.rejected("invalid", str(exc))
        except Exception as exc:  # a bug in a handler: report, do not die
            self.commands_rejected += 1
            return Reply.rejected("internal", f"unexpected {type(exc).__name__}: {exc}")
        if not isinstance(cmd, QUERIES):
            self.commands_applied += 1
            self._event("command", name=cmd.name, args=_brief(cmd.arguments()))
        return Reply(ok=True, k=self.k, result=result)

    # gains and controller

    def count_rejected(self) -> None:
        """A message the pacer could not even hand over (not a Request, or undecodable)."""
        self.commands_rejected += 1

    def _gains(self) -> Gains:
        p = self.loop.params
        hp = p.highpass
        return Gains(P=p.P, D=p.D, K=p.K, velocity_error_hz=hp.velocity_error_hz,
                     acceleration_hz=hp.acceleration_hz, gauge_hz=hp.gauge_hz,
                     return_frequency_hz=p.return_frequency_hz,
                     allow_unstable=bool(p.allow_unstable), warning=p.warning)

    def _get_gains(self, cmd: GetGains) -> Gains:
        return self._gains()

    def _set_gains(self, cmd: SetGains) -> Gains:
        """Any subset of GAIN_NAMES. P, D outside the validated box need ``allow_unstable``
        (it stays in effect for later changes of the other gains while P, D are unchanged);
        accepting them is an event and a warning in the state."""
        allow_unstable, changes = cmd.allow_unstable, cmd.changes()
        if allow_unstable is not None and not isinstance(allow_unstable, bool):
            raise ValueError(f"allow_unstable must be true or false, got {allow_unstable!r}")
        cur = self.loop.params
        # each value is checked once, by the parameter dataclasses (estimator_core.tunables)
        hp_changes = {k: v for k, v in changes.items() if k in _HIGHPASS_GAINS}
        top = {k: v for k, v in changes.items() if k not in _HIGHPASS_GAINS}
        if allow_unstable is None:
            allow_unstable = cur.allow_unstable and not (set(BOX_GAINS) & set(changes))
        params = dataclasses.replace(cur, highpass=dataclasses.replace(cur.highpass,
                                                                       **hp_changes),
                                     allow_unstable=allow_unstable, explore=False, **top)
        if params.within_box and params.allow_unstable:
            params = dataclasses.replace(params, allow_unstable=False)  # nothing to allow
        self.loop.set_parameters(params)  # validated (bounds) before anything changes
        if params.warning is not None:
            self._event("unstable_gains", P=params.P, D=params.D, message=params.warning)
        return self._gains()

    def _set_controller(self, cmd: SetController) -> ControllerState:
        enabled, mode = cmd.enabled, cmd.mode
        if not isinstance(enabled, bool):
            raise TypeError(f"enabled must be true or false, got {enabled!r}")
        if mode is not None and mode not in CONTROLLER_MODES:
            raise ValueError(f"mode must be one of {list(CONTROLLER_MODES)}, got {mode!r}")
        if enabled and (self.loop.mode if mode is None else mode) == "off":
            raise ValueError(f"cannot switch the controller on in mode 'off'; give a mode: "
                             f"{[m for m in CONTROLLER_MODES if m != 'off']}")
        if enabled and self.fault:
            raise CommandError("a fault is latched; clear it (clear_fault) before switching "
                               "the controller on")
        self.loop.set_controller(enabled, mode)  # validates before it changes anything
        return ControllerState(enabled=self.loop.enabled, mode=self.loop.mode)

    # motions
    def _start_trajectory(self, cmd: StartTrajectory) -> TrajectoryStarted:
        from server.planning import POSE_TOLERANCE_M, PlannedMotion

        plan, queue = cmd.plan, cmd.queue
        if not isinstance(plan, PlannedMotion):
            raise TypeError(f"plan must be a PlannedMotion (server.planning), got "
                            f"{type(plan).__name__}")
        if not isinstance(queue, bool):
            raise TypeError(f"queue must be true or false, got {queue!r}")
        if self.halted:
            raise CommandError("the loop halted after an error; restart the server")
        if self.trajectory_active and not queue:
            raise CommandError(f"a trajectory is running until sample {self._queue_end_k()} "
                               f"(t = {self._queue_end_k() * self.T:.3f} s); wait, stop it, or "
                               f"send \"queue\": true")
        tail = self.tail_pose
        gap = math.hypot(plan.start[0] - tail[0], plan.start[1] - tail[1])
        if gap > POSE_TOLERANCE_M:
            raise CommandError(f"the motion was planned from {plan.start}, but the rig will be "
                               f"at {tuple(tail)} ({gap * 1e3:.2f} mm away): it moved "
                               f"meanwhile; plan again")
        k_start = self._queue_end_k()
        summary = MotionSummary.of(plan, next(self._motion_ids), k_start)
        for i, part in enumerate(plan.parts):
            self.queue.append((part, PartSummary(
                id=summary.id, part=i, parts=len(plan.parts),
                type="approach" if (plan.approach and i == 0) else plan.kind,
                start=_pose(part.commanded.start_point), end=_pose(part.commanded.end_point),
                duration_s=part.duration, shaper=part.shaper, start_k=None, end_k=None,
                motion=summary)))
        queued = self.current is not None
        if not queued:
            self._commit_next()
        return TrajectoryStarted(trajectory=summary, queued=queued, start_k=k_start,
                                 end_k=summary.end_k)

    def _queue_end_k(self) -> int:
        end = self.trajectory_end_k
        for part, _ in self.queue:
            end += part.n_samples
        return end

    def _stop(self, cmd: Stop) -> Stopping:
        duration = STOP_DURATION_S if cmd.duration is None else cmd.duration
        if not isinstance(duration, (int, float)) or isinstance(duration, bool):
            raise TypeError(f"duration must be a number of seconds, got {duration!r}")
        if not (math.isfinite(duration) and STOP_MIN_S <= duration <= STOP_MAX_S):
            raise ValueError(f"stop duration must be in [{STOP_MIN_S:g}, {STOP_MAX_S:g}] s, "
                             f"got {duration!r}")
        dropped = len(self.queue)
        if self.current is None:
            self.queue.clear()
            return Stopping(stopping=False, end_k=self.k, dropped=dropped,
                            pose=tuple(self.commanded_pose))
        plan = self.loop.plan_stop(float(duration))  # validated path; raises before changes
        self.queue.clear()
        was = self.current["summary"]
        end = _pose(plan.commanded.end_point)
        summary = PartSummary(id=was.id, part=was.part, parts=was.parts, type="stop",
                              start=_pose(plan.commanded.start_point), end=end,
                              duration_s=plan.duration, shaper="none", start_k=None,
                              end_k=None, motion=was.motion)
        self._event("stop", stopped=was, dropped=dropped)
        self.queue.append((plan, summary))
        self.current = None
        self._commit_next()
        return Stopping(stopping=True, end_k=self.current["end_k"], dropped=dropped, pose=end)

    # estimator
    def _estimator_values(self) -> EstimatorTuning:
        p = self.loop.estimator.params
        return EstimatorTuning(
            sigma_m=p.actuator.sigma_m, q_position=p.dae.q_position,
            q_velocity=p.dae.used_q_velocity if hasattr(p.dae, "used_q_velocity")
            else p.dae.q_velocity, q_offset=p.dae.q_offset, sigma_kappa=p.dae.sigma_kappa)

    def _set_estimator(self, cmd: SetEstimator) -> EstimatorTuning:
        changes = {name: check(name, v) for name, v in cmd.changes().items()}  # all first
        est = self.loop.estimator
        p = est.params
        act = {k: v for k, v in changes.items() if k in _ACTUATOR_SETTINGS}
        dae = {k: v for k, v in changes.items() if k not in _ACTUATOR_SETTINGS}
        params = dataclasses.replace(p, actuator=dataclasses.replace(p.actuator, **act),
                                     dae=dataclasses.replace(p.dae, **dae))
        est.retune(params)
        return self._estimator_values()

    def _reset_estimator(self, cmd: ResetEstimator) -> EstimatorReset:
        """Re-initialise the DAE filter from the actuator filters (valid in motion; the
        controller is switched off while the estimate re-converges, as after the divergence
        watch); the whole estimator at rest at the last readings only when the actuator
        filters' estimates are not finite."""
        est = self.loop.estimator
        if np.all(np.isfinite(est.xa)):
            est.reinitialise()
            how = "reinitialised"
        else:
            from estimator_core.estimation.fault_detection import latch

            est.reset(self._last_s_meas.copy(), sample=self.k)
            latch(est.kernel_state.monitor)  # off while it converges, as after reinitialise
            how = "at_rest"
        self._event("estimator_reset", how=how)
        return EstimatorReset(reset_k=self.k, how=how)

    # faults
    def _health(self) -> EstimatorHealth:
        from estimator_core.estimation.fault_detection import DETECTORS, flag_names

        est = self.loop.estimator
        counters = est.counters._asdict()
        return EstimatorHealth(flags=est.fault_flags, flag_names=tuple(flag_names(
            est.fault_flags)), latched=est.fault_latched,
            detections={name: int(counters[name]) for name in DETECTORS})

    def _faults_state(self, removed: int = 0) -> FaultsState:
        return FaultsState(source="emulated", faults=tuple(self._injected), removed=removed,
                           health=self._health())

    def _inject_fault(self, cmd: InjectFault) -> FaultsState:
        from rig_emulator.plant.faults import FaultSpec

        now = self.k * self.T
        t0 = now + self.T if cmd.t0 is None else cmd.t0
        if not isinstance(t0, (int, float)) or isinstance(t0, bool):
            raise TypeError(f"t0 must be a number of seconds on the loop's clock, got {t0!r}")
        if not t0 > now:  # the reading at t = now is taken already
            raise ValueError(f"t0 = {t0:g} s is not in the future: the loop is at t = "
                             f"{now:.4f} s (give t0 > {now:.4f} s, or leave it out for the next "
                             f"sample)")
        duration = math.inf if cmd.duration is None else cmd.duration
        spec = FaultSpec(cmd.kind, cmd.target, float(t0), duration, cmd.param)  # validates
        (k0, k1), = self.loop.emulator.add_faults((spec,))
        fault = InjectedFault(kind=spec.kind, target=spec.target, t0=spec.t0,
                              duration=None if math.isinf(spec.duration) else spec.duration,
                              param=spec.param, sample=k0,
                              end_sample=None if math.isinf(spec.duration) else k1)
        self._injected.append(fault)
        self._event("fault_injected", fault=fault)
        return self._faults_state()

    def _get_faults(self, cmd: GetFaults) -> FaultsState:
        return self._faults_state()

    def _clear_faults(self, cmd: ClearFaults) -> FaultsState:
        removed = self.loop.emulator.clear_faults()
        self._injected.clear()
        self._event("faults_cleared", removed=removed)
        return self._faults_state(removed)

    def _clear_fault(self, cmd: ClearFault) -> FaultCleared:
        if self.halted:
            raise CommandError("the loop halted after an error; restart the server")
        was = self.fault
        self.fault = False
        if was:
            self._event("fault_cleared")
        return FaultCleared(cleared=was)

    def _get_state(self, cmd: GetState) -> LoopState:
        est = self.loop.estimator
        names = ("steps", "newton_nonconverged", "gauge_gated", "gauge_missing",
                 "encoder_missing", "cholesky_repairs")
        counters = est.counters._asdict()
        return LoopState(
            k=self.k, t=self.k * self.T, mode=self.mode,
            trajectory=None if self.current is None else self.current["summary"],
            queue=tuple(s for _, s in self.queue),
            commanded_pose=tuple(self.commanded_pose), tail_pose=tuple(self.tail_pose),
            controller=ControllerStatus(enabled=self.loop.enabled, mode=self.loop.mode,
                                        flags_latched=self.flags_latched,
                                        allow_unstable=bool(self.loop.params.allow_unstable),
                                        warning=self.loop.params.warning),
            gains=self._gains(),
            estimator=EstimatorStatus(
                tuning=self._estimator_values(),
                counters={n: int(counters[n]) for n in names}, health=self._health()),
            fault=self.fault, fault_samples=self.fault_samples,
            saturated_samples=self.saturated_samples, halted=self.halted, error=self.error,
            faults=tuple(self._injected))


def checked_start_mode(mode) -> str:
    """A controller mode to start in (switched off), validated."""
    if mode not in CONTROLLER_MODES:
        raise ValueError(f"controller_mode must be one of {list(CONTROLLER_MODES)}, got "
                         f"{mode!r}")
    return mode


def _pose(point) -> tuple[float, float]:
    return float(point[0]), float(point[1])


def _brief(kwargs: dict) -> dict:
    """Command arguments for the event log (a plan as its summary)."""
    out = {}
    for k, v in kwargs.items():
        out[k] = v.summary() if hasattr(v, "summary") else v
    return out


def _nees2(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Position NEES e^T P_pp^-1 e per sample (err (N, 2), cov (N, 4, 4)); NaN if singular."""
    a, b, d = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    det = a * d - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        v = (d * err[:, 0] ** 2 - 2.0 * b * err[:, 0] * err[:, 1] + a * err[:, 1] ** 2) / det
    return np.where(det > 0, v, np.nan)

