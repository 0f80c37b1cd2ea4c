"""The real-time loop in its own process.

The web server (uvicorn + viser) shares one GIL among its threads; a request handler or a
plot update holding it for a few milliseconds would make an in-process loop miss deadlines.
So the :class:`~rig_emulator.closedloop.ClosedLoop` runs in a child process that only steps,
paces, applies commands and publishes:

* telemetry, one row per sample, into a :class:`server.telemetry.TelemetryRing`;
* loop statistics into a :class:`server.telemetry.SharedRecord` (:data:`STATS_FIELDS`);
* command replies through a reply queue.

Process start method: ``spawn``. The parent is a threaded server (uvicorn's loop, viser's
threads, the client's reply thread); ``fork`` would copy locks held by those threads and
numba/LLVM state mid-use, which is the classic fork-with-threads deadlock. ``spawn`` starts a
fresh interpreter that imports only what the loop needs, behaves the same on Linux, macOS and
Windows, and its extra start-up cost (imports, loading the numba cache) is paid once per run.
``forkserver`` would also be safe but only pays off when many children are started.

Pacing: batches of ``batch`` (40) samples, one per ``period_s / speed`` (10 ms) of wall time
on ``time.monotonic`` (CLOCK_MONOTONIC is system-wide, so the parent can compare the
heartbeat with its own clock). A late batch runs back to back with the next ones (no sleep)
as long as the loop is at most ``max_catchup`` (2) batches behind; further behind, the
schedule slips to now and an overrun is counted (the lost wall time is ``slip_s``).

Commands are applied between batches (a sample boundary) one at a time; a handler validates
everything before it changes anything, so a command that raises (ParameterError, ValueError,
TypeError, ...) changes nothing and its reply carries the message. A reply of an applied
command carries ``k``, the index of the first sample computed with it in effect.

Faults: a sample whose command was non-finite (control flags 4 or 8) latches ``fault``,
switches the controller off (the kernel already replaced the command by the feedforward) and
refuses switching it on again until ``clear_fault``; saturated samples (flag 1) are counted.
An exception in the loop step halts stepping (``halted``) but the process keeps its heartbeat
and keeps answering commands; nothing crashes the process short of a kill.
"""

from __future__ import annotations

import atexit
import collections
import dataclasses
import gc
import itertools
import math
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimator_core.controller import CONTROLLER_MODES, FLAG_NONFINITE, FLAG_SATURATED
from estimator_core.params import HOME_POSE, ParameterError
from estimator_core.trajectories import HoldTrajectory  # noqa: F401 (re-exported)
from server.telemetry import (
    CHANNEL_INDEX,
    LOOP_MODES,
    MAX_DRAWN_MODES,
    SAMPLE_RATE_HZ,
    TELEMETRY_CHANNELS,
    RingReader,
    RingWriter,
    SharedRecord,
    TelemetryRing,
)

START_METHOD = "spawn"
BATCH = 40  # samples per batch
PERIOD_S = 0.010  # wall time per batch at speed 1
MAX_CATCHUP = 2  # batches run back to back before the schedule slips
LATENESS_WINDOW = 500  # batches (5 s at speed 1) of the lateness and compute statistics
MAX_COMMANDS_PER_BOUNDARY = 16
EVENT_HISTORY = 1000  # events the client keeps
FLAG_FAULT = 8  # rig_emulator.closedloop.FLAG_FAULT (not imported: keeps numba out of here)
FAULT_BITS = FLAG_NONFINITE | FLAG_FAULT | FLAG_SATURATED  # clamped commands latch a fault

LOOP_STATES = ("starting", "warming_up", "running", "stopped", "error")
STATS_FIELDS: tuple[str, ...] = (
    "pid", "state", "sample_index", "t_sim", "heartbeat", "speed", "batches",
    "rtf_last", "rtf_min", "overruns", "slip_s",
    "lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms",
    "compute_us_per_sample", "compute_us_per_sample_max",
    "fault", "flags_latched", "fault_samples", "saturated_samples", "halted",
    "controller_enabled", "controller_mode_code", "trajectory_active",
    "commands_applied", "commands_rejected", "warmup_s", "scheduling_code",
)
_INT_STATS = {"pid", "sample_index", "batches", "overruns", "fault_samples",
              "saturated_samples", "flags_latched", "commands_applied", "commands_rejected",
              "controller_mode_code", "scheduling_code"}
_BOOL_STATS = {"fault", "halted", "controller_enabled", "trajectory_active"}


class CommandError(ValueError):
    """A command that cannot be applied in the loop's current state."""


# ----------------------------------------------------------------------------- loop core


