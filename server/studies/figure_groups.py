"""The measurements behind ``flexrig figures`` (pure computation: nothing here formats text or
touches a file). See :mod:`server.studies.figures` for the command, the file and the comparison.

One function per group (:data:`GROUPS`: ``_group_<name>``) runs the measurements through the
project's public functions (``modal_basis``/``drives_locked_modes``, ``simulate_open_loop``/
``estimate_run``, ``compare_models``, ``simulate_closed_loop``, ``stability_map``,
``FilterpyEstimator``, ``run_benchmarks``) and records each figure in a :class:`Recorder` with
its value, unit, tolerance and the command (and seed) that produced it. The smaller functions
(``model_modes``, ``estimator_metrics`` + ``record_estimator_seed``, ``controller_metrics`` +
``record_controller_seed``, ``stability_result`` + ``record_stability_row``,
``filterpy_difference``) are what the one-seed tests (``tests/test_figures.py``) call, so that a
test computes a figure exactly as the group does.

Tolerance kinds (:func:`within`, shared by ``flexrig figures --check`` and the tests):

* ``relative``: |new - pinned| <= max(rel |pinned|, abs). Accuracy figures (estimator, Fig. 3,
  open loop) and controller figures at 10 %, consistency figures (NEES, decay ratios, counts) at
  15 %, model figures (eigenvalues, static response) at 0.1 % -- deterministic linear algebra,
  where 0.1 % already is a changed model. ``abs`` is the floor for tiny figures (2 µm for
  end-effector errors, twice the encoder resolution; 1e-5 1/m = 1 % of sigma_kappa for
  curvatures).
* ``band``: threshold-crossing figures (settling times), the same formula with rel = 15 % and
  abs = 0.2 s; the reasons are at :data:`SETTLING_BAND`.
* ``magnitude``: round-off-level figures (energy drift, closure residuals, filterpy vs compiled
  difference): |new| <= max(factor |pinned|, abs). A regression of the integrator or of the
  closure moves them by orders of magnitude; round-off does not.
* ``exact``: booleans and counts that must not move (stable / unstable, Newton failures).
* ``timing``: reported beside the pinned value, never compared (machine load).
* ``reported``: values of runs that saturate or diverge; recorded, not compared.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

SEEDS = tuple(range(10))

# ----------------------------------------------------------------------------- tolerances


def rel(r: float, floor: float) -> dict:
    return {"kind": "relative", "rel": r, "abs": floor}


def magnitude(factor: float, floor: float) -> dict:
    return {"kind": "magnitude", "factor": factor, "abs": floor}


EXACT = {"kind": "exact"}
TIMING = {"kind": "timing"}
REPORTED = {"kind": "reported"}
MODEL = rel(1e-3, 1e-9)  # eigenvalues and static responses: deterministic linear algebra
MM = rel(0.10, 0.002)  # end-effector errors [mm]; floor 2 µm (twice the encoder resolution)
CTRL_MM = rel(0.10, 0.005)  # controller tracking / residual / correction [mm]
CTRL_ACC = rel(0.10, 0.05)  # correction accelerations [m/s^2]
KAPPA = rel(0.10, 1e-5)  # curvatures [1/m]; floor 1 % of sigma_kappa
BIAS = rel(0.15, 2e-5)  # mean curvature errors (near zero, either sign)
CONSISTENCY = rel(0.15, 0.05)  # NEES, decay and growth ratios
COUNT = rel(0.15, 2.0)  # gated outliers, saturated samples
ROUNDOFF = magnitude(10.0, 1e-12)
# Settling time = the last time the error norm leaves the 1 mm band. Two things move it when
# the response changes a little: (1) the error oscillates at the first mode (2.49 Hz), so its
# norm peaks every half period T_1/2 = 0.2 s and the last crossing can jump to the neighbouring
# peak when a peak's height passes 1 mm -- hence the 0.2 s floor; (2) on the decaying envelope
# A e^{-sigma t}, t_s = ln(A / 1 mm) / sigma moves in proportion to the decay rate sigma, i.e.
# to the damping the loop adds -- hence 15 %, which catches a 15 % loss of damping (the
# amplitudes themselves are pinned at 10 % by the residual and tracking figures). 'never
# settles' (None) must stay None.
SETTLING_BAND = {"kind": "band", "rel": 0.15, "abs": 0.2}


def within(tol: dict, pinned: Any, value: Any) -> bool:
    """Does ``value`` agree with the ``pinned`` one under the tolerance ``tol``?"""
    kind = tol["kind"]
    if kind in ("timing", "reported"):
        return True
    if pinned is None or value is None:
        return pinned is None and value is None
    if kind == "exact" or isinstance(pinned, (bool, str)) or isinstance(value, (bool, str)):
        return pinned == value
    pinned, value = float(pinned), float(value)
    if not math.isfinite(value):
        return False
    if kind in ("relative", "band"):
        return abs(value - pinned) <= max(tol["rel"] * abs(pinned), tol["abs"])
    if kind == "magnitude":
        return abs(value) <= max(tol["factor"] * abs(pinned), tol["abs"])
    raise ValueError(f"unknown tolerance kind {kind!r}")


def tolerance_text(tol: dict) -> str:
    kind = tol["kind"]
    if kind in ("relative", "band"):
        return f"{kind} ±{100 * tol['rel']:g} % (≥ {tol['abs']:g})"
    if kind == "magnitude":
        return f"≤ {tol['factor']:g}× (or {tol['abs']:g})"
    return kind


# ----------------------------------------------------------------------------- recording


def _plain(value: Any) -> Any:
    """A JSON value: numpy scalars to Python, non-finite floats to None."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    value = float(value)
    return value if math.isfinite(value) else None


class Recorder:
    """The figures of one group: ``add(key, value, unit, tolerance, command, seed)``."""

    def __init__(self, group: str, progress: Callable[[str], None] | None = None):
        self.group = group
        self.figures: dict[str, dict] = {}
        self._progress = progress

    def add(self, key: str, value: Any, unit: str, tol: dict, command: str,
            seed: int | list | None = None) -> None:
        name = f"{self.group}.{key}"
        if name in self.figures:
            raise KeyError(f"figure {name} recorded twice")
        self.figures[name] = {"value": _plain(value), "unit": unit, "tolerance": tol,
                              "command": command, "seed": seed}

    def note(self, text: str) -> None:
        if self._progress is not None:
            self._progress(f"{self.group}: {text}")


class HookPending(RuntimeError):
    """A group whose computation is still to be written (see :func:`_group_at_rest`)."""


# ----------------------------------------------------------------------------- model


def model_modes(out: Recorder) -> None:
    """The linear figures: modes, damping, the G_c constants, the static C_kappa check (the
    cheap part of the model group, also the one-seed test's)."""
    from estimator_core.model.analysis import drives_locked_modes, rest_state, static_tip_load
    from estimator_core.model.modes import modal_basis
    from estimator_core.params import RigParameters

    rig = RigParameters()
    cmd = "flexrig modes --json"
    pinned6 = modal_basis(rig, "pinned", 6)
    modes = drives_locked_modes(pinned6)
    for i, f in enumerate(modes.frequencies_hz, 1):
        out.add(f"pinned6.f{i}_hz", f, "Hz", MODEL, cmd)
    for i, z in enumerate(modes.damping_ratios, 1):
        out.add(f"pinned6.zeta{i}", z, "", MODEL, cmd)
    w1 = 2 * np.pi * modes.frequencies_hz[0]
    out.add("omega1_squared", w1**2, "s^-2", MODEL, cmd)
    out.add("two_zeta1_omega1", 2 * modes.damping_ratios[0] * w1, "s^-1", MODEL, cmd)
    clamped = drives_locked_modes(modal_basis(rig, "clamped", 10)).frequencies_hz
    for i, f in enumerate(clamped[:4], 1):
        out.add(f"clamped10.f{i}_hz", f, "Hz", MODEL,
                "flexrig modes --json --family clamped --n-modes 10")
    q, _ = rest_state(pinned6)
    e2 = np.array([-np.sin(q[0]), np.cos(q[0])])
    _, kappa = static_tip_load(pinned6, 1.0 * e2)
    for g, k in enumerate(kappa, 1):
        out.add(f"static_kappa_gauge{g}", k, "1/m", MODEL, "flexrig figures --only model")


