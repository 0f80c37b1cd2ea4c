"""Trajectory requests -> validated plans, in the server process.

A request (the body of ``POST /api/trajectories`` without its ``queue``/``approach`` flags) is
turned into trajectory objects, shaped, sampled and checked against the rig (reachability,
stroke, drive velocity and acceleration limits) here, outside the real-time loop: with a
shaper this includes a simulation of the planned response (~30 ms) that the paced loop could
not afford. The loop process receives the finished :class:`PlannedMotion` (picklable) and only
commits it at a sample boundary.

Order of the checks (the API's 422-before-409 rule): everything about the request itself
first (:class:`TrajectoryRejected`); only then whether it starts where the rig will be
(:class:`PoseConflict`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimator_core.model.kinematics import KinematicsError, inverse_kinematics
from estimator_core.motion.trajectories import (
    MIN_SEGMENT_LENGTH,
    CircleTrajectory,
    LineTrajectory,
    PointToPointTrajectory,
    TrajectoryError,
)
from estimator_core.params import HOME_POSE, ParameterError
from estimator_core.tunables import SHAPER_KINDS

POSE_TOLERANCE_M = 1e-4  # a trajectory must start within 0.1 mm of the tail pose
MAX_MOTION_S = 300.0  # longest accepted trajectory (holds and shaper tail included)
MAX_WAYPOINTS = 100
APPROACH_MIN_S = 0.5  # approach duration: max(0.5 s, 3 s/m x distance), lengthened x1.5
APPROACH_S_PER_M = 3.0  # until the drive limits hold (the default line: 0.18 m in 0.5 s)
TRAJECTORY_TYPES = ("line", "circle", "p2p")
_FIELDS = {
    "line": ({"end", "duration"}, {"start", "hold", "shaper"}),
    "circle": ({"center", "radius", "duration"}, {"turns", "hold", "shaper"}),
    "p2p": ({"waypoints", "duration"}, {"hold", "shaper"}),
}


@dataclass(frozen=True)
class TrajectorySpec:
    """One motion as both front ends describe it -- the CLI's options and the body of
    ``POST /api/trajectories`` -- once each has checked its own input and filled in its
    defaults: ``type`` (one of :data:`TRAJECTORY_TYPES`), the fields of that type (m, s), the
    holds before and after (``hold``). ``start_angle`` (rad) places a circle's first point."""

    type: str
    duration: float
    hold: float = 0.0
    start: tuple[float, float] | None = None  # line
    end: tuple[float, float] | None = None  # line
    center: tuple[float, float] | None = None  # circle
    radius: float | None = None  # circle
    turns: float = 1.0  # circle
    start_angle: float = math.pi / 2  # circle: the top
    waypoints: tuple[tuple[float, float], ...] | None = None  # p2p


def trajectory_from_spec(spec: TrajectorySpec):
    """The trajectory object of ``spec`` -- the one place a motion is built from a
    description (the CLI and the planner). Raises TrajectoryError / ParameterError (their
    messages say what is wrong) and ValueError for an unknown type."""
    hold = dict(hold_before=spec.hold, hold_after=spec.hold)
    if spec.type == "line":
        return LineTrajectory(start=spec.start, end=spec.end, duration=spec.duration, **hold)
    if spec.type == "circle":
        return CircleTrajectory(center=spec.center, radius=spec.radius, duration=spec.duration,
                                turns=spec.turns, start_angle=spec.start_angle, **hold)
    if spec.type == "p2p":
        return PointToPointTrajectory(waypoints=spec.waypoints, duration=spec.duration, **hold)
    raise ValueError(f"trajectory type must be one of {list(TRAJECTORY_TYPES)}, got "
                     f"{spec.type!r}")


class TrajectoryRejected(ValueError):
    """The request is invalid or infeasible (HTTP 422); nothing was changed."""


class PoseConflict(Exception):
    """The request is valid but does not start where the rig will be (HTTP 409)."""


@dataclass(frozen=True, eq=False)
class PlannedMotion:
    """One request, planned: its parts (an approach, then the motion; or the motion alone) as
    :class:`rig_emulator.loop.closedloop.TrajectoryPlan` s, committed back to back by the loop."""

    parts: tuple  # TrajectoryPlan, ...
    kind: str  # "line" | "circle" | "p2p" | "home"
    start: tuple[float, float]  # where the first part starts (must be the loop's tail pose)
    end: tuple[float, float]
    shaper: str
    approach: bool
    request: dict

    @property
    def duration_s(self) -> float:
        return float(sum(p.duration for p in self.parts))

    @property
    def n_samples(self) -> int:
        return int(sum(p.n_samples for p in self.parts))

    def summary(self) -> dict[str, Any]:
        return {"type": self.kind, "start": list(self.start), "end": list(self.end),
                "duration_s": self.duration_s, "shaper": self.shaper,
                "approach": self.approach, "parts": len(self.parts)}


