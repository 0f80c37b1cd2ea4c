"""Runs over the emulated plant: the closed loop of Fig. 6 and the open-loop feedforward runs."""

from rig_emulator.loop.closedloop import ClosedLoop, ClosedLoopConfig, simulate_closed_loop
from rig_emulator.loop.openloop import OpenLoopRun, simulate_open_loop

__all__ = ["ClosedLoop", "ClosedLoopConfig", "OpenLoopRun", "simulate_closed_loop",
           "simulate_open_loop"]
