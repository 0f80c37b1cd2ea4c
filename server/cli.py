"""The ``flexrig`` command line: ``modes``, ``simulate``, ``stability-map``, ``compare-models``,
``bench``, ``figures``, ``serve``.

Every subcommand validates all of its arguments before it runs anything (and before it creates a
``--record`` file); a bad argument prints one message to stderr and exits with code 2.  With
``--json`` exactly one JSON object goes to stdout (non-finite numbers become ``null``); anything
else the libraries might print while computing is sent to stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from estimator_core.model.modes import MAX_MODES, MODE_FAMILIES
from estimator_core.motion.trajectories import validate_trajectory
from estimator_core.params import RigParameters
from estimator_core.tunables import CONTROLLER_MODES, FEEDTHROUGH_SOURCES, SHAPER_KINDS, TUNABLES
from server.jsonable import jsonable as _jsonable
from server.planning import TRAJECTORY_TYPES, TrajectorySpec, trajectory_from_spec

PROG = "flexrig"
SENSOR_PROFILES = ("default", "clean")
DRIVE_MODES = ("servo", "ideal")
SCALE_RANGE = (0.5, 2.0)

# defaults per trajectory type (m, s); the line is the paper's case, circle and p2p start at home
TRAJECTORY_DEFAULTS: dict[str, dict[str, Any]] = {
    "line": {"start": (0.40, 0.80), "end": (0.55, 0.70), "duration": 0.5, "hold": 1.0},
    "circle": {"center": (0.40, 0.75), "radius": 0.05, "duration": 2.0, "turns": 1.0,
               "hold": 1.0},
    "p2p": {"waypoints": ((0.40, 0.80), (0.50, 0.75), (0.45, 0.70)), "duration": 1.5,
            "hold": 1.0},
}
# which trajectory options each type takes (dest names)
TRAJECTORY_OPTIONS: dict[str, tuple[str, ...]] = {
    t: tuple(d) for t, d in TRAJECTORY_DEFAULTS.items()
}
_ALL_TRAJECTORY_OPTIONS = ("start", "end", "center", "radius", "turns", "waypoints", "duration",
                           "hold")

_VALUE_OPTIONS: set[str] = set()  # options that take a value (for negative-number values)
_NEGATIVE_VALUE = re.compile(r"^-(\d|\.\d)")


# ----------------------------------------------------------------------------- parsing helpers


class _Parser(argparse.ArgumentParser):
    """One-line error messages: what was wrong, and where to look for what is allowed."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def _positive(text: str) -> float:
    value = _finite(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def _non_negative(text: str) -> float:
    value = _finite(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def _scale(text: str) -> float:
    value = _finite(text)
    lo, hi = SCALE_RANGE
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(f"must lie in [{lo}, {hi}], got {text!r}")
    return value


def _integer(text: str, lo: int, hi: int | None = None) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < lo or (hi is not None and value > hi):
        allowed = f"in {lo}..{hi}" if hi is not None else f">= {lo}"
        raise argparse.ArgumentTypeError(f"must be an integer {allowed}, got {text!r}")
    return value


def _n_modes(text: str) -> int:
    return _integer(text, 1, MAX_MODES)


def _seed(text: str) -> int:
    return _integer(text, 0)


def _repeats(text: str) -> int:
    return _integer(text, 1)


def _point(text: str) -> tuple[float, float]:
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(
            f"expected X,Y in m (two numbers separated by a comma), got {text!r}")
    try:
        x, y = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected X,Y in m (two numbers separated by a comma), got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"X,Y must be finite numbers, got {text!r}")
    return (x, y)


def _two_numbers(text: str, expected: str) -> tuple[float, float]:
    """Two comma-separated numbers; else "expected {expected} (two numbers ...)"."""
    try:
        a, b = (float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected {expected} (two numbers separated by a comma), got {text!r}") from None
    return a, b


def _gains(text: str) -> tuple[float, float]:
    P, D = _two_numbers(text, "P,D in s^-2,s^-1")
    if not (math.isfinite(P) and math.isfinite(D)):
        raise argparse.ArgumentTypeError(f"P,D must be finite numbers, got {text!r}")
    return (P, D)


def _fault(text: str):
    from rig_emulator.plant.faults import parse_fault

    try:
        return parse_fault(text)
    except ValueError as err:  # ParameterError: names the part that is wrong
        raise argparse.ArgumentTypeError(f"{err} (in {text!r})") from None


def _start_error(text: str) -> tuple[float, float]:
    from rig_emulator.loop.closedloop import START_ERROR_LIMITS

    tip, drive = (1e3 * v for v in START_ERROR_LIMITS)
    a, b = _two_numbers(text, "TIP_MM,DRIVE_MM in mm")
    parts = text.split(",")
    if not (math.isfinite(a) and abs(a) <= tip):
        raise argparse.ArgumentTypeError(f"TIP_MM must be a number with |TIP_MM| <= {tip:g} mm, "
                                         f"got {parts[0]!r}")
    if not (math.isfinite(b) and abs(b) <= drive):
        raise argparse.ArgumentTypeError(f"DRIVE_MM must be a number with |DRIVE_MM| <= "
                                         f"{drive:g} mm, got {parts[1]!r}")
    return (a, b)


def _waypoints(text: str) -> tuple[tuple[float, float], ...]:
    items = [p for p in text.split(";") if p.strip()]
    if len(items) < 2:
        raise argparse.ArgumentTypeError(
            f"expected at least two points 'X,Y;X,Y;...' in m, got {text!r}")
    points = []
    for i, item in enumerate(items):
        try:
            points.append(_point(item.strip()))
        except argparse.ArgumentTypeError as err:
            raise argparse.ArgumentTypeError(f"waypoint {i + 1}: {err}") from None
    return tuple(points)


def _add_value(parser: argparse.ArgumentParser, *names: str, **kwargs: Any) -> None:
    _VALUE_OPTIONS.update(names)
    parser.add_argument(*names, **kwargs)


def _join_negative_values(argv: Sequence[str]) -> list[str]:
    """``--start -0.1,0.8`` -> ``--start=-0.1,0.8`` (argparse takes '-0.1,0.8' for an option)."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        if (tok in _VALUE_OPTIONS and i + 1 < len(argv)
                and _NEGATIVE_VALUE.match(argv[i + 1])):
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def _xy(point: tuple[float, float]) -> str:
    return f"{point[0]:g},{point[1]:g}"


def _gains_help() -> str:
    """``--gains`` help from the tunables table and the mode defaults (never copied)."""
    from estimator_core.control.controller import ControllerParameters

    p, d = TUNABLES["P"], TUNABLES["D"]
    paper, both = (ControllerParameters.for_mode(m) for m in ("paper", "paper+damping"))
    return (f"PD gains in {p.unit},{d.unit}, validated in P in {p.bounds.text('')} and "
            f"D in {d.bounds.text('')} (defaults: paper {paper.P:g},{paper.D:g}; "
            f"paper+damping {both.P:g},{both.D:g})")


def _damping_gain_help() -> str:
    from estimator_core.control.controller import ControllerParameters

    k = TUNABLES["K"]
    return (f"modal damping gain K in {k.unit}, added to 2 zeta_1 omega_1, in "
            f"{k.bounds.text('')} (default {ControllerParameters.for_mode('damping').K:g})")


def _add_json(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true",
                        help="print exactly one JSON object on stdout (non-finite numbers -> null)")


def _add_model_options(parser: argparse.ArgumentParser) -> None:
    _add_value(parser, "--n-modes", type=_n_modes, default=None, metavar="N",
               help=f"number of elastic modes of the long link, 1..{MAX_MODES}")
    _add_value(parser, "--family", choices=MODE_FAMILIES, default="pinned",
               help="mode family: 'pinned' (drives-locked modes, w(0) = w(l_J) = 0) or "
                    "'clamped' (cantilever modes with the tip mass); default pinned")


def _add_trajectory_options(parser: argparse.ArgumentParser) -> None:
    d = TRAJECTORY_DEFAULTS
    g = parser.add_argument_group(
        "trajectory", "desired end-effector motion (rest-to-rest C^3 profile, holds before and "
        "after); values in m and s. A negative first value needs no '=': --start -0.1,0.8")
    _add_value(g, "--trajectory", choices=TRAJECTORY_TYPES, default="line",
               help="line | circle | p2p (point-to-point through waypoints); default line")
    line, circle, p2p = d["line"], d["circle"], d["p2p"]
    _add_value(g, "--start", type=_point, metavar="X,Y",
               help=f"line: start point (default {_xy(line['start'])} = home)")
    _add_value(g, "--end", type=_point, metavar="X,Y",
               help=f"line: end point (default {_xy(line['end'])})")
    _add_value(g, "--center", type=_point, metavar="X,Y",
               help=f"circle: centre (default {_xy(circle['center'])}; the circle starts at "
                    "its top point)")
    _add_value(g, "--radius", type=_positive, metavar="R",
               help=f"circle: radius > 0 (default {circle['radius']:g})")
    _add_value(g, "--turns", type=_positive, metavar="N",
               help=f"circle: number of turns > 0 (default {circle['turns']:g})")
    wps = ";".join(_xy(p) for p in p2p["waypoints"])
    _add_value(g, "--waypoints", type=_waypoints, metavar="'X,Y;X,Y;...'",
               help=f"p2p: at least two points, stopping at each (default '{wps}'; quote it "
                    "for the shell)")
    _add_value(g, "--duration", type=_positive, metavar="S",
               help=f"motion time > 0 without the holds (default: line {line['duration']:g}, "
                    f"circle {circle['duration']:g}, p2p {p2p['duration']:g})")
    _add_value(g, "--hold", type=_non_negative, metavar="S",
               help="hold >= 0 before and after the motion, every type (default 1)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Live estimation monitoring for a flexible parallel manipulator "
                    "(after Morlock, Schröck, Burkhardt, Seifried, IFAC 2017).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True,
                                parser_class=_Parser)

    p = sub.add_parser("modes", help="eigenfrequencies of the drives-locked mechanism",
                       description="Natural frequencies and damping ratios of the "
                                   "drives-locked mechanism at the home pose.")
    _add_model_options(p)
    _add_json(p)
    p.set_defaults(func=_cmd_modes, _parser=p)

    p = sub.add_parser("simulate", help="feedforward run on the emulated rig, estimator and "
                                        "(optionally) the end-effector controller in the loop",
                       description="Run the rigid-model feedforward of a trajectory on the "
                                   "emulated rig with the estimator in the loop and, with "
                                   "--controller, the end-effector feedback; report the "
                                   "tracking, estimation and control figures.")
    _add_trajectory_options(p)
    g = p.add_argument_group("emulated rig")
    _add_model_options(g)
    _add_value(g, "--seed", type=_seed, default=0, metavar="S",
               help="seed of the sensor noise generator, integer >= 0 (default 0)")
    _add_value(g, "--sensors", choices=SENSOR_PROFILES, default="default",
               help="sensor profile: 'default' (noise, offsets, outliers) or 'clean'")
    _add_value(g, "--drives", choices=DRIVE_MODES, default="servo",
               help="drive model: 'servo' (30 Hz cascade with friction and the mechanism's "
                    "load) or 'ideal' (s follows the command)")
    _add_truth_option(g)
    lo, hi = SCALE_RANGE
    _add_value(g, "--truth-ei-scale", type=_scale, default=1.0, metavar="F",
               help=f"bending stiffness factor of the truth only, in [{lo}, {hi}] (default 1)")
    _add_value(g, "--truth-ee-mass-scale", type=_scale, default=1.0, metavar="F",
               help=f"end-effector mass/inertia factor of the truth only, in [{lo}, {hi}] "
                    "(default 1)")
    _add_value(g, "--record", metavar="FILE.csv", default=None,
               help="write one CSV row per sample (t, drives, end-effector, curvatures, ...)")
    from rig_emulator.plant.faults import FAULT_KINDS

    _add_value(g, "--fault", type=_fault, action="append", default=[],
               metavar="KIND:TARGET:T0:DURATION[:PARAM]",
               help=f"inject a fault (repeatable): KIND one of {', '.join(FAULT_KINDS)}; "
                    "TARGET gauge1..gauge3 or drive1, drive2; T0 and DURATION in s (inf: to "
                    "the end; encoder-glitch takes 0: one sample); PARAM the amplitude in "
                    "sigma_kappa for gauge-offset and gauge-burst, in m for encoder-glitch, the "
                    "position in m for drive-clamp (docs/faults.md)")
    g = p.add_argument_group("estimator", "actuator UKFs + DAE UKF on the rig's measurements")
    _add_value(g, "--estimator-modes", type=_n_modes, default=1, metavar="N",
               help=f"elastic modes of the estimator's model, 1..{MAX_MODES} (default 1, the "
                    "paper's; 1 mode uses the middle gauge, more use all three)")
    _add_value(g, "--estimator-family", choices=MODE_FAMILIES, default="pinned",
               help="mode family of the estimator's model (default pinned)")
    from estimator_core.estimation.dae_ukf import KINEMATICS

    _add_value(g, "--estimator-kinematics", choices=KINEMATICS, default="linear",
               help="the estimator model's kinematics: 'linear' (the paper's) or "
                    "'second-order' (the link's axial shortening in the end-effector output "
                    "and the joint constraint; docs/geometric-nonlinearity.md)")
    _add_value(g, "--estimator-start-error", type=_start_error, default=(0.0, 0.0),
               metavar="TIP_MM,DRIVE_MM",
               help="a wrong start: the truth is released at t = 0 from a static tip "
                    "deflection of TIP_MM along e_2 while the estimator starts at rest "
                    "undeformed, its drive states DRIVE_MM off the truth (default 0,0)")
    _add_value(g, "--plot", metavar="OUT.png", default=None,
               help="draw the Fig. 4/5 analogues (curvature measured/estimated/true, "
                    "estimated vs true tracking error) to a PNG file; with "
                    "--compare-controller the Fig. 7 analogue (error norm off/on, paths)")
    g = p.add_argument_group("controller", "end-effector feedback on the estimate (section 5) "
                             "and input shaping")
    _add_value(g, "--controller", choices=CONTROLLER_MODES, default=None,
               help="off (default), paper (PD (18) + G_c (19)), damping (modal damping of the "
                    "first mode), paper+damping")
    _add_value(g, "--gains", type=_gains, default=None, metavar="P,D", help=_gains_help())
    _add_value(g, "--damping-gain", type=_finite, default=None, metavar="K",
               help=_damping_gain_help())
    g.add_argument("--allow-unstable-gains", action="store_true",
                   help="accept --gains outside the validated (stable) box, up to "
                        f"{TUNABLES['P'].unstable_bounds.upper:g}; the "
                        "run reports a warning (e.g. the paper's own 5,20 self-excites here)")
    _add_value(g, "--shaper", choices=SHAPER_KINDS, default="none",
               help="input shaping of the feedforward's path parameter: none, zv, zvd")
    g.add_argument("--no-compensation", action="store_true",
                   help="leave out the bending-mode compensation G_c (19)")
    _add_value(g, "--compensator", choices=("model", "paper"), default="model",
               help="numerator of G_c: the model's drives-locked first mode (default) or the "
                    "paper's constants 246.1 s^-2 and 0.228 s^-1")
    _add_value(g, "--feedthrough", choices=FEEDTHROUGH_SOURCES, default="exact",
               help="D_r (17): exact at the estimated drive positions every sample (default) or "
                    "the paper's table of 101 linearisations along the trajectory")
    _add_value(g, "--settle-hold", type=_non_negative, default=60.0, metavar="S",
               help="hold appended after the trajectory to measure settling_time_s "
                    "(default 60 s; 0 = only the trajectory's own hold)")
    g.add_argument("--compare-controller", action="store_true",
                   help="run 'off' and the --controller mode (default paper+damping) on the "
                        "same seed and report both and the improvement")
    _add_json(p)
    p.set_defaults(func=_cmd_simulate, _parser=p)

    from rig_emulator.loop.closedloop import REST_DURATION_S, REST_SEEDS, STABILITY_D, STABILITY_P

    grid = (f"P in {{{', '.join(f'{v:g}' for v in STABILITY_P)}}} s^-2 x D in "
            f"{{{', '.join(f'{v:g}' for v in STABILITY_D)}}} s^-1")
    p = sub.add_parser("stability-map", help="PD gain map of the end-effector controller",
                       description="Closed-loop runs of the default line (truth n_e = 6, servo "
                                   "drives, default sensors, estimator n_e = 1 in the loop) for "
                                   f"{grid}, each also started at rest at home on "
                                   f"{len(REST_SEEDS)} seeds: stable or not, tracking rms, "
                                   "residual, largest corrections; and the mode's default "
                                   "gains without G_c. Stable: finite, never saturated, the "
                                   "error decays after the motion, no 2 s-window maximum "
                                   "above 0.5 mm exceeds an earlier one by more than 5 %, and "
                                   "at rest the tip stays within 0.5 mm.")
    _add_value(p, "--controller", choices=("paper", "paper+damping"), default="paper",
               help="controller mode of the map (default paper)")
    _add_truth_option(p)
    _add_value(p, "--seed", type=_seed, default=0, metavar="S",
               help="seed of the sensor noise (default 0)")
    _add_value(p, "--settle-hold", type=_non_negative, default=20.0, metavar="S",
               help="hold after the motion over which stability is judged (default 20 s)")
    _add_value(p, "--rest-s", type=_non_negative, default=REST_DURATION_S, metavar="S",
               help=f"duration of each at-rest check (default {REST_DURATION_S:g} s; 0 leaves "
                    "the at-rest checks out)")
    _add_value(p, "--rest-seeds", type=_seed, default=len(REST_SEEDS), metavar="N",
               help=f"number of at-rest checks, seeds 0..N-1 (default {len(REST_SEEDS)})")
    _add_json(p)
    p.set_defaults(func=_cmd_stability_map, _parser=p)

    p = sub.add_parser("compare-models", help="1-mode vs 6-mode model under the same feedforward",
                       description="The paper's Fig. 3: end-effector deviation between the "
                                   "1-mode and the 6-mode model under the same feedforward "
                                   "(ideal drives, clean sensors), and the rms curvature "
                                   "modes 2-6 put into each gauge. With --truth-a/--truth-b "
                                   "also the path difference between two truths of the rig "
                                   "(rms, max, mean tip shift).")
    _add_trajectory_options(p)
    from rig_emulator.plant.emulator import TRUTH_MODELS

    g = p.add_argument_group("truths", "compare two models of the rig under the same "
                             "feedforward (ideal drives, clean sensors)")
    _add_value(g, "--truth-a", choices=TRUTH_MODELS, default=None,
               help="first truth (default linear when --truth-b is given)")
    _add_value(g, "--truth-b", choices=TRUTH_MODELS, default=None,
               help="second truth (default exact when --truth-a is given)")
    _add_json(p)
    p.set_defaults(func=_cmd_compare_models, _parser=p)

    p = sub.add_parser("bench", help="time the emulator and the estimator per sample",
                       description="Median wall time per sample of the emulated rig (n_e = 1 "
                                   "and 6, and the geometrically exact truth) and of the "
                                   "estimator (n_e = 1 and 6) on batches of 40 samples of the "
                                   "default line, and of the filterpy reference build of the "
                                   "same estimator in the same run.")
    _add_value(p, "--repeats", type=_repeats, default=None, metavar="N",
               help="timed batches per measurement, integer >= 1 (default 500)")
    _add_json(p)
    p.set_defaults(func=_cmd_bench, _parser=p)

    from server.studies.figure_groups import GROUPS

    p = sub.add_parser("figures", help="compute every figure the README and docs/ state, pin "
                                       "them in docs/figures.json and render their tables",
                       description="Run every measurement the README and docs/ state (groups: "
                                   f"{', '.join(GROUPS)}; the whole set takes tens of "
                                   "minutes), write docs/figures.json stamped with a hash of "
                                   "the numerical sources and render the marked tables of "
                                   "README.md and docs/*.md from it. --check recomputes and "
                                   "compares instead (exit code 1 and a table of what moved "
                                   "beyond its tolerance; timings are reported, not compared).")
    p.add_argument("--check", action="store_true",
                   help="recompute and compare with docs/figures.json; writes nothing")
    p.add_argument("--render", action="store_true",
                   help="only render the marked sections of README.md and docs/*.md from "
                        "docs/figures.json as it is (no computation)")
    _add_value(p, "--only", type=_figure_groups, default=None, metavar="GROUP,...",
               help="only these groups (comma-separated); the others stay as they are in the "
                    "file")
    _add_json(p)
    p.set_defaults(func=_cmd_figures, _parser=p)

    p = sub.add_parser("serve", help="live dashboard: the emulated rig in real time with REST "
                                     "API, telemetry WebSocket and 3D view",
                       description="Run the emulated rig, estimator and controller in real time "
                                   "(resting at home, 0.40,0.80 m) behind a REST API (/api, "
                                   "docs at /docs), the telemetry WebSocket and the dashboard "
                                   "(/), and a 3D view. Flags override the environment "
                                   "variables FLEXRIG_HOST, FLEXRIG_PORT, FLEXRIG_VISER_PORT, "
                                   "FLEXRIG_SPEED, FLEXRIG_TOKEN, FLEXRIG_TRUTH. Stop with "
                                   "Ctrl-C.")
    _add_value(p, "--host", default=None, metavar="HOST",
               help="address both servers bind (default 127.0.0.1, local only); anything but "
                    "localhost requires a token for changes")
    _add_value(p, "--port", default=None, metavar="PORT",
               help="HTTP port, 1..65535 (default 8000)")
    _add_value(p, "--viser-port", default=None, metavar="PORT",
               help="port of the 3D view (viser), 1..65535; 0 disables it (default 8080)")
    _add_value(p, "--speed", default=None, metavar="F",
               help="simulated seconds per wall second, in [0.01, 100] (default 1 = real time)")
    _add_value(p, "--token", default=None, metavar="TOKEN",
               help="token clients send as 'Authorization: Bearer TOKEN' to change anything "
                    "(at least 8 characters); generated and printed when the host is not "
                    "localhost and none is given")
    _add_value(p, "--seed", default=None, metavar="S",
               help="seed of the sensor noise generator, integer >= 0 (default 0)")
    _add_value(p, "--truth", default=None, metavar="MODEL",
               help="model of the emulated rig: 'linear' (floating-frame modes, the "
                    "estimator's own kinematics) or 'exact' (geometrically exact beam); fixed "
                    "for the server's life, changing it is a restart (default linear)")
    p.set_defaults(func=_cmd_serve, _parser=p)
    return parser


# ----------------------------------------------------------------------------- output




def _format(value: Any) -> str:
    if isinstance(value, dict):
        return ", ".join(f"{k}={_format(v)}" for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_format(v) for v in value) + "]"
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.6g}"
    return "-" if value is None else str(value)


def _print_table(rows: dict[str, Any]) -> None:
    width = max((len(k) for k in rows), default=0)
    for key, value in rows.items():
        print(f"  {key:<{width}}  {_format(value)}")


def _json_result(args: argparse.Namespace, result: dict) -> str:
    """The ``--json`` text of a result, checked against the command's typed schema
    (:mod:`server.cli_results`): a key the code and the schema disagree on is a bug, raised here
    rather than printed as a silent change of the public interface."""
    from server.cli_results import conformance

    plain = _jsonable(result)
    problems = conformance(args._parser.prog, plain)
    if problems:
        raise RuntimeError(f"{args._parser.prog} --json result does not match its schema in "
                           "server/cli_results.py: " + "; ".join(problems[:5]))
    return json.dumps(plain, indent=2, allow_nan=False)


def _emit(args: argparse.Namespace, result: dict, text: Callable[[dict], None]) -> None:
    if args.json:
        print(_json_result(args, result))
    else:
        text(result)


@contextlib.contextmanager
def _stdout_to_stderr(active: bool) -> Iterator[None]:
    """While computing with --json, send whatever is printed (Python or C level) to stderr."""
    if not active:
        yield
        return
    saved = None
    try:
        sys.stdout.flush()
        saved = os.dup(1)
        os.dup2(2, 1)
    except (OSError, ValueError, AttributeError):
        saved = None
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        if saved is not None:
            with contextlib.suppress(OSError, ValueError, AttributeError):
                sys.stderr.flush()
            os.dup2(saved, 1)
            os.close(saved)


def _fail(args: argparse.Namespace, message: str) -> None:
    """A validation error: one line on stderr, exit code 2 (raises SystemExit)."""
    args._parser.error(message)


# ----------------------------------------------------------------------------- validation


def _trajectory_from_args(args: argparse.Namespace):
    """The trajectory and its echo; raises SystemExit(2) on a bad or infeasible trajectory."""
    kind = args.trajectory
    allowed = TRAJECTORY_OPTIONS[kind]
    for name in _ALL_TRAJECTORY_OPTIONS:
        if getattr(args, name) is not None and name not in allowed:
            takes = ", ".join("--" + a for a in allowed)
            users = [t for t in TRAJECTORY_TYPES if name in TRAJECTORY_OPTIONS[t]]
            _fail(args, f"--{name} applies to --trajectory {' / '.join(users)} only; "
                        f"--trajectory {kind} takes {takes}")
    opts = {name: (getattr(args, name) if getattr(args, name) is not None else default)
            for name, default in TRAJECTORY_DEFAULTS[kind].items()}
    try:
        traj = trajectory_from_spec(TrajectorySpec(type=kind, **opts))
        _check_rest_poses(kind, traj)
        validate_trajectory(RigParameters(), traj)
    except ValueError as err:  # TrajectoryError, KinematicsError, ParameterError
        _fail(args, f"invalid {kind} trajectory: {err}")
    echo: dict[str, Any] = {"type": kind}
    for name, value in opts.items():
        echo[name] = ([list(p) for p in value] if name == "waypoints"
                      else list(value) if isinstance(value, tuple) else value)
    echo["total_duration_s"] = traj.total_duration
    return traj, echo


def _check_rest_poses(kind: str, traj) -> None:
    """The poses the motion rests at (start, end, every waypoint) first, as the API does: an
    unreachable end point is reported as unreachable, not as the first sample on the way to
    it that comes too close to a singularity. Raises KinematicsError naming the option."""
    from estimator_core.model.kinematics import KinematicsError, inverse_kinematics

    if kind == "line":
        poses = [("--start", traj.start_point), ("--end", traj.end_point)]
    elif kind == "circle":
        poses = [("the circle's first point (--center, --radius)", traj.start_point)]
    else:
        poses = [(f"waypoint {i + 1} of --waypoints", p) for i, p in enumerate(traj.waypoints)]
    rig = RigParameters()
    for name, point in poses:
        try:
            inverse_kinematics(rig, np.asarray(point, dtype=float))
        except KinematicsError as err:
            raise KinematicsError(f"{name}: {err}") from err


def _check_record_path(args: argparse.Namespace) -> Path | None:
    if args.record is None:
        return None
    path = Path(args.record)
    if not path.name or path.is_dir():
        _fail(args, f"--record {args.record!r} is a directory; give a file name such as "
                    "run.csv")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        _fail(args, f"--record {args.record!r}: directory {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK):
        _fail(args, f"--record {args.record!r}: directory {str(parent)!r} is not writable")
    return path


def _check_plot_path(args: argparse.Namespace) -> Path | None:
    if getattr(args, "plot", None) is None:
        return None
    path = Path(args.plot)
    if path.suffix.lower() != ".png":
        _fail(args, f"--plot {args.plot!r}: give a .png file name")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        _fail(args, f"--plot {args.plot!r}: directory {str(parent)!r} does not exist or is "
                    "not writable")
    return path


# ----------------------------------------------------------------------------- subcommands


def _cmd_modes(args: argparse.Namespace) -> int:
    from estimator_core.model.analysis import drives_locked_modes
    from estimator_core.model.modes import modal_basis

    n_modes = 6 if args.n_modes is None else args.n_modes
    with _stdout_to_stderr(args.json):
        modes = drives_locked_modes(modal_basis(RigParameters(), args.family, n_modes))
    result = {
        "frequencies_hz": [float(f) for f in modes.frequencies_hz],
        "damping_ratios": [float(z) for z in modes.damping_ratios],
        "family": args.family,
        "n_modes": n_modes,
    }

    def text(r: dict) -> None:
        print(f"drives-locked modes at the home pose ({r['family']} family, "
              f"{r['n_modes']} modes)")
        print(f"  {'mode':>4}  {'f [Hz]':>10}  {'zeta':>10}")
        for i, (f, z) in enumerate(zip(r["frequencies_hz"], r["damping_ratios"],
                                       strict=True)):
            print(f"  {i + 1:>4}  {f:>10.4f}  {z:>10.5f}")

    _emit(args, result, text)
    return 0


def _add_truth_option(g) -> None:
    from rig_emulator.plant.emulator import TRUTH_MODELS

    _add_value(g, "--truth", choices=TRUTH_MODELS, default="linear",
               help="model of the emulated rig: 'linear' (floating-frame modes, the "
                    "estimator's own kinematics) or 'exact' (geometrically exact beam; see "
                    "docs/geometric-nonlinearity.md); default linear")


def _emulator_config(args: argparse.Namespace):
    from rig_emulator.plant.emulator import EmulatorConfig
    from rig_emulator.plant.sensors import SensorParameters

    n_modes = 6 if args.n_modes is None else args.n_modes
    faults = tuple(getattr(args, "fault", None) or ())
    try:
        config = EmulatorConfig(n_modes=n_modes, family=args.family, drives=args.drives,
                                truth=args.truth,
                                sensors=SensorParameters.profile(args.sensors),
                                ei_scale=args.truth_ei_scale,
                                ee_mass_scale=args.truth_ee_mass_scale, faults=faults)
    except ValueError as err:  # ParameterError
        _fail(args, f"invalid emulator configuration: {err}")
    echo = {"n_modes": n_modes, "family": args.family, "seed": args.seed,
            "sensors": args.sensors, "drives": args.drives, "truth": args.truth,
            "truth_ei_scale": args.truth_ei_scale,
            "truth_ee_mass_scale": args.truth_ee_mass_scale,
            "record": args.record}
    if hasattr(args, "fault"):
        echo["faults"] = [f.as_dict() for f in faults]
    return config, echo


def _estimator_params(args: argparse.Namespace):
    from estimator_core.estimation.dae_ukf import DaeUkfParameters
    from estimator_core.estimation.estimator import EstimatorParameters

    try:
        params = EstimatorParameters(dae=DaeUkfParameters(
            n_modes=args.estimator_modes, family=args.estimator_family,
            kinematics=args.estimator_kinematics))
    except ValueError as err:  # ParameterError
        _fail(args, f"invalid estimator configuration: {err}")
    dae = params.dae
    echo = {"n_modes": dae.n_modes, "family": dae.family, "kinematics": dae.kinematics,
            "sigma_ee_model_m": dae.used_sigma_ee_model, "gauges": list(dae.used_gauges),
            "integrator": dae.used_integrator, "static_correction": dae.used_static_correction}
    return params, echo


def _controller_params(args: argparse.Namespace, mode: str):
    from estimator_core.control.controller import ControllerParameters
    from estimator_core.control.filters import CompensatorParameters

    overrides: dict[str, Any] = {"compensation": not args.no_compensation,
                                 "feedthrough": args.feedthrough,
                                 "compensator": (CompensatorParameters.paper()
                                                 if args.compensator == "paper" else None)}
    if args.gains is not None:
        overrides["P"], overrides["D"] = args.gains
    if args.damping_gain is not None:
        overrides["K"] = args.damping_gain
    if args.allow_unstable_gains:
        overrides["allow_unstable"] = True
    try:
        params = ControllerParameters.for_mode(mode, **overrides)
    except ValueError as err:  # ParameterError
        _fail(args, f"invalid controller configuration: {err}")
    echo = {"mode": mode, "P": params.P, "D": params.D, "K": params.K,
            "compensation": params.compensation, "compensator": args.compensator,
            "feedthrough": params.feedthrough,
            "shaper": args.shaper, "tau_off_s": params.tau_off,
            "highpass_hz": {"gauge": params.highpass.gauge_hz,
                            "velocity_error": params.highpass.velocity_error_hz,
                            "acceleration": params.highpass.acceleration_hz},
            "settle_hold_s": args.settle_hold,
            "allow_unstable": params.allow_unstable, "warning": params.warning}
    if params.warning is not None:
        print(f"flexrig: warning: {params.warning}", file=sys.stderr)
    return params, echo


_CLOSED_LOOP_KEYS = ("tracking_rms_mm", "settling_time_s", "residual_mm", "correction_max_mm",
                     "correction_velocity_max", "correction_acceleration_max",
                     "command_saturated_samples", "feedthrough_singular_samples",
                     "fault_samples", "diverged")


def _closed_loop_result(trajectory, config, params, ctrl, mode, args):
    from estimator_core.estimation.fault_detection import FF_LATCHED
    from rig_emulator.loop.closedloop import ClosedLoopConfig, simulate_closed_loop
    from server.studies.evaluation import evaluate_closed_loop
    from server.studies.faults import detection_counts, fault_outcomes

    tip_mm, drive_mm = args.estimator_start_error
    cfg = ClosedLoopConfig(emulator=config, estimator=params, controller=ctrl, mode=mode,
                           shaper=args.shaper, start_error=(1e-3 * tip_mm, 1e-3 * drive_mm))
    run = simulate_closed_loop(trajectory, cfg, np.random.default_rng(args.seed),
                               extra_hold=args.settle_hold)
    estimated = evaluate_closed_loop(run, params)
    result = dict(estimated.metrics())
    loop = run.metrics()
    result.update({k: loop[k] for k in _CLOSED_LOOP_KEYS})
    result["faults"] = fault_outcomes(run)
    result["fault_detections"] = detection_counts(run.estimator_counters)
    result["estimator_reinitialisations"] = result["fault_detections"]["divergence"]
    result["estimator_fault_latched"] = bool(run.estimator_flags[-1] >> FF_LATCHED & 1)
    result["convergence_time_s"] = loop["convergence_time_s"]
    result["estimator_start_error_mm"] = [tip_mm, drive_mm]
    result["controller"] = mode
    result["shaper"] = args.shaper
    result["wall_s"] = loop["wall_s"]
    # simulated seconds of the whole run (the settling hold included) per wall second of it
    result["simulated_s"] = float(run.t[-1] - run.t[0])
    result["real_time_factor"] = loop["real_time_factor"]
    return result, run, estimated


def _reduction(off: float | None, on: float | None) -> float | None:
    if off is None or on is None or not off > 0:
        return None
    return 1.0 - on / off


def record_columns(estimated, run) -> dict[str, np.ndarray]:
    """The ``--record`` CSV's columns, in order: those of the estimated run
    (``server.studies.evaluation.EstimatedRun``), then the controller's drive corrections of the
    closed-loop run (``rig_emulator.loop.closedloop.ClosedLoopRun``)."""
    cols = estimated.record_columns()
    n = len(cols["t"])
    cols["s1_corr"] = run.corr[:n, 0, 0]
    cols["s2_corr"] = run.corr[:n, 0, 1]
    return cols


def _cmd_simulate(args: argparse.Namespace) -> int:
    from rig_emulator.loop.openloop import write_csv

    trajectory, traj_echo = _trajectory_from_args(args)
    config, config_echo = _emulator_config(args)
    params, est_echo = _estimator_params(args)
    compare = bool(args.compare_controller)
    mode = args.controller or ("paper+damping" if compare else "off")
    if compare and mode == "off":
        _fail(args, "--compare-controller compares 'off' with a controller: give --controller "
                    "paper, damping or paper+damping (default paper+damping)")
    ctrl, ctrl_echo = _controller_params(args, mode)
    if args.shaper != "none":
        try:
            from estimator_core.model.modes import modal_basis
            from estimator_core.motion.shaping import model_shaper, shaped
            from estimator_core.motion.trajectories import feedforward

            basis = modal_basis(config.rig, params.dae.family, params.dae.n_modes)
            feedforward(config.rig, shaped(trajectory, model_shaper(
                args.shaper, basis, tuple(np.asarray(trajectory.end_point, dtype=float)))))
        except ValueError as err:
            _fail(args, f"the {args.shaper}-shaped trajectory is infeasible: {err}")
    record = _check_record_path(args)
    plot = _check_plot_path(args)
    with _stdout_to_stderr(args.json):
        result, run, estimated = _closed_loop_result(trajectory, config, params, ctrl, mode,
                                                     args)
        if compare:
            off_ctrl, _ = _controller_params(args, "off")
            off, off_run, _ = _closed_loop_result(trajectory, config, params, off_ctrl, "off",
                                                  args)
            on = result
            s_off, s_on = off["settling_time_s"], on["settling_time_s"]
            result = {"off": off, "on": on,
                      "tracking_rms_reduction": _reduction(off["tracking_rms_mm"],
                                                           on["tracking_rms_mm"]),
                      "residual_reduction": _reduction(off["residual_mm"], on["residual_mm"]),
                      "settling_speedup": (s_off / s_on if s_off is not None and s_on
                                           else None)}
        if record is not None:
            write_csv(record, record_columns(estimated, run))
        if plot is not None:
            if compare:
                from server.studies.plots import plot_controller_comparison

                plot_controller_comparison(off_run, run, plot)
            else:
                from server.studies.plots import plot_estimation

                plot_estimation(estimated, plot)
    result["trajectory"] = traj_echo
    result["config"] = config_echo
    result["estimator"] = est_echo
    result["controller_config"] = ctrl_echo

    def text(r: dict) -> None:
        print(f"run: {_format(r['trajectory'])}")
        print(f"emulated rig: {_format(r['config'])}")
        print(f"estimator: {_format(r['estimator'])}")
        print(f"controller: {_format(r['controller_config'])}")
        echo = ("trajectory", "config", "estimator", "controller_config")
        if compare:
            for part in ("off", "on"):
                print(f"controller {part}:")
                _print_table(r[part])
            _print_table({k: v for k, v in r.items() if k not in echo + ("off", "on")})
        else:
            _print_table({k: v for k, v in r.items() if k not in echo})
        if record is not None:
            print(f"recorded the trajectory's samples to {record}")

    _emit(args, result, text)
    return 0


def _cmd_stability_map(args: argparse.Namespace) -> int:
    from estimator_core.control.controller import ControllerParameters
    from estimator_core.motion.trajectories import default_line
    from rig_emulator.loop.closedloop import ClosedLoopConfig, stability_map

    if args.settle_hold < 4.0:
        _fail(args, f"--settle-hold must be >= 4 s to judge the decay, got {args.settle_hold}")
    from rig_emulator.plant.emulator import EmulatorConfig

    cfg = ClosedLoopConfig(controller=ControllerParameters.for_mode(args.controller),
                           mode=args.controller, emulator=EmulatorConfig(truth=args.truth))
    rest_seeds = tuple(range(args.rest_seeds)) if args.rest_s > 0 else ()
    with _stdout_to_stderr(args.json):
        result = stability_map(default_line(), cfg, seed=args.seed, hold=args.settle_hold,
                               rest_seeds=rest_seeds, rest_s=args.rest_s or 60.0)
    result["truth"] = args.truth

    def text(r: dict) -> None:
        print(f"stability map, controller {r['mode']}, truth {r['truth']}, seed {r['seed']}, "
              f"hold {r['hold_s']} s")
        print(f"  {'P':>5} {'D':>5}  {'stable':>6}  {'rms mm':>8}  {'resid mm':>9}  "
              f"{'corr mm':>8}  {'rest mm':>8}")
        for row in r["grid"] + [r["without_compensation"]]:
            tag = "" if row["compensation"] else "  (without G_c)"
            rest = "-" if row["rest_max_mm"] is None else f"{row['rest_max_mm']:.3f}"
            print(f"  {row['P']:>5g} {row['D']:>5g}  {str(row['stable']):>6}  "
                  f"{row['tracking_rms_mm']:>8.2f}  {row['residual_mm']:>9.2f}  "
                  f"{row['correction_max_mm']:>8.2f}  {rest:>8}{tag}")

    _emit(args, result, text)
    return 0


def _cmd_compare_models(args: argparse.Namespace) -> int:
    from rig_emulator.loop.openloop import compare_models, compare_truths

    trajectory, traj_echo = _trajectory_from_args(args)
    truths = None
    if args.truth_a is not None or args.truth_b is not None:
        truths = (args.truth_a or "linear", args.truth_b or "exact")
    with _stdout_to_stderr(args.json):
        result = dict(compare_models(trajectory))
        if truths is not None:
            result["truth_comparison"] = compare_truths(trajectory, *truths)
    result["trajectory"] = traj_echo

    def text(r: dict) -> None:
        print(f"1-mode vs 6-mode model, same feedforward: {_format(r['trajectory'])}")
        _print_table({k: v for k, v in r.items() if k not in ("trajectory", "truth_comparison")})
        if "truth_comparison" in r:
            tc = r["truth_comparison"]
            print(f"truth {tc['truth_a']} vs truth {tc['truth_b']} ({tc['drives']} drives, "
                  "clean sensors):")
            _print_table({k: v for k, v in tc.items() if k not in ("truth_a", "truth_b")})

    _emit(args, result, text)
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from server.studies.bench import DEFAULT_BATCHES, run_benchmarks

    repeats = DEFAULT_BATCHES if args.repeats is None else args.repeats
    with _stdout_to_stderr(args.json):
        result = run_benchmarks(repeats)

    def text(r: dict) -> None:
        print("timing per sample [µs] (median over batches, p10/p90), filterpy ratio")
        _print_table(r)

    _emit(args, result, text)
    return 0


def _figure_groups(text: str) -> tuple[str, ...]:
    from server.studies.figures import parse_groups

    try:
        return parse_groups(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _cmd_figures(args: argparse.Namespace) -> int:
    from server.studies import figures

    def progress(message: str) -> None:
        print(f"figures: {message}", file=sys.stderr, flush=True)

    if args.render and (args.check or args.only):
        _fail(args, "--render renders the file as it is: it takes no --check or --only")
    with _stdout_to_stderr(args.json):
        code, summary = figures.run(args.only, args.check, progress, render_only=args.render)
    if args.json:
        print(_json_result(args, {k: v for k, v in summary.items()
                                  if k not in ("text", "timings_text")}))
    else:
        figures.print_summary(code, summary)
    return code


def _cmd_serve(args: argparse.Namespace) -> int:
    from server.serve import serve

    flags = {name: getattr(args, name)
             for name in ("host", "port", "viser_port", "speed", "token", "seed", "truth")}
    return serve(flags, fail=lambda message: _fail(args, message))


# ----------------------------------------------------------------------------- entry point


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parser.parse_args(_join_negative_values(argv))
        return int(args.func(args))
    except SystemExit as exc:  # --help (0) and validation errors (2)
        code = exc.code
        if code is None:
            return 0
        if isinstance(code, int):
            return code
        print(code, file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