def _group_model(out: Recorder) -> None:
    from estimator_core.model import dynamics as model
    from estimator_core.model.analysis import drives_locked_modes
    from estimator_core.motion.trajectories import default_line
    from estimator_core.params import RigParameters
    from rig_emulator.loop.openloop import simulate_open_loop
    from rig_emulator.plant.emulator import EmulatorConfig, RigEmulator, rest_command
    from rig_emulator.plant.sensors import SensorParameters

    model_modes(out)
    out.note("modes done; energy with drives locked")
    undamped = RigParameters(zeta_1=0.0)
    clean = SensorParameters.clean()
    residuals = []
    for family, n in (("pinned", 6), ("clamped", 4)):
        cfg = EmulatorConfig(rig=undamped, n_modes=n, family=family, drives="ideal",
                             sensors=clean, substeps=16)
        emu = RigEmulator(cfg, np.random.default_rng(0))
        x0 = emu.truth()
        locked = drives_locked_modes(emu.basis)
        w = 2 * np.pi * locked.frequencies_hz
        emu.reset_state(x0.q + locked.shapes @ (0.05 / w), np.zeros(n + 2), x0.s, np.zeros(2))
        E0 = emu.truth().energy
        steps = int(round(10.0 / cfg.rig.T))
        _, truth = emu.run(np.repeat(rest_command(x0.s)[None], steps, axis=0))
        E = np.array([model.mechanical_energy(truth.q[k], truth.qd[k], truth.s[k],
                                              truth.sd[k], emu.c)
                      for k in range(0, truth.t.size, 400)])
        out.add(f"energy_drift.{family}{n}", np.max(np.abs(E - E0)) / E0, "",
                magnitude(10.0, 1e-12), "flexrig figures --only model")
        residuals.append(float(np.max(truth.residual)))

    out.note("energy against the work of the drives")
    cfg = EmulatorConfig(rig=undamped, drives="ideal", sensors=clean)
    run = simulate_open_loop(default_line(), cfg, np.random.default_rng(0))
    emu = RigEmulator(cfg, np.random.default_rng(0))
    E = np.array([model.mechanical_energy(run.q[k], run.qd[k], run.s[k], run.sd[k], emu.c)
                  for k in range(run.t.size)])
    E_max = float(np.max(np.abs(E)))
    out.add("energy_work_error_rel", np.max(np.abs(E - E[0] - run.work)) / E_max, "E_max",
            magnitude(10.0, 1e-10), "flexrig figures --only model")
    out.add("energy_max_j", E_max, "J", MODEL, "flexrig figures --only model")
    residuals.append(float(np.max(run.residual)))
    for family, n, drives in (("pinned", 6, "servo"), ("clamped", 4, "servo"),
                              ("pinned", 1, "ideal")):
        r = simulate_open_loop(default_line(), EmulatorConfig(n_modes=n, family=family,
                                                              drives=drives),
                               np.random.default_rng(1))
        residuals.append(float(np.max(r.residual)))
    out.add("constraint_residual_max", max(residuals), "", ROUNDOFF,
            "flexrig figures --only model")

    out.note("free vibration")
    f, zeta, f1 = free_vibration_fit()
    out.add("free_vibration_f_hz", f, "Hz", rel(1e-4, 1e-9), "flexrig figures --only model")
    out.add("free_vibration_f_rel_error", f / f1 - 1, "", rel(0.0, 5e-5),
            "flexrig figures --only model")
    out.add("free_vibration_zeta", zeta, "", rel(0.01, 1e-6), "flexrig figures --only model")


def free_vibration_fit(duration_s: float = 40.0) -> tuple[float, float, float]:
    """Free vibration of the emulated rig (ideal drives, clean sensors, drives held at home)
    from q_e1 = 0.01: the frequency [Hz] and damping ratio of a damped sinusoid fitted to the
    middle gauge's curvature (started at the FFT peak, the first second skipped while the
    higher modes decay), and the first drives-locked eigenfrequency [Hz] it should match."""
    from scipy.optimize import curve_fit

    from estimator_core.model.analysis import drives_locked_modes
    from rig_emulator.plant.emulator import EmulatorConfig, RigEmulator, rest_command
    from rig_emulator.plant.sensors import SensorParameters

    cfg = EmulatorConfig(drives="ideal", sensors=SensorParameters.clean())
    emu = RigEmulator(cfg, np.random.default_rng(0))
    x0 = emu.truth()
    q0 = x0.q.copy()
    q0[2] = 0.01
    emu.reset_state(q0, np.zeros_like(q0), x0.s, np.zeros(2))
    _, truth = emu.run(np.repeat(rest_command(x0.s)[None], int(round(duration_s / cfg.rig.T)),
                                 axis=0))
    sl = slice(int(round(1.0 / cfg.rig.T)), None, 8)  # skip 1 s: the higher modes decay
    t, y = truth.t[sl], truth.kappa[sl, 1]
    f1 = float(drives_locked_modes(emu.basis).frequencies_hz[0])

    def damped(t, a, zeta_w, f, phi, off):
        return a * np.exp(-zeta_w * t) * np.cos(2 * np.pi * f * t + phi) + off

    spec = np.abs(np.fft.rfft((y - y.mean()) * np.hanning(y.size)))
    f_fft = np.fft.rfftfreq(y.size, t[1] - t[0])[np.argmax(spec)]
    p, _ = curve_fit(damped, t, y, p0=[np.ptp(y) / 2, 0.1, f_fft, 0.0, 0.0])
    return float(p[2]), float(p[1] / (2 * np.pi * p[2])), f1


# ----------------------------------------------------------------------------- Fig. 3


def _group_fig3(out: Recorder) -> None:
    from estimator_core.model.analysis import ee_jacobian, locked_matrices, rest_state
    from estimator_core.model.modes import modal_basis
    from estimator_core.motion.trajectories import default_line
    from estimator_core.params import RigParameters
    from rig_emulator.loop.openloop import compare_models

    cmd = "flexrig compare-models --json"
    r = compare_models(default_line())
    out.add("ee_deviation_rms_mm", r["ee_deviation_rms_mm"], "mm", rel(0.10, 1e-4), cmd)
    out.add("ee_deviation_max_mm", r["ee_deviation_max_mm"], "mm", rel(0.10, 1e-4), cmd)
    for g, v in enumerate(r["higher_mode_curvature_rms"], 1):
        out.add(f"higher_mode_curvature_rms_gauge{g}", v, "1/m", rel(0.10, 1e-6), cmd)
    for g, v in enumerate(r["curvature_deviation_rms"], 1):
        out.add(f"curvature_deviation_rms_gauge{g}", v, "1/m", rel(0.10, 1e-6), cmd)
    # static tip compliance along e_2 of the drives-locked mechanism, 1 mode and 6 modes
    rig = RigParameters()
    for n in (1, 6):
        basis = modal_basis(rig, "pinned", n)
        q, s = rest_state(basis)
        _, Kr, _, N = locked_matrices(basis, q)
        e2 = np.array([-np.sin(q[0]), np.cos(q[0])])
        G = ee_jacobian(basis, q, s) @ N
        out.add(f"tip_compliance_{n}mode_mm_per_n", 1e3 * e2 @ G @ np.linalg.solve(Kr, G.T @ e2),
                "mm/N", MODEL, "flexrig figures --only fig3")


# ----------------------------------------------------------------------------- estimator


@dataclass(frozen=True)
class EstimatorCase:
    label: str
    emulator: dict
    estimator: dict
    seeds: tuple[int, ...]
    curvature: bool = False  # the curvature paragraph's figures (n_e = 1)
    baselines: bool = True


ESTIMATOR_CASES: dict[str, EstimatorCase] = {
    "nominal": EstimatorCase("estimator n_e = 1 (bounds: 0.8 / 3.0)", {}, {}, SEEDS,
                             curvature=True),
    "mismatch": EstimatorCase("mismatch EI × 1.03, m_E × 1.10 (bound 1.5 and 0.25 × gauge-free)",
                              {"ei_scale": 1.03, "ee_mass_scale": 1.10}, {}, SEEDS),
    "clean": EstimatorCase("`clean` sensors (seed 0)", {"sensors": "clean"}, {}, (0,)),
    "pinned6": EstimatorCase("estimator n_e = 6 `pinned` (3 gauges)", {}, {"n_modes": 6}, SEEDS),
    "clamped4_pinned_truth": EstimatorCase(
        "estimator n_e = 4 `clamped` on the `pinned` truth", {},
        {"n_modes": 4, "family": "clamped"}, SEEDS),
    "clamped4_clamped_truth": EstimatorCase(
        "estimator n_e = 4 `clamped`, truth `clamped` n_e = 10 (NEES bound [1, 3], ≤ 6)",
        {"family": "clamped", "n_modes": 10}, {"n_modes": 4, "family": "clamped"}, SEEDS),
}
# single runs the estimator section's text quotes (seed 0)
ESTIMATOR_EXTRAS: dict[str, tuple[dict, dict]] = {
    "no_static_correction": ({}, {"static_correction": False}),
    "clamped4_clamped_truth_no_static_correction": (
        {"family": "clamped", "n_modes": 10},
        {"n_modes": 4, "family": "clamped", "static_correction": False}),
    "clamped6_clamped_truth": ({"family": "clamped", "n_modes": 10},
                               {"n_modes": 6, "family": "clamped"}),
    "clamped4_clamped_truth_q_velocity_3e-4": ({"family": "clamped", "n_modes": 10},
                                               {"n_modes": 4, "family": "clamped",
                                                "q_velocity": 3e-4}),
}


