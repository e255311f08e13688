"""The safety supervisor: decides, independently of the network, whether a command may reach the base.

It looks at the lidar reader's state and the age of the newest revolution, the raw samples of that
revolution (not the network's bins), the base's own report and link, the decision latencies, and the goal.
The rules are one ordered table, runtime/stops.py (`RULES`; docs/runtime.md, "Stops"): the first row that
holds is the stop's reason. `hazard` checks the rows that need no decision (the daemon's watch between
revolutions, `watch`); `decide` checks them all on a decision. After a too_close stop, the shield (with
`shield`, the default) tries the network's other actions in order of Q-value and drives the first whose
corridor is clear (`shield_overrides`).

A stop is zero velocity, sent at once (no deceleration ramp: the base ramps by itself). Every other command
is clamped to |v| <= max_v, |omega| <= max_omega and to the acceleration limits relative to the previous
command. Each stop is logged and counted once per episode (`stops_by_reason`).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from firmware_bridge.base import BaseState
from runtime.config import SupervisorSettings
from runtime.lidar.revolution import Revolution
from runtime.stops import PAST_BASE_ROWS, RULES, LidarView, Snapshot, StopReason, first_holding, stale_after_s

__all__ = ["Supervisor", "Verdict", "LidarView", "Goals", "StopReason", "corridor_clearance_m", "corridor_is_clear",
           "first_clear", "shield_ranking"]

log = logging.getLogger("lidarpilot.supervisor")

MAX_ACCEL_DT_S = 0.25
"""The acceleration limit allows the change over at most this long: after a pause the base is at rest
(or at the last command), not at a velocity that grew while nothing was commanded."""
MAX_CORRIDOR_TURN_RAD = math.radians(60.0)
@dataclass(frozen=True)
class Verdict:
    """The command to send: (v, omega) after limits, or zero with the reason of the stop."""

    v_m_s: float
    omega_rad_s: float
    stop_reason: StopReason | None
    proposed: tuple[float, float] | None
    """What the policy asked for (None on a policy fault)."""
    clamped: bool = False
    shielded: bool = False
    """The network's first choice would have been a too_close stop: this is its best clear alternative."""

    @property
    def is_stop(self) -> bool:
        return self.stop_reason is not None


class Goals:
    """Goals in the odometry frame at start-up, visited in order."""

    def __init__(self, goals: Sequence[tuple[float, float]], radius_m: float):
        if not goals:
            raise ValueError("at least one goal is needed")
        if not radius_m > 0:
            raise ValueError(f"goal radius must be > 0, got {radius_m!r}")
        self.goals = [(float(x), float(y)) for x, y in goals]
        self.radius_m = float(radius_m)
        self.index = 0
        self.reached = 0
        self.just_reached = False
        """The last `update` reached a goal."""

    @property
    def current(self) -> tuple[float, float]:
        """The goal being driven to (the last one once all are reached)."""
        return self.goals[min(self.index, len(self.goals) - 1)]

    @property
    def done(self) -> bool:
        return self.index >= len(self.goals)

    @property
    def at_goal(self) -> bool:
        """The goal_reached rule's input: a goal was reached at the last update, or the last goal before."""
        return self.just_reached or self.done

    def update(self, pose: Sequence[float]) -> bool:
        """Advance past the current goal if the pose is within the radius; True when one was reached now."""
        self.just_reached = False
        if self.done:
            return False
        gx, gy = self.goals[self.index]
        if math.hypot(gx - pose[0], gy - pose[1]) < self.radius_m:
            log.info("goal %d/%d reached at (%.3f, %.3f)", self.index + 1, len(self.goals), pose[0], pose[1])
            self.index += 1
            self.reached += 1
            self.just_reached = True
        return self.just_reached


