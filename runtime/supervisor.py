"""The safety supervisor: decides, independently of the network, whether a command may reach the base.

It looks at the lidar reader's state and the age of the newest revolution, the raw samples of that
revolution (not the network's bins), the base's own report and link, the decision latencies, and the goal.
The rules are one ordered table, runtime/stops.py (`RULES`; docs/runtime.md, "Stops"): the first row that
holds is the stop's reason. `hazard` checks the rows that need no decision (the daemon's watch between
revolutions, `watch`); `decide` checks them all on a decision. After a too_close stop, the shield (with
`shield`, the default) tries the network's other actions in order of Q-value and drives the first whose
corridor is clear (`shield_overrides`).

A decision first applies the limits to the proposal (|v| <= max_v, |omega| <= max_omega, and the
acceleration limits relative to the previous command; a rotation in place or a stop of the action table, v = 0,
goes out with v = 0 at once, as a stop does), then judges the command as it will be sent: its
corridor must be clear for its stopping distance (`StoppingModel`: the standstill clearance, plus the way
the robot covers while the command stands until a stop could replace it, plus the base's braking distance).
A stop is zero velocity, sent at once (no deceleration ramp: the base ramps by itself). Each stop is logged
and counted once per episode (`stops_by_reason`).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from firmware_bridge.base import UNDECLARED_DECEL_M_S2, BaseState
from runtime.config import SupervisorSettings
from runtime.lidar.revolution import Revolution
from runtime.stops import PAST_BASE_ROWS, RULES, LidarView, Snapshot, StopReason, first_holding, stale_after_s

__all__ = ["Supervisor", "Verdict", "LidarView", "Goals", "StopReason", "StoppingModel", "stopping_model",
           "corridor_clearance_m", "corridor_is_clear", "stop_corridor_m", "first_clear", "shield_ranking"]

log = logging.getLogger("lidarpilot.supervisor")

MAX_ACCEL_DT_S = 0.25
"""The acceleration limit allows the change over at most this long: after a pause the base is at rest
(or at the last command), not at a velocity that grew while nothing was commanded."""
MAX_CORRIDOR_TURN_RAD = math.radians(60.0)
IN_PLACE_V_M_S = 1e-3
"""A command slower than this is a rotation in place (or, with omega 0, a stop): it sweeps no corridor, and a
proposal of it is sent without the linear ramp, as a stop is (`Supervisor._limited`)."""


@dataclass(frozen=True)
class StoppingModel:
    """How much clearance a command needs at one decision (docs/runtime.md, "Stopping distance").

    Seen from the decision (`now_s`), a command of speed v carries the robot

        standstill_m + s * hold_s + s^2 / (2 * decel_m_s2),   s = max(|v|, base_speed_m_s)

    before it stands still: the command stands for up to `hold_s` until a stop could replace it, then the
    base brakes at no less than `decel_m_s2`, and it keeps `standstill_m` (stop_distance_m, from the lidar
    centre) when it stands. The returns themselves are older than the decision: each is brought nearer by
    s * (now_s - its arrival time) before it is compared (`corridor_clearance_m`), so altogether a return
    measured `age` ago must lie beyond standstill + s * (age + hold) + s^2 / (2 decel).
    """

    now_s: float
    """The decision's time, on the revolution's clock (time.monotonic() on the robot, sim time in the sim)."""
    hold_s: float
    """Longest a command sent now stands before a stop can replace it (`stopping_model`)."""
    decel_m_s2: float
    standstill_m: float
    base_speed_m_s: float = 0.0
    """The fastest the base may already be moving (it may still be braking from an earlier command)."""

    def speed_m_s(self, v_m_s: float) -> float:
        """The speed the robot may have while a command of speed `v_m_s` stands (the base moves toward it)."""
        return max(abs(v_m_s), self.base_speed_m_s)

    def required_m(self, v_m_s: float) -> float:
        """Clearance (from the lidar centre, from now) that a command of speed `v_m_s` needs."""
        s = self.speed_m_s(v_m_s)
        return self.standstill_m + s * self.hold_s + s * s / (2.0 * self.decel_m_s2)


def stopping_model(
    settings: SupervisorSettings, *, now_s: float, period_s: float, base_decel_m_s2: float | None,
    base_speed_m_s: float = 0.0,
) -> StoppingModel:
    """The stopping model of one decision at `now_s` with revolutions `period_s` apart.

    hold: the next revolution completes one period after this one, and its command is written within the
    latency budget; if it never comes, the stale_scan stop goes out `stale_revolutions` periods after this
    revolution: the later of the two (a decision that overruns the budget is beyond it: counted, and
    `latency_overrun` after `overrun_limit`). decel: `supervisor.base_decel_m_s2`, or when 0 the base
    driver's figure (None: UNDECLARED_DECEL_M_S2)."""
    period_s = max(float(period_s), 0.0) if math.isfinite(period_s) else 0.0
    hold_s = max(period_s + settings.latency_budget_ms * 1e-3, stale_after_s(settings, period_s))
    decel = settings.base_decel_m_s2 or base_decel_m_s2 or UNDECLARED_DECEL_M_S2
    return StoppingModel(now_s=float(now_s), hold_s=hold_s, decel_m_s2=float(decel),
                         standstill_m=settings.stop_distance_m, base_speed_m_s=abs(float(base_speed_m_s)))


