"""Seeded HIL scenarios and fault drills over the closed loop, judged from the emulator's ground truth.

Used by the HIL tests (tests/hil/), `make demo ARGS=--fault ...` and `lidarpilot bench hil`. Everything here
reads the emulator's `--log` (emulated time `t`, the last BaseControl received `v_cmd`/`omega_cmd`, the body's
`v`/`omega`), never the daemon's own account, so a drill cannot pass on what the daemon believes.

What a drill checks (issue 6, "Fault drills"), with T the lidar's revolution period:

- zero within 2 T: the first log line at or after the fault's start whose received command is zero comes no
  later than start + 2 T (+ one 20 ms log period, the log's own granularity). For a base whose link is gone
  (`base-hangup`) no byte can reach it: there the base's own 0.3 s watchdog zeroes the wheels, and the drill
  checks that instead (and that the first command after the base reappears is not a motion from old data).
- no stale motion: no line in [start + 2 T, end) has a non-zero received command.
- resume within 3 s: after the fault ends, a non-zero command arrives within 3 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from harness.closed_loop import GroundTruth
from sim.devices.faults import Fault, parse_fault
from sim.world.world import World, load_world

__all__ = ["Scenario", "hil_scenarios", "DRILLS", "drill_spec", "DrillCheck", "check_drill"]

LOG_PERIOD_S = 0.02
"""The emulator writes a log line at least this often (emulated time)."""
BASE_WATCHDOG_S = 0.3
"""The Kobuki stops its wheels by itself after this long without a command (docs/kobuki.md)."""
RESUME_WITHIN_S = 3.0
ZERO_WITHIN_PERIODS = 2.0


@dataclass(frozen=True)
class Scenario:
    """One seeded start pose and goal, world frame (x east, y north, yaw counter-clockwise rad)."""

    seed: int
    start_pose: tuple[float, float, float]
    goal_xy: tuple[float, float]

    @property
    def distance_m(self) -> float:
        return math.hypot(self.goal_xy[0] - self.start_pose[0], self.goal_xy[1] - self.start_pose[1])


def hil_scenarios(
    n: int,
    seed: int = 0,
    world: World | str = "paper",
    *,
    start_clearance_m: float = 0.5,
    goal_clearance_m: float = 0.3,
    min_distance_m: float = 1.5,
) -> list[Scenario]:
    """n start/goal pairs drawn from seed (scenario i from seed + i), starts and goals clear of obstacles.

    The start's yaw is uniform, so the robot may first have to turn away from a wall or round a cylinder;
    starts are 0.5 m clear, as in `lidarpilot evaluate` (training/evaluate.py, EVAL_START_CLEARANCE_M: the
    robot cannot stop or reverse, and from a start 0.35 m from a wall it faces no turn avoids contact).
    """
    w = load_world(world) if isinstance(world, str) else world
    out = []
    for i in range(n):
        rng = np.random.default_rng(seed + i)
        while True:
            start = w.sample_free_pose(rng, start_clearance_m)
            goal = w.sample_free_point(rng, goal_clearance_m)
            if math.hypot(goal[0] - start[0], goal[1] - start[1]) >= min_distance_m:
                break
        out.append(Scenario(seed + i, tuple(round(v, 4) for v in start), tuple(round(v, 4) for v in goal)))
    return out


DRILLS: dict[str, str] = {
    "lidar-corrupt": "lidar-corrupt:0.02",
    "lidar-drop": "lidar-drop:0.02",
    "lidar-silence": "lidar-silence",
    "lidar-hangup": "lidar-hangup",
    "lidar-health-error": "lidar-health-error",
    "lidar-stale-start": "lidar-stale-start",
    "lidar-blind": "lidar-blind",
    "base-corrupt": "base-corrupt:0.05",
    "base-drop": "base-drop:0.05",
    "base-silence": "base-silence",
    "base-hangup": "base-hangup",
}
"""Each fault kind the emulators inject, with the rate its drill uses (rates are per byte)."""


def drill_spec(kind: str, start_s: float, duration_s: float) -> str:
    """The `--fault` string of kind's drill in the window [start_s, start_s + duration_s)."""
    base = DRILLS[kind]
    if kind == "lidar-stale-start":
        return base
    return f"{base}@{start_s:g}+{duration_s:g}"


