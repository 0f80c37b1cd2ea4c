"""Request and reply models of the REST API (pydantic; used by server/app.py only).

Requests forbid unknown fields and take finite JSON numbers only (no strings, no booleans for
numbers); lengths in m, times in s, frequencies in Hz. The tunable fields (gains, estimator
tuning) take their descriptions, units and bounds from :mod:`estimator_core.tunables` and are
checked by its :func:`~estimator_core.tunables.check` (the message the loop and the
dataclasses give too); ``/api/config`` ``gain_bounds`` is built from the same table.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from estimator_core.tunables import (
    CONTROLLER_MODES,
    CONTROLLER_TUNABLES,
    ESTIMATOR_NAMES,
    GAIN_NAMES,
    SHAPER_KINDS,
    TUNABLES,
    check,
)

Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
PositiveNumber = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)]
NonNegativeNumber = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0)]
Point = Annotated[tuple[Number, Number], Field(description="[x, y] in m")]
Flag = Annotated[bool, Field(strict=True)]
ShaperKind = Literal[SHAPER_KINDS]  # type: ignore[valid-type]
ControllerMode = Literal[CONTROLLER_MODES]  # type: ignore[valid-type]


def tunable_field(name: str) -> Any:
    """The optional request field of a tunable: its description, unit and range from the
    table (bounds in the schema; the check is :func:`estimator_core.tunables.check`)."""
    t = TUNABLES[name]
    text = f"{t.description}, in {t.bounds.text(t.unit)}"
    if t.unstable_bounds is not None:
        text = (f"{t.description}, in the validated (stable) box {t.bounds.text(t.unit)}; "
                f"up to {t.unstable_bounds.upper:g} {t.unit} with allow_unstable")
    b = t.allowed(allow_unstable=True)  # what a request may carry at all
    schema = {"exclusiveMinimum" if b.lower_open else "minimum": b.lower,
              "exclusiveMaximum" if b.upper_open else "maximum": b.upper}
    return Field(default=None, strict=True, allow_inf_nan=False, description=text,
                 json_schema_extra=schema)


class Request(BaseModel):
    """A request body: unknown fields are an error."""

    model_config = ConfigDict(extra="forbid")


# ----------------------------------------------------------------------------- trajectories


class _TrajectoryOptions(Request):
    shaper: ShaperKind | None = Field(  # type: ignore[valid-type]
        default=None, description="input shaping of the path parameter: none (default), zv, zvd")
    queue: Flag = Field(default=False, description="append after the running and queued "
                                                   "motions instead of refusing (409)")
    approach: Flag = Field(default=False, description="first move from the commanded pose to "
                                                      "the start when they differ")

    def spec(self) -> dict[str, Any]:
        """The planner's spec: the trajectory fields that were given (lists, not tuples)."""
        data = self.model_dump(exclude={"queue", "approach"}, exclude_none=True)
        return {k: _lists(v) for k, v in data.items()}


class LineRequest(_TrajectoryOptions):
    """A straight line from ``start`` (default: the commanded pose) to ``end``."""

    type: Literal["line"]
    start: Point | None = Field(default=None, description="[x, y] m; default: the pose where "
                                                          "the running and queued motions end")
    end: Point
    duration: PositiveNumber = Field(description="motion time in s, holds excluded")
    hold: NonNegativeNumber | None = Field(default=None, description="hold before and after "
                                                                     "the motion in s (default 0)")


class CircleRequest(_TrajectoryOptions):
    """A circle starting (and ending) at its top point, center + [0, radius], which must be
    the commanded pose (or approach)."""

    type: Literal["circle"]
    center: Point
    radius: PositiveNumber = Field(description="m")
    duration: PositiveNumber = Field(description="motion time in s, holds excluded")
    turns: PositiveNumber | None = Field(default=None, description="number of turns (default 1)")
    hold: NonNegativeNumber | None = Field(default=None, description="hold before and after "
                                                                     "the motion in s (default 0)")


class PointToPointRequest(_TrajectoryOptions):
    """Rest-to-rest moves through ``waypoints``, stopping at each."""

    type: Literal["p2p"]
    waypoints: list[Point] = Field(min_length=2, max_length=100,
                                   description="at least two [x, y] points in m, the first "
                                               "being the commanded pose (or approach)")
    duration: PositiveNumber = Field(description="motion time in s, holds excluded")
    hold: NonNegativeNumber | None = Field(default=None, description="hold before and after "
                                                                     "the motion in s (default 0)")


