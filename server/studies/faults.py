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

from estimator_core.estimation.fault_detection import DETECTORS, FF_GAUGE_GATED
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