def _point(value: Any, name: str) -> tuple[float, float]:
    arr = np.asarray(value, dtype=object)
    if arr.shape != (2,) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                    for v in arr):
        raise TrajectoryRejected(f"{name} must be [x, y] in metres, got {value!r}")
    x, y = float(arr[0]), float(arr[1])
    if not (math.isfinite(x) and math.isfinite(y)):
        raise TrajectoryRejected(f"{name} must be finite numbers, got {value!r}")
    return x, y


def _number(value: Any, name: str, *, positive: bool = False, unit: str = "s") -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise TrajectoryRejected(f"{name} must be a number [{unit}], got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise TrajectoryRejected(f"{name} must be finite, got {value!r}")
    if positive and v <= 0:
        raise TrajectoryRejected(f"{name} must be > 0 {unit}, got {v:g}")
    if not positive and v < 0:
        raise TrajectoryRejected(f"{name} must be >= 0 {unit}, got {v:g}")
    return v


def pose_text(p) -> str:
    """``(0.55, 0.70)``: the fewest decimals (2 to 4) that show the pose to 0.1 mm."""
    for digits in (2, 3, 4):
        if all(abs(round(float(v), digits) - float(v)) < 0.5 * POSE_TOLERANCE_M for v in p):
            break
    return f"({float(p[0]):.{digits}f}, {float(p[1]):.{digits}f})"


def _distance(a, b) -> float:
    return float(math.hypot(a[0] - b[0], a[1] - b[1]))


class TrajectoryPlanner:
    """Plans requests for one loop configuration (the same rig and estimator model as the loop
    process, so the shaped commands and planned responses are the ones the loop would make)."""

    def __init__(self, config=None):
        from estimator_core.estimation.estimator import Estimator
        from rig_emulator.loop.closedloop import ClosedLoopConfig

        self.config = ClosedLoopConfig() if config is None else config
        self.rig = self.config.emulator.rig
        self.basis = Estimator(self.rig, self.config.estimator).basis

    # -- building blocks ---------------------------------------------------------------------
    def _trajectory(self, spec: dict, tail_pose: tuple[float, float]):
        if not isinstance(spec, dict):
            raise TrajectoryRejected(f"a trajectory must be a JSON object, got "
                                     f"{type(spec).__name__}")
        kind = spec.get("type")
        if kind not in TRAJECTORY_TYPES:
            raise TrajectoryRejected(f"type must be one of {list(TRAJECTORY_TYPES)}, got "
                                     f"{kind!r}")
        required, optional = _FIELDS[kind]
        given = set(spec) - {"type"}
        unknown = given - required - optional
        if unknown:
            raise TrajectoryRejected(f"unknown field(s) {sorted(unknown)} for a {kind}; "
                                     f"allowed: {sorted(required | optional)}")
        missing = required - given
        if missing:
            raise TrajectoryRejected(f"a {kind} needs {sorted(missing)}")
        duration = _number(spec["duration"], "duration", positive=True)
        hold = _number(spec.get("hold", 0.0), "hold")
        try:
            if kind == "line":
                start = _point(spec["start"], "start") if spec.get("start") is not None \
                    else tuple(tail_pose)
                if _distance(start, tail_pose) <= POSE_TOLERANCE_M:
                    start = tuple(tail_pose)  # within tolerance: no step in the command
                end = _point(spec["end"], "end")
                if start == tuple(tail_pose) and _distance(start, end) <= MIN_SEGMENT_LENGTH:
                    raise TrajectoryRejected(
                        f"the rig is already at {pose_text(tail_pose)} m: a line needs an end "
                        f"point different from its start (send another \"end\")")
                traj = trajectory_from_spec(TrajectorySpec(
                    "line", duration, hold, start=start, end=end))
            elif kind == "circle":
                center = _point(spec["center"], "center")
                # the first point defaults to the tail pose: the circle starts at the angle of
                # the tail pose seen from the center (exactly the tail pose when it lies on the
                # circle; the top, like the CLI, when it is the center itself)
                dx, dy = tail_pose[0] - center[0], tail_pose[1] - center[1]
                angle = math.atan2(dy, dx) if math.hypot(dx, dy) > 1e-12 else math.pi / 2
                traj = trajectory_from_spec(TrajectorySpec(
                    "circle", duration, hold, center=center,
                    radius=_number(spec["radius"], "radius", positive=True, unit="m"),
                    turns=_number(spec.get("turns", 1.0), "turns", positive=True, unit="turns"),
                    start_angle=angle))
            else:
                wps = spec["waypoints"]
                if not isinstance(wps, (list, tuple)) or not 2 <= len(wps) <= MAX_WAYPOINTS:
                    raise TrajectoryRejected(f"waypoints must be a list of 2 to {MAX_WAYPOINTS} "
                                             f"[x, y] points, got {wps!r}")
                pts = tuple(_point(w, f"waypoints[{i}]") for i, w in enumerate(wps))
                if _distance(pts[0], tail_pose) <= POSE_TOLERANCE_M:
                    pts = (tuple(tail_pose), *pts[1:])
                traj = trajectory_from_spec(TrajectorySpec("p2p", duration, hold,
                                                           waypoints=pts))
        except (TrajectoryError, ParameterError) as err:
            raise TrajectoryRejected(str(err)) from err
        return kind, traj

    def _plan_one(self, traj, shaper: str, what: str = "trajectory"):
        from rig_emulator.loop.closedloop import plan_trajectory

        if traj.total_duration > MAX_MOTION_S:
            raise TrajectoryRejected(f"the {what} lasts {traj.total_duration:g} s; at most "
                                     f"{MAX_MOTION_S:g} s")
        for name, point in (("start", traj.start_point), ("end", traj.end_point)):
            try:  # the ends first: a clearer message than the first bad sample's
                inverse_kinematics(self.rig, np.asarray(point, dtype=float))
            except KinematicsError as err:
                raise TrajectoryRejected(f"the {what}'s {name}: {err}") from err
        try:
            plan = plan_trajectory(self.config, self.basis, traj, shaper)
        except (TrajectoryError, ParameterError, ValueError) as err:
            msg = str(err)
            raise TrajectoryRejected(msg if what == "trajectory" else f"{what}: {msg}") from err
        if plan.duration > MAX_MOTION_S:
            raise TrajectoryRejected(f"the shaped {what} lasts {plan.duration:g} s; at most "
                                     f"{MAX_MOTION_S:g} s")
        return plan

    def _approach(self, start, goal):
        """A rest-to-rest point-to-point motion start -> goal within the drive limits."""
        dist = _distance(start, goal)
        duration = max(APPROACH_MIN_S, APPROACH_S_PER_M * dist)
        last: Exception | None = None
        for _ in range(6):
            traj = PointToPointTrajectory(waypoints=(tuple(start), tuple(goal)),
                                          duration=duration, hold_before=0.0, hold_after=0.0)
            try:
                return self._plan_one(traj, "none", "approach")
            except TrajectoryRejected as err:
                if "limit" not in str(err):
                    raise  # unreachable on the way: a longer duration will not help
                last = err
                duration *= 1.5
        raise TrajectoryRejected(f"no approach within the drive limits: {last}")

    # -- requests ----------------------------------------------------------------------------
    def plan(self, spec: dict, tail_pose, *, approach: bool = False) -> PlannedMotion:
        """Plan a request starting at ``tail_pose`` (where the rig rests once the running and
        queued motions are over). Raises TrajectoryRejected, then PoseConflict."""
        tail = _point(list(tail_pose), "tail pose")
        if not isinstance(approach, bool):
            raise TrajectoryRejected(f"approach must be true or false, got {approach!r}")
        shaper = spec.get("shaper", "none") if isinstance(spec, dict) else "none"
        if shaper is None:
            shaper = "none"
        if shaper not in SHAPER_KINDS:
            raise TrajectoryRejected(f"shaper must be one of {list(SHAPER_KINDS)}, got "
                                     f"{shaper!r}")
        kind, traj = self._trajectory(spec, tail)
        main = self._plan_one(traj, shaper)
        start = tuple(float(v) for v in traj.start_point)
        parts: tuple = (main,)
        gap = _distance(start, tail)
        if gap > POSE_TOLERANCE_M:
            if not approach:
                raise PoseConflict(
                    f"the {kind} starts at ({start[0]:.4f}, {start[1]:.4f}) m, "
                    f"{gap * 1e3:.2f} mm from where the rig will be, ({tail[0]:.4f}, "
                    f"{tail[1]:.4f}) m; start there (omit 'start' for a line) or set "
                    f"\"approach\": true to move there first")
            parts = (self._approach(tail, start), main)
        end = tuple(float(v) for v in traj.end_point)
        return PlannedMotion(parts=parts, kind=kind, start=tail if len(parts) > 1 else start,
                             end=end, shaper=shaper, approach=len(parts) > 1,
                             request=dict(spec))

    def plan_home(self, tail_pose) -> PlannedMotion | None:
        """A point-to-point motion from ``tail_pose`` to the home pose (None: already there)."""
        tail = _point(list(tail_pose), "tail pose")
        if _distance(tail, HOME_POSE) <= POSE_TOLERANCE_M:
            return None
        plan = self._approach(tail, HOME_POSE)
        return PlannedMotion(parts=(plan,), kind="home", start=tail, end=tuple(HOME_POSE),
                             shaper="none", approach=False, request={"type": "home"})

    def warm_up(self) -> None:
        """Compile/load the kernels planning uses (a shaped plan runs the model emulator)."""
        self.plan({"type": "line", "end": [HOME_POSE[0] + 0.01, HOME_POSE[1]],
                   "duration": 0.2, "shaper": "zv"}, HOME_POSE)