TrajectoryRequest = Annotated[LineRequest | CircleRequest | PointToPointRequest,
                              Field(discriminator="type")]
TRAJECTORY_MODELS: dict[str, type[Request]] = {
    "line": LineRequest, "circle": CircleRequest, "p2p": PointToPointRequest}


class StopRequest(Request):
    duration: PositiveNumber | None = Field(default=None, description="s until at rest "
                                                                      "(default: the loop's)")


# ----------------------------------------------------------------------------- tuning


class GainsUpdate(Request):
    """Any subset of the controller's tunable values; the others keep theirs. P and D outside
    the validated box are refused unless ``allow_unstable`` is true (then logged as an event
    and shown as a warning in the state)."""

    allow_unstable: Flag | None = Field(  # before the gains: their check reads it
        default=None, description="accept P, D outside the validated (stable) box, up to "
                                  f"{TUNABLES['P'].unstable_bounds.upper:g}; default false")
    P: float | None = tunable_field("P")
    D: float | None = tunable_field("D")
    K: float | None = tunable_field("K")
    velocity_error_hz: float | None = tunable_field("velocity_error_hz")
    acceleration_hz: float | None = tunable_field("acceleration_hz")
    gauge_hz: float | None = tunable_field("gauge_hz")
    return_frequency_hz: float | None = tunable_field("return_frequency_hz")

    @field_validator(*GAIN_NAMES)
    @classmethod
    def _checked(cls, value: float | None, info: ValidationInfo) -> float | None:
        if value is None:
            return value
        return check(info.field_name, value,
                     allow_unstable=bool(info.data.get("allow_unstable")))


class ControllerUpdate(Request):
    enabled: Flag
    mode: ControllerMode | None = Field(  # type: ignore[valid-type]
        default=None, description=f"one of {', '.join(CONTROLLER_MODES)}; default: unchanged "
                                  f"(the service starts in paper+damping, switched off)")


class EstimatorUpdate(Request):
    """Any subset of the estimator's tuning."""

    sigma_m: float | None = tunable_field("sigma_m")
    q_position: float | None = tunable_field("q_position")
    q_velocity: float | None = tunable_field("q_velocity")
    q_offset: float | None = tunable_field("q_offset")
    sigma_kappa: float | None = tunable_field("sigma_kappa")

    @field_validator(*ESTIMATOR_NAMES)
    @classmethod
    def _checked(cls, value: float | None, info: ValidationInfo) -> float | None:
        return value if value is None else check(info.field_name, value)


FAULT_KINDS = ("gauge-nan", "gauge-stuck", "gauge-offset", "gauge-burst", "encoder-glitch",
               "encoder-frozen", "drive-clamp")  # rig_emulator.plant.faults.FAULT_KINDS
FaultKind = Literal[FAULT_KINDS]  # type: ignore[valid-type]


class FaultRequest(Request):
    """One fault to inject into the emulated rig: the fields of ``flexrig simulate --fault
    KIND:TARGET:T0:DURATION[:PARAM]`` (docs/faults.md)."""

    kind: FaultKind = Field(description=f"one of {', '.join(FAULT_KINDS)}")  # type: ignore
    target: Literal["gauge1", "gauge2", "gauge3", "drive1", "drive2"] = Field(
        description="gauge1..gauge3 for the gauge kinds, drive1 or drive2 for the encoder and "
                    "drive kinds")
    t0: NonNegativeNumber | None = Field(
        default=None, description="start in s on the loop's clock (the state's t); default: "
                                  "the next sample")
    duration: NonNegativeNumber | None = Field(
        default=None, description="s; null or absent: to the end (inf); encoder-glitch takes "
                                  "0 (one sample)")
    param: Number | None = Field(
        default=None, description="the amplitude in sigma_kappa (gauge-offset, gauge-burst), "
                                  "the jump in m (encoder-glitch), the position in m "
                                  "(drive-clamp); the other kinds take none")


