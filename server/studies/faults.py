"""What became of each injected fault in a closed-loop run (pure computation).

Per injection (:func:`fault_outcomes`):

- ``detected`` / ``detection_delay_s``: the first detection that answers the fault, on its
  target, from its start to 0.5 s after its end (:data:`ANSWER`): the stuck-gauge detector
  for ``gauge-stuck``, the offset-jump detector for ``gauge-offset`` (a step the offset state
  absorbs without one is not detected, and needs not be), a gated reading for
  ``gauge-burst``, the missing reading itself for ``gauge-nan``, the encoder gate for
  ``encoder-glitch``, the frozen-encoder detector for ``encoder-frozen``, the drive-following
  detector for ``drive-clamp``;
- ``peak_ee_est_error_mm``: the largest end-effector estimate error from the fault's start to
  0.5 s after its end (:data:`AFTER_S`);
- ``recovery_s``: from the fault's end (its start for a fault lasting to the end of the run)
  to the first time after which the estimate error stays under 0.5 mm to the run's end (0 if
  it never left the bound after the fault's end; None if it is over it at the end).
"""

from __future__ import annotations

import math

import numpy as np

from estimator_core.estimation.fault_detection import DETECTORS, FF_GAUGE_GATED, FF_LATCHED
from rig_emulator.loop.closedloop import CONVERGED_M
from rig_emulator.plant.faults import FaultSpec

AFTER_S = 0.5  # s after a fault's end that still count as its effect
# the detector answering each kind (None: see the module docstring)
ANSWER = {"gauge-stuck": "gauge_stuck", "gauge-offset": "gauge_offset_jump",
          "gauge-burst": None, "gauge-nan": None, "encoder-glitch": "encoder_glitch",
          "encoder-frozen": "encoder_frozen", "drive-clamp": "drive_following"}


def fault_outcomes(run) -> list[dict]:
    """One dict per injected fault of ``run`` (a ClosedLoopRun): the fault's fields, its first
    sample and what the estimator made of it (module docstring)."""
    T = run.config.emulator.rig.T
    t = run.t
    err = np.linalg.norm(run.ee_est - run.ee_true, axis=1)
    out = []
    for spec in run.config.emulator.faults:
        k0, k1 = spec.samples(T)
        k_end = min(k1, t.size)  # one past the last affected sample
        out.append({**spec.as_dict(), "sample": k0, **_detection(run, spec, k0, k_end, T),
                    **_effect(t, err, k0, k_end, math.isinf(spec.duration), T)})
    return out


def _detection(run, spec: FaultSpec, k0: int, k_end: int, T: float) -> dict:
    last = k_end + int(round(AFTER_S / T))
    target = spec.target_index
    first = None
    if spec.kind == "gauge-nan":
        bad = ~np.isfinite(run.open_run.kappa_meas[k0:last, target]) if k0 < \
            run.open_run.kappa_meas.shape[0] else np.zeros(0, dtype=bool)
        first = k0 + int(np.argmax(bad)) if bad.any() else None
    elif spec.kind == "gauge-burst":
        gated = (run.estimator_flags[k0:last] >> (FF_GAUGE_GATED + target)) & 1
        first = k0 + int(np.argmax(gated)) if gated.any() else None
    else:
        det = ANSWER[spec.kind]
        for sample, name, tgt, value in run.events:
            if name == det and tgt == target and k0 <= sample < last and value != 0.0:
                first = sample
                break
    if first is None:
        return {"detected": False, "detection_delay_s": None}
    return {"detected": True, "detection_delay_s": (first - k0) * T}


def _effect(t: np.ndarray, err: np.ndarray, k0: int, k_end: int, persistent: bool,
            T: float) -> dict:
    if k0 >= t.size:
        return {"peak_ee_est_error_mm": None, "recovery_s": None}
    last = min(t.size, k_end + int(round(AFTER_S / T)))
    peak = float(np.max(err[k0:last])) if last > k0 else float(err[k0])
    k_from = k0 if persistent else min(k_end, t.size - 1)
    above = np.nonzero(~(err[k_from:] < CONVERGED_M))[0]
    if above.size == 0:
        recovery = 0.0
    elif k_from + above[-1] == t.size - 1:
        recovery = None
    else:
        recovery = float((above[-1] + 1) * T)
    return {"peak_ee_est_error_mm": 1e3 * peak, "recovery_s": recovery}