@dataclass(frozen=True)
class Verdict:
    """The command to send: (v, omega) after limits, or zero with the reason of the stop."""

    v_m_s: float
    omega_rad_s: float
    stop_reason: StopReason | None
    proposed: tuple[float, float] | None
    """What the policy asked for (None on a policy fault)."""
    clamped: bool = False
    """The limits changed the command (the proposal's, or the shield's alternative's)."""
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
    travel_m_s: float = 0.0,
    now_s: float | None = None,
) -> float:
    """Distance along the direction of travel to the nearest valid return inside the corridor the robot
    sweeps (half_width_m either side), looking `length_m` ahead; inf if there is none.

    The corridor points where the command goes: forward for v > 0, backward for v < 0, and bends with the
    arc: a return at distance r is judged in a corridor turned by half the heading change over the time
    it takes to cover r (at most 60 deg), where the arc is when the robot gets that far, so that a hard
    turn away from an obstacle is not mistaken for driving into it, and a near obstacle is not turned away
    by a heading the robot reaches only farther on. Pure rotation (v = 0) sweeps nothing (and is never
    worse than a stop: the base brakes all the same).

    With `now_s`, each return ahead is first brought nearer by travel_m_s * (now_s - its arrival time):
    where it may be now, if the robot went at travel_m_s since it was measured (the result may be < 0).
    """
    if abs(v_m_s) < IN_PLACE_V_M_S or length_m <= 0:
        return math.inf
    d = rev.distance_mm
    valid = d > 0
    reach_mm = _corridor_reach_mm(rev, length_m, half_width_m, travel_m_s, now_s)
    if reach_mm is not None:
        valid &= d <= reach_mm
    if not valid.any():
        return math.inf
    r = d[valid] * 0.001
    age_s = 0.0 if now_s is None else np.maximum(now_s - rev.t_s[valid], 0.0)
    theta = np.radians(mount_yaw_deg - rev.angle_deg[valid])
    # the robot on its arc reaches a point at distance r heading half its turn over r off its start heading
    turn = np.clip(omega_rad_s * (r / abs(v_m_s)) / 2.0, -MAX_CORRIDOR_TURN_RAD, MAX_CORRIDOR_TURN_RAD)
    if v_m_s < 0:
        theta = theta - math.pi
        turn = -turn
    phi = theta - turn
    x = r * np.cos(phi)
    y = r * np.sin(phi)
    x_now = x - travel_m_s * age_s
    inside = (x > 0) & (x_now < length_m) & (np.abs(y) < half_width_m)
    return float(x_now[inside].min()) if inside.any() else math.inf