def emulator_config(**kw):
    from rig_emulator.plant.emulator import EmulatorConfig
    from rig_emulator.plant.sensors import SensorParameters

    kw = dict(kw)
    if "sensors" in kw:
        kw["sensors"] = SensorParameters.profile(kw["sensors"])
    return EmulatorConfig(**kw)


def estimator_params(**kw):
    from estimator_core.estimation.dae_ukf import DaeUkfParameters
    from estimator_core.estimation.estimator import EstimatorParameters

    return EstimatorParameters(dae=DaeUkfParameters(**kw))


def _simulate_command(emulator: dict, estimator: dict, seed: int) -> str:
    opts = {"ei_scale": "--truth-ei-scale", "ee_mass_scale": "--truth-ee-mass-scale",
            "sensors": "--sensors", "family": "--family", "n_modes": "--n-modes"}
    est_opts = {"n_modes": "--estimator-modes", "family": "--estimator-family"}
    parts = ["flexrig simulate --json --settle-hold 0", f"--seed {seed}"]
    parts += [f"{opts[k]} {v}" for k, v in emulator.items()]
    parts += [f"{est_opts[k]} {v}" for k, v in estimator.items() if k in est_opts]
    extra = [f"{k}={v}" for k, v in estimator.items() if k not in est_opts]
    cmd = " ".join(parts)
    return cmd + (f"  (DaeUkfParameters {', '.join(extra)}; python only)" if extra else "")


def estimator_metrics(emulator: dict, estimator: dict, seed: int, baselines: bool = True,
                      runs: dict | None = None) -> dict:
    """``flexrig simulate``'s estimator figures of one open-loop run of the default line
    (``runs`` caches the open-loop runs by emulator configuration and seed)."""
    from estimator_core.motion.trajectories import default_line
    from rig_emulator.loop.openloop import simulate_open_loop
    from server.studies.evaluation import estimate_run

    key = (tuple(sorted(emulator.items())), seed)
    run = None if runs is None else runs.get(key)
    if run is None:
        run = simulate_open_loop(default_line(), emulator_config(**emulator),
                                 np.random.default_rng(seed))
        if runs is not None:
            runs[key] = run
    return estimate_run(run, estimator_params(**estimator), baselines=baselines).metrics()


PER_SEED_ESTIMATOR = (("ee_est_error_rms_mm", "mm", MM), ("ee_est_error_max_mm", "mm", MM),
                      ("ee_gaugefree_error_rms_mm", "mm", MM),
                      ("ee_static_error_rms_mm", "mm", MM), ("ee_rigid_error_rms_mm", "mm", MM),
                      ("nees_mean", "", CONSISTENCY),
                      ("estimator_residual_max", "", ROUNDOFF),
                      ("newton_nonconverged", "", EXACT))
PER_SEED_CURVATURE = (("curvature_bias_est", "1/m", BIAS), ("curvature_bias_meas", "1/m", KAPPA),
                      ("curvature_est_noise", "1/m", KAPPA),
                      ("curvature_meas_noise", "1/m", KAPPA),
                      ("curvature_est_max_step", "1/m", KAPPA),
                      ("curvature_est_error_rms", "1/m", KAPPA),
                      ("curvature_meas_error_rms", "1/m", KAPPA),
                      ("curvature_est_vs_mode1_error_rms", "1/m", KAPPA),
                      ("gauge_gated", "", COUNT), ("newton_iterations_max", "", rel(0.0, 1.0)))


def record_estimator_seed(out: Recorder, case: str, seed: int, m: dict, command: str,
                          curvature: bool) -> None:
    """The per-seed figures of one estimator run (shared with the one-seed test)."""
    for key, unit, tol in PER_SEED_ESTIMATOR + (PER_SEED_CURVATURE if curvature else ()):
        if m[key] is None and key.endswith(BASELINE_KEYS):
            continue  # run without the baselines
        out.add(f"{case}.seed{seed}.{key}", m[key], unit, tol, command, seed)


BASELINE_KEYS = ("gaugefree_error_rms_mm", "static_error_rms_mm", "rigid_error_rms_mm")


def _group_estimator(out: Recorder) -> None:
    runs: dict = {}
    for name, case in ESTIMATOR_CASES.items():
        rows = []
        for seed in case.seeds:
            m = estimator_metrics(case.emulator, case.estimator, seed, case.baselines, runs)
            rows.append(m)
            record_estimator_seed(out, name, seed, m,
                                  _simulate_command(case.emulator, case.estimator, seed),
                                  case.curvature)
        out.note(f"{name}: {len(case.seeds)} seeds")
        seeds = list(case.seeds)
        cmd = f"flexrig figures --only estimator (seeds {seeds[0]}–{seeds[-1]})"

        def col(key, rows=rows):
            return np.array([r[key] for r in rows], dtype=float)

        for key, what in (("ee_est_error_rms_mm", "rms"), ("ee_est_error_max_mm", "max")):
            out.add(f"{name}.{what}_mean_mm", col(key).mean(), "mm", MM, cmd, seeds)
            out.add(f"{name}.{what}_worst_mm", col(key).max(), "mm", MM, cmd, seeds)
        for key, what in (("ee_gaugefree_error_rms_mm", "gaugefree"),
                          ("ee_static_error_rms_mm", "static"),
                          ("ee_rigid_error_rms_mm", "rigid")):
            out.add(f"{name}.{what}_rms_mean_mm", col(key).mean(), "mm", MM, cmd, seeds)
        out.add(f"{name}.nees_mean", col("nees_mean").mean(), "", CONSISTENCY, cmd, seeds)
        out.add(f"{name}.nees_worst", col("nees_mean").max(), "", CONSISTENCY, cmd, seeds)
        if case.curvature:
            out.add(f"{name}.curvature_bias_est_abs_max", np.abs(col("curvature_bias_est")).max(),
                    "1/m", BIAS, cmd, seeds)
            out.add(f"{name}.curvature_bias_meas_abs_max",
                    np.abs(col("curvature_bias_meas")).max(), "1/m", KAPPA, cmd, seeds)
            for key in ("curvature_est_noise", "curvature_meas_noise", "curvature_est_error_rms",
                        "curvature_meas_error_rms", "curvature_est_vs_mode1_error_rms"):
                out.add(f"{name}.{key}_mean", col(key).mean(), "1/m", KAPPA, cmd, seeds)
            out.add(f"{name}.curvature_est_max_step_max", col("curvature_est_max_step").max(),
                    "1/m", KAPPA, cmd, seeds)
            out.add(f"{name}.gauge_gated_min", col("gauge_gated").min(), "", COUNT, cmd, seeds)
            out.add(f"{name}.gauge_gated_max", col("gauge_gated").max(), "", COUNT, cmd, seeds)
            out.add(f"{name}.estimator_residual_max", col("estimator_residual_max").max(), "",
                    ROUNDOFF, cmd, seeds)
            out.add(f"{name}.newton_nonconverged_total", col("newton_nonconverged").sum(), "",
                    EXACT, cmd, seeds)
            out.add(f"{name}.newton_iterations_max", col("newton_iterations_max").max(), "",
                    rel(0.0, 1.0), cmd, seeds)
    for name, (emulator, estimator) in ESTIMATOR_EXTRAS.items():
        m = estimator_metrics(emulator, estimator, 0, False, runs)
        command = _simulate_command(emulator, estimator, 0)
        out.add(f"{name}.seed0.ee_est_error_rms_mm", m["ee_est_error_rms_mm"], "mm", MM,
                command, 0)
        out.add(f"{name}.seed0.nees_mean", m["nees_mean"], "", CONSISTENCY, command, 0)
    out.note("extras done; higher cantilever modes of a 6-mode clamped truth")
    # modes 5-6 of a 6-mode clamped truth at the gauges (the clamped truth needs n_e = 10)
    from estimator_core.model.modes import modal_basis
    from estimator_core.motion.trajectories import default_line
    from rig_emulator.loop.openloop import simulate_open_loop

    cfg = emulator_config(family="clamped", n_modes=6)
    run = simulate_open_loop(default_line(), cfg, np.random.default_rng(0))
    C = modal_basis(cfg.truth_rig, "clamped", 6).constants.C_kappa
    higher = run.q[:, 6:8] @ C[:, 4:6].T
    for g, v in enumerate(np.sqrt(np.mean(higher**2, axis=0)), 1):
        out.add(f"clamped6_truth.modes5_6_curvature_rms_gauge{g}", v, "1/m", KAPPA,
                "flexrig figures --only estimator", 0)


