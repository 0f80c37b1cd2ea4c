"""Rendering of the documents' figures from docs/figures.json (``flexrig figures``).

Each renderer (:data:`RENDERERS`) is a pure function of the figures (``{name: {"value", ...}}``)
that returns the text between ``<!-- figures:NAME -->`` and ``<!-- /figures -->`` in a document
(README.md and the pages ``docs/*.md``, :func:`documents`; a marker may sit in any of them);
:func:`render_text` replaces only what lies between the markers. The layouts follow the tables
and sentences the README had before they were generated.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server.studies.figure_groups import (
    CONTROLLER_HOLD_S,
    ESTIMATOR_CASES,
    STABILITY_MODES,
    gain_key,
)

# ----------------------------------------------------------------------------- formatting

_SUP = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def sig(x: Any, n: int = 3) -> str:
    """``x`` to ``n`` significant digits, trailing zeros kept (m·10ᵉ outside 1e-3..1e5)."""
    if x is None:
        return "—"
    x = float(x)
    if x == 0:
        return "0"
    if not 1e-3 <= abs(x) < 1e5:
        return sci(x, n)
    e = math.floor(math.log10(abs(x)))
    digits = n - 1 - e
    if digits < 0:
        return f"{round(x, digits):.0f}"
    text = f"{x:.{digits}f}"
    if abs(float(text)) >= 10 ** (e + 1):  # rounded up into the next decade (9.996 -> 10.00)
        text = f"{x:.{max(digits - 1, 0)}f}"
    return text


def sci(x: Any, n: int = 2) -> str:
    """m·10ᵉ with ``n`` significant digits of m."""
    if x is None:
        return "—"
    x = float(x)
    if x == 0:
        return "0"
    e = math.floor(math.log10(abs(x)))
    m = round(x / 10**e, n - 1)
    if abs(m) >= 10:
        m, e = m / 10, e + 1
    return f"{m:.{n - 1}f}·10{str(e).translate(_SUP)}".replace("-", "−")


def _v(figs: dict, name: str) -> Any:
    return figs[name]["value"]


# ----------------------------------------------------------------------------- renderers


def render_model_table(f: dict) -> str:
    g = "model."
    freqs = ", ".join(sig(_v(f, f"{g}pinned6.f{i}_hz"), 5) for i in range(1, 7))
    zetas = ", ".join(sig(_v(f, f"{g}pinned6.zeta{i}"), 3) for i in range(1, 7))
    clamped = ", ".join(sig(_v(f, f"{g}clamped10.f{i}_hz"), 5) for i in range(1, 5))
    kappa = ", ".join(sig(_v(f, f"{g}static_kappa_gauge{i}"), 5) for i in range(1, 4))
    rows = [
        "| figure | measured | reference / bound |",
        "|---|---|---|",
        f"| drives-locked frequencies, `pinned` n_e = 6 | {freqs} Hz | 2.489, 16.155, 37.759, "
        "60.986, 116.99, 141.66 Hz (±0.5 %) |",
        f"| damping ratios, `pinned` | {zetas} | ζ₁ = 0.0073 (β = 2ζ₁/ω₁) |",
        f"| ω₁², 2ζ₁ω₁ | {sig(_v(f, g + 'omega1_squared'), 4)} s⁻², "
        f"{sig(_v(f, g + 'two_zeta1_omega1'), 4)} s⁻¹ | 246.1, 0.228 of (19) (±1 %) |",
        f"| drives-locked frequencies, `clamped` n_e = 10 | {clamped} Hz (first four) | ±0.5 % |",
        f"| static C_κ check, tip force 1 N along e₂, n_e = 6 | {kappa} m⁻¹ | 0.017857, "
        "0.035714, 0.053571 (±0.1 %) |",
        f"| energy drift, drives locked, undamped, T/16, 10 s | "
        f"{sci(_v(f, g + 'energy_drift.pinned6'))} (`pinned` 6), "
        f"{sci(_v(f, g + 'energy_drift.clamped4'))} (`clamped` 4) | < 10⁻⁶ |",
        f"| E(t) − E(0) − work of the drives, default line, undamped, ideal drives, at T | "
        f"{sci(_v(f, g + 'energy_work_error_rel'))} E_max (E_max = "
        f"{sig(_v(f, g + 'energy_max_j'), 3)} J) | < 10⁻⁵ E_max |",
        f"| constraint residual after closure | ≤ {sci(_v(f, g + 'constraint_residual_max'))} "
        "| < 10⁻¹⁰ |",
        f"| free vibration, 40 s, fitted frequency | {sig(_v(f, g + 'free_vibration_f_hz'), 6)} "
        f"Hz ({sci(_v(f, g + 'free_vibration_f_rel_error'))} of f₁), fitted ζ "
        f"{sig(_v(f, g + 'free_vibration_zeta'), 3)} | ±0.5 % |",
    ]
    return "\n".join(rows)


def render_fig3_text(f: dict) -> str:
    g = "fig3."
    k = [_v(f, f"{g}higher_mode_curvature_rms_gauge{i}") for i in (1, 2, 3)]
    return (f"differ by {sig(_v(f, g + 'ee_deviation_rms_mm'), 2)} mm rms, "
            f"{sig(_v(f, g + 'ee_deviation_max_mm'), 2)} mm max at the end-effector, while modes "
            f"2–6 put {1e3 * k[0]:.1f}, {1e3 * k[1]:.1f} and {1e3 * k[2]:.1f}·10⁻³ m⁻¹ rms into "
            "the three gauges")


def render_fig3_compliance(f: dict) -> str:
    return (f"{_v(f, 'fig3.tip_compliance_1mode_mm_per_n'):.2f} of "
            f"{_v(f, 'fig3.tip_compliance_6mode_mm_per_n'):.2f} mm/N")


def render_openloop_text(f: dict) -> str:
    g = "openloop."
    return (f"tracking error {sig(_v(f, g + 'tracking_error_rms_mm'))} mm rms, "
            f"{sig(_v(f, g + 'tracking_error_max_mm'))} mm max, overshoot "
            f"{sig(_v(f, g + 'overshoot_mm'))} mm over the final hold")


def render_estimator_table(f: dict) -> str:
    rows = ["| case | EE rms [mm] | EE max [mm] | gauge-free / static / rigid rms [mm] | "
            "NEES (dim 2) |", "|---|---|---|---|---|"]
    for name, case in ESTIMATOR_CASES.items():
        g = f"estimator.{name}."

        def pair(what, g=g, case=case):
            mean, worst = _v(f, g + f"{what}_mean_mm"), _v(f, g + f"{what}_worst_mm")
            return sig(mean) if len(case.seeds) == 1 else f"{sig(mean)} / {sig(worst)}"

        base = " / ".join(sig(_v(f, g + f"{b}_rms_mean_mm"))
                          for b in ("gaugefree", "static", "rigid"))
        n_mean, n_worst = _v(f, g + "nees_mean"), _v(f, g + "nees_worst")
        nees = sig(n_mean) if len(case.seeds) == 1 else f"{sig(n_mean)} / {sig(n_worst)}"
        rows.append(f"| {case.label} | {pair('rms')} | {pair('max')} | {base} | {nees} |")
    return "\n".join(rows)


def render_curvature_text(f: dict) -> str:
    g = "estimator.nominal."
    return (
        "Curvature at the middle gauge, n_e = 1 (σ_κ = 10⁻³ m⁻¹, seeds 0–9): bias of the "
        f"estimate |mean| ≤ {sci(_v(f, g + 'curvature_bias_est_abs_max'))} (raw gauge: up to "
        f"{sci(_v(f, g + 'curvature_bias_meas_abs_max'))}, its offset), noise "
        f"{sci(_v(f, g + 'curvature_est_noise_mean'))} (raw "
        f"{sci(_v(f, g + 'curvature_meas_noise_mean'))}), largest step "
        f"{sci(_v(f, g + 'curvature_est_max_step_max'))}; error against the true curvature of "
        f"all six modes {sci(_v(f, g + 'curvature_est_error_rms_mean'))} rms (raw "
        f"{sci(_v(f, g + 'curvature_meas_error_rms_mean'))}), against the first-mode part "
        f"{sci(_v(f, g + 'curvature_est_vs_mode1_error_rms_mean'))} (that difference is the "
        f"modes 2–6 content the estimate now carries); {_v(f, g + 'gauge_gated_min'):.0f}–"
        f"{_v(f, g + 'gauge_gated_max'):.0f} outliers gated per run; closure residual ≤ "
        f"{sci(_v(f, g + 'estimator_residual_max'), 1)} at every step; Newton "
        + ("never failed" if _v(f, g + "newton_nonconverged_total") == 0 else
           f"failed {_v(f, g + 'newton_nonconverged_total'):.0f} times")
        + f" (it uses its {_v(f, g + 'newton_iterations_max'):.0f} iterations during the "
        "motion).")


def _est(f: dict, name: str) -> Any:
    return _v(f, f"estimator.{name}")


NO_CORRECTION_CLAMPED = "clamped4_clamped_truth_no_static_correction.seed0.ee_est_error_rms_mm"
# the estimator section's sentences (seed 0 single runs and table aggregates), inline
ESTIMATOR_TEXT: dict[str, Callable[[dict], str]] = {
    "static-correction-off": lambda f: (
        f"{sig(_est(f, 'no_static_correction.seed0.ee_est_error_rms_mm'), 2)} mm rms"),
    "static-correction-1mode": lambda f: (
        f"{sig(_est(f, 'no_static_correction.seed0.ee_est_error_rms_mm'), 2)} → "
        f"{sig(_est(f, 'nominal.seed0.ee_est_error_rms_mm'), 2)} mm rms"),
    "static-correction-clamped": lambda f: (
        f"{sig(_est(f, 'clamped4_clamped_truth.seed0.ee_est_error_rms_mm'), 2)} vs "
        f"{sig(_est(f, NO_CORRECTION_CLAMPED), 3)} mm rms on seed 0"),
    "clamped-q-velocity-nees": lambda f: (
        f"NEES {sig(_est(f, 'clamped4_clamped_truth_q_velocity_3e-4.seed0.nees_mean'), 2)}"),
    "clamped-on-pinned": lambda f: (
        f"{sig(_est(f, 'clamped4_pinned_truth.rms_mean_mm'), 2)} mm"),
    "clamped6-higher-modes": lambda f: (
        f"{1e3 * _est(f, 'clamped6_truth.modes5_6_curvature_rms_gauge1'):.0f} and "
        f"{1e3 * _est(f, 'clamped6_truth.modes5_6_curvature_rms_gauge3'):.0f}·10⁻³ m⁻¹ rms into "
        "gauges 1 and 3"),
    "clamped-nees": lambda f: f"NEES {sig(_est(f, 'clamped4_clamped_truth.nees_mean'), 2)}",
    "clamped-vs-gaugefree": lambda f: (
        f"{sig(_est(f, 'clamped4_clamped_truth.rms_mean_mm'), 2)} vs "
        f"{sig(_est(f, 'clamped4_clamped_truth.gaugefree_rms_mean_mm'), 2)} mm"),
    "clamped6-estimator": lambda f: (
        f"{sig(_est(f, 'clamped6_clamped_truth.seed0.ee_est_error_rms_mm'), 2)} mm"),
}


def _bench_range(f: dict, key: str, n: int = 2) -> str:
    vals = [v["value"] for k, v in f.items()
            if k.startswith("bench.run") and k.split(".", 2)[2] == key and v["value"] is not None]
    if not vals:
        raise KeyError(key)
    lo, hi = min(vals), max(vals)
    a, b = sig(lo, n), sig(hi, n)
    return a if a == b else f"{a}–{b}"


def render_speed_text(f: dict) -> str:
    r = _bench_range
    runs = len({k.split(".")[1] for k in f if k.startswith("bench.run")})
    try:
        load = f", load average {r(f, 'load_average_1min', 2)} on the 2 cores"
    except KeyError:
        load = ""
    fp = max(v["value"] for k, v in f.items() if k.endswith("filterpy_max_ee_difference_m")
             and k.startswith("bench."))
    loop = [v["value"] for k, v in f.items()
            if k.startswith("bench.run") and k.endswith(".closed_loop_us_per_step")]
    lo, hi = (math.floor(250.0 / max(loop)), math.floor(250.0 / min(loop)))
    factor = f"{lo}" if lo == hi else f"{lo}–{hi}"
    return (
        f"{runs} runs{load}): emulator {r(f, 'emulator1_us_per_step')} µs at n_e = 1 and "
        f"{r(f, 'emulator6_us_per_step')} µs at n_e = 6; estimator "
        f"{r(f, 'estimator_us_per_step')} µs at n_e = 1 (target 10) and "
        f"{r(f, 'estimator6_us_per_step', 2)} µs at n_e = 6 (target 100); the filterpy "
        f"reference build {r(f, 'filterpy_reference_us_per_step', 3)} µs, i.e. "
        f"{r(f, 'speedup_vs_filterpy', 3)}× slower, with the same end-effector estimate to "
        f"{sci(fp)} m over the default line. Closed loop (emulator n_e = 6 + both filters + "
        f"controller, `paper+damping`): {r(f, 'closed_loop_us_per_step', 3)} µs per sample "
        f"(target 25, i.e. {factor}× real time), of which the controller block is "
        f"{r(f, 'controller_us_per_step', 2)} µs")


def _cell(f: dict, pre: str) -> str:
    if _v(f, pre + ".saturated"):
        return "✗ saturates"
    mark = "✓" if _v(f, pre + ".stable") else "✗"
    text = f"{mark} {sig(_v(f, pre + '.tracking_rms_mm'))} / {sig(_v(f, pre + '.residual_mm'))}"
    ts = _v(f, pre + ".settling_time_s")
    return text + (f" ({sig(ts)} s)" if ts is not None else "")


def render_stability_table(f: dict) -> str:
    pat = re.compile(r"^stability\.(.+)\.P([0-9.]+)_D([0-9.]+)\.stable$")
    points: dict[str, set] = {}
    for k in f:
        m = pat.match(k)
        if m:
            points.setdefault(m.group(1), set()).add((float(m.group(2)), float(m.group(3))))
    if not all(mode in points for mode in STABILITY_MODES):
        raise KeyError("stability")
    Ds = sorted({d for pts in points.values() for _, d in pts})
    rows = ["| P \\\\ D | " + " | ".join(f"{d:g}" for d in Ds) + " |",
            "|---|" + "---|" * len(Ds)]
    for mode in STABILITY_MODES:
        for P in sorted({p for p, _ in points[mode]}):
            cells = [_cell(f, f"stability.{mode}.{gain_key(P, D)}") if (P, D) in points[mode]
                     else "—" for D in Ds]
            rows.append(f"| `{mode}` {P:g} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def _ctrl(f: dict, case: str, key: str, seed: int = 0) -> Any:
    """A figure of one controller run (``controller.CASE.seedS.KEY``)."""
    return _v(f, f"controller.{case}.seed{seed}.{key}")


def _ctrl_gains(f: dict, case: str, k: bool = False) -> str:
    """A controller case's gains as "P, D" (", K k" with ``k``)."""
    g = f"controller.{case}."
    text = f"{_v(f, g + 'P'):g}, {_v(f, g + 'D'):g}"
    return text + (f", K {_v(f, g + 'K'):g}" if k else "")


