"""The real-time loop in its own process.

The web server (uvicorn + viser) shares one GIL among its threads; a request handler or a
plot update holding it for a few milliseconds would make an in-process loop miss deadlines.
So the :class:`~rig_emulator.loop.closedloop.ClosedLoop` runs in a child process that only steps,
paces, applies commands and publishes:

* telemetry, one row per sample, into a :class:`server.telemetry.TelemetryRing`;
* loop statistics into a :class:`server.telemetry.SharedRecord` (laid out by
  :class:`server.protocol.LoopStats`);
* command replies and events through a reply queue (the messages: :mod:`server.protocol`).

One module per role:

* :mod:`server.loop.core`: :class:`LoopCore`, the closed loop with its commands, motion
  queue, events and telemetry rows (no pacing, no process);
* :mod:`server.loop.pacing`: the child's side: :class:`LoopSettings`, the pacer,
  :func:`raise_priority` and the process's entry point;
* :mod:`server.loop.client`: :class:`LoopClient`, the parent's handle on a running loop;
* :mod:`server.loop.process`: :class:`LoopProcess`, spawning and stopping the child.
"""

from server.loop.client import EVENT_HISTORY, LoopClient
from server.loop.core import (
    BATCH,
    FAULT_BITS,
    FLAG_FAULT,
    CommandError,
    LoopCore,
)
from server.loop.pacing import (
    LATENESS_WINDOW,
    MAX_CATCHUP,
    MAX_COMMANDS_PER_BOUNDARY,
    NICE,
    PERIOD_S,
    RT_PRIORITY,
    LoopSettings,
    raise_priority,
)
from server.loop.process import START_METHOD, LoopProcess
from server.protocol import GAIN_NAMES, LOOP_STATES, SCHEDULING, STATS_FIELDS, STOP_DURATION_S

__all__ = [
    "BATCH", "EVENT_HISTORY", "FAULT_BITS", "FLAG_FAULT", "GAIN_NAMES",
    "LATENESS_WINDOW", "LOOP_STATES", "MAX_CATCHUP", "MAX_COMMANDS_PER_BOUNDARY", "NICE",
    "PERIOD_S", "RT_PRIORITY", "SCHEDULING", "START_METHOD", "STATS_FIELDS", "STOP_DURATION_S",
    "CommandError", "LoopClient", "LoopCore", "LoopProcess", "LoopSettings", "raise_priority",
]
