"""Fuzz target: the supervisor (runtime/supervisor.py, the table of runtime/stops.py) on damaged revolutions.

Revolutions as `harness.fuzz.lidar.draw_revolution` draws them (NaN, infinite, negative, huge samples, angles
anywhere), a third of them with no return at all, under every reader state, base fault and command.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from firmware_bridge.base import BaseState
from harness.fuzz.lidar import LIDAR, draw_revolution
from harness.fuzz.targets import Target
from runtime.config import SupervisorSettings
from runtime.lidar.revolution import Revolution
from runtime.stops import valid_returns_floor
from runtime.supervisor import LidarView, Supervisor

__all__ = ["TARGETS", "STATES", "COMMANDS", "check_supervisor", "has_return"]

STATES = ("ok",) * 6 + ("stale", "starting", "resyncing", "reconnecting", "health_error", "closed", "", "OK", "x")
COMMANDS = np.array([(0.3, 1.5), (0.3, 0.0), (0.5, -2.0), (-0.3, 0.5), (0.0, 1.0), (0.05, 0.0), (1e300, -1e300)])


def draw_supervisor_case(rng: np.random.Generator) -> dict[str, Any]:
    angle, dist, quality = draw_revolution(rng)
    if rng.random() < 0.3:  # no valid return at all: a covered lens (zeros), or damage that reads as none
        dist = np.asarray([0.0, -0.0, -1.0, math.nan, -math.inf])[rng.integers(0, 5, size=len(dist))]
    flags = rng.random(5) < 0.1
    return {
        "angle": angle, "dist": dist, "quality": quality,
        "state": STATES[int(rng.integers(len(STATES)))],
        "base": BaseState(alive=not flags[0], link_degraded=bool(flags[1]), bumper=bool(flags[2]),
                          cliff=bool(flags[3]), wheel_drop=bool(flags[4])),
        "proposed": None if rng.random() < 0.05 else tuple(COMMANDS[int(rng.integers(len(COMMANDS)))]),
        "alternatives": [tuple(c) for c in COMMANDS[rng.permutation(len(COMMANDS))]],
        "age_s": float(rng.choice([0.001, 0.05, 0.2, 0.3, 10.0])),
        "goal_reached": bool(rng.random() < 0.05),
    }


def has_return(dist: np.ndarray) -> bool:
    """Any sample with a distance > 0 (NaN and negative ones are none; +inf, which no frame carries, would be)."""
    return bool(np.any(dist > 0))


def check_supervisor(case: dict[str, Any]) -> None:
    """Whatever the revolution's samples (NaN, infinite, negative, huge, angles anywhere): hazard and decide
    never raise, a stop is zero velocity, every command is finite and within the limits, and a revolution
    with no return at all (a blinded lidar) never drives. (A revolution the plausibility check refuses never
    reaches the supervisor: the assembler does not publish it, see `check_assembler`.)"""
    t0 = 100.0
    n = len(case["angle"])
    rev = Revolution(case["angle"], case["dist"], case["quality"].astype(np.int16), np.full(n, t0), t0)
    s = SupervisorSettings()
    sup = Supervisor(s)
    lidar = LidarView(case["state"], 1, 0.125, valid_returns_floor(LIDAR))
    now = t0 + case["age_s"]
    sup.hazard(now, lidar, rev, 1, case["base"])
    v = sup.decide(now, lidar, rev, 1, case["base"], case["proposed"], goal_reached=case["goal_reached"],
                   alternatives=case["alternatives"])
    cmd = (float(v.v_m_s), float(v.omega_rad_s))
    assert all(math.isfinite(c) for c in cmd), f"a non-finite command {cmd}"
    assert abs(cmd[0]) <= s.max_v_m_s and abs(cmd[1]) <= s.max_omega_rad_s, f"command {cmd} beyond the limits"
    if v.is_stop:
        assert cmd == (0.0, 0.0), f"stop {v.stop_reason} with command {cmd}"
    else:
        assert has_return(case["dist"]), f"drives {cmd} on a revolution with no return"


TARGETS = (
    Target("supervisor", "Supervisor.hazard/decide on blinded and damaged revolutions", (), draw_supervisor_case,
           check_supervisor),
)