def _corridor_reach_mm(rev: Revolution, length_m: float, half_width_m: float, travel_m_s: float,
                       now_s: float | None) -> float | None:
    """A distance (mm) beyond which no return can be inside the corridor, or None when there is no such bound.

    A return inside has x > 0, x - travel * age < length and |y| < half_width, so x < length + travel *
    max_age and r^2 = x^2 + y^2 < (length + travel * max_age)^2 + half_width^2. Returns beyond that never count;
    dropping them first (most of a revolution, for the short corridors of a decision) leaves the trigonometry
    below to the few that may, with the same result. The bound has a margin (1% and 1 mm) for rounding."""
    max_age_s = 0.0
    if now_s is not None and travel_m_s > 0 and rev.t_s.size:
        max_age_s = max(now_s - float(rev.t_s.min()), 0.0)
    reach_m = math.hypot(length_m + travel_m_s * max_age_s, half_width_m)
    if not math.isfinite(reach_m):
        return None
    return reach_m * 1010.0 + 1.0


def corridor_is_clear(
    revolution: Revolution, command: tuple[float, float], settings: SupervisorSettings, *, mount_yaw_deg: float,
    stopping: StoppingModel,
) -> bool:
    """No valid return in the corridor `command` (as it is sent) sweeps within its stopping distance (the
    too_close rule; also what `lidarpilot evaluate --shield` applies in simulation)."""
    clearance, required = stop_corridor_m(revolution, command, settings, mount_yaw_deg, stopping)
    return clearance >= required


def stop_corridor_m(
    revolution: Revolution, command: tuple[float, float], settings: SupervisorSettings, mount_yaw_deg: float,
    stopping: StoppingModel,
) -> tuple[float, float]:
    """(clearance, required) of `command`: the corridor looks as far ahead as the command needs clearance."""
    required = stopping.required_m(command[0])
    clearance = corridor_clearance_m(
        revolution, command[0], command[1], mount_yaw_deg=mount_yaw_deg,
        half_width_m=settings.robot_radius_m + settings.side_margin_m, length_m=required,
        travel_m_s=stopping.speed_m_s(command[0]), now_s=stopping.now_s,
    )
    return clearance, required