def detection_counts(counters: dict) -> dict:
    """``fault_detections``: the count per detector from the estimator's counters."""
    return {name: int(counters.get(name, 0)) for name in DETECTORS}


def curvature_bias_recovery(run, nominal, gauge: int, t_from: float, sigma: float,
                            window_s: float = 0.1, bound: float = 0.2) -> float | None:
    """After a gauge offset step at ``t_from``: the time [s] until the estimated curvature's
    bias at ``gauge`` that the step causes stays under ``bound`` sigma (sigma in 1/m). The bias
    is the moving average over ``window_s`` of the faulty run's estimated curvature minus the
    fault-free run's (``nominal``: same seed, same everything else), so it is the step's
    effect alone. None if it is over the bound at the end."""
    T = run.config.emulator.rig.T
    n = int(round(window_s / T))
    d = run.kappa_est[:, gauge] - nominal.kappa_est[:, gauge]
    k0 = int(math.ceil(t_from / T - 1e-9))
    d = d[k0:]
    if d.size < n:
        return None
    avg = np.convolve(d, np.ones(n) / n, mode="valid")
    above = np.nonzero(~(np.abs(avg) < bound * sigma))[0]
    if above.size == 0:
        return 0.0
    if above[-1] == avg.size - 1:
        return None
    return float((above[-1] + 1) * T)


# ----------------------------------------------------------------------------- the studies

SIGMA_KAPPA = 1e-3  # 1/m, the unit of the gauge amplitudes (rig_emulator.plant.faults)
TABLE_HOLD_S = 5.0  # settle hold of the fault table's runs
TABLE_MODES = ("off", "paper+damping")
# the fault table: name -> --fault, each on the default line (motion 1.0-1.5 s), mid-motion;
# drive 1 passes 0.02 m at ~1.29 s, so the clamp stops it there for the rest of the motion
FAULT_TABLE = {
    "gauge-nan": "gauge-nan:gauge2:1.2:0.2",
    "gauge-stuck": "gauge-stuck:gauge2:1.2:0.2",
    "gauge-offset-2": "gauge-offset:gauge2:1.2:inf:2",
    "gauge-offset-20": "gauge-offset:gauge2:1.2:inf:20",
    "gauge-burst": "gauge-burst:gauge2:1.2:0.005:30",
    "encoder-glitch": "encoder-glitch:drive1:1.2:0:1e-3",
    "encoder-frozen": "encoder-frozen:drive1:1.2:0.02",
    "drive-clamp": "drive-clamp:drive1:1.2:0.3:0.02",
}
# whether a detector must answer the case (a 2 sigma_kappa step is absorbed without one)
TABLE_DETECTED = {name: name != "gauge-offset-2" for name in FAULT_TABLE}
# the controller latch applies where the drive cannot follow (drive following)
TABLE_LATCH = {name: name == "drive-clamp" for name in FAULT_TABLE}
FALSE_ALARM_HOLD_S = 20.0
FALSE_ALARM_MISMATCH = {"ei_scale": 1.03, "ee_mass_scale": 1.10}
WRONG_START = (5e-3, 1e-3)  # m: --estimator-start-error 5,1
RESET_AT = {"line": 1.25, "circle": 2.0}  # s: mid-motion estimator resets


def trajectories() -> dict:
    """The default line, circle and p2p (the CLI's defaults)."""
    from estimator_core.motion.trajectories import (
        CircleTrajectory,
        PointToPointTrajectory,
        default_line,
    )

    return {"line": default_line(),
            "circle": CircleTrajectory(center=(0.40, 0.75), radius=0.05, duration=2.0),
            "p2p": PointToPointTrajectory(waypoints=((0.40, 0.80), (0.50, 0.75), (0.45, 0.70)),
                                          duration=1.5)}