# ----------------------------------------------------------------------------- open loop


def _group_openloop(out: Recorder) -> None:
    from estimator_core.motion.trajectories import default_line
    from rig_emulator.loop.openloop import simulate_open_loop

    m = simulate_open_loop(default_line(), emulator_config(), np.random.default_rng(0)).metrics()
    cmd = "flexrig simulate --json --settle-hold 0"
    tol = rel(0.10, 0.01)
    out.add("tracking_error_rms_mm", m["tracking_error_rms_mm"], "mm", tol, cmd, 0)
    out.add("tracking_error_max_mm", m["tracking_error_max_mm"], "mm", tol, cmd, 0)
    out.add("overshoot_mm", m["overshoot_mm"], "mm", tol, cmd, 0)


# ----------------------------------------------------------------------------- controller

CONTROLLER_HOLD_S = 60.0  # the settling hold of `flexrig simulate`
# the README's non-default motions (the CLI's defaults for circle and p2p)
CIRCLE = {"center": (0.40, 0.75), "radius": 0.05, "duration": 2.0, "turns": 1.0, "hold": 1.0}
P2P = {"waypoints": ((0.40, 0.80), (0.50, 0.75), (0.45, 0.70)), "duration": 1.5, "hold": 1.0}


def trajectory(kind: str):
    from estimator_core.motion.trajectories import (
        CircleTrajectory,
        PointToPointTrajectory,
        default_line,
    )

    if kind == "line":
        return default_line()
    if kind == "circle":
        c = CIRCLE
        return CircleTrajectory(center=c["center"], radius=c["radius"], duration=c["duration"],
                                turns=c["turns"], hold_before=c["hold"], hold_after=c["hold"])
    if kind == "p2p":
        return PointToPointTrajectory(waypoints=P2P["waypoints"], duration=P2P["duration"],
                                      hold_before=P2P["hold"], hold_after=P2P["hold"])
    raise ValueError(f"unknown trajectory {kind!r}")


@dataclass(frozen=True)
class ControllerCase:
    mode: str
    seeds: tuple[int, ...] = (0,)
    shaper: str = "none"
    ee_mass_scale: float = 1.0
    trajectory: str = "line"
    hold: float = CONTROLLER_HOLD_S
    overrides: tuple[tuple[str, Any], ...] = ()  # ControllerParameters fields
    truth: str = "linear"  # the emulated rig's model

    def command(self, seed: int, params) -> str:
        """The ``flexrig simulate`` call of this run with the gains ``params`` it used."""
        parts = ["flexrig simulate --json", f"--seed {seed}"]
        if self.trajectory in ("circle", "p2p"):
            parts.append(f"--trajectory {self.trajectory}")
        if self.mode != "off":
            parts.append(f"--controller {self.mode} --gains {params.P:g},{params.D:g} "
                         f"--damping-gain {params.K:g}")
            if not getattr(params, "within_box", True):
                parts.append("--allow-unstable-gains")
        if self.shaper != "none":
            parts.append(f"--shaper {self.shaper}")
        if self.ee_mass_scale != 1.0:
            parts.append(f"--truth-ee-mass-scale {self.ee_mass_scale:g}")
        if self.truth != "linear":
            parts.append(f"--truth {self.truth}")
        if self.hold != CONTROLLER_HOLD_S:
            parts.append(f"--settle-hold {self.hold:g}")
        ov = dict(self.overrides)
        if "feedthrough" in ov:
            parts.append(f"--feedthrough {ov.pop('feedthrough')}")
        for k in ("P", "D", "allow_unstable"):
            ov.pop(k, None)
        cmd = " ".join(parts)
        return cmd + (f"  (ControllerParameters {ov}; python only)" if ov else "")


CONTROLLER_CASES: dict[str, ControllerCase] = {
    "off": ControllerCase("off"),
    "paper": ControllerCase("paper"),
    # the paper's own gains: outside the box (they self-excite here, issue 10), run explicitly
    "paper.own": ControllerCase("paper", overrides=(("D", 20.0), ("allow_unstable", True))),
    "paper+damping": ControllerCase("paper+damping", seeds=SEEDS),
    "zv.off": ControllerCase("off", shaper="zv"),
    "zv.paper+damping": ControllerCase("paper+damping", shaper="zv"),
    "mass1.3.zv.off": ControllerCase("off", shaper="zv", ee_mass_scale=1.3),
    "mass1.3.zv.paper+damping": ControllerCase("paper+damping", shaper="zv", ee_mass_scale=1.3),
    "circle.off": ControllerCase("off", trajectory="circle"),
    "circle.paper+damping": ControllerCase("paper+damping", trajectory="circle"),
    "p2p.off": ControllerCase("off", trajectory="p2p"),
    "p2p.paper+damping": ControllerCase("paper+damping", trajectory="p2p"),
    # the controller section's text: D_r table vs exact, high-pass corners, D = 20 with damping
    "paper.table": ControllerCase("paper", hold=5.0, overrides=(("feedthrough", "table"),)),
    "paper+damping.table": ControllerCase("paper+damping", hold=5.0,
                                          overrides=(("feedthrough", "table"),)),
    "paper+damping.highpass0.5": ControllerCase("paper+damping",
                                                overrides=(("highpass_hz", 0.5),)),
    "paper+damping.highpass2": ControllerCase("paper+damping", overrides=(("highpass_hz", 2.0),)),
    "paper+damping.highpass0": ControllerCase("paper+damping", overrides=(("highpass_hz", 0.0),)),
    "paper+damping.D20": ControllerCase("paper+damping", hold=5.0,
                                        overrides=(("D", 20.0), ("allow_unstable", True))),
}
CONTROLLER_FIGURES = (("tracking_rms_mm", "mm", CTRL_MM), ("settling_time_s", "s", SETTLING_BAND),
                      ("residual_mm", "mm", CTRL_MM), ("correction_max_mm", "mm", CTRL_MM),
                      ("correction_acceleration_max", "m/s^2", CTRL_ACC),
                      ("command_saturated_samples", "", COUNT),
                      ("ee_est_error_rms_mm", "mm", MM))


def controller_parameters(case: ControllerCase):
    from estimator_core.control.controller import ControllerParameters
    from estimator_core.control.filters import HighPassParameters

    ov = dict(case.overrides)
    if "highpass_hz" in ov:
        f = ov.pop("highpass_hz")
        ov["highpass"] = HighPassParameters(velocity_error_hz=f, acceleration_hz=f)
    return ControllerParameters.for_mode(case.mode, **ov)


def controller_metrics(case: ControllerCase, seed: int) -> dict:
    """One closed-loop run (``rig_emulator.loop.closedloop.simulate_closed_loop``): its metrics,
    the gains used and the equivalent command."""
    from rig_emulator.loop.closedloop import ClosedLoopConfig, simulate_closed_loop

    params = controller_parameters(case)
    cfg = ClosedLoopConfig(emulator=emulator_config(ee_mass_scale=case.ee_mass_scale,
                                                    truth=case.truth),
                           controller=params, mode=case.mode, shaper=case.shaper)
    run = simulate_closed_loop(trajectory(case.trajectory), cfg, np.random.default_rng(seed),
                               extra_hold=case.hold)
    m = dict(run.metrics())
    m.update(P=params.P, D=params.D, K=params.K, command=case.command(seed, params))
    return m


