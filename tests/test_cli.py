"""The ``flexrig`` command line: JSON output, recording, validation (exit code 2), bench."""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from estimator_core.control.controller import D_BOUNDS, K_BOUNDS
from server.cli import main

REPO = Path(__file__).resolve().parents[1]
SHORT = ["--hold", "0.2"]  # a short run where the defaults are not what is tested
NO_SETTLE = ["--settle-hold", "0"]  # simulate without the 60 s settling hold
FAST = ["--drives", "ideal", "--sensors", "clean", "--settle-hold", "0"]
METRIC_KEYS = {"duration_s", "steps", "tracking_error_rms_mm", "tracking_error_max_mm",
               "overshoot_mm", "constraint_residual_max", "wall_s", "real_time_factor"}
RECORD_COLUMNS = ["t", "s1_cmd", "s2_cmd", "s1", "s2", "ee_x_des", "ee_y_des", "ee_x_true",
                  "ee_y_true", "kappa1_true", "kappa2_true", "kappa3_true", "kappa1_meas",
                  "kappa2_meas", "kappa3_meas"]


CLASS_NAME = re.compile(r"\b[A-Z][a-z]+(?:[A-Z][a-z]*)+\b")  # LineTrajectory, TrajectoryPlan


def run_json(capsys, *argv: str) -> dict:
    code = main([*argv, "--json"])
    out = capsys.readouterr().out
    assert code == 0
    return json.loads(out)  # exactly one JSON object, nothing else on stdout


def run_error(capsys, *argv: str) -> str:
    code = main(list(argv))
    captured = capsys.readouterr()
    assert code == 2
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    return lines[0]


# ----------------------------------------------------------------------------- modes


def test_modes_json_matches_reference_frequencies(capsys):
    r = run_json(capsys, "modes", "--n-modes", "3")
    assert r["family"] == "pinned" and r["n_modes"] == 3
    np.testing.assert_allclose(r["frequencies_hz"], [2.489, 16.155, 37.759], rtol=5e-3)
    assert len(r["damping_ratios"]) == 3
    assert r["damping_ratios"][0] == pytest.approx(0.0073, rel=1e-3)


def test_modes_default_and_text(capsys):
    assert main(["modes", "--family", "clamped", "--n-modes", "2"]) == 0
    out = capsys.readouterr().out
    assert "clamped" in out and "f [Hz]" in out
    r = run_json(capsys, "modes")
    assert r["n_modes"] == 6 and len(r["frequencies_hz"]) == 6


# ----------------------------------------------------------------------------- simulate


@pytest.fixture(scope="module")
def default_line_run():
    """simulate --json of the paper's default line, ideal drives, clean sensors."""
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["simulate", "--trajectory", "line", *FAST, "--json"])
    assert code == 0
    return json.loads(buf.getvalue())


def test_simulate_default_line_figures(default_line_run):
    r = default_line_run
    assert METRIC_KEYS <= set(r)
    assert r["duration_s"] == pytest.approx(2.5)
    assert r["steps"] == 10000
    assert 20.0 < r["tracking_error_rms_mm"] < 50.0
    assert r["tracking_error_max_mm"] >= r["tracking_error_rms_mm"]
    assert 40.0 < r["overshoot_mm"] < 100.0
    assert r["constraint_residual_max"] < 1e-10
    assert r["wall_s"] > 0 and r["real_time_factor"] > 0
    assert r["trajectory"] == {"type": "line", "start": [0.40, 0.80], "end": [0.55, 0.70],
                               "duration": 0.5, "hold": 1.0, "total_duration_s": 2.5}
    assert r["config"]["drives"] == "ideal" and r["config"]["sensors"] == "clean"
    assert r["config"]["n_modes"] == 6 and r["config"]["family"] == "pinned"


def test_simulate_record_writes_one_row_per_sample(capsys, tmp_path):
    path = tmp_path / "run.csv"
    r = run_json(capsys, "simulate", *SHORT, *NO_SETTLE, "--record", str(path), "--seed", "3")
    assert r["config"]["record"] == str(path)
    assert not (tmp_path / "run.csv.part").exists()
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    header, data = rows[0], np.array(rows[1:], dtype=float)
    assert set(RECORD_COLUMNS) <= set(header)
    assert data.shape == (r["steps"] + 1, len(header))
    t = data[:, header.index("t")]
    np.testing.assert_allclose(np.diff(t), 0.25e-3, rtol=1e-9)
    assert t[-1] == pytest.approx(r["duration_s"])
    # every column is finite; only the NIS is undefined (NaN) where no gauge was accepted
    finite = [i for i, name in enumerate(header) if name != "nis"]
    assert np.isfinite(data[:, finite]).all()
    # default sensors: the measured curvature is the true one plus noise/offset
    k_true = data[:, header.index("kappa2_true")]
    k_meas = data[:, header.index("kappa2_meas")]
    assert 0 < np.std(k_meas - k_true) < 0.05


