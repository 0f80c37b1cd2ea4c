"""Typed schemas of the CLI's ``--json`` results: one ``TypedDict`` per command (and its
variants), the single statement of every key a script may read.

The CLI checks each result against its schema before printing it (:func:`conformance`), so a
key the code adds, drops or retypes without the schema is an error in the test suite, not a
silent change of the public interface; the contract snapshot (``tests/contract/cli_json.json``)
is extracted from these classes, never from runs.

Types: ``Number`` is a JSON number, or ``null`` where the value is not finite (the CLI prints
non-finite floats as ``null``) or not defined for the run (e.g. no settling within the hold);
``int``, ``bool``, ``str`` are exact; ``X | None`` may be ``null``; ``Any`` any JSON value (a
pinned figure's value); lists, ``dict[str, T]`` (objects keyed by a name, e.g. a figure group)
and nested schemas as written. Keys are required unless marked ``NotRequired``.
"""


import types
import typing
from typing import Any, NotRequired, TypedDict, Union

#: A JSON number, or null where it is not finite or not defined.
Number = float | None


class ModesResult(TypedDict):
    frequencies_hz: list[Number]
    damping_ratios: list[Number]
    family: str
    n_modes: int


class LineEcho(TypedDict):
    type: str
    start: list[float]
    end: list[float]
    duration: float
    hold: float
    total_duration_s: float


class CircleEcho(TypedDict):
    type: str
    center: list[float]
    radius: float
    duration: float
    turns: float
    hold: float
    total_duration_s: float


class PointToPointEcho(TypedDict):
    type: str
    waypoints: list[list[float]]
    duration: float
    hold: float
    total_duration_s: float


TrajectoryEcho = LineEcho | CircleEcho | PointToPointEcho


class FaultEcho(TypedDict):
    """One injected fault (``--fault``; docs/faults.md). ``duration`` null: to the end of the
    run (inf); ``param`` null for the kinds without one."""

    kind: str
    target: str
    t0: float
    duration: Number
    param: Number


class FaultOutcome(FaultEcho):
    """What the estimator made of one injected fault (``server.studies.faults``)."""

    sample: int
    detected: bool
    detection_delay_s: Number
    peak_ee_est_error_mm: Number
    recovery_s: Number


class EmulatorEcho(TypedDict):
    n_modes: int
    family: str
    seed: int
    sensors: str
    drives: str
    truth: str
    truth_ei_scale: float
    truth_ee_mass_scale: float
    record: str | None
    faults: NotRequired[list[FaultEcho]]


class EstimatorEcho(TypedDict):
    n_modes: int
    family: str
    kinematics: str
    sigma_ee_model_m: float
    gauges: list[int]
    integrator: str
    static_correction: bool


class HighPassEcho(TypedDict):
    gauge: float
    velocity_error: float
    acceleration: float


class ControllerEcho(TypedDict):
    mode: str
    P: float
    D: float
    K: float
    compensation: bool
    compensator: str
    feedthrough: str
    shaper: str
    tau_off_s: float
    highpass_hz: HighPassEcho
    settle_hold_s: float
    allow_unstable: bool
    warning: str | None


class RunMetrics(TypedDict):
    """One closed-loop run (``--controller off`` included): tracking, model, estimator
    (``server.studies.evaluation.EstimatedRun.metrics``) and controller figures."""

    duration_s: float
    steps: int
    tracking_error_rms_mm: Number
    tracking_error_max_mm: Number
    overshoot_mm: Number
    constraint_residual_max: Number
    newton_nonconverged: int
    wall_s: Number
    real_time_factor: Number
    emulator_newton_nonconverged: int
    ee_est_error_rms_mm: Number
    ee_est_error_max_mm: Number
    ee_rigid_error_rms_mm: Number
    ee_gaugefree_error_rms_mm: Number
    ee_static_error_rms_mm: Number
    curvature_est_error_rms: Number
    curvature_meas_error_rms: Number
    curvature_mode1_est_error_rms: Number
    curvature_est_vs_mode1_error_rms: Number
    curvature_bias_est: Number
    curvature_bias_meas: Number
    curvature_est_noise: Number
    curvature_meas_noise: Number
    curvature_est_max_step: Number
    nees_mean: Number
    nees_dim: int
    nis_mean: Number
    nis_dim: int
    estimator_residual_max: Number
    newton_iterations_max: int
    gauge_gated: int
    gauge_missing: int
    cholesky_repairs: int
    estimator_us_per_step: Number
    estimator_diverged: bool
    tracking_rms_mm: Number
    settling_time_s: Number
    residual_mm: Number
    correction_max_mm: Number
    correction_velocity_max: Number
    correction_acceleration_max: Number
    command_saturated_samples: int
    feedthrough_singular_samples: int
    fault_samples: int
    diverged: bool
    controller: str
    shaper: str
    simulated_s: Number
    faults: list[FaultOutcome]
    fault_detections: dict[str, int]  # per detector (estimator_core.estimation.fault_detection)
    estimator_reinitialisations: int
    estimator_fault_latched: bool  # at the run's end (the controller is off while latched)
    convergence_time_s: Number  # the estimate's error under 0.5 mm for good before the motion
    estimator_start_error_mm: list[float]  # --estimator-start-error TIP_MM, DRIVE_MM