def render_controller_table(f: dict) -> str:
    def v(case, key, seed=0):
        return _ctrl(f, case, key, seed)

    def settle(x):
        return f"never ({CONTROLLER_HOLD_S:g} s)" if x is None else sig(x)

    def corr(case):
        return (f"{sig(v(case, 'correction_max_mm'))} mm, "
                f"{sig(v(case, 'correction_acceleration_max'))} m/s²")

    def gains(case, k=False):
        return _ctrl_gains(f, case, k)

    def rng(key, n=3):
        lo = _v(f, f"controller.paper+damping.{key}_min")
        hi = _v(f, f"controller.paper+damping.{key}_max")
        a, b = (f"{lo:.2f}", f"{hi:.2f}") if n == 4 else (sig(lo, n), sig(hi, n))
        return a if a == b else f"{a}–{b}"

    pd = "controller.paper+damping."
    off_rms, off_ts = v("off", "tracking_rms_mm"), v("off", "settling_time_s")
    reduction = 1 - _v(f, pd + "tracking_rms_mm_mean") / off_rms
    pd_ts = _v(f, pd + "settling_time_s_mean")
    speedup = (f" ({off_ts / pd_ts:.0f}×)" if off_ts is not None and pd_ts else "")
    seeds = sorted({int(k.split(".seed")[1].split(".")[0]) for k in f if k.startswith(pd + "seed")})
    pd_corr = (f"{sig(_v(f, pd + 'correction_max_mm_max'))} mm, "
               f"{sig(_v(f, pd + 'correction_acceleration_max_max'))} m/s²")
    rows = [
        "| case | tracking rms [mm] | settling [s] | residual [mm] | largest correction |",
        "|---|---|---|---|---|",
        f"| `off` (every seed: without feedback the truth does not depend on the sensor noise) "
        f"| {off_rms:.2f} | {settle(off_ts)} | {sig(v('off', 'residual_mm'))} | — |",
        f"| `paper` ({gains('paper')}), seed 0 | {sig(v('paper', 'tracking_rms_mm'))} | "
        f"{settle(v('paper', 'settling_time_s'))} | {sig(v('paper', 'residual_mm'))} | "
        f"{corr('paper')} |",
        *([f"| `paper` at the paper's own ({gains('paper.own')}), outside the validated box "
           f"(`--allow-unstable-gains`), seed 0 | {sig(v('paper.own', 'tracking_rms_mm'))} | "
           f"{settle(v('paper.own', 'settling_time_s'))} | "
           f"{sig(v('paper.own', 'residual_mm'))} | {corr('paper.own')} |"]
          if "controller.paper.own.P" in f else []),
        f"| `paper+damping` ({gains('paper+damping', True)}), seeds {seeds[0]}–{seeds[-1]} | "
        f"{rng('tracking_rms_mm', 4)} (−{100 * reduction:.0f} %) | "
        f"{rng('settling_time_s')}{speedup} | {rng('residual_mm')} | {pd_corr} |",
        f"| shaper `zv`, `off` | {sig(v('zv.off', 'tracking_rms_mm'))} | "
        f"{settle(v('zv.off', 'settling_time_s'))} | {sig(v('zv.off', 'residual_mm'))} | — |",
        f"| shaper `zv` + `paper+damping` | {sig(v('zv.paper+damping', 'tracking_rms_mm'))} | "
        f"{settle(v('zv.paper+damping', 'settling_time_s'))} | "
        f"{sig(v('zv.paper+damping', 'residual_mm'))} | {corr('zv.paper+damping')} |",
        f"| m_E × 1.3: `zv` | {sig(v('mass1.3.zv.off', 'tracking_rms_mm'))} | "
        f"{settle(v('mass1.3.zv.off', 'settling_time_s'))} | "
        f"{sig(v('mass1.3.zv.off', 'residual_mm'))} | — |",
        f"| m_E × 1.3: `zv` + `paper+damping` (estimator and shaper nominal) | "
        f"{sig(v('mass1.3.zv.paper+damping', 'tracking_rms_mm'))} | "
        f"{settle(v('mass1.3.zv.paper+damping', 'settling_time_s'))} | "
        f"{sig(v('mass1.3.zv.paper+damping', 'residual_mm'))} | "
        f"{corr('mass1.3.zv.paper+damping')} |",
    ]
    for case, label in (("circle", "circle r = 5 cm, 2 s"),
                        ("p2p", "p2p (default waypoints, 1.5 s)")):
        a, b = f"{case}.off", f"{case}.paper+damping"
        cells = [" / ".join(fmt(v(x, key)) for x in (a, b)) for key, fmt in
                 (("tracking_rms_mm", sig), ("settling_time_s", settle), ("residual_mm", sig))]
        rows.append(f"| {label}: `off` / `paper+damping` | " + " | ".join(cells)
                    + f" | {corr(b)} |")
    return "\n".join(rows)