@pytest.mark.parametrize("argv", [
    ["--trajectory", "circle"],
    ["--trajectory", "p2p", "--waypoints", "0.40,0.80;0.45,0.78", "--duration", "0.5"],
    ["--trajectory", "line", "--n-modes", "1", "--family", "clamped",
     "--truth-ei-scale", "0.8", "--truth-ee-mass-scale", "1.5"],
])
def test_simulate_other_trajectories_and_options(capsys, argv):
    r = run_json(capsys, "simulate", *argv, *SHORT, *FAST)
    assert METRIC_KEYS <= set(r)
    assert r["constraint_residual_max"] < 1e-10
    assert r["trajectory"]["type"] == argv[1]
    assert r["trajectory"]["hold"] == 0.2


def test_simulate_circle_echoes_defaults(capsys):
    r = run_json(capsys, "simulate", "--trajectory", "circle", "--hold", "0", *FAST)
    assert r["trajectory"] == {"type": "circle", "center": [0.40, 0.75], "radius": 0.05,
                               "duration": 2.0, "turns": 1.0, "hold": 0.0,
                               "total_duration_s": 2.0}
    assert r["steps"] == 8000


def test_simulate_text_output(capsys):
    assert main(["simulate", *SHORT, *FAST]) == 0
    out = capsys.readouterr().out
    assert "tracking_error_rms_mm" in out and "overshoot_mm" in out
    with pytest.raises(json.JSONDecodeError):
        json.loads(out)


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize("argv, expected", [
    (["modes", "--n-modes", "11"], ["--n-modes", "1..10"]),
    (["modes", "--n-modes", "0"], ["--n-modes", "1..10"]),
    (["modes", "--n-modes", "two"], ["--n-modes", "integer"]),
    (["modes", "--family", "free"], ["--family", "pinned", "clamped"]),
    (["simulate", "--n-modes", "11"], ["--n-modes", "1..10"]),
    (["simulate", "--start", "0.4"], ["--start", "X,Y"]),
    (["simulate", "--start", "0.4;0.8"], ["--start", "X,Y"]),
    (["simulate", "--end", "a,b"], ["--end", "X,Y"]),
    (["simulate", "--end", "nan,0.7"], ["--end", "finite"]),
    (["simulate", "--duration", "-0.5"], ["--duration", "> 0"]),
    (["simulate", "--duration", "abc"], ["--duration", "number"]),
    (["simulate", "--duration", "inf"], ["--duration", "finite"]),
    (["simulate", "--hold", "-1"], ["--hold", ">= 0"]),
    (["simulate", "--truth-ei-scale", "3"], ["--truth-ei-scale", "[0.5, 2.0]"]),
    (["simulate", "--truth-ee-mass-scale", "0.4"], ["--truth-ee-mass-scale", "[0.5, 2.0]"]),
    (["simulate", "--truth-ei-scale", "nan"], ["--truth-ei-scale", "finite"]),
    (["simulate", "--seed", "-1"], ["--seed", ">= 0"]),
    (["simulate", "--sensors", "noisy"], ["--sensors", "default", "clean"]),
    (["simulate", "--drives", "perfect"], ["--drives", "servo", "ideal"]),
    (["simulate", "--trajectory", "spiral"], ["--trajectory", "line", "circle", "p2p"]),
    (["simulate", "--controller", "pid"], ["--controller", "paper+damping"]),
    (["simulate", "--controller", "paper", "--gains", "5"], ["--gains", "P,D"]),
    (["simulate", "--controller", "paper", "--gains", "100,20"], ["P", "[5, 20]"]),
    (["simulate", "--controller", "paper", "--gains", "5,-1"],
     ["D", f"[{D_BOUNDS[0]:g}, {D_BOUNDS[1]:g}]"]),
    # the paper's own gains self-excite on this rig (issue 10): only with the explicit flag
    (["simulate", "--controller", "paper", "--gains", "5,20"], ["D", "allow-unstable-gains"]),
    (["simulate", "--controller", "paper", "--gains", "5,500", "--allow-unstable-gains"],
     ["D", "[0, 200]"]),
    (["simulate", "--controller", "damping", "--damping-gain", "-1"],
     ["K", f"[{K_BOUNDS[0]:g}, {K_BOUNDS[1]:g}]"]),
    (["simulate", "--controller", "damping", "--damping-gain", "nan"], ["--damping-gain",
                                                                        "finite"]),
    (["simulate", "--shaper", "zvdd"], ["--shaper", "zv", "zvd"]),
    (["simulate", "--settle-hold", "-1"], ["--settle-hold", ">= 0"]),
    (["simulate", "--compare-controller", "--controller", "off"], ["--compare-controller"]),
    (["simulate", "--radius", "0.1"], ["--radius", "circle"]),
    (["simulate", "--trajectory", "circle", "--waypoints", "0,0;1,1"], ["--waypoints", "p2p"]),
    (["simulate", "--trajectory", "circle", "--radius", "0"], ["--radius", "> 0"]),
    (["simulate", "--trajectory", "circle", "--radius", "0.5"], ["circle", "unreachable"]),
    (["simulate", "--trajectory", "p2p", "--waypoints", "0.4,0.8"], ["--waypoints", "two"]),
    (["simulate", "--trajectory", "p2p", "--waypoints", "0.4,0.8;0.5,x"],
     ["--waypoints", "waypoint 2", "X,Y"]),
    (["simulate", "--start", "0.4,0.8", "--end", "0.4,0.8"],
     ["a line needs an end point different from its start", "(0.4, 0.8) m"]),
    # an unreachable end point is unreachable (as in the API), not the singularity the line
    # passes on its way there (issue 10)
    (["simulate", "--end", "0.55,1.5"], ["--end", "unreachable", "exceeds L"]),
    (["simulate", "--end", "0.40,0.84"], ["--end", "unreachable", "joint height"]),
    (["simulate", "--trajectory", "p2p", "--waypoints", "0.4,0.8;0.4,1.3"],
     ["waypoint 2 of --waypoints", "unreachable"]),
    (["simulate", "--start", "-0.1,0.8"], ["stroke"]),
    (["simulate", "--end", "0.9,0.9"], ["line trajectory", "end-effector"]),
    (["simulate", "--duration", "0.05"], ["velocity limit", "longer duration"]),
    (["compare-models", "--duration", "0"], ["--duration", "> 0"]),
    (["compare-models", "--end", "2,2"], ["line trajectory", "--end", "unreachable"]),
    (["bench", "--repeats", "0"], ["--repeats", ">= 1"]),
    (["simulate", "--bogus"], ["unrecognized", "--bogus"]),
    ([], ["COMMAND"]),
])
def test_validation_errors_exit_2_with_message(capsys, tmp_path, argv, expected):
    record = tmp_path / "run.csv"
    if argv and argv[0] == "simulate":
        argv = [*argv, "--record", str(record)]
    message = run_error(capsys, *argv)
    assert "error" in message
    for word in expected:
        assert word in message, message
    assert not CLASS_NAME.search(message), message  # plain words, no internal class names
    assert not record.exists()
    assert list(tmp_path.iterdir()) == []


