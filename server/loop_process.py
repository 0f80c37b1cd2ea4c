"""Compatibility module: the real-time loop moved to the package :mod:`server.loop` (one
module per role: core, pacing, client, process; the messages and the statistics record's
layout are in server/protocol.py). This re-exports the names it had."""

from estimator_core.motion.trajectories import HoldTrajectory  # noqa: F401 (re-exported)
from server.loop import *  # noqa: F403
from server.loop import __all__ as _loop_all

__all__ = [*_loop_all, "HoldTrajectory"]