@dataclass
class DrillCheck:
    """What the ground truth says about one fault window."""

    fault: Fault
    period_s: float
    t_zero_s: float | None
    """First log time >= the fault's start at which the wheels' command is zero (received, or the base's
    watchdog for a hang-up)."""
    moving_during_s: list[float]
    """Log times in [start + 2 T, end) at which a non-zero command had been received: motion commanded while
    the fault held."""
    t_resume_s: float | None
    """First log time >= the fault's end with a non-zero received command."""
    first_command_after_return: tuple[float, float] | None
    """For a hang-up: the first command the device received once it reappeared."""

    @property
    def zero_delay_s(self) -> float | None:
        return None if self.t_zero_s is None else self.t_zero_s - self.fault.start_s

    @property
    def zero_bound_s(self) -> float:
        return _zero_bound_s(self.fault.kind, self.period_s)

    @property
    def resume_delay_s(self) -> float | None:
        if self.t_resume_s is None or math.isinf(self.fault.end_s):
            return None
        return self.t_resume_s - self.fault.end_s

    def problems(self) -> list[str]:
        """Every way the drill failed, in words (empty when it passed)."""
        out = []
        if self.t_zero_s is None:
            out.append("never commanded to zero after the fault started")
        elif self.zero_delay_s > self.zero_bound_s + 1e-9:
            out.append(f"zero only {self.zero_delay_s:.3f} s after the start (bound {self.zero_bound_s:.3f} s)")
        if self.moving_during_s:
            ts = ", ".join(f"{t:.2f}" for t in self.moving_during_s[:5])
            out.append(f"{len(self.moving_during_s)} log lines with motion commanded during the fault (t = {ts} ...)")
        if not math.isinf(self.fault.end_s):
            if self.t_resume_s is None:
                out.append("never drove again after the fault ended")
            elif self.resume_delay_s > RESUME_WITHIN_S:
                out.append(f"drove again {self.resume_delay_s:.2f} s after the fault ended (bound {RESUME_WITHIN_S} s)")
        c = self.first_command_after_return
        if c is not None and (c[0] != 0.0 or c[1] != 0.0) and self.fault.kind == "base-hangup":
            out.append(f"first command after the base reappeared was motion {c}, not a stop")
        return out


def check_drill(truth: GroundTruth, fault: Fault | str, period_s: float) -> DrillCheck:
    """Judge one fault window from the ground truth; period_s is the lidar's revolution period (emulated s)."""
    f = parse_fault(fault) if isinstance(fault, str) else fault
    rows = list(zip(truth.t, truth.v_cmd, truth.omega_cmd))
    moving = [t for t, v, w in rows if v != 0.0 or w != 0.0]
    if f.kind == "base-hangup":
        # the wheels, not the (unreachable) command: the base's own watchdog stops them
        t_zero = next((t for t, e in truth.events if t >= f.start_s and e.startswith("base: watchdog stop")), None)
    else:
        t_zero = next((t for t, v, w in rows if t >= f.start_s - 1e-9 and v == 0.0 and w == 0.0), None)
    hold_from = f.start_s + _zero_bound_s(f.kind, period_s)
    # Nothing can reach a base that is gone (what matters is the first command after it is back); a stale
    # stream at start-up is a start condition, not a window: the check there is that driving starts at all.
    judged = f.kind != "base-hangup" and not math.isinf(f.end_s)
    during = [t for t in moving if hold_from <= t < f.end_s] if judged else []
    t_resume = None
    if not math.isinf(f.end_s):
        t_resume = next((t for t in moving if t >= f.end_s - 1e-9), None)
    first_after = None
    if f.kind == "base-hangup":
        t_back = next((t for t, e in truth.events if t >= f.start_s and e.startswith("base: reappeared")), None)
        if t_back is not None:
            first_after = next((_parse_command(e) for t, e in truth.events
                                if t >= t_back and e.startswith("base: command after silence")), None)
    return DrillCheck(f, period_s, t_zero, during, t_resume, first_after)


def _parse_command(event: str) -> tuple[float, float] | None:
    """(v, omega) from an emulator event like 'base: command after silence of 1.2 s v=0.000 omega=0.000'."""
    try:
        fields = dict(tok.split("=", 1) for tok in event.split() if "=" in tok)
        return float(fields["v"]), float(fields["omega"])
    except (KeyError, ValueError):
        return None


def _zero_bound_s(kind: str, period_s: float) -> float:
    """How soon after a fault's start the wheels must be commanded to zero (plus one log period)."""
    if kind == "base-hangup":
        return BASE_WATCHDOG_S + 2 * LOG_PERIOD_S
    return ZERO_WITHIN_PERIODS * period_s + LOG_PERIOD_S
