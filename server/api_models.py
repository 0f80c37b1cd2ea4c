"""Request and reply models of the REST API (pydantic; used by server/app.py only).

Requests forbid unknown fields and take finite JSON numbers only (no strings, no booleans for
numbers); lengths in m, times in s, frequencies in Hz. The bounds of the gains come from
estimator_core.control.controller, so the API and the loop agree.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from estimator_core.control.controller import (
    CONTROLLER_MODES,
    D_BOUNDS,
    EXPLORE_BOUNDS,
    K_BOUNDS,
    P_BOUNDS,
    RETURN_BOUNDS_HZ,
)
from estimator_core.motion.shaping import SHAPER_KINDS

CORNER_BOUNDS_HZ = (0.0, 2.0)  # high-pass corners (0 = bypass), contract of set_gains
TRAJECTORY_TYPES = ("line", "circle", "p2p")

Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
PositiveNumber = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)]
NonNegativeNumber = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0)]
Point = Annotated[tuple[Number, Number], Field(description="[x, y] in m")]
Flag = Annotated[bool, Field(strict=True)]
ShaperKind = Literal[SHAPER_KINDS]  # type: ignore[valid-type]
ControllerMode = Literal[CONTROLLER_MODES]  # type: ignore[valid-type]


def _bounded(bounds: tuple[float, float], unit: str, what: str) -> Any:
    lo, hi = bounds
    return Field(default=None, strict=True, allow_inf_nan=False, ge=lo, le=hi,
                 description=f"{what}, in [{lo:g}, {hi:g}] {unit}")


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


def _gain_outside_box(bounds: tuple[float, float], unit: str, what: str) -> Any:
    lo, hi = bounds
    return Field(default=None, strict=True, allow_inf_nan=False, gt=EXPLORE_BOUNDS[0],
                 le=EXPLORE_BOUNDS[1],
                 description=f"{what}, in the validated (stable) box [{lo:g}, {hi:g}] {unit}; "
                             f"up to {EXPLORE_BOUNDS[1]:g} {unit} with allow_unstable")


class GainsUpdate(Request):
    """Any subset of the controller's tunable values; the others keep theirs. P and D outside
    the validated box are refused unless ``allow_unstable`` is true (then logged as an event
    and shown as a warning in the state)."""

    allow_unstable: Flag | None = Field(
        default=None, description="accept P, D outside the validated (stable) box, up to "
                                  f"{EXPLORE_BOUNDS[1]:g}; default false")
    P: float | None = _gain_outside_box(P_BOUNDS, "1/s^2", "PD stiffness gain")
    D: float | None = _gain_outside_box(D_BOUNDS, "1/s", "PD damping gain")
    K: float | None = _bounded(K_BOUNDS, "1/s", "modal damping gain")
    velocity_error_hz: float | None = _bounded(CORNER_BOUNDS_HZ, "Hz",
                                               "high-pass corner of the velocity error")
    acceleration_hz: float | None = _bounded(CORNER_BOUNDS_HZ, "Hz",
                                             "high-pass corner of the acceleration corrections")
    gauge_hz: float | None = _bounded(CORNER_BOUNDS_HZ, "Hz",
                                      "high-pass corner of the gauge signals (0 = bypass)")
    return_frequency_hz: float | None = _bounded(RETURN_BOUNDS_HZ, "Hz",
                                                 "return-to-zero frequency when switched off")

    @field_validator("P", "D")
    @classmethod
    def _inside_the_box(cls, value: float | None, info: ValidationInfo) -> float | None:
        if value is None or info.data.get("allow_unstable"):
            return value
        lo, hi = P_BOUNDS if info.field_name == "P" else D_BOUNDS
        unit = "1/s^2" if info.field_name == "P" else "1/s"
        if not lo <= value <= hi:
            raise ValueError(f"{value:g} is outside the validated (stable) box [{lo:g}, "
                             f"{hi:g}] {unit} (stability map, docs/controller.md); send "
                             f'"allow_unstable": true to use it anyway')
        return value


class ControllerUpdate(Request):
    enabled: Flag
    mode: ControllerMode | None = Field(  # type: ignore[valid-type]
        default=None, description=f"one of {', '.join(CONTROLLER_MODES)}; default: unchanged "
                                  f"(the service starts in paper+damping, switched off)")


class EstimatorUpdate(Request):
    """Any subset of the estimator's tuning (all > 0)."""

    sigma_m: PositiveNumber | None = Field(default=None, description="actuator filters' "
                                                                     "manoeuvre std, m/s^2")
    q_position: PositiveNumber | None = Field(default=None, description="process noise of the "
                                                                        "positions")
    q_velocity: PositiveNumber | None = Field(default=None, description="process noise of the "
                                                                        "velocities")
    q_offset: PositiveNumber | None = Field(default=None, description="random walk of the "
                                                                      "gauge offsets, (1/m)^2/s")
    sigma_kappa: PositiveNumber | None = Field(default=None, description="gauge noise std, 1/m")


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
    gain_bounds: dict[str, Any] | None = Field(
        default=None, description="per tunable gain: [lo, hi] and unit of the validated box; "
                                  "allow_unstable_max: the limit of P and D with "
                                  "allow_unstable")


def gain_bounds() -> dict[str, Any]:
    """The bounds of every tunable gain, from estimator_core.control.controller (one source)."""
    return {"P": {"range": list(P_BOUNDS), "unit": "1/s^2"},
            "D": {"range": list(D_BOUNDS), "unit": "1/s"},
            "K": {"range": list(K_BOUNDS), "unit": "1/s"},
            "velocity_error_hz": {"range": list(CORNER_BOUNDS_HZ), "unit": "Hz"},
            "acceleration_hz": {"range": list(CORNER_BOUNDS_HZ), "unit": "Hz"},
            "gauge_hz": {"range": list(CORNER_BOUNDS_HZ), "unit": "Hz"},
            "return_frequency_hz": {"range": list(RETURN_BOUNDS_HZ), "unit": "Hz"},
            "allow_unstable_max": EXPLORE_BOUNDS[1]}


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