GAIN_NAMES = ("P", "D", "K", "velocity_error_hz", "acceleration_hz", "gauge_hz",
              "return_frequency_hz")
_HIGHPASS_GAINS = {"velocity_error_hz", "acceleration_hz", "gauge_hz"}
STOP_DURATION_S = 0.4  # default smooth-stop time (one period of the 2.5 Hz mode)
ESTIMATOR_BOUNDS: dict[str, tuple[float, float, str]] = {
    "sigma_m": (1e-3, 1e3, "m/s^2"),
    "q_position": (1e-16, 1.0, "(kg^1/2 m)^2/s"),
    "q_velocity": (1e-12, 1e2, "(kg^1/2 m/s)^2/s"),
    "q_offset": (1e-14, 1.0, "(1/m)^2/s"),
    "sigma_kappa": (1e-6, 1e-1, "1/m"),
}


class LoopCore:
    """The closed loop with its commands, motion queue, events and telemetry rows, without
    pacing (the loop process drives it; tests may drive it in-process).

    Motions arrive planned (:class:`server.planning.PlannedMotion`, prepared in the server
    process) and are committed here at a sample boundary; a motion's parts and any queued
    motions run back to back, the next one committed at the exact sample the previous ends."""

    def __init__(self, config=None, seed: int = 0, ee_start: tuple[float, float] = HOME_POSE,
                 writer: RingWriter | None = None, batch: int = BATCH,
                 controller_mode: str | None = None):
        from rig_emulator.closedloop import ClosedLoop, ClosedLoopConfig  # numba lives here

        config = ClosedLoopConfig() if config is None else config
        self.config = config
        self.loop = ClosedLoop(config, np.random.default_rng(seed), tuple(ee_start))
        if controller_mode is not None:  # start in this mode, switched off (a toggle without
            self.loop.set_controller(False, _start_mode(controller_mode))  # a mode uses it)
        self.T = float(self.loop.rig.T)
        self.writer = writer
        self.k = 0  # next sample index (= samples done)
        self.commanded_pose = (float(ee_start[0]), float(ee_start[1]))
        self.loop.start(HoldTrajectory(self.commanded_pose))
        self.current: dict | None = None  # the running part: plan, summary, start_k, end_k
        self.queue: collections.deque = collections.deque()  # (plan, summary) parts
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
        self.pending_events: list[dict] = []
        self._motion_ids = itertools.count(1)
        self._handlers = {
            "get_state": self._get_state,
            "get_gains": self._get_gains,
            "set_gains": self._set_gains,
            "set_controller": self._set_controller,
            "start_trajectory": self._start_trajectory,
            "stop": self._stop,
            "set_estimator": self._set_estimator,
            "reset_estimator": self._reset_estimator,
            "clear_fault": self._clear_fault,
        }

    @property
    def commands(self) -> tuple[str, ...]:
        return tuple(self._handlers)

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
            return self.queue[-1][1]["end"]
        if self.current is not None:
            return self.current["summary"]["end"]
        return self.commanded_pose

    @property
    def mode(self) -> str:
        return "fault" if self.fault else ("running" if self.trajectory_active else "idle")

    def _event(self, kind: str, **info) -> dict:
        self.event_seq += 1
        ev = {"seq": self.event_seq, "k": self.k, "type": kind, **info}
        self.pending_events.append(ev)
        return ev

    def take_events(self) -> list[dict]:
        ev, self.pending_events = self.pending_events, []
        return ev

    # -- stepping ----------------------------------------------------------------------------
    def _commit_next(self) -> None:
        plan, summary = self.queue.popleft()
        self.loop.commit(plan)
        n = plan.n_samples
        self.current = {"plan": plan, "summary": summary, "start_k": self.k,
                        "end_k": self.k + n}
        summary["start_k"], summary["end_k"] = self.k, self.k + n
        self._event("trajectory_started", trajectory=_public(summary))

    def step(self, n: int) -> None:
        """Run n samples (committing queued parts at their exact start sample), account the
        flags and append the telemetry rows (no-op if halted)."""
        left = int(n)
        while left > 0 and not self.halted:
            if self.current is not None and self.k >= self.current["end_k"]:
                done = self.current["summary"]
                self.current = None
                self.commanded_pose = tuple(done["end"])
                self._event("trajectory_finished", trajectory=_public(done))
            if self.current is None and self.queue:
                self._commit_next()
            m = left if self.current is None else max(1, min(left,
                                                             self.current["end_k"] - self.k))
            self._advance(m)
            left -= m
        if self.current is not None and self.k >= self.current["end_k"] and not self.queue:
            done = self.current["summary"]
            self.current = None
            self.commanded_pose = tuple(done["end"])
            self._event("trajectory_finished", trajectory=_public(done))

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
    def command(self, name: str, kwargs: dict | None = None) -> dict[str, Any]:
        """Apply one command now (between samples); never raises. Reply: ``ok``, ``k`` (the
        first sample with the command in effect), ``result``; or ``error`` with ``kind``
        ("invalid": bad arguments, "conflict": not possible in this state, "internal")."""
        handler = self._handlers.get(name) if isinstance(name, str) else None
        if handler is None:
            self.commands_rejected += 1
            return {"ok": False, "k": None, "kind": "invalid",
                    "error": f"unknown command {name!r}; known: {', '.join(self._handlers)}"}
        if kwargs is None:
            kwargs = {}
        if not isinstance(kwargs, dict):
            self.commands_rejected += 1
            return {"ok": False, "k": None, "kind": "invalid",
                    "error": "command arguments must be a dict"}
        try:
            result = handler(**kwargs)
        except CommandError as exc:
            self.commands_rejected += 1
            return {"ok": False, "k": None, "kind": "conflict", "error": str(exc)}
        except (ParameterError, ValueError, TypeError) as exc:
            self.commands_rejected += 1
            return {"ok": False, "k": None, "kind": "invalid", "error": str(exc)}
        except Exception as exc:  # a bug in a handler: report, do not die
            self.commands_rejected += 1
            return {"ok": False, "k": None, "kind": "internal",
                    "error": f"unexpected {type(exc).__name__}: {exc}"}
        if name not in ("get_state", "get_gains"):
            self.commands_applied += 1
            self._event("command", name=name, args=_brief(kwargs))
        return {"ok": True, "k": self.k, "result": result}

    # gains and controller
    def _gains(self) -> dict:
        p = self.loop.params
        hp = p.highpass
        return {"P": p.P, "D": p.D, "K": p.K, "velocity_error_hz": hp.velocity_error_hz,
                "acceleration_hz": hp.acceleration_hz, "gauge_hz": hp.gauge_hz,
                "return_frequency_hz": p.return_frequency_hz,
                "allow_unstable": bool(p.allow_unstable), "warning": p.warning}

    def _get_gains(self) -> dict:
        return self._gains()

    def _set_gains(self, allow_unstable: bool | None = None, **changes) -> dict:
        """Any subset of GAIN_NAMES. P, D outside the validated box need ``allow_unstable``
        (it stays in effect for later changes of the other gains while P, D are unchanged);
        accepting them is an event and a warning in the state."""
        unknown = set(changes) - set(GAIN_NAMES)
        if unknown:
            raise ValueError(f"unknown gain(s) {sorted(unknown)}; allowed: {list(GAIN_NAMES)}")
        if allow_unstable is not None and not isinstance(allow_unstable, bool):
            raise ValueError(f"allow_unstable must be true or false, got {allow_unstable!r}")
        for name, v in changes.items():
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
        cur = self.loop.params
        hp_changes = {k: float(v) for k, v in changes.items() if k in _HIGHPASS_GAINS}
        top = {k: float(v) for k, v in changes.items() if k not in _HIGHPASS_GAINS}
        if allow_unstable is None:
            allow_unstable = cur.allow_unstable and not ({"P", "D"} & set(changes))
        params = dataclasses.replace(cur, highpass=dataclasses.replace(cur.highpass,
                                                                       **hp_changes),
                                     allow_unstable=allow_unstable, explore=False, **top)
        if params.within_box and params.allow_unstable:
            params = dataclasses.replace(params, allow_unstable=False)  # nothing to allow
        self.loop.set_parameters(params)  # validated (bounds) before anything changes
        if params.warning is not None:
            self._event("unstable_gains", P=params.P, D=params.D, message=params.warning)
        return self._gains()

    def _set_controller(self, enabled: bool, mode: str | None = None) -> dict:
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
        return {"enabled": self.loop.enabled, "mode": self.loop.mode}

    # motions
    def _start_trajectory(self, plan, queue: bool = False) -> dict:
        from server.planning import POSE_TOLERANCE_M, PlannedMotion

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
        motion_id = next(self._motion_ids)
        summary = dict(plan.summary(), id=motion_id)
        k_start = self._queue_end_k()
        for i, part in enumerate(plan.parts):
            ps = {"id": motion_id, "part": i, "parts": len(plan.parts),
                  "type": "approach" if (plan.approach and i == 0) else plan.kind,
                  "start": tuple(float(v) for v in part.commanded.start_point),
                  "end": tuple(float(v) for v in part.commanded.end_point),
                  "duration_s": part.duration, "shaper": part.shaper,
                  "start_k": None, "end_k": None, "motion": summary}
            self.queue.append((part, ps))
        queued = self.current is not None
        if not queued:
            self._commit_next()
        summary["start_k"] = k_start
        summary["end_k"] = k_start + plan.n_samples
        return {"trajectory": summary, "queued": queued, "start_k": k_start,
                "end_k": summary["end_k"]}

    def _queue_end_k(self) -> int:
        end = self.trajectory_end_k
        for part, _ in self.queue:
            end += part.n_samples
        return end

    def _stop(self, duration: float = STOP_DURATION_S) -> dict:
        if not isinstance(duration, (int, float)) or isinstance(duration, bool):
            raise TypeError(f"duration must be a number of seconds, got {duration!r}")
        from rig_emulator.closedloop import STOP_MAX_S, STOP_MIN_S

        if not (math.isfinite(duration) and STOP_MIN_S <= duration <= STOP_MAX_S):
            raise ValueError(f"stop duration must be in [{STOP_MIN_S:g}, {STOP_MAX_S:g}] s, "
                             f"got {duration!r}")
        dropped = len(self.queue)
        if self.current is None:
            self.queue.clear()
            return {"stopping": False, "end_k": self.k, "dropped": dropped,
                    "pose": list(self.commanded_pose)}
        plan = self.loop.plan_stop(float(duration))  # validated path; raises before changes
        self.queue.clear()
        was = self.current["summary"]
        end = tuple(float(v) for v in plan.commanded.end_point)
        summary = {"id": was["id"], "part": was["part"], "parts": was["parts"], "type": "stop",
                   "start": tuple(float(v) for v in plan.commanded.start_point), "end": end,
                   "duration_s": plan.duration, "shaper": "none", "start_k": None,
                   "end_k": None, "motion": was["motion"]}
        self._event("stop", stopped=_public(was), dropped=dropped)
        self.queue.append((plan, summary))
        self.current = None
        self._commit_next()
        return {"stopping": True, "end_k": self.current["end_k"], "dropped": dropped,
                "pose": list(end)}

    # estimator
    def _estimator_values(self) -> dict:
        p = self.loop.estimator.params
        return {"sigma_m": p.actuator.sigma_m, "q_position": p.dae.q_position,
                "q_velocity": p.dae.used_q_velocity if hasattr(p.dae, "used_q_velocity")
                else p.dae.q_velocity, "q_offset": p.dae.q_offset,
                "sigma_kappa": p.dae.sigma_kappa}

    def _set_estimator(self, **changes) -> dict:
        unknown = set(changes) - set(ESTIMATOR_BOUNDS)
        if unknown:
            raise ValueError(f"unknown estimator setting(s) {sorted(unknown)}; allowed: "
                             f"{list(ESTIMATOR_BOUNDS)}")
        for name, v in changes.items():
            lo, hi, unit = ESTIMATOR_BOUNDS[name]
            if (not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v)
                    or not lo <= v <= hi):
                raise ValueError(f"{name} must be a number in [{lo:g}, {hi:g}] {unit}, got "
                                 f"{v!r}")
        est = self.loop.estimator
        p = est.params
        act = {k: float(v) for k, v in changes.items() if k == "sigma_m"}
        dae = {k: float(v) for k, v in changes.items() if k != "sigma_m"}
        params = dataclasses.replace(p, actuator=dataclasses.replace(p.actuator, **act),
                                     dae=dataclasses.replace(p.dae, **dae))
        est.retune(params)
        return self._estimator_values()

    def _reset_estimator(self) -> dict:
        self.loop.estimator.reset(self._last_s_meas.copy())
        self._event("estimator_reset")
        return {"reset_k": self.k}

    def _clear_fault(self) -> dict:
        if self.halted:
            raise CommandError("the loop halted after an error; restart the server")
        was = self.fault
        self.fault = False
        if was:
            self._event("fault_cleared")
        return {"cleared": was}

    def _get_state(self) -> dict:
        est = self.loop.estimator
        names = ("steps", "newton_nonconverged", "gauge_gated", "gauge_missing",
                 "encoder_missing", "cholesky_repairs")
        return {"k": self.k, "t": self.k * self.T, "mode": self.mode,
                "trajectory": None if self.current is None else _public(self.current["summary"]),
                "queue": [_public(s) for _, s in self.queue],
                "commanded_pose": list(self.commanded_pose), "tail_pose": list(self.tail_pose),
                "controller": {"enabled": self.loop.enabled, "mode": self.loop.mode,
                               "flags_latched": self.flags_latched,
                               "allow_unstable": bool(self.loop.params.allow_unstable),
                               "warning": self.loop.params.warning},
                "gains": self._gains(),
                "estimator": {"tuning": self._estimator_values(),
                              "counters": {n: int(v) for n, v in zip(names, est.counts,
                                                                     strict=True)}},
                "fault": self.fault, "fault_samples": self.fault_samples,
                "saturated_samples": self.saturated_samples, "halted": self.halted,
                "error": self.error}


