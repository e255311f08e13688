"""What the daemon tells the world about each decision: one `DecisionFrame` per decision, `Event`s between them.

The daemon builds a frame once per decision and hands it to each of its sinks (the flight record, the live
view); a sink never raises into the control loop and never blocks it (a sink that fails says so in its
`error` and is then skipped). Events are the things a user looks for on a timeline: a stop and its reason,
a fault, a goal reached, and every warning or error the daemon logs.

Time: `t_s` values are the daemon's clock (time.monotonic() on the robot). A sink that needs wall-clock time
(an MCAP log time) converts with `unix_offset_s`, taken once when the sink is opened.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from runtime.lidar.revolution import Revolution

__all__ = ["DecisionFrame", "Event", "Sink", "SinkLogHandler", "unix_offset_s", "EVENT_LEVELS"]

EVENT_LEVELS = ("debug", "info", "warning", "error", "fatal")
"""Event levels, as foxglove.Log names them (its enum: UNKNOWN 0, DEBUG 1, INFO 2, WARNING 3, ERROR 4, FATAL 5)."""


def unix_offset_s() -> float:
    """time.time() - time.monotonic() now: add it to a monotonic time to get Unix seconds."""
    return time.time() - time.monotonic()


@dataclass(frozen=True, slots=True)
class DecisionFrame:
    """Everything about one decision, by reference (the arrays are not copied; a sink must not change them).

    revolution: the raw samples the observation was built from (angle_deg clockwise from the device's forward
        mark, distance_mm 0 = no return, quality, t_s monotonic arrival time each), in arrival order.
    new_scan: per sample, True where the device set its start flag (None: only the first sample, the
        revolution starting at the flag).
    obs: the network's input (float32): obs[:n_bins] the bins, obs[n_bins:] the goal features.
    pose: odometry (x_m, y_m, theta_rad; robot frame x forward, y left, counter-clockwise).
    action / q: the network's choice and Q-values (None when its output was not finite).
    proposed: the command the action stands for (v_m_s, omega_rad_s), before the supervisor; None as above.
    command: what was sent (v_m_s, omega_rad_s) after the supervisor; stop: the stop's reason, or None.
    latency_ms: sample that completed the revolution -> command written (None: nothing could be written).
    stages_ms: the latency's parts (runtime/daemon.py STAGES), empty when nothing was written.
    t_written_s: when the command bytes were written (None as latency_ms).
    """

    i: int
    t_s: float
    seq: int
    generation: int
    revolution: Revolution
    new_scan: np.ndarray | None
    obs: np.ndarray
    n_bins: int
    pose: tuple[float, float, float]
    goal_xy: tuple[float, float]
    action: int | None
    q: np.ndarray | None
    proposed: tuple[float, float] | None
    command: tuple[float, float]
    stop: str | None
    latency_ms: float | None
    stages_ms: dict[str, float]
    t_written_s: float | None


@dataclass(frozen=True, slots=True)
class Event:
    """A stop (name = its reason), a fault (name = its kind), a goal, or a logged message (name = the logger).

    kind: "stop", "stop_cleared", "fault", "goal", "log"; level: one of EVENT_LEVELS."""

    t_s: float
    kind: str
    level: str
    name: str
    message: str


@runtime_checkable
class Sink(Protocol):
    """Where frames and events go. Every method returns at once and never raises."""

    path: str
    """What it writes to (a file, an address), for messages."""
    error: str | None
    """Why it stopped working (None while it works)."""

    def open(self, header: dict[str, Any]) -> None:
        """Start: the header holds model, contract, config, lidar setup and version (runtime/daemon.py)."""

    def lidar_setup(self, setup: dict[str, Any]) -> None:
        """The device identified (or another after a reconnect): profile, mode, sample rate, baud rate."""

    def decision(self, frame: DecisionFrame) -> None: ...

    def event(self, event: Event) -> None: ...

    def close(self) -> None: ...

    def stats(self) -> dict[str, Any]:
        """For the daemon's report."""


class SinkLogHandler(logging.Handler):
    """Forwards the daemon's log records (WARNING and up by default) to its sinks as `log` events."""

    _LEVELS = {logging.DEBUG: "debug", logging.INFO: "info", logging.WARNING: "warning",
               logging.ERROR: "error", logging.CRITICAL: "fatal"}

    def __init__(self, emit_event, level: int = logging.WARNING, clock=time.monotonic):
        super().__init__(level)
        self._emit_event = emit_event
        self._clock = clock

    def emit(self, record: logging.LogRecord) -> None:
        try:
            level = self._LEVELS.get(record.levelno, "warning" if record.levelno < logging.ERROR else "error")
            self._emit_event(Event(self._clock(), "log", level, record.name, record.getMessage()))
        except Exception:  # a log handler never raises into the code that logged
            self.handleError(record)
