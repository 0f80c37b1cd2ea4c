"""Timing of the emulated rig (``flexrig bench``).

The emulator is timed the way a closed loop will use it: ``RigEmulator.run`` on short batches of
drive commands (40 samples = 10 ms at T = 0.25 ms), taken from the rigid feedforward of the
default line and cycled (the emulator is put back at rest when the feedforward runs out).  The
figure is the median over batches of the wall time per sample (``time.perf_counter``), with the
10th and 90th percentiles beside it.

``run_benchmarks`` assembles the ``flexrig bench`` dictionary from named parts
(:data:`BENCH_PARTS`); later components add their own parts there.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from estimator_core.params import RigParameters
from estimator_core.trajectories import default_line, feedforward

from .emulator import EmulatorConfig, RigEmulator
from .openloop import feedforward_commands

DEFAULT_BATCHES = 500
DEFAULT_BATCH = 40
DEFAULT_WARMUP = 20


def _check_count(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def bench_emulator(n_modes: int, batches: int = DEFAULT_BATCHES, batch: int = DEFAULT_BATCH,
                   warmup: int = DEFAULT_WARMUP) -> dict:
    """Median (p10, p90) wall time per sample [µs] of ``RigEmulator.run`` on batches of
    ``batch`` samples, over ``batches`` timed batches after ``warmup`` untimed ones (the first
    call also compiles or loads the numba kernels)."""
    batches = _check_count("batches", batches, 1)
    batch = _check_count("batch", batch, 1)
    warmup = _check_count("warmup", warmup, 1)
    config = EmulatorConfig(n_modes=n_modes)
    rig: RigParameters = config.rig
    emu = RigEmulator(config, np.random.default_rng(0))
    cmds = feedforward_commands(feedforward(rig, default_line(), rig.T))
    if cmds.shape[0] < batch:
        raise ValueError(f"batch must be at most {cmds.shape[0]} samples, got {batch}")
    s_rest = cmds[0, 0].copy()
    pos = 0

    def next_batch() -> np.ndarray:
        nonlocal pos
        if pos + batch > cmds.shape[0]:
            emu.reset_at_rest(s_rest)
            pos = 0
        chunk = cmds[pos:pos + batch]
        pos += batch
        return chunk

    for _ in range(warmup):
        emu.run(next_batch())
    per_step = np.empty(batches)
    for i in range(batches):
        chunk = next_batch()
        t0 = time.perf_counter()
        emu.run(chunk)
        per_step[i] = (time.perf_counter() - t0) / batch * 1e6
    p10, median, p90 = np.percentile(per_step, [10.0, 50.0, 90.0])
    return {
        "n_modes": int(n_modes),
        "us_per_step": float(median),
        "us_per_step_p10": float(p10),
        "us_per_step_p90": float(p90),
        "batches": batches,
        "batch_samples": batch,
        "steps": batches * batch,
    }


def emulator_part(n_modes: int) -> Callable[[int], dict]:
    """A bench part: ``emulator<n>_us_per_step`` (median) and its p10/p90."""

    def part(repeats: int) -> dict:
        r = bench_emulator(n_modes, batches=repeats)
        prefix = f"emulator{n_modes}"
        return {
            f"{prefix}_us_per_step": r["us_per_step"],
            f"{prefix}_us_per_step_p10": r["us_per_step_p10"],
            f"{prefix}_us_per_step_p90": r["us_per_step_p90"],
        }

    return part


BENCH_PARTS: dict[str, Callable[[int], dict]] = {
    "emulator1": emulator_part(1),
    "emulator6": emulator_part(6),
}


def run_benchmarks(repeats: int = DEFAULT_BATCHES,
                   parts: dict[str, Callable[[int], dict]] | None = None) -> dict:
    """The ``flexrig bench`` dictionary: context keys, then every part's keys in order."""
    repeats = _check_count("repeats", repeats, 1)
    rig = RigParameters()
    out: dict = {
        "batch_samples": DEFAULT_BATCH,
        "repeats": repeats,
        "statistic": "median over batches (p10/p90 beside)",
        "sample_time_us": rig.T * 1e6,
        "parts": [],
    }
    for name, part in (BENCH_PARTS if parts is None else parts).items():
        out["parts"].append(name)
        out.update(part(repeats))
    return out