class RunEchoes(TypedDict):
    trajectory: TrajectoryEcho
    config: EmulatorEcho
    estimator: EstimatorEcho
    controller_config: ControllerEcho


class SimulateResult(RunMetrics, RunEchoes):
    """``flexrig simulate --json`` (one run)."""


class SimulateComparison(RunEchoes):
    """``flexrig simulate --compare-controller --json``: the run without and with the
    controller, and the relative improvements (null where not defined)."""

    off: RunMetrics
    on: RunMetrics
    tracking_rms_reduction: Number
    residual_reduction: Number
    settling_speedup: Number


class TrackingPair(TypedDict):
    low: Number
    high: Number


class TruthComparison(TypedDict):
    """``compare-models --truth-a A --truth-b B``: B's end-effector path minus A's."""

    truth_a: str
    truth_b: str
    drives: str
    ee_deviation_rms_mm: Number
    ee_deviation_max_mm: Number
    mean_tip_shift_mm: list[Number]  # (x, y) mean of B - A
    mean_tip_shift_norm_mm: Number
    tracking_error_rms_mm: dict[str, Number]  # {"a": ..., "b": ...}


class CompareModelsResult(TypedDict):
    ee_deviation_rms_mm: Number
    ee_deviation_max_mm: Number
    higher_mode_curvature_rms: list[Number]
    curvature_deviation_rms: list[Number]
    tracking_error_rms_mm: TrackingPair
    low_modes: int
    high_modes: int
    drives: str
    trajectory: TrajectoryEcho
    truth_comparison: NotRequired[TruthComparison]


def _timings(*prefixes: str) -> dict[str, Any]:
    return {f"{p}_us_per_step{s}": Number for p in prefixes for s in ("", "_p10", "_p90")}


BenchResult = TypedDict("BenchResult", {  # noqa: UP013 (keys are built, not written)
    "batch_samples": int, "repeats": int, "statistic": str, "sample_time_us": float,
    "parts": list[str],
    **_timings("emulator1", "emulator6", "estimator", "filterpy_reference"),
    "filterpy_reference_steps": int, "speedup_vs_filterpy": Number,
    "filterpy_max_ee_difference_m": Number,
    **_timings("estimator6", "controller", "closed_loop"),
    **_timings("estimator_second_order"),
    **_timings("emulator_exact"),
})
BenchResult.__doc__ = "``flexrig bench --json`` (every part; see docs/cli.md)."

class StabilityPoint(TypedDict):
    """One gain point of the stability map (``rig_emulator.loop.closedloop.stability_point``)."""

    P: float
    D: float
    K: float
    compensation: bool
    stable: bool
    decay_ratio: Number
    growth_ratio: Number
    window_maxima_mm: list[Number]
    rest_window_maxima_mm: list[list[Number]]
    rest_max_mm: Number
    rest_growth_ratio: Number
    rest_seeds: list[int]
    rest_s: float
    tracking_rms_mm: Number
    residual_mm: Number
    settling_time_s: Number
    correction_max_mm: Number
    correction_acceleration_max: Number
    command_saturated_samples: int


class StabilityMapResult(TypedDict):
    mode: str
    truth: str
    seed: int
    hold_s: float
    rest_seeds: list[int]
    rest_s: float
    grid: list[StabilityPoint]
    without_compensation: StabilityPoint


class FigureGroupRun(TypedDict):
    status: str
    wall_s: float
    figures: int
    message: NotRequired[str]


class FigureMoved(TypedDict):
    figure: str
    pinned: Any
    value: Any
    tolerance: dict[str, Any]
    reason: str


class FigureTiming(TypedDict):
    figure: str
    pinned: Any
    now: Any


class FiguresBase(TypedDict):
    file: str
    source_hash: str
    check: bool
    groups: dict[str, FigureGroupRun]


class FiguresWritten(FiguresBase):
    """``flexrig figures [--only ...] --json``: computed, written and rendered."""

    written: bool
    rendered: list[str]
    skipped: dict[str, str]
    groups_from_other_sources: list[str]


class FiguresChecked(FiguresBase):
    """``flexrig figures --check --json``: computed and compared, nothing written."""

    pinned_source_hash: str
    ok: bool
    moved: list[FigureMoved]
    timings: list[FigureTiming]


class FiguresRendered(FiguresBase):
    """``flexrig figures --render --json``: the documents rendered from the file as it is."""

    pinned_source_hash: str
    rendered: list[str]
    skipped: dict[str, str]
    groups_from_other_sources: list[str]


class FiguresError(TypedDict):
    """``flexrig figures --json`` when it cannot run (exit code 2)."""

    error: str