def record_controller_seed(out: Recorder, name: str, case: ControllerCase, seed: int,
                           m: dict) -> None:
    """The figures of one closed-loop run (shared with the one-seed test)."""
    for key, unit, tol in CONTROLLER_FIGURES:
        out.add(f"{name}.seed{seed}.{key}", m[key], unit, tol, m["command"], seed)


def _group_controller(out: Recorder) -> None:
    for name, case in CONTROLLER_CASES.items():
        rows = []
        for seed in case.seeds:
            m = controller_metrics(case, seed)
            rows.append(m)
            record_controller_seed(out, name, case, seed, m)
        gains = rows[0]
        for key in ("P", "D", "K"):
            out.add(f"{name}.{key}", gains[key], "s^-2" if key == "P" else "s^-1", EXACT,
                    gains["command"])
        if len(case.seeds) > 1:
            cmd = f"flexrig figures --only controller (seeds {case.seeds[0]}–{case.seeds[-1]})"
            seeds = list(case.seeds)
            for key, unit, tol in CONTROLLER_FIGURES:
                vals = [r[key] for r in rows]
                if any(v is None for v in vals):
                    out.add(f"{name}.{key}_min", None, unit, tol, cmd, seeds)
                    out.add(f"{name}.{key}_max", None, unit, tol, cmd, seeds)
                    continue
                out.add(f"{name}.{key}_min", min(vals), unit, tol, cmd, seeds)
                out.add(f"{name}.{key}_max", max(vals), unit, tol, cmd, seeds)
                out.add(f"{name}.{key}_mean", float(np.mean(vals)), unit, tol, cmd, seeds)
        out.note(f"{name} ({len(case.seeds)} run{'s' if len(case.seeds) > 1 else ''})")


# ----------------------------------------------------------------------------- stability map

STABILITY_MODES = ("paper", "paper+damping")
STABILITY_HOLD_S = 20.0


def gain_key(P: float, D: float) -> str:
    return f"P{P:g}_D{D:g}"


def stability_result(mode: str, emulator=None, **kwargs) -> dict:
    """``rig_emulator.loop.closedloop.stability_map`` of the default line for ``mode``'s documented
    defaults, as ``flexrig stability-map`` runs it, on ``emulator`` (an ``EmulatorConfig``; None:
    the default, linear truth); ``kwargs`` go to stability_map."""
    from estimator_core.control.controller import ControllerParameters
    from estimator_core.motion.trajectories import default_line
    from rig_emulator.loop.closedloop import ClosedLoopConfig, stability_map

    cfg = ClosedLoopConfig(controller=ControllerParameters.for_mode(mode), mode=mode)
    if emulator is not None:
        cfg = ClosedLoopConfig(emulator=emulator, controller=cfg.controller, mode=mode)
    kwargs.setdefault("hold", STABILITY_HOLD_S)
    return stability_map(default_line(), cfg, seed=0, **kwargs)


def record_stability_row(out: Recorder, mode: str, row: dict, key: str,
                         truth: str = "linear") -> None:
    """The figures of one gain point of the stability map (shared with the one-seed test)."""
    cmd = f"flexrig stability-map --json --controller {mode}"
    if truth != "linear":
        cmd = (f"flexrig stability-map --json --truth {truth} --rest-seeds "
               f"{len(EXACT_REST_SEEDS)} --controller {mode}")
    saturated = bool(row.get("command_saturated_samples"))
    pre = f"{mode}.{key}"
    out.add(f"{pre}.stable", bool(row["stable"]), "", EXACT, cmd, 0)
    out.add(f"{pre}.saturated", saturated, "", EXACT, cmd, 0)
    for name, unit, tol in (("tracking_rms_mm", "mm", CTRL_MM), ("residual_mm", "mm", CTRL_MM),
                            ("settling_time_s", "s", SETTLING_BAND),
                            ("correction_max_mm", "mm", CTRL_MM),
                            ("correction_acceleration_max", "m/s^2", CTRL_ACC),
                            ("decay_ratio", "", CONSISTENCY), ("growth_ratio", "", CONSISTENCY),
                            ("rest_max_mm", "mm", rel(0.15, 0.02)),
                            ("rest_growth_ratio", "", CONSISTENCY)):
        if name in row:
            out.add(f"{pre}.{name}", row[name], unit, REPORTED if saturated else tol, cmd, 0)


def _group_stability(out: Recorder) -> None:
    for mode in STABILITY_MODES:
        t0 = time.perf_counter()
        r = stability_result(mode)
        for row in r["grid"]:
            record_stability_row(out, mode, row, gain_key(row["P"], row["D"]))
        nc = r["without_compensation"]
        record_stability_row(out, mode, nc, "without_compensation")
        out.add(f"{mode}.without_compensation.P", nc["P"], "s^-2", EXACT,
                f"flexrig stability-map --json --controller {mode}")
        out.add(f"{mode}.without_compensation.D", nc["D"], "s^-1", EXACT,
                f"flexrig stability-map --json --controller {mode}")
        out.note(f"{mode}: {len(r['grid'])} gain points in {time.perf_counter() - t0:.0f} s")


# ----------------------------------------------------------------------------- at rest (HOOK)

AT_REST_SEEDS = (0, 1, 2, 3, 4)
AT_REST_S = 60.0


AT_REST_MODES = ("paper", "damping", "paper+damping")


def rest_key(P: float, D: float, K: float) -> str:
    return f"P{P:g}_D{D:g}_K{K:g}"


def record_at_rest(out: Recorder, mode: str, seeds, emulator=None, prefix: str = "",
                   where: str = "") -> float:
    """The at-rest check of ``mode`` at every point of its gain box
    (``rig_emulator.loop.closedloop.gain_box_points``), ``seeds`` each, on ``emulator`` (None:
    the linear truth): figures ``{prefix}{mode}.{point}.seed{n}.*`` and the worst error, whose
    label ends in ``where``. Returns the worst maximum error [mm]."""
    from rig_emulator.loop.closedloop import ClosedLoopConfig, gain_box_points, rest_check

    worst = 0.0
    for params in gain_box_points(mode):
        cfg = ClosedLoopConfig(controller=params, mode=mode)
        if emulator is not None:
            cfg = ClosedLoopConfig(emulator=emulator, controller=params, mode=mode)
        key = rest_key(params.P, params.D, params.K)
        command = (f"rig_emulator.loop.closedloop.rest_check(mode={mode!r}, P={params.P:g}, "
                   f"D={params.D:g}, K={params.K:g}, duration_s={AT_REST_S:g})")
        if emulator is not None:
            command += f" on EmulatorConfig(truth={emulator.truth!r})"
        for seed in seeds:
            r = rest_check(cfg, seed, AT_REST_S)
            pre = f"{prefix}{mode}.{key}.seed{seed}"
            out.add(f"{pre}.max_error_mm", r.max_error_mm, "mm", rel(0.15, 0.02), command, seed)
            out.add(f"{pre}.stable", bool(r.stable), "", EXACT, command, seed)
            worst = max(worst, r.max_error_mm)
    out.add(f"{prefix}{mode}.worst_max_error_mm", worst, "mm", rel(0.15, 0.02),
            f"{mode}: every box point{where}", None)
    return worst


def _group_at_rest(out: Recorder) -> None:
    """Issue 10, section 1: each mode on, at rest at home, at the validated box's corners, edge
    midpoints and centre (``rig_emulator.loop.closedloop.gain_box_points``: (P, D) for `paper` and
    `paper+damping`, plus K at its bounds for `paper+damping`; K for `damping`), seeds 0-4,
    60 s each; the tip must stay within 0.5 mm (``RestCheck.stable``)."""
    from rig_emulator.loop.closedloop import gain_box_points

    for mode in AT_REST_MODES:
        t0 = time.perf_counter()
        worst = record_at_rest(out, mode, AT_REST_SEEDS, where=" and seed")
        out.note(f"{mode}: {len(gain_box_points(mode))} box points x {len(AT_REST_SEEDS)} "
                 f"seeds, worst {worst:.3f} mm, {time.perf_counter() - t0:.0f} s")


# ----------------------------------------------------------------------------- on the exact truth

EXACT_REST_SEEDS = (0,)  # the exact truth costs ~4x the linear one per sample: one seed