def _start_mode(mode) -> str:
    """A controller mode to start in (switched off), validated."""
    if mode not in CONTROLLER_MODES:
        raise ValueError(f"controller_mode must be one of {list(CONTROLLER_MODES)}, got "
                         f"{mode!r}")
    return mode


def _public(summary: dict) -> dict:
    """A part summary as JSON-able data (no nested motion's plan objects)."""
    out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in summary.items()
           if k != "motion"}
    if "motion" in summary:
        m = summary["motion"]
        out["motion"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in m.items()}
    return out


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


# ----------------------------------------------------------------------------- child side


@dataclass(frozen=True)
class LoopSettings:
    config: Any = None  # ClosedLoopConfig; None: the default
    seed: int = 0
    ee_start: tuple[float, float] = HOME_POSE
    speed: float = 1.0
    batch: int = BATCH
    period_s: float = PERIOD_S
    max_catchup: int = MAX_CATCHUP
    realtime: bool = True  # raise the loop's scheduling priority (see raise_priority)
    controller_mode: str | None = None  # start in this mode, switched off (None: the config's)

    def __post_init__(self) -> None:
        if self.controller_mode is not None:
            _start_mode(self.controller_mode)
        if not (isinstance(self.speed, (int, float)) and math.isfinite(self.speed)
                and 0.01 <= self.speed <= 100.0):
            raise ValueError(f"speed must be in [0.01, 100], got {self.speed!r}")
        if not (isinstance(self.batch, int) and 1 <= self.batch <= 4000):
            raise ValueError(f"batch must be an integer in [1, 4000], got {self.batch!r}")
        if not (math.isfinite(self.period_s) and self.period_s > 0):
            raise ValueError(f"period_s must be > 0, got {self.period_s!r}")
        if not (isinstance(self.max_catchup, int) and self.max_catchup >= 0):
            raise ValueError(f"max_catchup must be an integer >= 0, got {self.max_catchup!r}")


