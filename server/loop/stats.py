"""The layout of the loop statistics record (a :class:`server.telemetry.SharedRecord` the
loop process writes and :class:`server.loop.client.LoopClient` reads): its fields, the loop
states and scheduling classes stored as codes, and which fields are counters and flags."""

from __future__ import annotations

LOOP_STATES = ("starting", "warming_up", "running", "stopped", "error")
STATS_FIELDS: tuple[str, ...] = (
    "pid", "state", "sample_index", "t_sim", "heartbeat", "speed", "batches",
    "rtf_last", "rtf_min", "overruns", "slip_s",
    "lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms",
    "compute_us_per_sample", "compute_us_per_sample_max",
    "fault", "flags_latched", "fault_samples", "saturated_samples", "halted",
    "controller_enabled", "controller_mode_code", "trajectory_active",
    "commands_applied", "commands_rejected", "warmup_s", "scheduling_code",
)
INT_STATS = {"pid", "sample_index", "batches", "overruns", "fault_samples",
             "saturated_samples", "flags_latched", "commands_applied", "commands_rejected",
             "controller_mode_code", "scheduling_code"}
BOOL_STATS = {"fault", "halted", "controller_enabled", "trajectory_active"}
SCHEDULING = ("normal", "nice", "fifo")  # scheduling_code