def _group_exact_stability(out: Recorder) -> None:
    """Issue 12, section 2: the stability map (both modes, the at-rest part on seed 0) and the
    at-rest check of the gain box (every mode, seed 0, 60 s) on the geometrically exact truth,
    as ``flexrig stability-map --truth exact`` runs them. One seed where the linear truth's
    groups take five: on the exact truth a sample costs ~4x, and the seeds vary only the sensor
    noise."""
    from rig_emulator.loop.closedloop import gain_box_points
    from rig_emulator.plant.emulator import EmulatorConfig

    emulator = EmulatorConfig(truth="exact")
    for mode in STABILITY_MODES:
        t0 = time.perf_counter()
        r = stability_result(mode, emulator=emulator, rest_seeds=EXACT_REST_SEEDS)
        for row in r["grid"]:
            record_stability_row(out, mode, row, gain_key(row["P"], row["D"]), truth="exact")
        record_stability_row(out, mode, r["without_compensation"], "without_compensation",
                             truth="exact")
        stable = sum(bool(row["stable"]) for row in r["grid"])
        out.add(f"{mode}.stable_points", stable, "", EXACT,
                f"flexrig stability-map --json --truth exact --rest-seeds "
                f"{len(EXACT_REST_SEEDS)} --controller {mode}")
        out.note(f"{mode}: {stable} of {len(r['grid'])} gain points stable on the exact truth, "
                 f"{time.perf_counter() - t0:.0f} s")
    for mode in AT_REST_MODES:
        t0 = time.perf_counter()
        worst = record_at_rest(out, mode, EXACT_REST_SEEDS, emulator, prefix="at_rest.",
                               where=", seed 0, exact truth")
        out.note(f"at rest, {mode}: {len(gain_box_points(mode))} box points on the exact truth, "
                 f"worst {worst:.3f} mm, {time.perf_counter() - t0:.0f} s")


# ----------------------------------------------------------------------------- filterpy

FILTERPY_CASES = (("pinned", 1), ("pinned", 2), ("clamped", 1), ("clamped", 3))


def filterpy_difference(family: str, n_modes: int, k0: int = 0,
                        samples: int | None = None) -> float:
    """Largest end-effector difference [m] between the compiled estimator and its filterpy
    build on the recorded default line (seed 0), from sample k0 (at rest there) over
    ``samples`` samples (None: to the end)."""
    from estimator_core.estimation.estimator import Estimator
    from estimator_core.estimation.filterpy_reference import FilterpyEstimator
    from server.studies.bench import default_line_run

    run = default_line_run()
    n = run.s_meas.shape[0] - 1 - k0 if samples is None else samples
    S = run.s_meas[k0 + 1:k0 + n + 1]
    K = run.kappa_meas[k0 + 1:k0 + n + 1]
    from dataclasses import replace

    from estimator_core.estimation.fault_detection import FaultDetectionParameters

    # the filters alone: the filterpy build has no fault detectors, and a restart in the
    # motion (k0 > 0) is a wrong start they would answer
    params = replace(estimator_params(n_modes=n_modes, family=family),
                     faults=FaultDetectionParameters(enabled=False))
    est = Estimator(run.config.rig, params)
    est.reset(run.s_meas[k0])
    ee = est.run(S, K).ee
    ref = FilterpyEstimator(run.config.rig, params, basis=est.basis)
    ref.reset(run.s_meas[k0])
    ee_ref = np.array([ref.step(S[k], K[k]) for k in range(n)])
    return float(np.max(np.linalg.norm(ee_ref - ee, axis=1)))


FILTERPY_TOL = magnitude(100.0, 1e-13)


def _group_filterpy(out: Recorder) -> None:
    for family, n in FILTERPY_CASES:
        t0 = time.perf_counter()
        d = filterpy_difference(family, n)
        out.add(f"{family}{n}.max_ee_difference_m", d, "m", FILTERPY_TOL,
                "flexrig figures --only filterpy", 0)
        out.note(f"{family} n_e = {n}: {d:.2g} m over the line in {time.perf_counter() - t0:.0f} s")


# ----------------------------------------------------------------------------- benchmarks

BENCH_RUNS = 3
BENCH_REPEATS = 500


def _group_bench(out: Recorder) -> None:
    from server.studies.bench import run_benchmarks

    for i in range(1, BENCH_RUNS + 1):
        # the machine's load beside the timings (they vary with it; the machine is shared)
        out.add(f"run{i}.load_average_1min", os.getloadavg()[0], "", REPORTED,
                "flexrig bench --json")
        r = run_benchmarks(BENCH_REPEATS)
        for key, value in r.items():
            if key.endswith(("_us_per_step", "_p10", "_p90")) or key == "speedup_vs_filterpy":
                unit = "" if key == "speedup_vs_filterpy" else "µs"
                out.add(f"run{i}.{key}", value, unit, TIMING, "flexrig bench --json")
            elif key == "filterpy_max_ee_difference_m":
                out.add(f"run{i}.{key}", value, "m", FILTERPY_TOL, "flexrig bench --json")
        out.note(f"run {i} of {BENCH_RUNS}")


# ----------------------------------------------------------------------------- nonlinearity

# the estimators of the geometric-nonlinearity table: name -> (family, n_modes, kinematics,
# seeds on the exact truth); one Q and R (the estimator's defaults) for every case
NONLINEAR_ESTIMATORS = {
    "pinned1.linear": ("pinned", 1, "linear", SEEDS),
    "pinned1.second_order": ("pinned", 1, "second-order", SEEDS),
    "pinned3.linear": ("pinned", 3, "linear", (0,)),
    "pinned3.second_order": ("pinned", 3, "second-order", SEEDS),
    "clamped4.linear": ("clamped", 4, "linear", (0,)),
    "clamped4.second_order": ("clamped", 4, "second-order", (0,)),
}
NONLINEAR_CONTROLLER = {
    "off": ControllerCase("off", truth="exact"),
    "paper+damping": ControllerCase("paper+damping", truth="exact"),
    "zv.off": ControllerCase("off", shaper="zv", truth="exact"),
    "zv.paper+damping": ControllerCase("paper+damping", shaper="zv", truth="exact"),
}


def _estimator_command(case: str, truth: str, family: str, n: int, kin: str, seed: int) -> str:
    return (f"flexrig figures --only nonlinearity (case {case}, truth {truth}, estimator "
            f"{family} n_e={n} {kin}, seed {seed}; server.studies.nonlinearity.case_metrics)")