def _feedthrough_text(f: dict) -> str:
    pairs = [(_ctrl(f, m, "tracking_rms_mm"), _ctrl(f, f"{m}.table", "tracking_rms_mm"))
             for m in ("paper", "paper+damping")]
    within = max(abs(a - b) / a for a, b in pairs)
    (pe, pt), (de, dt) = pairs
    return (f"equal within {max(1, math.ceil(100 * within)):.0f} % (tracking rms `paper` "
            f"{sig(pe)} vs {sig(pt)} mm, `paper+damping` {sig(de)} vs {sig(dt)} mm, seed 0)")


def _highpass_text(f: dict) -> str:
    def case(c):
        return (f"{sig(_ctrl(f, c, 'tracking_rms_mm'))} mm rms, residual "
                f"{sig(_ctrl(f, c, 'residual_mm'))} mm, settling "
                f"{sig(_ctrl(f, c, 'settling_time_s'))} s")
    return (f"`paper+damping` with both at 0.5 Hz: {case('paper+damping.highpass0.5')}; at "
            f"2 Hz: {case('paper+damping.highpass2')}; bypassed: "
            f"{case('paper+damping.highpass0')}; the defaults: {case('paper+damping')}")


def _d20_text(f: dict) -> str:
    return (f"D = 20 passes the estimator's velocity noise as "
            f"{sig(_ctrl(f, 'paper+damping.D20', 'correction_acceleration_max'), 2)} m/s² of "
            f"acceleration corrections and costs the estimate "
            f"{sig(_ctrl(f, 'paper+damping.D20', 'ee_est_error_rms_mm'), 2)} mm rms; D = 10 keeps "
            f"it at {sig(_ctrl(f, 'paper+damping', 'ee_est_error_rms_mm'), 2)} mm")