class _Pacer:
    def __init__(self, core: LoopCore, settings: LoopSettings, stats: SharedRecord,
                 cmd_q, reply_q, warmup_s: float):
        self.core, self.s, self.stats = core, settings, stats
        self.cmd_q, self.reply_q = cmd_q, reply_q
        self.period = settings.period_s / settings.speed
        self.overruns = 0
        self.slip_s = 0.0
        self.batches = 0
        self.rtf_last = math.nan
        self.rtf_min = math.nan
        self.warmup_s = warmup_s
        self.scheduling_code = 0  # index into SCHEDULING
        self.lateness = np.zeros(LATENESS_WINDOW)
        self.compute = np.zeros(LATENESS_WINDOW)
        self.n_window = 0
        self.parent = mp.parent_process()
        self._stat_cache = (math.nan,) * 5

    def publish(self, state: str, heartbeat: float) -> None:
        core, st = self.core, self.stats
        v, ix = st.local, st.index
        if self.batches % 10 == 0 or self.n_window < 10:  # percentiles every 100 ms
            m = min(self.n_window, LATENESS_WINDOW)
            if m:
                lat, comp = self.lateness[:m], self.compute[:m]
                p50, p99 = np.percentile(lat, (50.0, 99.0))
                self._stat_cache = (1e3 * p50, 1e3 * p99, 1e3 * float(lat.max()),
                                    1e6 * float(comp.mean()) / self.s.batch,
                                    1e6 * float(comp.max()) / self.s.batch)
        for name, val in (
                ("pid", os.getpid()), ("state", LOOP_STATES.index(state)),
                ("sample_index", core.k), ("t_sim", core.k * core.T), ("heartbeat", heartbeat),
                ("speed", self.s.speed), ("batches", self.batches), ("rtf_last", self.rtf_last),
                ("rtf_min", self.rtf_min), ("overruns", self.overruns), ("slip_s", self.slip_s),
                ("lateness_p50_ms", self._stat_cache[0]),
                ("lateness_p99_ms", self._stat_cache[1]),
                ("lateness_max_ms", self._stat_cache[2]),
                ("compute_us_per_sample", self._stat_cache[3]),
                ("compute_us_per_sample_max", self._stat_cache[4]),
                ("fault", core.fault), ("flags_latched", core.flags_latched),
                ("fault_samples", core.fault_samples),
                ("saturated_samples", core.saturated_samples), ("halted", core.halted),
                ("controller_enabled", core.loop.enabled),
                ("controller_mode_code", CONTROLLER_MODES.index(core.loop.mode)),
                ("trajectory_active", core.trajectory_active),
                ("commands_applied", core.commands_applied),
                ("commands_rejected", core.commands_rejected), ("warmup_s", self.warmup_s),
                ("scheduling_code", self.scheduling_code)):
            v[ix[name]] = float(val)
        st.publish()

    def handle_commands(self) -> bool:
        """Apply the queued commands (at most a few per boundary). True: shut down."""
        for _ in range(MAX_COMMANDS_PER_BOUNDARY):
            try:
                msg = self.cmd_q.get_nowait()
            except queue.Empty:
                return False
            except (EOFError, OSError):
                return True  # the parent's end is gone
            rid = msg.get("id") if isinstance(msg, dict) else None
            name = msg.get("name") if isinstance(msg, dict) else None
            if name == "shutdown":
                self.reply_q.put({"id": rid, "ok": True, "k": self.core.k, "result": None})
                return True
            reply = self.core.command(name, msg.get("kwargs") if isinstance(msg, dict) else None)
            reply["id"] = rid
            self.reply_q.put(reply)
        return False

    def run(self) -> None:
        period, n, T = self.period, self.s.batch, self.core.T
        max_late = self.s.max_catchup * period
        t_next = time.monotonic()
        win_t0, win_k0 = t_next, self.core.k
        while True:
            now = time.monotonic()
            late = now - t_next
            if late > max_late:  # too far behind: slip the schedule
                self.overruns += 1
                self.slip_s += late
                t_next = now
            i = self.n_window % LATENESS_WINDOW
            self.lateness[i] = max(late, 0.0)
            if self.handle_commands():
                break
            c0 = time.perf_counter()
            self.core.step(n)
            self.compute[i] = time.perf_counter() - c0
            if self.core.pending_events:
                self.reply_q.put({"id": None, "event": "log", "entries": self.core.take_events()})
            self.n_window += 1
            self.batches += 1
            t_next += period
            now = time.monotonic()
            if now - win_t0 >= 1.0:
                self.rtf_last = (self.core.k - win_k0) * T / (now - win_t0)
                self.rtf_min = (self.rtf_last if math.isnan(self.rtf_min)
                                else min(self.rtf_min, self.rtf_last))
                win_t0, win_k0 = now, self.core.k
                if self.parent is not None and not self.parent.is_alive():
                    break  # orphaned: nobody will read or stop us
            self.publish("running", now)
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)