def test_record_into_missing_directory_is_rejected(capsys, tmp_path):
    target = tmp_path / "missing" / "run.csv"
    message = run_error(capsys, "simulate", "--record", str(target))
    assert "does not exist" in message
    assert not target.parent.exists()
    message = run_error(capsys, "simulate", "--record", str(tmp_path))
    assert "directory" in message
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", ["modes", "simulate", "compare-models", "bench"])
def test_every_subcommand_has_help(capsys, command):
    assert main([command, "--help"]) == 0
    out = capsys.readouterr().out
    assert "--json" in out and f"flexrig {command}" in out
    assert main(["--help"]) == 0
    assert command in capsys.readouterr().out


# ----------------------------------------------------------------------------- compare, bench


def test_compare_models_deviation_small_but_not_zero(capsys):
    r = run_json(capsys, "compare-models", "--trajectory", "line", *SHORT)
    assert 0.0 < r["ee_deviation_rms_mm"] < 1.0
    assert r["ee_deviation_max_mm"] >= r["ee_deviation_rms_mm"]
    assert len(r["higher_mode_curvature_rms"]) == 3
    assert all(v > 0 for v in r["higher_mode_curvature_rms"])
    assert r["trajectory"]["type"] == "line"


def test_bench_json_positive(capsys):
    r = run_json(capsys, "bench", "--repeats", "3")
    for key in ("emulator1_us_per_step", "emulator6_us_per_step"):
        assert r[key] > 0
        assert r[f"{key}_p10"] <= r[key] <= r[f"{key}_p90"]
    assert r["batch_samples"] == 40 and r["repeats"] == 3