def corridor_clearance_m(
    rev: Revolution,
    v_m_s: float,
    omega_rad_s: float,
    *,
    mount_yaw_deg: float,
    half_width_m: float,
    length_m: float,
) -> float:
    """Distance along the direction of travel to the nearest valid return inside the corridor the robot
    sweeps (half_width_m either side), looking `length_m` ahead; inf if there is none.

    The corridor points where the command goes: forward for v > 0, backward for v < 0, turned by half the
    heading change over the time it takes to cover `length_m` (at most 60 deg), so that a hard turn away
    from an obstacle is not mistaken for driving into it. Pure rotation (v = 0) sweeps nothing.
    """
    if abs(v_m_s) < 1e-3 or length_m <= 0:
        return math.inf
    d = rev.distance_mm
    valid = d > 0
    if not valid.any():
        return math.inf
    r = d[valid] * 0.001
    theta = np.radians(mount_yaw_deg - rev.angle_deg[valid])
    turn = omega_rad_s * (length_m / abs(v_m_s)) / 2.0
    turn = max(-MAX_CORRIDOR_TURN_RAD, min(MAX_CORRIDOR_TURN_RAD, turn))
    if v_m_s < 0:
        theta = theta - math.pi
        turn = -turn
    phi = theta - turn
    x = r * np.cos(phi)
    y = r * np.sin(phi)
    inside = (x > 0) & (x < length_m) & (np.abs(y) < half_width_m)
    return float(x[inside].min()) if inside.any() else math.inf


def corridor_is_clear(
    revolution: Revolution, command: tuple[float, float], settings: SupervisorSettings, *, mount_yaw_deg: float
) -> bool:
    """No valid return in the corridor `command` would sweep within the stop distance (the too_close rule;
    also what `lidarpilot evaluate --shield` applies in simulation)."""
    return _stop_corridor_clearance_m(revolution, command, settings, mount_yaw_deg) >= settings.stop_distance_m


def _stop_corridor_clearance_m(
    revolution: Revolution, command: tuple[float, float], settings: SupervisorSettings, mount_yaw_deg: float
) -> float:
    """corridor_clearance_m of `command` in the stop corridor the settings give."""
    return corridor_clearance_m(
        revolution, command[0], command[1], mount_yaw_deg=mount_yaw_deg,
        half_width_m=settings.robot_radius_m + settings.side_margin_m, length_m=settings.stop_distance_m,
    )


def first_clear(
    revolution: Revolution, commands: Iterable[tuple[float, float]], settings: SupervisorSettings, *,
    mount_yaw_deg: float,
) -> int | None:
    """The position of the first command in `commands` whose corridor is clear (None if none is): the
    shield's rule. `commands` is consumed lazily, only as far as needed."""
    for i, command in enumerate(commands):
        if corridor_is_clear(revolution, command, settings, mount_yaw_deg=mount_yaw_deg):
            return i
    return None


def shield_ranking(scores: np.ndarray, action: int) -> Iterator[int]:
    """`action`, then the policy's other actions by score, best first (ties in index order): the order
    in which the shield tries them."""
    yield int(action)
    for k in np.argsort(-np.asarray(scores, np.float64), kind="stable"):
        if int(k) != int(action):
            yield int(k)