def _without_gc_text(f: dict) -> str:
    parts = []
    for mode in ("paper", "paper+damping"):
        pre = f"stability.{mode}.without_compensation."
        gains = f"({_v(f, pre + 'P'):g}, {_v(f, pre + 'D'):g})"
        if _v(f, pre + "saturated"):
            what = (f"saturates the drives ({sig(_v(f, pre + 'tracking_rms_mm'))} mm rms, decay "
                    f"ratio {sig(_v(f, pre + 'decay_ratio'))})")
        else:
            what = ("is " + ("stable" if _v(f, pre + "stable") else "unstable")
                    + f" ({sig(_v(f, pre + 'tracking_rms_mm'))} mm rms)")
        parts.append(f"`{mode}` at {gains} {what}")
    return "; ".join(parts)


def _overshoot_text(f: dict) -> str:
    return (f"{sig(_ctrl(f, 'paper', 'residual_mm'))} vs {sig(_ctrl(f, 'off', 'residual_mm'))} "
            f"mm open loop, `paper` at ({_ctrl_gains(f, 'paper')})")


def _slow_motions_text(f: dict) -> str:
    def more(case):
        a = _ctrl(f, f"{case}.off", "tracking_rms_mm")
        b = _ctrl(f, f"{case}.paper+damping", "tracking_rms_mm")
        return f"{100 * (b / a - 1):+.0f} %"
    ts_off = _ctrl(f, "circle.off", "settling_time_s")
    ts_pd = _ctrl(f, "circle.paper+damping", "settling_time_s")
    return (f"tracking rms {more('circle')}, {more('p2p')}) while it still settles the circle "
            f"{ts_off / ts_pd:.0f}× faster")