def _nonlinear_model_checks(out: Recorder) -> None:
    """The exact truth's own checks (the tests assert them; here the numbers)."""
    from dataclasses import replace

    from estimator_core.model.analysis import drives_locked_modes
    from estimator_core.model.modes import modal_basis
    from estimator_core.motion.trajectories import default_line
    from estimator_core.params import RigParameters
    from rig_emulator.loop.openloop import simulate_open_loop
    from rig_emulator.plant import exact as X
    from rig_emulator.plant.emulator import EXACT_ELEMENTS, EmulatorConfig, RigEmulator
    from rig_emulator.plant.sensors import SensorParameters
    from server.studies.nonlinearity import EXUDYN_TRAJECTORIES, spin_up_linear

    rig = RigParameters()
    cmd = "flexrig figures --only nonlinearity (model checks; tests/test_exact_truth.py)"
    out.add("exact.elements", EXACT_ELEMENTS, "", EXACT, cmd)
    n = EXACT_ELEMENTS
    deflection, shortening = X.elastica(rig, n)
    out.add("elastica.deflection_per_L", deflection, "", MODEL, cmd)
    out.add("elastica.shortening_per_L", shortening, "", MODEL, cmd)
    # drives-locked modes at home against the FE model
    fe = drives_locked_modes(modal_basis(rig, "pinned", 10))
    emu = RigEmulator(EmulatorConfig(truth="exact"), np.random.default_rng(0))
    fx, zx = X.locked_modes(emu.xc, emu.kernel_exact.state, emu.kernel_exact.work)
    out.add("locked.f1_4_rel_error_max", np.max(np.abs(fx[:4] / fe.frequencies_hz[:4] - 1)), "",
            ROUNDOFF, cmd)
    out.add("locked.zeta1_6_rel_error_max",
            np.max(np.abs(zx[:6] / fe.damping_ratios[:6] - 1)), "", ROUNDOFF, cmd)
    out.add("locked.f1_hz", fx[0], "Hz", MODEL, cmd)
    # mesh and step convergence on the default line (servo, clean sensors)
    base = EmulatorConfig(truth="exact", sensors=SensorParameters.clean())
    runs = {k: simulate_open_loop(default_line(), replace(base, exact_elements=k),
                                  np.random.default_rng(0)) for k in (n, 2 * n, 4 * n)}
    runs["T/2"] = simulate_open_loop(default_line(), replace(base, exact_substeps=2),
                                     np.random.default_rng(0))
    sigma_kappa = SensorParameters().sigma_kappa

    def diff(a, b):
        d = np.linalg.norm(runs[a].ee_true - runs[b].ee_true, axis=1)
        return 1e3 * float(np.sqrt(np.mean(d**2))), 1e3 * float(np.max(d))

    for a, b in ((n, 2 * n), (2 * n, 4 * n), (n, 4 * n), (n, "T/2")):
        rms, mx = diff(a, b)
        tag = f"{a}_vs_{b}".replace("/", "")
        out.add(f"convergence.{tag}.rms_mm", rms, "mm", ROUNDOFF, cmd)
        out.add(f"convergence.{tag}.max_mm", mx, "mm", ROUNDOFF, cmd)
    dk = runs[n].kappa_true - runs[4 * n].kappa_true
    out.add("convergence.kappa_rms_per_sigma_max",
            float(np.max(np.sqrt(np.mean(dk**2, axis=0)))) / sigma_kappa, "", ROUNDOFF, cmd)
    out.add("convergence.kappa_max_per_sigma_max", float(np.max(np.abs(dk))) / sigma_kappa, "",
            ROUNDOFF, cmd)
    out.add("run.residual_max", float(np.max(runs[n].residual)), "", ROUNDOFF, cmd)
    # Exudyn (tests/data/exudyn, scripts/exudyn_reference.py)
    from pathlib import Path

    from server.planning import TrajectorySpec, trajectory_from_spec

    data = Path(__file__).resolve().parents[2] / "tests" / "data" / "exudyn"
    for name, spec in EXUDYN_TRAJECTORIES.items():
        ref = np.genfromtxt(data / f"rig_{name}.csv", delimiter=",", names=True)
        cfg = replace(base, rig=replace(rig, J_E=0.0), drives="prescribed")
        r = simulate_open_loop(trajectory_from_spec(TrajectorySpec(**spec)), cfg,
                               np.random.default_rng(0))
        d = np.linalg.norm(r.ee_true - np.column_stack([ref["ee_x"], ref["ee_y"]]), axis=1)
        out.add(f"exudyn.{name}.rms_mm", 1e3 * float(np.sqrt(np.mean(d**2))), "mm", ROUNDOFF,
                cmd)
        out.add(f"exudyn.{name}.max_mm", 1e3 * float(np.max(d)), "mm", ROUNDOFF, cmd)
    ours = X.spin_up_beam()
    ref = np.genfromtxt(data / "spinup.csv", delimiter=",", names=True)
    lin = spin_up_linear()
    out.add("spinup.exact_peak_m", float(np.min(ours[:, 2])), "m", MODEL, cmd)
    out.add("spinup.exudyn_peak_m", float(np.min(ref["tip_transverse"])), "m", EXACT, cmd)
    out.add("spinup.max_difference_per_peak",
            float(np.max(np.abs(ours[:, 2] - ref["tip_transverse"])))
            / float(np.max(np.abs(ref["tip_transverse"]))), "", ROUNDOFF, cmd)
    at8 = int(np.argmin(np.abs(lin[:, 0] - 8.0)))
    out.add("spinup.linear_no_stiffening_at_8s_m", float(lin[at8, 1]), "m", rel(0.05, 1e-3), cmd)
    out.add("spinup.linear_no_stiffening_at_12s_m", float(lin[int(np.argmin(np.abs(
        lin[:, 0] - 12.0))), 1]), "m", magnitude(100.0, 1.0), cmd)


def _group_nonlinearity(out: Recorder) -> None:
    from server.studies.nonlinearity import (
        CASES,
        case_metrics,
        case_run,
        estimator_parameters,
    )

    _nonlinear_model_checks(out)
    out.note("model checks done")
    for case in CASES:
        runs = {t: case_run(case, t) for t in ("linear", "exact")}
        d = runs["exact"].ee_true - runs["linear"].ee_true
        dn = np.linalg.norm(d, axis=1)
        cmd = f"flexrig compare-models --truth-a linear --truth-b exact (case {case}; servo)"
        out.add(f"{case}.truths.rms_mm", 1e3 * float(np.sqrt(np.mean(dn**2))), "mm", MM, cmd)
        out.add(f"{case}.truths.max_mm", 1e3 * float(np.max(dn)), "mm", MM, cmd)
        shift = d.mean(axis=0)
        out.add(f"{case}.truths.mean_shift_mm", 1e3 * float(np.linalg.norm(shift)), "mm", MM,
                cmd)
        out.add(f"{case}.tracking_rms_mm", runs["exact"].metrics()["tracking_error_rms_mm"],
                "mm", MM, cmd)
        for name, (family, n, kin, seeds) in NONLINEAR_ESTIMATORS.items():
            params = estimator_parameters(kin, n, family)
            rows = []
            for seed in seeds:
                m = case_metrics(runs["exact"], seed, params,
                                 baselines=(name == "pinned1.linear" and seed == 0))
                rows.append(m)
                if name == "pinned1.linear" and seed == 0:
                    for key in ("gaugefree", "static", "rigid"):
                        out.add(f"{case}.exact.baseline.{key}_rms_mm",
                                m[f"ee_{key}_error_rms_mm"], "mm", MM,
                                _estimator_command(case, "exact", family, n, kin, seed), seed)
            c = _estimator_command(case, "exact", family, n, kin, seeds[0])
            rms = np.array([r["ee_est_error_rms_mm"] for r in rows])
            mx = np.array([r["ee_est_error_max_mm"] for r in rows])
            nees = np.array([r["nees_trajectory_mean"] for r in rows])
            key = f"{case}.exact.{name}"
            sl = list(seeds)
            out.add(f"{key}.seed0.rms_mm", rms[0], "mm", MM, c, 0)
            out.add(f"{key}.seed0.max_mm", mx[0], "mm", MM, c, 0)
            out.add(f"{key}.seed0.nees", nees[0], "", CONSISTENCY, c, 0)
            if len(seeds) > 1:
                out.add(f"{key}.rms_mean_mm", rms.mean(), "mm", MM, c, sl)
                out.add(f"{key}.rms_worst_mm", rms.max(), "mm", MM, c, sl)
                out.add(f"{key}.max_worst_mm", mx.max(), "mm", MM, c, sl)
                out.add(f"{key}.nees_mean", nees.mean(), "", CONSISTENCY, c, sl)
                out.add(f"{key}.nees_min", nees.min(), "", CONSISTENCY, c, sl)
                out.add(f"{key}.nees_max", nees.max(), "", CONSISTENCY, c, sl)
                out.add(f"{key}.worst_seed", int(seeds[int(np.argmax(rms))]), "", REPORTED, c, sl)
        for name in ("pinned1.linear", "pinned1.second_order", "pinned3.second_order"):
            family, n, kin, _ = NONLINEAR_ESTIMATORS[name]
            m = case_metrics(runs["linear"], 0, estimator_parameters(kin, n, family))
            c = _estimator_command(case, "linear", family, n, kin, 0)
            out.add(f"{case}.linear.{name}.seed0.rms_mm", m["ee_est_error_rms_mm"], "mm", MM, c,
                    0)
            out.add(f"{case}.linear.{name}.seed0.nees", m["nees_trajectory_mean"], "",
                    CONSISTENCY, c, 0)
        out.note(f"{case} done")
    for name, case in NONLINEAR_CONTROLLER.items():
        m = controller_metrics(case, 0)
        for key, unit, tol in CONTROLLER_FIGURES:
            out.add(f"closed_loop.{name}.seed0.{key}", m[key], unit, tol, m["command"], 0)
    out.note("closed loop on the exact truth done")


# ----------------------------------------------------------------------------- faults

FAULT_SEEDS = SEEDS  # seeds 0-9 of the false alarms and the wrong start
DELAY = rel(0.15, 0.002)  # detection delays [s]: a few samples of slack
RECOVERY = {"kind": "band", "rel": 0.15, "abs": 0.05}  # recovery times [s]