def _config(mode: str, faults=(), mismatch: dict | None = None, start_error=(0.0, 0.0),
            truth: str = "linear", estimator=None):
    from dataclasses import replace

    from estimator_core.control.controller import ControllerParameters
    from estimator_core.estimation.estimator import EstimatorParameters
    from rig_emulator.loop.closedloop import ClosedLoopConfig
    from rig_emulator.plant.emulator import EmulatorConfig

    emu = replace(EmulatorConfig(truth=truth, faults=tuple(faults)), **(mismatch or {}))
    return ClosedLoopConfig(emulator=emu, estimator=estimator or EstimatorParameters(),
                            controller=ControllerParameters.for_mode(mode), mode=mode,
                            start_error=start_error)


def run_case(trajectory, mode: str, seed: int, hold: float, **config):
    """One closed-loop run (``config``: see :func:`_config`) with the controller switched on
    from the start (``mode`` != off), as ``flexrig simulate`` runs it."""
    from rig_emulator.loop.closedloop import simulate_closed_loop

    return simulate_closed_loop(trajectory, _config(mode, **config),
                                np.random.default_rng(seed), extra_hold=hold)


def table_row(name: str, mode: str, seed: int = 0) -> dict:
    """The fault table's row of ``name`` (FAULT_TABLE) in ``mode`` on seed ``seed``: the
    outcome (:func:`fault_outcomes`), the divergences, the latch; for the offset steps the
    curvature bias's recovery to 0.2 sigma_kappa against the fault-free run."""
    from rig_emulator.plant.faults import parse_fault

    line = trajectories()["line"]
    spec = parse_fault(FAULT_TABLE[name])
    run = run_case(line, mode, seed, TABLE_HOLD_S, faults=(spec,))
    out = fault_outcomes(run)[0]
    c = run.estimator_counters
    out.update(divergences=int(c["divergence"]),
               latched=bool(np.any(run.estimator_flags >> FF_LATCHED & 1)),
               detections=detection_counts(c))
    if spec.kind == "gauge-offset":
        nominal = run_case(line, mode, seed, TABLE_HOLD_S)
        out["bias_recovery_s"] = curvature_bias_recovery(run, nominal, spec.target_index,
                                                         spec.t0, SIGMA_KAPPA)
    return out


def false_alarms(run) -> int:
    """Detections plus re-initialisations of a fault-free run (every detector counts)."""
    return int(sum(detection_counts(run.estimator_counters).values()))


def reset_mid_motion(trajectory, mode: str, seed: int, t_reset: float,
                     hold: float = 3.0) -> dict:
    """The service's estimator reset in motion: the closed loop run to ``t_reset``, the DAE
    filter re-initialised from the actuator filters (``Estimator.reinitialise``, as
    ``POST /api/estimator/reset`` does), then on to the end: the time from the reset until
    the end-effector estimate error stays under 0.5 mm, and its peak over the 0.5 s after."""
    from rig_emulator.loop.closedloop import ClosedLoop

    cfg = _config(mode)
    loop = ClosedLoop(cfg, np.random.default_rng(seed), tuple(trajectory.start_point))
    loop.start(trajectory)
    T = loop.rig.T
    n_total = int(round((trajectory.total_duration + hold) / T))
    kr = int(round(t_reset / T))
    e, s, *_ = loop.advance(kr)
    before = np.linalg.norm(s.ee - e.ee, axis=1)
    loop.estimator.reinitialise()
    e, s, *_ = loop.advance(n_total - kr)
    after = np.linalg.norm(s.ee - e.ee, axis=1)
    above = np.nonzero(~(after < CONVERGED_M))[0]
    if above.size == 0:
        conv = 0.0
    elif above[-1] == after.size - 1:
        conv = None
    else:
        conv = float((above[-1] + 1) * T)
    return {"convergence_s": conv, "peak_mm": 1e3 * float(np.max(after[:int(0.5 / T)])),
            "before_max_mm": 1e3 * float(np.max(before)),
            "latched": bool(loop.estimator.fault_latched)}