def _at_rest_text(f: dict) -> str:
    parts = []
    for mode in ("paper", "damping", "paper+damping"):
        pre = f"at-rest.{mode}."
        n = len({k[len(pre):].split(".seed")[0] for k in f
                 if k.startswith(pre) and ".seed" in k})
        parts.append(f"`{mode}` {sig(_v(f, pre + 'worst_max_error_mm'), 2)} mm ({n} points)")
    seeds = sorted({int(k.rsplit(".seed", 1)[1].split(".")[0]) for k in f
                    if k.startswith("at-rest.") and ".seed" in k})
    return ("largest tip error at rest over the box's corners, edge midpoints and centre, 60 s, "
            f"seeds {seeds[0]}–{seeds[-1]}: " + ", ".join(parts))


# the controller section's sentences, inline
CONTROLLER_TEXT: dict[str, Callable[[dict], str]] = {
    "feedthrough-table": _feedthrough_text,
    "highpass-corners": _highpass_text,
    "damping-d20": _d20_text,
    "slow-motions": _slow_motions_text,
    "paper-overshoot": _overshoot_text,
}


# the README's front-door table: a few figures of the pages, each with the page it comes from
def render_headline_table(f: dict) -> str:
    pd = "controller.paper+damping."
    off_rms = _v(f, "controller.off.seed0.tracking_rms_mm")
    off_ts = _v(f, "controller.off.seed0.settling_time_s")
    pd_rms = _v(f, pd + "tracking_rms_mm_mean")
    pd_ts = _v(f, pd + "settling_time_s_mean")
    lo, hi = (_v(f, pd + f"tracking_rms_mm_{x}") for x in ("min", "max"))
    ts_lo, ts_hi = (_v(f, pd + f"settling_time_s_{x}") for x in ("min", "max"))
    gains = f"P {_v(f, pd + 'P'):g}, D {_v(f, pd + 'D'):g}, K {_v(f, pd + 'K'):g}"
    loop = [v["value"] for k, v in f.items()
            if k.startswith("bench.run") and k.endswith(".closed_loop_us_per_step")]
    if not loop:
        raise KeyError("bench.run*.closed_loop_us_per_step")
    rt = (math.floor(250.0 / max(loop)), math.floor(250.0 / min(loop)))
    factor = f"{rt[0]}" if rt[0] == rt[1] else f"{rt[0]}–{rt[1]}"
    settle = (f"settling {sig(off_ts)} s → {sig(ts_lo)}–{sig(ts_hi)} s"
              if off_ts is not None and pd_ts else "")
    seeds = sorted({int(k.split(".seed")[1].split(".")[0]) for k in f if k.startswith(pd + "seed")})
    est_seeds = ESTIMATOR_CASES["nominal"].seeds
    rows = [
        "| figure | value | details |",
        "|---|---|---|",
        f"| first bending mode of the rig, drives locked (`pinned`, n_e = 6) | "
        f"{sig(_v(f, 'model.pinned6.f1_hz'), 5)} Hz, ζ₁ = {sig(_v(f, 'model.pinned6.zeta1'), 3)} "
        "| [model](docs/model.md) |",
        "| end-effector estimate, the paper's 1-mode estimator, default line, seeds "
        f"{min(est_seeds)}–{max(est_seeds)} | "
        f"{sig(_v(f, 'estimator.nominal.rms_mean_mm'))} mm rms, mean over the seeds (worst "
        f"seed {sig(_v(f, 'estimator.nominal.rms_worst_mm'))}; rigid kinematics "
        f"{sig(_v(f, 'estimator.nominal.rigid_rms_mean_mm'))}) | [estimator](docs/estimator.md) |",
        f"| tracking error, default line, controller `off` → `paper+damping` ({gains}), "
        f"seeds {seeds[0]}–{seeds[-1]} | {off_rms:.2f} → {lo:.2f}–{hi:.2f} mm rms "
        f"(−{100 * (1 - pd_rms / off_rms):.0f} %){'; ' + settle if settle else ''} "
        "| [controller](docs/controller.md) |",
        f"| closed loop per 250 µs sample (emulator n_e = 6 + both filters + controller) | "
        f"{_bench_range(f, 'closed_loop_us_per_step', 3)} µs ({factor}× real time) "
        "| [architecture](docs/architecture.md#speed) |",
    ]
    return "\n".join(rows)