def given_fields(model: BaseModel) -> dict[str, Any]:
    """The fields a request set (None = not given)."""
    return {k: v for k, v in model.model_dump(exclude_none=True).items()}


def allowed_fields(model: type[BaseModel]) -> list[str]:
    return list(model.model_fields)


# ----------------------------------------------------------------------------- replies


class Reply(BaseModel):
    """A reply; more keys than documented may appear."""

    model_config = ConfigDict(extra="allow")


class AppliedReply(Reply):
    k: int | None = Field(description="sample index at which the loop applied the command")


class TrajectoryReply(AppliedReply):
    trajectory: dict[str, Any] | None = None
    queued: bool = False
    start_k: int | None = None
    end_k: int | None = None


class GainsReply(Reply):
    P: float | None = None
    D: float | None = None
    K: float | None = None
    velocity_error_hz: float | None = None
    acceleration_hz: float | None = None
    gauge_hz: float | None = None
    return_frequency_hz: float | None = None
    allow_unstable: bool = Field(default=False, description="P, D lie outside the validated "
                                                            "box, accepted explicitly")
    warning: str | None = Field(default=None, description="why the gains in effect may be "
                                                          "unstable (null inside the box)")


class AppliedGainsReply(GainsReply):
    k: int | None = Field(description="sample index at which the loop applied the command")


class StateReply(Reply):
    k: int
    t: float | None = None
    mode: str = Field(description="idle, running or fault")
    trajectory: dict[str, Any] | None = None
    queue: list[dict[str, Any]] = []
    commanded_pose: list[float | None] | None = None
    tail_pose: list[float | None] | None = None
    controller: dict[str, Any] | None = None
    gains: dict[str, Any] | None = None
    estimator: dict[str, Any] | None = None
    loop: dict[str, Any] = Field(description="loop statistics (rtf, lateness, overruns, ...)")
    view: dict[str, Any] | None = Field(
        default=None, description="the 3D view's deflection exaggeration: exaggeration (the "
                                  "factor drawn), exaggeration_auto (chosen automatically or "
                                  "set by a user); null without a 3D view")


class HealthReply(Reply):
    ok: bool
    heartbeat_age_s: float | None
    max_heartbeat_age_s: float
    loop_state: str
    message: str


class LoopConfig(BaseModel):
    speed: float
    batch: int
    period_s: float


class ConfigReply(Reply):
    viser_port: int | None
    token_required: bool
    channels: list[str]
    sample_rate_hz: float
    loop: LoopConfig
    truth: str = Field(description="the emulated rig's truth model: linear (the floating-frame "
                                   "modes) or exact (the geometrically exact beam); fixed at "
                                   "start (flexrig serve --truth, FLEXRIG_TRUTH), changing it "
                                   "is a restart")
    gain_bounds: dict[str, Any] | None = Field(
        default=None, description="per tunable gain: range [lo, hi] of the validated box, "
                                  "unit, symbol, description; allow_unstable_max: the limit "
                                  "of P and D with allow_unstable")


def gain_bounds() -> dict[str, Any]:
    """Per gain of :data:`estimator_core.tunables.CONTROLLER_TUNABLES`: ``range`` [lo, hi] and
    ``unit`` of the validated box (what the dashboard's fields take), ``symbol`` and
    ``description``; ``allow_unstable_max``: the limit of P and D with allow_unstable."""
    bounds: dict[str, Any] = {
        t.name: {"range": [t.bounds.lower, t.bounds.upper], "unit": t.unit,
                 "symbol": t.symbol, "description": t.description}
        for t in CONTROLLER_TUNABLES.values()}
    bounds["allow_unstable_max"] = max(t.unstable_bounds.upper
                                       for t in CONTROLLER_TUNABLES.values()
                                       if t.unstable_bounds is not None)
    return bounds


class ErrorBody(BaseModel):
    status: int
    kind: str = Field(description="validation, rejected, conflict, unauthorized, not_found, "
                                  "method_not_allowed, unavailable, timeout or internal")
    message: str = Field(description="what was wrong and what is allowed")
    errors: list[dict[str, Any]] | None = Field(
        default=None, description="validation: one entry {field, message} per problem")


class ErrorReply(BaseModel):
    error: ErrorBody


def _lists(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return [_lists(v) for v in value]
    return value