SCHEDULING = ("normal", "nice", "fifo")  # scheduling_code
RT_PRIORITY = 10  # SCHED_FIFO priority of the loop (1..99; low: above every normal task)
NICE = -10


def raise_priority() -> str:
    """Put the loop above the web side, a browser and anything else on the machine: SCHED_FIFO
    where allowed (root, CAP_SYS_NICE or an rtprio limit; the loop sleeps ~80 % of each
    period and the kernel's RT throttling caps it anyway), else a lower nice value, else
    nothing. Returns which one it got."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
        return "fifo"
    except (AttributeError, PermissionError, OSError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, NICE)
        return "nice"
    except (AttributeError, PermissionError, OSError):
        return "normal"


def _child_main(settings: LoopSettings, ring_name: str, stats_name: str, cmd_q,
                reply_q) -> None:
    """Entry point of the loop process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the parent, which stops us
    stats = SharedRecord.attach(stats_name, STATS_FIELDS)
    ring = TelemetryRing.attach(ring_name)

    def state(name: str) -> None:
        stats.local[stats.index["state"]] = LOOP_STATES.index(name)
        stats.local[stats.index["pid"]] = os.getpid()
        stats.local[stats.index["heartbeat"]] = time.monotonic()
        stats.publish()

    try:
        state("starting")
        core = LoopCore(settings.config, settings.seed, settings.ee_start, ring.writer(),
                        settings.batch, controller_mode=settings.controller_mode)
        state("warming_up")
        t0 = time.perf_counter()
        core.step(settings.batch)  # compiles (or loads) the numba kernels; real rest samples
        warmup = time.perf_counter() - t0
        if core.halted:
            raise RuntimeError(f"warm-up step failed:\n{core.error}")
        gc.collect()
        gc.freeze()  # the imported world is permanent: keeps later collections short
        pacer = _Pacer(core, settings, stats, cmd_q, reply_q, warmup)
        pacer.scheduling_code = SCHEDULING.index(raise_priority() if settings.realtime
                                                 else "normal")
        pacer.publish("running", time.monotonic())
        reply_q.put({"id": None, "event": "ready", "pid": os.getpid(), "warmup_s": warmup,
                     "sample_index": core.k, "commands": list(core.commands)})
        pacer.run()
        pacer.publish("stopped", time.monotonic())
    except BaseException:
        stats.local[stats.index["state"]] = LOOP_STATES.index("error")
        stats.publish()
        reply_q.put({"id": None, "event": "error", "error": traceback.format_exc()})
    finally:
        reply_q.close()
        reply_q.join_thread()  # flush the replies before exiting
        ring.close()
        stats.close()