NONLINEAR_CASE_LABELS = {
    "line": "default line", "line_reversed": "line reversed",
    "line_fastest": "fastest line (drive limits)", "circle": "5 cm circle, 2 s",
    "p2p": "default p2p", "line_mismatch": "line, EI ×1.03, m_E ×1.10",
}


def render_nonlinearity_table(f: dict) -> str:
    """Truth × estimator kinematics × family × trajectory (issue 12 §2)."""
    rows = ["| case | exact − linear truth rms / max [mm] | linear truth, paper's estimator "
            "rms [mm] | exact truth: paper's (linear) n_e = 1 rms [mm] | second-order n_e = 1 "
            "rms mean / worst, max worst [mm] | NEES mean [min–max] | second-order n_e = 3 rms "
            "mean / worst [mm], NEES | clamped n_e = 4 linear / second-order rms [mm], NEES |",
            "|---|---|---|---|---|---|---|---|"]
    for case, label in NONLINEAR_CASE_LABELS.items():
        g = f"nonlinearity.{case}."
        x = g + "exact."
        p1 = x + "pinned1.second_order."
        p3 = x + "pinned3.second_order."
        rows.append(
            f"| {label} | {sig(_v(f, g + 'truths.rms_mm'))} / {sig(_v(f, g + 'truths.max_mm'))} "
            f"| {sig(_v(f, g + 'linear.pinned1.linear.seed0.rms_mm'))} "
            f"| {sig(_v(f, x + 'pinned1.linear.rms_mean_mm'))} "
            f"| {sig(_v(f, p1 + 'rms_mean_mm'))} / {sig(_v(f, p1 + 'rms_worst_mm'))}, "
            f"{sig(_v(f, p1 + 'max_worst_mm'))} "
            f"| {sig(_v(f, p1 + 'nees_mean'), 2)} [{sig(_v(f, p1 + 'nees_min'), 2)}–"
            f"{sig(_v(f, p1 + 'nees_max'), 2)}] "
            f"| {sig(_v(f, p3 + 'rms_mean_mm'))} / {sig(_v(f, p3 + 'rms_worst_mm'))}, "
            f"{sig(_v(f, p3 + 'nees_mean'), 2)} "
            f"| {sig(_v(f, x + 'clamped4.linear.seed0.rms_mm'))} / "
            f"{sig(_v(f, x + 'clamped4.second_order.seed0.rms_mm'))}, "
            f"{sig(_v(f, x + 'clamped4.second_order.seed0.nees'), 2)} |")
    return "\n".join(rows)


def render_nonlinearity_checks(f: dict) -> str:
    g = "nonlinearity."
    v = lambda k: _v(f, g + k)  # noqa: E731
    n = v("exact.elements")
    return (
        f"{n} elements: elastica (P L²/EI = 1) deflection {sig(v('elastica.deflection_per_L'), 4)}"
        f" L and shortening {sig(v('elastica.shortening_per_L'), 3)} L (the elastica: 0.3017 L, "
        f"0.0564 L); "
        f"drives locked at home f₁–f₄ within {sci(v('locked.f1_4_rel_error_max'))} and ζ₁–ζ₆ "
        f"within {sci(v('locked.zeta1_6_rel_error_max'))} (relative) of the 200-element FE "
        f"model; default line N vs 2N {sig(v(f'convergence.{n}_vs_{2 * n}.rms_mm'), 2)} mm rms, "
        f"2N vs 4N {sig(v(f'convergence.{2 * n}_vs_{4 * n}.rms_mm'), 2)} mm, N vs 4N "
        f"{sig(v(f'convergence.{n}_vs_{4 * n}.rms_mm'), 2)} mm rms / "
        f"{sig(v(f'convergence.{n}_vs_{4 * n}.max_mm'), 2)} mm max, gauge curvature "
        f"{sig(v('convergence.kappa_rms_per_sigma_max'), 2)} σ_κ rms "
        f"({sig(v('convergence.kappa_max_per_sigma_max'), 2)} σ_κ max); step T vs T/2 "
        f"{sci(v(f'convergence.{n}_vs_T2.max_mm'))} mm max; constraint residual ≤ "
        f"{sci(v('run.residual_max'))} after every sample; Exudyn (40 ANCF elements, prescribed "
        f"sleds): line {sci(v('exudyn.line.rms_mm'))} / {sci(v('exudyn.line.max_mm'))} mm, "
        f"p2p {sci(v('exudyn.p2p.rms_mm'))} / {sci(v('exudyn.p2p.max_mm'))} mm, circle "
        f"{sci(v('exudyn.circle.rms_mm'))} / {sci(v('exudyn.circle.max_mm'))} mm (rms / max); "
        f"spin-up beam peak tip deflection −{sig(abs(v('spinup.exact_peak_m')), 4)} m (Exudyn "
        f"−{sig(abs(v('spinup.exudyn_peak_m')), 4)} m, largest difference "
        f"{sci(v('spinup.max_difference_per_peak'))} of the peak), while the linear model "
        f"without geometric stiffening is at −"
        f"{sig(abs(v('spinup.linear_no_stiffening_at_8s_m')), 3)} m at 8 s and "
        f"{sci(v('spinup.linear_no_stiffening_at_12s_m'))} m at 12 s (it "
        f"diverges)")