#: command (as the contract names it) -> the schemas its result may take
SCHEMAS: dict[str, tuple[type, ...]] = {
    "flexrig modes": (ModesResult,),
    "flexrig simulate": (SimulateResult, SimulateComparison),
    "flexrig compare-models": (CompareModelsResult,),
    "flexrig stability-map": (StabilityMapResult,),
    "flexrig bench": (BenchResult,),
    "flexrig figures": (FiguresWritten, FiguresChecked, FiguresRendered, FiguresError),
}


# ----------------------------------------------------------------------------- checking


def _is_typeddict(t: Any) -> bool:
    return isinstance(t, type) and issubclass(t, dict) and hasattr(t, "__required_keys__")


def _hints(schema: type) -> dict[str, Any]:
    return typing.get_type_hints(schema, include_extras=True)


def _strip_not_required(t: Any) -> Any:
    return typing.get_args(t)[0] if typing.get_origin(t) is NotRequired else t


def _problems(t: Any, value: Any, where: str) -> list[str]:
    """What is wrong with ``value`` against the type ``t`` (empty: it conforms)."""
    t = _strip_not_required(t)
    origin = typing.get_origin(t)
    if t is Any:
        return []
    if origin in (Union, types.UnionType):
        options = typing.get_args(t)
        if any(not _problems(o, value, where) for o in options):
            return []
        return [f"{where}: {value!r:.60} is none of {describe(t)}"]
    if t is type(None):
        return [] if value is None else [f"{where}: expected null, got {value!r:.60}"]
    if _is_typeddict(t):
        if not isinstance(value, dict):
            return [f"{where}: expected an object, got {value!r:.60}"]
        hints = _hints(t)
        out = [f"{where}: key {k!r} missing" for k in sorted(t.__required_keys__)
               if k not in value]
        out += [f"{where}: key {k!r} is not in the schema {t.__name__}" for k in value
                if k not in hints]
        for k, v in value.items():
            if k in hints:
                out += _problems(hints[k], v, f"{where}.{k}")
        return out
    if origin is dict:
        if not isinstance(value, dict):
            return [f"{where}: expected an object, got {value!r:.60}"]
        key_t, item = typing.get_args(t)
        return [p for k, v in value.items() for p in _problems(item, v, f"{where}[{k!r}]")]
    if origin is list:
        if not isinstance(value, list):
            return [f"{where}: expected a list, got {value!r:.60}"]
        (item,) = typing.get_args(t)
        return [p for i, v in enumerate(value) for p in _problems(item, v, f"{where}[{i}]")]
    if t is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif t is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif t in (bool, str):
        ok = isinstance(value, t)
    else:
        raise TypeError(f"unsupported schema type {t!r} at {where}")
    return [] if ok else [f"{where}: expected {describe(t)}, got {value!r:.60}"]


def conformance(command: str, result: Any) -> list[str]:
    """Problems of a result (as printed: after the CLI's JSON conversion) against the schemas
    of ``command``; empty when it conforms to one of them."""
    found = []
    for schema in SCHEMAS[command]:
        problems = _problems(schema, result, schema.__name__)
        if not problems:
            return []
        found.append(problems)
    return min(found, key=len)


def describe(t: Any) -> Any:
    """A type as the contract snapshot records it: ``number``, ``integer``, ``boolean``,
    ``string``, ``null``, ``array[T]``, unions ``null|T`` (sorted), and an object as
    ``{key: {"type": ..., "required": bool}}`` (nested objects under ``fields``)."""
    t = _strip_not_required(t)
    origin = typing.get_origin(t)
    if t is Any:
        return "any"
    if origin is dict:
        inner = describe(typing.get_args(t)[1])
        return f"map[{inner}]" if isinstance(inner, str) else {"map": inner}
    if origin in (Union, types.UnionType):
        options = typing.get_args(t)
        if any(_is_typeddict(o) for o in options):
            return {"variants": {o.__name__: describe(o) for o in options}}
        parts = [describe(o) for o in options]
        names = sorted(set(parts), key=lambda n: (n != "null", n))
        return "|".join(names)
    if t is type(None):
        return "null"
    if _is_typeddict(t):
        hints = _hints(t)
        return {k: {"required": k in t.__required_keys__, **_node(hints[k])} for k in hints}
    if origin is list:
        inner = describe(typing.get_args(t)[0])
        return f"array[{inner}]" if isinstance(inner, str) else {"array": inner}
    return {float: "number", int: "integer", bool: "boolean", str: "string"}[t]


def _node(t: Any) -> dict[str, Any]:
    d = describe(t)
    if isinstance(d, str):
        return {"type": d}
    if "variants" in d:
        return {"type": "object", "variants": d["variants"]}
    if "array" in d:
        return {"type": "array[object]", "items": d["array"]}
    if "map" in d:
        return {"type": "map[object]", "values": d["map"]}
    return {"type": "object", "fields": d}


def contract() -> dict[str, Any]:
    """Every command's result schemas, as :func:`describe` writes them."""
    return {cmd: {s.__name__: describe(s) for s in schemas} for cmd, schemas in SCHEMAS.items()}