class Supervisor:
    """Turns a proposed command into the command to send, by the table of runtime/stops.py."""

    def __init__(self, settings: SupervisorSettings, *, mount_yaw_deg: float = 0.0):
        self.s = settings
        self.mount_yaw_deg = float(mount_yaw_deg)
        self.stops_by_reason: Counter[str] = Counter()
        self.stop_reason: StopReason | None = StopReason.STARTUP
        """The reason of the stop in force (None while driving); "startup" until the first decision."""
        self.budget_overruns = 0
        self.overruns_in_row = 0
        self.clamps = 0
        self.shield_overrides = 0
        self._last_cmd = (0.0, 0.0)
        self._last_cmd_t: float | None = None
        self._base_fault = False
        self._t_fault_clear = -math.inf

    # -- rules -------------------------------------------------------------------------------------
    def _evaluate(self, snapshot: Snapshot) -> StopReason | None:
        """The first row of the table that holds, and the base-fault bookkeeping that the row implies."""
        i = first_holding(snapshot)
        if i is not None and RULES[i].refuses_older_data:
            self._base_fault = True
        elif self._base_fault and (i is None or i >= PAST_BASE_ROWS):
            self._base_fault = False  # the base is fine again (seen with a usable lidar)
            self._t_fault_clear = snapshot.now
        return None if i is None else RULES[i].reason

    def _snapshot(self, now, lidar, revolution, generation, base, **decision) -> Snapshot:
        return Snapshot(now, lidar, revolution, generation, base, self.s, self.overruns_in_row, self._base_fault,
                        self._t_fault_clear, **decision)

    def hazard(
        self,
        now: float,
        lidar: LidarView,
        revolution: Revolution | None,
        generation: int | None,
        base: BaseState,
    ) -> StopReason | None:
        """A reason to stop now, whatever the network wants (None if there is none): the rows of the table
        that need no decision."""
        return self._evaluate(self._snapshot(now, lidar, revolution, generation, base))

    def watch(self, now: float, lidar: LidarView, revolution: Revolution | None, generation: int | None,
              base: BaseState) -> StopReason | None:
        """Between revolutions: the reason of a stop to send now (a new one; None when none is due). The caller
        sends base.stop() at once, then `note_stop`s it."""
        reason = self.hazard(now, lidar, revolution, generation, base)
        return reason if reason is not None and reason != self.stop_reason else None

    def stale_at(self, revolution: Revolution, lidar: LidarView) -> float | None:
        """While driving, when `revolution` (the newest) turns stale: the loop must look again then. None while
        stopped (nothing to stop)."""
        if self.stop_reason is not None:
            return None
        return revolution.t_complete_s + stale_after_s(self.s, lidar.period_s)

    def decide(
        self,
        now: float,
        lidar: LidarView,
        revolution: Revolution,
        generation: int,
        base: BaseState,
        proposed: tuple[float, float] | None,
        *,
        goal_reached: bool = False,
        alternatives: Iterable[tuple[float, float]] = (),
    ) -> Verdict:
        """The verdict on one decision (a new revolution and what the policy made of it).

        alternatives: the network's other actions as (v, omega), best first; with `shield` on, the first
        whose corridor is clear replaces a proposal that would be a too_close stop."""
        clearance = math.inf
        if proposed is not None:
            clearance = _stop_corridor_clearance_m(revolution, proposed, self.s, self.mount_yaw_deg)
        reason = self._evaluate(self._snapshot(now, lidar, revolution, generation, base, decision=True,
                                               proposed=proposed, goal_reached=goal_reached, clearance_m=clearance))
        command = proposed
        shielded = False
        if reason is StopReason.TOO_CLOSE and self.s.shield:
            alts = list(alternatives)
            k = first_clear(revolution, alts, self.s, mount_yaw_deg=self.mount_yaw_deg)
            if k is not None:
                reason, command, shielded = None, alts[k], True
                self.shield_overrides += 1
        if reason is not None:
            self.note_stop(reason, now)
            return Verdict(0.0, 0.0, reason, proposed)
        v, w, clamped = self._limit(command[0], command[1], now)
        if self.stop_reason is not None:
            log.info("driving again (after %s)", self.stop_reason)
            self.stop_reason = None
        self._last_cmd, self._last_cmd_t = (v, w), now
        return Verdict(v, w, None, proposed, clamped, shielded)

    def note_stop(self, reason: str, now: float) -> None:
        """Record a stop that is being sent (counted once per episode of one reason)."""
        reason = StopReason(reason)
        if reason != self.stop_reason:
            self.stops_by_reason[reason.value] += 1
            log.warning("stop: %s", reason) if reason is not StopReason.GOAL_REACHED else log.info("stop: %s", reason)
            self.stop_reason = reason
        self._last_cmd, self._last_cmd_t = (0.0, 0.0), now

    def record_latency(self, latency_ms: float) -> bool:
        """Account one decision's latency (sample that completed the revolution -> command written); True when
        this one makes the run of overruns reach `overrun_limit` (a latency_overrun fault begins)."""
        if latency_ms > self.s.latency_budget_ms:
            self.budget_overruns += 1
            self.overruns_in_row += 1
            if self.overruns_in_row == self.s.overrun_limit:
                log.warning("decision latency over the %.0f ms budget %d times in a row",
                            self.s.latency_budget_ms, self.overruns_in_row)
                return True
        else:
            self.overruns_in_row = 0
        return False

    def _limit(self, v: float, w: float, now: float) -> tuple[float, float, bool]:
        s = self.s
        v0, w0 = v, w
        v = min(max(v, -s.max_v_m_s), s.max_v_m_s)
        w = min(max(w, -s.max_omega_rad_s), s.max_omega_rad_s)
        dt = MAX_ACCEL_DT_S if self._last_cmd_t is None else min(max(now - self._last_cmd_t, 0.0), MAX_ACCEL_DT_S)
        lv, lw = self._last_cmd
        dv, dw = s.max_accel_m_s2 * dt, s.max_alpha_rad_s2 * dt
        v = min(max(v, lv - dv), lv + dv)
        w = min(max(w, lw - dw), lw + dw)
        clamped = (v, w) != (v0, w0)
        if clamped:
            self.clamps += 1
        return v, w, clamped