def render_nonlinearity_closed_loop(f: dict) -> str:
    g = "nonlinearity.closed_loop."
    off, on = g + "off.seed0.", g + "paper+damping.seed0."
    rms_off, rms_on = _v(f, off + "tracking_rms_mm"), _v(f, on + "tracking_rms_mm")
    s_off, s_on = _v(f, off + "settling_time_s"), _v(f, on + "settling_time_s")
    speed = f"{sig(s_off / s_on, 2)}×" if s_off and s_on else "n/a"
    return (f"on the exact truth (seed 0, the paper's estimator): `paper+damping` "
            f"{sig(rms_on)} mm rms against {sig(rms_off)} mm off "
            f"(−{sig(100 * (1 - rms_on / rms_off), 2)} %), settling {sig(s_on)} s against "
            f"{sig(s_off)} s ({speed} faster); `zv` shaping residual "
            f"{sig(_v(f, g + 'zv.off.seed0.residual_mm'))} mm (controller off), "
            f"{sig(_v(f, g + 'zv.paper+damping.seed0.residual_mm'))} mm with `paper+damping`")


def _gain_points(f: dict, head: str) -> list[tuple[float, float, str]]:
    """(P, D, key) of the stability map's gain points under ``head`` (sorted by P, then D)."""
    keys = (k[len(head):-len(".stable")] for k in f
            if k.startswith(head + "P") and k.endswith(".stable"))
    return sorted((float(k[1:k.index("_D")]), float(k[k.index("_D") + 2:]), k) for k in keys)


def render_exact_stability(f: dict) -> str:
    """The stability map and the at-rest check of the gain box on the exact truth, with the
    points where the map differs from the linear truth's (group ``stability``, if present)."""
    g = "exact-stability."
    parts = []
    for mode in ("paper", "paper+damping"):
        pts = _gain_points(f, f"{g}{mode}.")
        unstable = [f"({P:g}, {D:g})" for P, D, k in pts if not _v(f, f"{g}{mode}.{k}.stable")]
        text = (f"`{mode}` {int(_v(f, f'{g}{mode}.stable_points'))} of {len(pts)} (P, D) points "
                f"stable (unstable: {', '.join(unstable) or 'none'})")
        linear = f"stability.{mode}."
        if all(f"{linear}{k}.stable" in f for _, _, k in pts):
            moved = [f"({P:g}, {D:g}) {'stable' if _v(f, f'{g}{mode}.{k}.stable') else 'unstable'}"
                     for P, D, k in pts
                     if _v(f, f"{g}{mode}.{k}.stable") != _v(f, f"{linear}{k}.stable")]
            text += (f"; against the linear truth's map: "
                     f"{', '.join(moved) + ' here' if moved else 'the same'}")
        parts.append(text)
    rest = []
    for mode in ("paper", "damping", "paper+damping"):
        keys = [k for k in f if k.startswith(f"{g}at_rest.{mode}.") and k.endswith(".stable")]
        bad = sum(1 for k in keys if not _v(f, k))
        rest.append(f"`{mode}` {len(keys) - bad} of {len(keys)} box points at rest, worst "
                    f"{sig(_v(f, f'{g}at_rest.{mode}.worst_max_error_mm'))} mm")
    return ("stability map of the default line on the exact truth (at-rest part on seed 0): "
            + "; ".join(parts) + ". At rest at home for 60 s at the gain box's points (seed 0, "
            "the tip within 0.5 mm): " + "; ".join(rest))


def render_fault_table(f: dict) -> str:
    """The fault table (group ``faults``): each kind on the default line, seed 0, controller
    off and paper+damping."""
    from server.studies.faults import FAULT_TABLE, TABLE_MODES

    def cell(name: str, mode: str) -> str:
        pre = f"faults.table.{name}.{mode}."
        det = _v(f, pre + "detected")
        delay = _v(f, pre + "detection_delay_s")
        d = (f"yes, {sig(1e3 * delay)} ms" if det and delay is not None
             else ("yes" if det else "no"))
        rec = _v(f, pre + "recovery_s")
        out = (f"{d} / {sig(_v(f, pre + 'peak_ee_est_error_mm'))} / "
               f"{'never' if rec is None else sig(rec)} / {int(_v(f, pre + 'divergences'))} / "
               f"{'yes' if _v(f, pre + 'latched') else 'no'}")
        if pre + "bias_recovery_s" in f:
            b = _v(f, pre + "bias_recovery_s")
            out += f"; bias < 0.2 σ_κ after {'never' if b is None else sig(b) + ' s'}"
        return out

    head = ("| fault (`--fault`) | " + " | ".join(f"`{m}`: detected (delay) / peak error [mm] "
                                                  f"/ recovery [s] / divergences / latched"
                                                  for m in TABLE_MODES) + " |")
    rows = [head, "|---|" + "---|" * len(TABLE_MODES)]
    for name, text in FAULT_TABLE.items():
        rows.append(f"| `{text}` | " + " | ".join(cell(name, m) for m in TABLE_MODES) + " |")
    return "\n".join(rows)