def test_bench_emulator_function():
    from server.studies.bench import bench_emulator

    r = bench_emulator(1, batches=300, batch=40, warmup=1)  # cycles past the end of the line
    assert r["us_per_step"] > 0 and r["steps"] == 12000
    with pytest.raises(ValueError):
        bench_emulator(1, batches=0)


def test_json_nonfinite_becomes_null():
    from server.cli import _jsonable

    out = _jsonable({"a": float("inf"), "b": [np.float64("nan"), np.int64(2)], "c": 1.5})
    assert json.dumps(out, allow_nan=False) == '{"a": null, "b": [null, 2], "c": 1.5}'


def test_json_stdout_not_polluted_by_library_output(capfd, monkeypatch):
    """Whatever is printed while computing (Python or C level) goes to stderr under --json."""
    import os

    import server.studies.evaluation as evaluation  # the simulate command's own reference

    original = evaluation.evaluate_closed_loop

    def noisy(*args, **kwargs):
        print("python-level chatter")
        os.write(1, b"fd-level chatter\n")
        return original(*args, **kwargs)

    monkeypatch.setattr(evaluation, "evaluate_closed_loop", noisy)
    assert main(["simulate", *SHORT, *FAST, "--json"]) == 0
    out, err = capfd.readouterr()
    assert METRIC_KEYS <= set(json.loads(out))
    assert "python-level chatter" in err and "fd-level chatter" in err


# ----------------------------------------------------------------------------- subprocess