def _group_faults(out: Recorder) -> None:
    """Issue 13: the fault table (every kind on the default line, seed 0, controller off and
    paper+damping), the false alarms (seeds 0-9, nominal and mismatched truth, line, circle
    and p2p, both modes, 20 s hold; the exact truth with the second-order n_e = 3 estimator
    on seed 0), the wrong start (--estimator-start-error +-5,+-1 at rest, seeds 0-9) and the
    estimator reset in motion (line and circle, seeds 0-9)."""
    from estimator_core.estimation.dae_ukf import DaeUkfParameters
    from estimator_core.estimation.estimator import EstimatorParameters
    from server.studies import faults as fs

    t0 = time.perf_counter()
    for name, text in fs.FAULT_TABLE.items():
        for mode in fs.TABLE_MODES:
            r = fs.table_row(name, mode)
            cmd = (f"flexrig simulate --json --settle-hold {fs.TABLE_HOLD_S:g} --controller "
                   f"{mode} --fault {text}")
            pre = f"table.{name}.{mode}"
            out.add(f"{pre}.detected", bool(r["detected"]), "", EXACT, cmd, 0)
            out.add(f"{pre}.detection_delay_s", r["detection_delay_s"], "s", DELAY, cmd, 0)
            out.add(f"{pre}.peak_ee_est_error_mm", r["peak_ee_est_error_mm"], "mm",
                    rel(0.15, 0.02), cmd, 0)
            out.add(f"{pre}.recovery_s", r["recovery_s"], "s", RECOVERY, cmd, 0)
            out.add(f"{pre}.divergences", r["divergences"], "", EXACT, cmd, 0)
            out.add(f"{pre}.latched", bool(r["latched"]), "", EXACT, cmd, 0)
            if "bias_recovery_s" in r:
                out.add(f"{pre}.bias_recovery_s", r["bias_recovery_s"], "s", RECOVERY,
                        f"{cmd} (the estimated curvature minus the fault-free run's, 0.1 s "
                        "average, under 0.2 sigma_kappa)", 0)
    out.note(f"fault table: {len(fs.FAULT_TABLE)} kinds x 2 modes, "
             f"{time.perf_counter() - t0:.0f} s")
    t0 = time.perf_counter()
    total = 0
    for tname, traj in fs.trajectories().items():
        for truth_name, mismatch in (("nominal", None), ("mismatch", fs.FALSE_ALARM_MISMATCH)):
            for mode in fs.TABLE_MODES:
                n = 0
                for seed in FAULT_SEEDS:
                    n += fs.false_alarms(fs.run_case(traj, mode, seed, fs.FALSE_ALARM_HOLD_S,
                                                     mismatch=mismatch))
                total += n
                extra = (" --truth-ei-scale 1.03 --truth-ee-mass-scale 1.10"
                         if mismatch else "")
                out.add(f"false_alarms.{tname}.{truth_name}.{mode}", n, "", EXACT,
                        f"flexrig simulate --json --trajectory {tname} --controller {mode} "
                        f"--settle-hold {fs.FALSE_ALARM_HOLD_S:g}{extra}: fault_detections "
                        f"summed over seeds 0-9", None)
    second = EstimatorParameters(dae=DaeUkfParameters(n_modes=3, kinematics="second-order"))
    for tname, traj in fs.trajectories().items():
        for mode in fs.TABLE_MODES:
            n = fs.false_alarms(fs.run_case(traj, mode, 0, fs.TABLE_HOLD_S, truth="exact",
                                            estimator=second))
            total += n
            out.add(f"false_alarms.{tname}.exact.{mode}", n, "", EXACT,
                    f"flexrig simulate --json --trajectory {tname} --controller {mode} "
                    f"--truth exact --estimator-kinematics second-order --estimator-modes 3 "
                    f"--settle-hold {fs.TABLE_HOLD_S:g}: fault_detections", 0)
    out.add("false_alarms.total", total, "", EXACT, "every false-alarm run above", None)
    out.note(f"false alarms: {total} in {time.perf_counter() - t0:.0f} s")
    t0 = time.perf_counter()
    line = fs.trajectories()["line"]
    worst = 0.0
    for sign in (1.0, -1.0):
        err = (sign * fs.WRONG_START[0], sign * fs.WRONG_START[1])
        arg = f"{1e3 * err[0]:g},{1e3 * err[1]:g}"
        for mode in fs.TABLE_MODES:
            for seed in FAULT_SEEDS:
                m = fs.run_case(line, mode, seed, 0.0, start_error=err).metrics()
                conv = m["convergence_time_s"]
                worst = max(worst, float("inf") if conv is None else conv)
                out.add(f"wrong_start.{arg}.{mode}.seed{seed}.convergence_time_s", conv, "s",
                        RECOVERY, f"flexrig simulate --json --controller {mode} "
                        f"--settle-hold 0 --estimator-start-error {arg} --seed {seed}", seed)
    out.add("wrong_start.worst_convergence_time_s", worst, "s", RECOVERY,
            "every wrong start above", None)
    worst_reset = 0.0
    for tname, t_reset in fs.RESET_AT.items():
        traj = fs.trajectories()[tname]
        for mode in fs.TABLE_MODES:
            for seed in FAULT_SEEDS:
                r = fs.reset_mid_motion(traj, mode, seed, t_reset)
                conv = r["convergence_s"]
                worst_reset = max(worst_reset, float("inf") if conv is None else conv)
                cmd = (f"server.studies.faults.reset_mid_motion({tname}, {mode!r}, {seed}, "
                       f"t_reset={t_reset:g})")
                out.add(f"reset_in_motion.{tname}.{mode}.seed{seed}.convergence_s", conv, "s",
                        RECOVERY, cmd, seed)
                out.add(f"reset_in_motion.{tname}.{mode}.seed{seed}.peak_mm", r["peak_mm"],
                        "mm", rel(0.15, 0.02), cmd, seed)
    out.add("reset_in_motion.worst_convergence_s", worst_reset, "s", RECOVERY,
            "every reset above", None)
    out.note(f"wrong start worst {worst:.3f} s, reset in motion worst {worst_reset:.3f} s, "
             f"{time.perf_counter() - t0:.0f} s")


# ----------------------------------------------------------------------------- groups


@dataclass(frozen=True)
class Group:
    compute: Callable[[Recorder], None]
    needs_controller: bool  # changes when the controller does
    what: str


GROUPS: dict[str, Group] = {
    "model": Group(_group_model, False, "modes, damping, G_c constants, static C_kappa, energy, "
                                        "closure, free vibration"),
    "fig3": Group(_group_fig3, False, "the paper's Fig. 3 (compare-models), tip compliance"),
    "openloop": Group(_group_openloop, False, "open-loop tracking of the default line"),
    "estimator": Group(_group_estimator, False, "estimator tables over seeds 0-9, curvature"),
    "filterpy": Group(_group_filterpy, False, "full-line filterpy cross-checks"),
    "controller": Group(_group_controller, True, "the controller results and text"),
    "stability": Group(_group_stability, True, "the stability map, both modes"),
    "at-rest": Group(_group_at_rest, True, "at rest at the gain box's points, every mode"),
    "bench": Group(_group_bench, True, "flexrig bench, three runs (timings, not pinned; the "
                                       "closed loop's includes the controller)"),
    "nonlinearity": Group(_group_nonlinearity, True, "the exact truth's checks, the "
                                                     "trajectory set on both truths with both "
                                                     "kinematics, the closed loop on exact"),
    "exact-stability": Group(_group_exact_stability, True, "the stability map and the at-rest "
                                                           "check of the gain box on the exact "
                                                           "truth (seed 0)"),
    "faults": Group(_group_faults, True, "the fault table, the false alarms, the wrong start "
                                         "and the estimator reset in motion"),
}


def parse_groups(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in GROUPS]
    if not names or bad:
        raise ValueError(f"unknown group(s) {', '.join(bad) or repr(text)}; "
                         f"groups: {', '.join(GROUPS)}")
    return names


@dataclass
class GroupResult:
    name: str
    status: str  # 'done' | 'pending'
    wall_s: float
    figures: dict[str, dict]
    message: str = ""


def compute(names: Iterable[str], progress: Callable[[str], None] | None = None
            ) -> list[GroupResult]:
    """Run the groups ``names`` (pure computation: nothing is written)."""
    results = []
    for name in names:
        rec = Recorder(name, progress)
        t0 = time.perf_counter()
        if progress is not None:
            progress(f"{name}: {GROUPS[name].what} ...")
        try:
            GROUPS[name].compute(rec)
            status, message = "done", ""
        except HookPending as err:
            status, message = "pending", str(err)
        wall = time.perf_counter() - t0
        if progress is not None:
            progress(f"{name}: {status}, {len(rec.figures)} figures in {wall:.1f} s")
        results.append(GroupResult(name, status, wall, rec.figures, message))
    return results