def render_fault_text(f: dict) -> str:
    """False alarms, the wrong start and the reset in motion (group ``faults``)."""
    total = int(_v(f, "faults.false_alarms.total"))
    worst = _v(f, "faults.wrong_start.worst_convergence_time_s")
    reset = _v(f, "faults.reset_in_motion.worst_convergence_s")
    return (f"False alarms: {total} detections and re-initialisations in all — seeds 0–9, "
            "nominal and mismatched truth (EI × 1.03, end-effector mass × 1.10), default line, "
            "circle and p2p, controller off and `paper+damping`, 20 s settle hold (120 runs), "
            "and the exact truth with the second-order n_e = 3 estimator (seed 0). Wrong start "
            "(`--estimator-start-error ±5,±1`, seeds 0–9, both modes, at rest before the "
            "default line's motion): the estimate within 0.5 mm from then to the motion's start "
            f"after at most {sig(worst)} s. The estimator reset in motion "
            "(`POST /api/estimator/reset`: the default line at 1.25 s and the circle at 2.0 s, "
            f"seeds 0–9, both modes): within 0.5 mm to the run's end after at most {sig(reset)} "
            "s.")


@dataclass(frozen=True)
class Renderer:
    render: Callable[[dict], str]
    groups: tuple[str, ...]


RENDERERS: dict[str, Renderer] = {
    "model-table": Renderer(render_model_table, ("model",)),
    "fig3-text": Renderer(render_fig3_text, ("fig3",)),
    "fig3-compliance": Renderer(render_fig3_compliance, ("fig3",)),
    "openloop-text": Renderer(render_openloop_text, ("openloop",)),
    "estimator-table": Renderer(render_estimator_table, ("estimator",)),
    "curvature-text": Renderer(render_curvature_text, ("estimator",)),
    **{name: Renderer(fn, ("estimator",)) for name, fn in ESTIMATOR_TEXT.items()},
    "speed-text": Renderer(render_speed_text, ("bench",)),
    "stability-table": Renderer(render_stability_table, ("stability",)),
    "controller-table": Renderer(render_controller_table, ("controller",)),
    **{name: Renderer(fn, ("controller",)) for name, fn in CONTROLLER_TEXT.items()},
    "without-gc": Renderer(_without_gc_text, ("stability",)),
    "at-rest-worst": Renderer(_at_rest_text, ("at-rest",)),
    "headline-table": Renderer(render_headline_table, ("model", "estimator", "controller",
                                                       "bench")),
    "nonlinearity-table": Renderer(render_nonlinearity_table, ("nonlinearity",)),
    "nonlinearity-checks": Renderer(render_nonlinearity_checks, ("nonlinearity",)),
    "nonlinearity-closed-loop": Renderer(render_nonlinearity_closed_loop, ("nonlinearity",)),
    "exact-stability": Renderer(render_exact_stability, ("exact-stability",)),
    "fault-table": Renderer(render_fault_table, ("faults",)),
    "fault-text": Renderer(render_fault_text, ("faults",)),
}
MARKER = re.compile(r"(<!-- figures:([a-z0-9-]+) -->)(.*?)(<!-- /figures -->)", re.DOTALL)


def render_text(text: str, doc: dict) -> tuple[str, list[str], dict[str, str]]:
    """Replace the content between every figures marker pair of ``text`` by its renderer's
    output. Returns (new text, rendered names, skipped names -> why)."""
    figs = doc["figures"]
    rendered: list[str] = []
    skipped: dict[str, str] = {}

    def sub(m: re.Match) -> str:
        name, body = m.group(2), m.group(3)
        r = RENDERERS.get(name)
        if r is None:
            skipped[name] = "no renderer of that name"
            return m.group(0)
        missing = [g for g in r.groups if g not in doc["groups"]]
        if missing:
            skipped[name] = f"group {', '.join(missing)} not in the figures file"
            return m.group(0)
        try:
            content = r.render(figs)
        except KeyError as err:
            skipped[name] = f"figure {err} missing"
            return m.group(0)
        lead = body[:len(body) - len(body.lstrip())]
        trail = body[len(body.rstrip()):]
        rendered.append(name)
        return f"{m.group(1)}{lead}{content}{trail}{m.group(4)}"

    return MARKER.sub(sub, text), rendered, skipped


def documents(root: Path) -> list[Path]:
    """The documents that carry figures markers: ``README.md`` and every ``docs/*.md``."""
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def render_file(doc: dict, path: Path) -> tuple[list[str], dict[str, str]]:
    """Render the marked sections of one document from ``doc`` in place (only between markers;
    re-read just before writing so that a concurrent edit elsewhere in the file is kept)."""
    for _ in range(5):
        before = path.read_text(encoding="utf-8")
        new, rendered, skipped = render_text(before, doc)
        if new == before:
            return rendered, skipped
        if path.read_text(encoding="utf-8") == before:
            tmp = path.with_name(path.name + ".figures.part")
            tmp.write_text(new, encoding="utf-8")
            tmp.replace(path)
            return rendered, skipped
    raise RuntimeError(f"{path.name} kept changing while rendering; run again")


def render_documents(doc: dict, paths: list[Path]) -> tuple[list[str], dict[str, str]]:
    """Render every document of ``paths`` (see :func:`render_file`). Returns the rendered
    names (in document order) and the skipped ones (name -> why, the document named)."""
    rendered: list[str] = []
    skipped: dict[str, str] = {}
    for path in paths:
        r, s = render_file(doc, path)
        rendered += r
        skipped.update({name: f"{why}, in {path.name}" if len(paths) > 1 else why
                        for name, why in s.items()})
    return rendered, skipped
