"""The `lidarpilot emulate` process loop: one Simulation, the RPLidar emulator and (optionally) a base emulator
(the Kobuki or the ROSArduinoBridge board).

A single thread steps emulated time in small fixed chunks: `sim.advance(chunk)`, the lidar emulator's
`service(t, samples)`, the base emulator's `service(t)`, the ground-truth log, then a sleep so that emulated
time runs at `speed` x real time. The chunk never depends on wall-clock timing or on the speed, so the same
seed, pose and commands give the same samples (tests rebuild them with a second Simulation).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from typing import IO

from sim.devices.rplidar_emulator import RPLidarEmulator

__all__ = ["Emulation", "DEFAULT_STEP_S", "LOG_PERIOD_S"]

LOG_PERIOD_S = 0.01
"""One log line per this much emulated time (plus at most one chunk): always within the 20 ms promised."""
LOG_FLUSH_S = 0.05
"""The log is flushed at least this often (wall clock): HIL tests read it while the process runs."""
MAX_LAG_S = 0.1
"""When the loop falls this far behind wall clock (x speed), it resets its schedule instead of bursting."""


DEFAULT_STEP_S = 0.010
"""Emulated seconds per loop step. Each step costs a roughly fixed ~0.7 ms of CPU (mostly the lidar model's
per-call numpy overhead), so 10 ms steps keep the process near 7% of a core at real time (4 ms: 16%).
Base frames (20 ms) fall exactly on steps; lidar bytes leave in bursts of at most one step, less than a
USB-serial adapter's own latency timer (16 ms on FTDI)."""


class Emulation:
    """One emulated robot: the loop that ties the Simulation to its device emulators.

    base: an object with `service(t_s) -> list[str]`, `last_command -> (v, omega)` and `close()` (a
    KobukiEmulator or an ArduinoEmulator), or None for a lidar alone. log: a text file for the ground-truth
    JSON lines, or None. on_step: called with the Simulation after each step (the live view's true pose:
    sim/devices/live_truth.py); it must return at once.
    """

    def __init__(
        self,
        sim,
        lidar: RPLidarEmulator,
        base=None,
        *,
        speed: float = 1.0,
        chunk_s: float | None = None,
        log: IO[str] | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_step: Callable[[object], None] | None = None,
    ):
        if not speed > 0 or not math.isfinite(speed):
            raise ValueError(f"speed must be a positive number, got {speed!r}")
        self.sim = sim
        self.lidar = lidar
        self.base = base
        self.speed = float(speed)
        self.chunk_s = float(chunk_s if chunk_s is not None else DEFAULT_STEP_S)
        if not 0.0 < self.chunk_s <= DEFAULT_STEP_S:
            raise ValueError(f"step must be in (0, {DEFAULT_STEP_S * 1000:g}] ms (the log promises a line "
                             f"every 20 ms, the base a frame every 20 ms), got {self.chunk_s * 1000:g} ms")
        self.log = log
        self._clock = clock
        self._on_step = on_step
        self.steps = 0
        self.lag_resets = 0
        self._events: list[str] = []
        self._next_log_t = 0.0
        self._last_flush = 0.0
        self._stop = False

    @property
    def t_s(self) -> float:
        return self.steps * self.chunk_s

    def stop(self) -> None:
        """Ask `run` to return after the current step (safe from a signal handler or another thread)."""
        self._stop = True

    def step(self) -> None:
        """Advance emulated time by one chunk and service every device."""
        self.steps += 1
        t = self.steps * self.chunk_s  # no accumulated float error in the schedule
        samples = self.sim.advance(t - self.sim.t_s)
        ev = self.lidar.service(t, samples)
        if ev:
            self._events += ev
        if self.base is not None:
            ev = self.base.service(t)
            if ev:
                self._events += ev
        if self.log is not None and t >= self._next_log_t - 1e-9:
            self._write_log(t)
            self._next_log_t = t + LOG_PERIOD_S
        if self._on_step is not None:
            self._on_step(self.sim)

    def _write_log(self, t: float) -> None:
        x, y, yaw = self.sim.pose
        v, omega = self.sim.velocity
        v_cmd, omega_cmd = self.base.last_command if self.base is not None else (0.0, 0.0)
        line = {
            "t": round(t, 6),
            "x": round(x, 6),
            "y": round(y, 6),
            "yaw": round(yaw, 6),
            "v_cmd": round(float(v_cmd), 6),
            "omega_cmd": round(float(omega_cmd), 6),
            "v": round(v, 6),
            "omega": round(omega, 6),
            "collision": bool(self.sim.in_collision),
            "events": self._events,
        }
        self._events = []
        self.log.write(json.dumps(line, separators=(",", ":")) + "\n")

    def flush_log(self) -> None:
        if self.log is not None:
            if self._events:
                self._write_log(self.t_s)
            self.log.flush()

    def run(self, duration_s: float | None = None) -> None:
        """Serve until `stop()` or until `duration_s` of emulated time, holding `speed` x real time."""
        start = self._clock()
        t0 = self.t_s
        self._last_flush = start
        while not self._stop:
            if duration_s is not None and self.t_s >= duration_s - 1e-9:
                break
            self.step()
            now = self._clock()
            if self.log is not None and now - self._last_flush >= LOG_FLUSH_S:
                self.log.flush()
                self._last_flush = now
            target = start + (self.t_s - t0) / self.speed
            wait = target - now
            if wait > 0:
                time.sleep(wait)
            elif -wait > MAX_LAG_S:
                # Fell behind (machine busy): resume from now rather than replaying the backlog in a burst.
                self.lag_resets += 1
                start, t0 = now, self.t_s
        self.flush_log()

    def close(self) -> None:
        self.flush_log()
        self.lidar.close()
        if self.base is not None:
            self.base.close()