def first_clear(
    revolution: Revolution, commands: Iterable[tuple[float, float]], settings: SupervisorSettings, *,
    mount_yaw_deg: float, stopping: StoppingModel,
) -> int | None:
    """The position of the first command in `commands` (each as it will be sent) whose corridor is clear
    (None if none is): the shield's rule. `commands` is consumed lazily, only as far as needed."""
    for i, command in enumerate(commands):
        if corridor_is_clear(revolution, command, settings, mount_yaw_deg=mount_yaw_deg, stopping=stopping):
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
        self._speed_bound = (0.0, 0.0)
        """(m/s, time): the fastest the base may have been moving then (`_base_speed_m_s`)."""
        self._decel_m_s2 = UNDECLARED_DECEL_M_S2
        """The base's braking at the last decision (`stopping_model`)."""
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
        base_decel_m_s2: float | None = None,
    ) -> Verdict:
        """The verdict on one decision (a new revolution and what the policy made of it).

        The proposal is limited first, and the corridor checked on the command as it will be sent.
        alternatives: the network's other actions as (v, omega), best first; with `shield` on, the first
        whose corridor is clear (each as it would be sent) replaces a proposal that would be a too_close
        stop. base_decel_m_s2: the base driver's `max_decel_m_s2` (`stopping_model`)."""
        stopping = self.stopping(now, lidar.period_s, base_decel_m_s2)
        command = None if proposed is None else self._limited(proposed, now)
        clearance, required = math.inf, 0.0
        if command is not None:
            clearance, required = stop_corridor_m(revolution, command, self.s, self.mount_yaw_deg, stopping)
        reason = self._evaluate(self._snapshot(now, lidar, revolution, generation, base, decision=True,
                                               proposed=proposed, goal_reached=goal_reached, clearance_m=clearance,
                                               required_m=required))
        chosen, shielded = proposed, False
        if reason is StopReason.TOO_CLOSE and self.s.shield:
            alts = list(alternatives)
            sent = [self._limited(a, now) for a in alts]
            k = first_clear(revolution, sent, self.s, mount_yaw_deg=self.mount_yaw_deg, stopping=stopping)
            if k is not None:
                reason, chosen, command, shielded = None, alts[k], sent[k], True
                self.shield_overrides += 1
        if reason is not None:
            self.note_stop(reason, now)
            return Verdict(0.0, 0.0, reason, proposed)
        v, w = command
        clamped = command != (chosen[0], chosen[1])
        self.clamps += clamped
        if self.stop_reason is not None:
            log.info("driving again (after %s)", self.stop_reason)
            self.stop_reason = None
        self._sent(command, now)
        return Verdict(v, w, None, proposed, clamped, shielded)

    def stopping(self, now: float, period_s: float, base_decel_m_s2: float | None = None) -> StoppingModel:
        """The stopping model of a decision at `now` (the base's speed bound included)."""
        self._decel_m_s2 = float(self.s.base_decel_m_s2 or base_decel_m_s2 or UNDECLARED_DECEL_M_S2)
        return stopping_model(self.s, now_s=now, period_s=period_s, base_decel_m_s2=base_decel_m_s2,
                              base_speed_m_s=self._base_speed_m_s(now))

    def _base_speed_m_s(self, now: float) -> float:
        """The fastest the base may be moving at `now`: it moves toward each command and brakes at no less
        than its deceleration, so no faster than the last command, or than the bound at the last command
        less what braking has taken off since (after a stop it is still slowing down)."""
        bound, t = self._speed_bound
        return max(abs(self._last_cmd[0]), bound - self._decel_m_s2 * max(now - t, 0.0))

    def _sent(self, command: tuple[float, float], now: float) -> None:
        self._speed_bound = (max(self._base_speed_m_s(now), abs(command[0])), now)
        self._last_cmd, self._last_cmd_t = command, now

    def note_stop(self, reason: str, now: float) -> None:
        """Record a stop that is being sent (counted once per episode of one reason)."""
        reason = StopReason(reason)
        if reason != self.stop_reason:
            self.stops_by_reason[reason.value] += 1
            log.warning("stop: %s", reason) if reason is not StopReason.GOAL_REACHED else log.info("stop: %s", reason)
            self.stop_reason = reason
        self._sent((0.0, 0.0), now)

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

    def _limited(self, command: tuple[float, float], now: float) -> tuple[float, float]:
        """`command` as it would be sent at `now`: within the speed limits and the acceleration limits
        around the previous command.

        An action table's in-place rotation (|v| < IN_PLACE_V_M_S) is sent with v = 0 at once, and its stop
        (v = omega = 0) as (0, 0) at once, as the supervisor's own stop is (the base brakes by its own ramp):
        ramped, the rotation would go out as a slower forward command, judged by the forward corridor check
        and refused where a stop, no safer, would not be."""
        s = self.s
        v, w = command
        in_place = abs(v) < IN_PLACE_V_M_S
        v = min(max(v, -s.max_v_m_s), s.max_v_m_s)
        w = min(max(w, -s.max_omega_rad_s), s.max_omega_rad_s)
        dt = MAX_ACCEL_DT_S if self._last_cmd_t is None else min(max(now - self._last_cmd_t, 0.0), MAX_ACCEL_DT_S)
        lv, lw = self._last_cmd
        dv, dw = s.max_accel_m_s2 * dt, s.max_alpha_rad_s2 * dt
        if in_place:
            return 0.0, (0.0 if w == 0.0 else min(max(w, lw - dw), lw + dw))
        v = min(max(v, lv - dv), lv + dv)
        w = min(max(w, lw - dw), lw + dw)
        return v, w