def test_module_entry_point_prints_one_json_object():
    proc = subprocess.run(
        [sys.executable, "-m", "server.cli", "simulate", "--json", *SHORT, *FAST],
        cwd=REPO, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    assert METRIC_KEYS <= set(r)
    assert r["steps"] == 3600
    bad = subprocess.run([sys.executable, "-m", "server.cli", "modes", "--n-modes", "99"],
                         cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert bad.returncode == 2 and bad.stdout == "" and "--n-modes" in bad.stderr


# ----------------------------------------------------------------------------- estimator (issue 3)

ESTIMATOR_KEYS = {
    "ee_est_error_rms_mm", "ee_est_error_max_mm", "ee_rigid_error_rms_mm",
    "ee_gaugefree_error_rms_mm", "ee_static_error_rms_mm", "curvature_est_error_rms",
    "curvature_meas_error_rms", "curvature_mode1_est_error_rms", "curvature_bias_est",
    "curvature_bias_meas", "curvature_est_noise", "curvature_est_max_step", "nees_mean",
    "nees_dim", "newton_nonconverged", "estimator_us_per_step"}


def test_simulate_reports_the_estimator_and_plots(tmp_path, capsys):
    png = tmp_path / "fig.png"
    csv_path = tmp_path / "run.csv"
    assert main(["simulate", "--estimator-modes", "2", "--plot", str(png), "--record",
                 str(csv_path), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert ESTIMATOR_KEYS <= set(r)
    assert r["estimator"]["n_modes"] == 2 and r["estimator"]["gauges"] == [0, 1, 2]
    assert r["nees_dim"] == 2 and r["nees_mean"] is not None
    assert r["ee_est_error_rms_mm"] < r["ee_gaugefree_error_rms_mm"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    header = csv_path.read_text().splitlines()[0].split(",")
    assert {"ee_x_est", "ee_y_est", "kappa1_est", "kappa2_est", "kappa3_est"} <= set(header)


@pytest.mark.parametrize("argv,words", [
    (["simulate", "--estimator-modes", "0"], ["--estimator-modes"]),
    (["simulate", "--estimator-family", "free"], ["--estimator-family"]),
    (["simulate", "--plot", "out.jpg"], ["--plot", ".png"]),
])
def test_simulate_rejects_bad_estimator_options(argv, words, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err
    assert not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- controller


def test_compare_controller_reports_both_runs_and_the_gains(capsys, tmp_path):
    png = tmp_path / "fig7.png"
    r = run_json(capsys, "simulate", "--compare-controller", "--settle-hold", "3", "--plot",
                 str(png))
    assert set(r) >= {"off", "on", "tracking_rms_reduction", "residual_reduction",
                      "settling_speedup", "controller_config"}
    assert r["off"]["controller"] == "off" and r["on"]["controller"] == "paper+damping"
    assert set(r["off"]) == set(r["on"])
    for key in ("controller", "shaper", "correction_max_mm", "settling_time_s", "residual_mm",
                "diverged", "ee_est_error_rms_mm", "tracking_rms_mm"):
        assert key in r["on"], key
    assert r["off"]["correction_max_mm"] == 0.0
    assert r["on"]["correction_max_mm"] > 0.0
    assert r["tracking_rms_reduction"] == pytest.approx(
        1 - r["on"]["tracking_rms_mm"] / r["off"]["tracking_rms_mm"])
    assert r["tracking_rms_reduction"] > 0.2
    assert r["controller_config"]["P"] == 10.0 and r["controller_config"]["K"] == 6.0
    assert png.stat().st_size > 10_000


def test_controller_off_is_the_open_loop_run(capsys):
    off = run_json(capsys, "simulate", *SHORT, *FAST)
    assert off["controller"] == "off" and off["correction_max_mm"] == 0.0
    zv = run_json(capsys, "simulate", *SHORT, *FAST, "--shaper", "zv")
    assert zv["shaper"] == "zv"
    assert zv["overshoot_mm"] < 0.05 * off["overshoot_mm"]


# ----------------------------------------------------------------------------- issue 10


def test_gains_help_names_the_controllers_bounds(capsys, monkeypatch):
    """The --gains help is derived from the tunables table (and the modes' defaults), never
    copied: changed bounds show in the help."""
    import dataclasses

    from estimator_core import tunables
    from estimator_core.control import controller

    p_box = (controller.P_BOUNDS[0] - 0.75, controller.P_BOUNDS[1] + 0.25)
    d_box = (controller.D_BOUNDS[0] - 0.5, controller.D_BOUNDS[1] + 0.125)
    for name, (lo, hi) in (("P", p_box), ("D", d_box)):
        monkeypatch.setitem(tunables.TUNABLES, name, dataclasses.replace(
            tunables.TUNABLES[name], bounds=tunables.Interval(lo, hi)))
    assert main(["simulate", "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps the help
    assert f"P in [{p_box[0]:g}, {p_box[1]:g}] and D in [{d_box[0]:g}, {d_box[1]:g}]" in out
    paper, both = (controller.ControllerParameters.for_mode(m) for m in ("paper",
                                                                         "paper+damping"))
    assert f"paper {paper.P:g},{paper.D:g}; paper+damping {both.P:g},{both.D:g}" in out
    k = controller.K_BOUNDS
    assert f"in [{k[0]:g}, {k[1]:g}] (default {controller.ControllerParameters().K:g})" in out


def test_real_time_factor_counts_the_whole_run_with_its_settling_hold(capsys):
    r = run_json(capsys, "simulate", *SHORT, "--drives", "ideal", "--sensors", "clean",
                 "--settle-hold", "0.5")
    assert r["duration_s"] == pytest.approx(0.9, abs=1e-9)  # the trajectory: holds + motion
    assert r["simulated_s"] == pytest.approx(r["duration_s"] + 0.5, abs=1e-9)
    assert r["real_time_factor"] == pytest.approx(r["simulated_s"] / r["wall_s"], rel=1e-9)
    doc = (REPO / "docs" / "cli.md").read_text()
    assert "`real_time_factor` (`simulated_s / wall_s`" in doc  # the text says the same


def test_plot_has_equal_axes_paths_and_the_fig_4b_curvature_panel(capsys, tmp_path,
                                                                 monkeypatch):
    import server.studies.plots as plots

    figures = []
    original = plots.estimation_figure

    def keep(estimated):
        figures.append(original(estimated))
        return figures[-1]

    monkeypatch.setattr(plots, "estimation_figure", keep)
    png = tmp_path / "fig.png"
    run_json(capsys, "simulate", *SHORT, *FAST, "--plot", str(png))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (fig,) = figures
    curvature, start, _, paths = fig.axes[:4]
    assert "curvature at the middle gauge" in curvature.get_title()
    assert "Fig. 4b" in curvature.get_title() and "Fig. 4a" in start.get_title()
    assert paths.get_aspect() == 1.0 and paths.get_adjustable() == "datalim"
    # as drawn: one metre is as long along x as along y
    box = paths.get_window_extent()
    (x0, x1), (y0, y1) = paths.get_xlim(), paths.get_ylim()
    assert (x1 - x0) / box.width == pytest.approx((y1 - y0) / box.height, rel=1e-3)