# ----------------------------------------------------------------------------- parent side


class LoopClient:
    """The parent's handle on a running loop: commands, statistics, telemetry readers.
    Thread-safe (replies are routed by request id by one background thread)."""

    def __init__(self, cmd_q, reply_q, stats_name: str, ring_name: str, is_alive):
        self._cmd_q, self._reply_q = cmd_q, reply_q
        self._stats = SharedRecord.attach(stats_name, STATS_FIELDS)
        self.ring = TelemetryRing.attach(ring_name)
        self._is_alive = is_alive
        self._ids = itertools.count(1)
        self._cond = threading.Condition()
        self._replies: dict[int, dict] = {}
        self._waiting: set[int] = set()
        self.events: list[dict] = []  # unsolicited messages (e.g. an error report)
        self._log: collections.deque = collections.deque(maxlen=EVENT_HISTORY)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._dispatch, name="loop-replies", daemon=True)
        self._thread.start()

    def _dispatch(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._reply_q.get(timeout=0.1)
            except queue.Empty:
                continue
            except (EOFError, OSError, ValueError):
                return
            with self._cond:
                rid = msg.get("id")
                if rid in self._waiting:
                    self._replies[rid] = msg
                    self._cond.notify_all()
                elif rid is None and msg.get("event") == "log":
                    self._log.extend(msg.get("entries", ()))
                    self._cond.notify_all()
                elif rid is None:
                    self.events.append(msg)
                # else: the caller timed out; drop the late reply

    def command(self, name: str, timeout: float = 5.0, **kwargs) -> dict:
        """Send one command and wait for its reply: {"ok", "k", "result" | "error", "id"}.
        Raises TimeoutError without a reply in ``timeout`` s, RuntimeError if the loop
        process is not running."""
        if not self._is_alive():
            raise RuntimeError("the loop process is not running")
        rid = next(self._ids)
        with self._cond:
            self._waiting.add(rid)
        try:
            self._cmd_q.put({"id": rid, "name": name, "kwargs": kwargs})
            deadline = time.monotonic() + timeout
            with self._cond:
                while rid not in self._replies:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise TimeoutError(f"no reply to {name!r} within {timeout:g} s")
                    self._cond.wait(min(left, 0.2))
                    if rid not in self._replies and not self._is_alive():
                        raise RuntimeError(f"the loop process ended before replying to "
                                           f"{name!r}")
                return self._replies.pop(rid)
        finally:
            with self._cond:
                self._waiting.discard(rid)
                self._replies.pop(rid, None)

    def events_since(self, seq: int) -> tuple[list[dict], int]:
        """Events the loop logged with ``seq`` >= the given one (each ``{"seq", "k", "type",
        ...}``; the newest :data:`EVENT_HISTORY` are kept) and the next seq to ask for."""
        with self._cond:
            out = [e for e in self._log if e["seq"] >= seq]
            nxt = self._log[-1]["seq"] + 1 if self._log else seq
        return out, max(nxt, seq)

    def stats(self) -> dict:
        """A consistent snapshot of the loop statistics (see :data:`STATS_FIELDS`; ``state``
        as a name, counters as ints, ``heartbeat_age_s`` against this process's monotonic
        clock)."""
        raw = self._stats.snapshot()
        out: dict[str, Any] = {}
        for k, v in raw.items():
            if k == "state":
                out[k] = LOOP_STATES[int(v)] if math.isfinite(v) else "starting"
            elif k in _INT_STATS:
                out[k] = int(v) if math.isfinite(v) else 0
            elif k in _BOOL_STATS:
                out[k] = bool(v) if math.isfinite(v) else False
            else:
                out[k] = v
        hb = raw["heartbeat"]
        out["heartbeat_age_s"] = time.monotonic() - hb if math.isfinite(hb) else math.inf
        if math.isfinite(raw["controller_mode_code"]):
            out["controller_mode"] = CONTROLLER_MODES[int(raw["controller_mode_code"])]
        code = raw.get("scheduling_code", math.nan)
        out["scheduling"] = SCHEDULING[int(code)] if math.isfinite(code) else "normal"
        return out

    def reader(self, start: str | int = "now", max_lag_s: float = 1.0) -> RingReader:
        """A telemetry reader with its own cursor (see :class:`server.telemetry.RingReader`)."""
        return RingReader(self.ring, start=start, max_lag_s=max_lag_s)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.ring.close()
        self._stats.close()


class LoopProcess:
    """Owner of the loop process and its shared memory.

    ``start()`` creates the ring and the statistics record, spawns the child, waits until it
    has compiled its kernels (the first run on a fresh numba cache takes a minute or two) and
    returns a :class:`LoopClient`; ``stop()`` asks the child to finish (a kill after
    ``timeout``) and removes the shared memory."""

    def __init__(self, config=None, *, seed: int = 0,
                 ee_start: tuple[float, float] = HOME_POSE, speed: float = 1.0,
                 batch: int = BATCH, period_s: float = PERIOD_S,
                 max_catchup: int = MAX_CATCHUP, ring_seconds: float = 30.0,
                 start_method: str = START_METHOD, realtime: bool = True,
                 controller_mode: str | None = None):
        self.settings = LoopSettings(config, seed, tuple(ee_start), float(speed), batch,
                                     period_s, max_catchup, bool(realtime),
                                     controller_mode=controller_mode)
        if not (math.isfinite(ring_seconds) and ring_seconds >= 2.0):
            raise ValueError(f"ring_seconds must be >= 2, got {ring_seconds!r}")
        if start_method not in ("spawn", "forkserver"):
            raise ValueError("start_method must be 'spawn' or 'forkserver' (fork is unsafe "
                             "with threads and numba)")
        self.ring_capacity = int(math.ceil(ring_seconds * SAMPLE_RATE_HZ))
        self._ctx = mp.get_context(start_method)
        self._proc = None
        self._ring: TelemetryRing | None = None
        self._stats: SharedRecord | None = None
        self._client: LoopClient | None = None
        self.ready_info: dict | None = None

    @property
    def client(self) -> LoopClient:
        if self._client is None:
            raise RuntimeError("the loop process is not started")
        return self._client

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def exitcode(self) -> int | None:
        return None if self._proc is None else self._proc.exitcode

    def is_alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def start(self, timeout: float = 600.0) -> LoopClient:
        if self._proc is not None:
            raise RuntimeError("already started")
        self._ring = TelemetryRing.create(self.ring_capacity)
        self._stats = SharedRecord.create(STATS_FIELDS)
        self._cmd_q = self._ctx.Queue()
        self._reply_q = self._ctx.Queue()
        self._proc = self._ctx.Process(
            target=_child_main, name="flexrig-loop", daemon=True,
            args=(self.settings, self._ring.name, self._stats.name, self._cmd_q,
                  self._reply_q))
        try:
            self._proc.start()
            deadline = time.monotonic() + timeout
            while True:
                try:
                    msg = self._reply_q.get(timeout=0.2)
                except queue.Empty:
                    if not self._proc.is_alive():
                        raise RuntimeError(f"the loop process exited during start-up (code "
                                           f"{self._proc.exitcode})") from None
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"the loop process was not ready within "
                                           f"{timeout:g} s") from None
                    continue
                if msg.get("event") == "ready":
                    self.ready_info = msg
                    break
                if msg.get("event") == "error":
                    raise RuntimeError(f"the loop process failed to start:\n{msg['error']}")
        except BaseException:
            self.stop(timeout=2.0)
            raise
        self._client = LoopClient(self._cmd_q, self._reply_q, self._stats.name,
                                  self._ring.name, self.is_alive)
        atexit.register(self.stop)  # before multiprocessing's own exit hook kills daemons
        return self._client

    def stop(self, timeout: float = 10.0) -> int | None:
        """Stop the loop (clean shutdown command, then terminate/kill if needed), release the
        shared memory. Returns the exit code (0: clean). Idempotent."""
        atexit.unregister(self.stop)
        proc = self._proc
        if proc is not None and proc.is_alive():
            try:
                self._cmd_q.put({"id": None, "name": "shutdown", "kwargs": {}})
            except (OSError, ValueError):
                pass
            proc.join(timeout)
            if proc.is_alive():
                proc.terminate()
                proc.join(2.0)
            if proc.is_alive():
                proc.kill()
                proc.join(2.0)
        if self._client is not None:
            self._client.close()
            self._client = None
        for q in (getattr(self, "_cmd_q", None), getattr(self, "_reply_q", None)):
            if q is not None:
                q.cancel_join_thread()  # the child is gone: do not block on unread data
                q.close()
        self._cmd_q = self._reply_q = None
        for shm in (self._ring, self._stats):
            if shm is not None:
                shm.close()
                shm.unlink()
        self._ring = self._stats = None
        return None if proc is None else proc.exitcode

    def __enter__(self) -> LoopClient:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
