"""runtime.supervisor: every stop rule, the limits, and the rule that data from before a fault never drives."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from firmware_bridge.base import UNDECLARED_DECEL_M_S2, BaseState
from runtime.config import SupervisorSettings
from runtime.lidar.revolution import Revolution
from runtime.stops import RULES, StopKind, StopReason
from runtime.supervisor import Goals, LidarView, Supervisor, corridor_clearance_m, stopping_model

OK_BASE = BaseState(alive=True)
PERIOD = 0.125


def revolution(points_robot=(), *, t=10.0, mount_yaw_deg=0.0, n=250) -> Revolution:
    """A revolution with zeros on an even grid plus valid returns at robot-frame (x, y) points."""
    grid = np.arange(n) * (360.0 / n)
    angle = list(grid)
    dist = [0.0] * n
    for x, y in points_robot:
        theta = math.degrees(math.atan2(y, x))
        angle.append((mount_yaw_deg - theta) % 360.0)
        dist.append(math.hypot(x, y) * 1000.0)
    k = len(angle)
    return Revolution(np.array(angle), np.array(dist), np.full(k, 15, np.int16), np.full(k, t), t)


def view(state="ok", generation=1, period=PERIOD) -> LidarView:
    return LidarView(state, generation, period)


def sup(**kw) -> Supervisor:
    return Supervisor(SupervisorSettings(**kw))


def test_clear_path_drives_with_the_proposed_command():
    s = sup()
    v = s.decide(10.01, view(), revolution(), 1, OK_BASE, (0.3, 0.75))
    assert not v.is_stop and (v.v_m_s, v.omega_rad_s) == (0.3, 0.75)
    assert s.stop_reason is None


@pytest.mark.parametrize("state", ["stale", "resyncing", "reconnecting", "health_error", "starting"])
def test_reader_fault_stops_with_its_state(state):
    s = sup()
    v = s.decide(10.01, view(state), revolution(), 1, OK_BASE, (0.3, 0.0))
    assert v.is_stop and v.stop_reason == f"lidar_{state}" and (v.v_m_s, v.omega_rad_s) == (0.0, 0.0)
    assert s.stops_by_reason[f"lidar_{state}"] == 1


def test_old_revolution_is_stale_after_two_periods():
    s = sup()
    rev = revolution(t=10.0)
    assert s.hazard(10.0 + 1.9 * PERIOD, view(), rev, 1, OK_BASE) is None
    assert s.hazard(10.0 + 2.1 * PERIOD, view(), rev, 1, OK_BASE) == "stale_scan"
    s3 = sup(stale_revolutions=3.0)
    assert s3.hazard(10.0 + 2.5 * PERIOD, view(), rev, 1, OK_BASE) is None


def test_revolution_from_an_earlier_stream_never_drives():
    s = sup()
    v = s.decide(10.01, view(generation=2), revolution(), 1, OK_BASE, (0.3, 0.0))
    assert v.stop_reason == "stale_scan"


def test_revolution_from_before_a_base_fault_never_drives_after_it():
    s = sup()
    rev = revolution(t=10.0)
    assert s.hazard(10.02, view(), rev, 1, BaseState(alive=False)) == "base_link_lost"
    # the link is back at 10.05; the revolution completed at 10.0 is from before the fault cleared
    assert s.hazard(10.05, view(), rev, 1, OK_BASE) is None
    v = s.decide(10.06, view(), rev, 1, OK_BASE, (0.3, 0.0))
    assert v.stop_reason == "stale_scan"
    v = s.decide(10.13, view(), revolution(t=10.125), 1, OK_BASE, (0.3, 0.0))
    assert not v.is_stop


@pytest.mark.parametrize("base,reason", [
    (BaseState(alive=False), "base_link_lost"),
    (BaseState(alive=True, bumper=True), "bumper"),
    (BaseState(alive=True, cliff=True), "cliff"),
    (BaseState(alive=True, wheel_drop=True), "wheel_drop"),
])
def test_base_reports_stop(base, reason):
    s = sup()
    v = s.decide(10.01, view(), revolution(), 1, base, (0.3, 0.0))
    assert v.stop_reason == reason


def test_repeated_overruns_stop_until_a_decision_meets_the_budget():
    s = sup(latency_budget_ms=50.0, overrun_limit=3)
    rev = revolution()
    for _ in range(2):
        s.record_latency(80.0)
    assert s.hazard(10.01, view(), rev, 1, OK_BASE) is None  # two are not "repeatedly"
    s.record_latency(51.0)
    assert s.decide(10.01, view(), rev, 1, OK_BASE, (0.3, 0.0)).stop_reason == "latency_overrun"
    assert s.budget_overruns == 3
    s.record_latency(1.0)
    assert not s.decide(10.02, view(), rev, 1, OK_BASE, (0.3, 0.0)).is_stop


def test_policy_fault_and_goal_reached_stop():
    s = sup()
    assert s.decide(10.01, view(), revolution(), 1, OK_BASE, None).stop_reason == "policy_fault"
    v = s.decide(10.02, view(), revolution(), 1, OK_BASE, (0.3, 0.0), goal_reached=True)
    assert v.stop_reason == "goal_reached"


def test_return_in_the_corridor_ahead_stops():
    s = sup(stop_distance_m=0.28, robot_radius_m=0.177, side_margin_m=0.02)
    ahead = revolution([(0.25, 0.05)])
    assert s.decide(10.01, view(), ahead, 1, OK_BASE, (0.3, 0.0)).stop_reason == "too_close"
    # the same return beside the path, behind the robot, or beyond the stopping distance (0.40 m at 0.3 m/s): no stop
    for pts in ([(0.25, 0.30)], [(-0.25, 0.0)], [(0.60, 0.0)]):
        s2 = sup(stop_distance_m=0.28)
        assert not s2.decide(10.01, view(), revolution(pts), 1, OK_BASE, (0.3, 0.0)).is_stop
    # backing up toward a return behind: stop; turning in place next to it: no stop
    s3 = sup(stop_distance_m=0.28)
    assert s3.decide(10.01, view(), revolution([(-0.25, 0.0)]), 1, OK_BASE, (-0.2, 0.0)).stop_reason == "too_close"
    s4 = sup(stop_distance_m=0.28)
    assert not s4.decide(10.01, view(), ahead, 1, OK_BASE, (0.0, 1.0)).is_stop


def test_shield_drives_the_best_clear_alternative_and_stops_when_none_is_clear():
    ahead_left = revolution([(0.22, 0.10)])  # a return ahead, a little to the left (x forward, y left)
    left, straight, right = (0.3, 1.5), (0.3, 0.0), (0.3, -1.5)
    s = sup(stop_distance_m=0.28)
    # the network wants straight on, then left (both sweep the return), then right (clear): right is driven
    v = s.decide(10.01, view(), ahead_left, 1, OK_BASE, straight, alternatives=[left, right])
    assert not v.is_stop and v.shielded and v.omega_rad_s < 0 and v.proposed == straight
    assert s.shield_overrides == 1
    # no clear alternative: a too_close stop, as without the shield
    s2 = sup(stop_distance_m=0.28)
    v2 = s2.decide(10.01, view(), revolution([(0.22, 0.10), (0.22, -0.10), (0.22, 0.0)]), 1, OK_BASE, straight,
                   alternatives=[left, right])
    assert v2.stop_reason == "too_close" and s2.shield_overrides == 0
    # shield off: the first choice alone decides
    s3 = sup(stop_distance_m=0.28, shield=False)
    assert s3.decide(10.01, view(), ahead_left, 1, OK_BASE, straight, alternatives=[right]).stop_reason == "too_close"


def test_corridor_turns_with_the_command_and_respects_the_mount():
    rev = revolution([(0.22, 0.12)])  # ahead and to the left
    straight = corridor_clearance_m(rev, 0.3, 0.0, mount_yaw_deg=0.0, half_width_m=0.2, length_m=0.28)
    right = corridor_clearance_m(rev, 0.3, -1.5, mount_yaw_deg=0.0, half_width_m=0.2, length_m=0.28)
    assert straight == pytest.approx(0.22, abs=1e-6)
    assert math.isinf(right)  # a hard right turn sweeps away from it
    # a lidar mounted backwards (yaw 180): the same robot-frame point is at a different lidar angle
    rev180 = revolution([(0.22, 0.0)], mount_yaw_deg=180.0)
    assert corridor_clearance_m(rev180, 0.3, 0.0, mount_yaw_deg=180.0, half_width_m=0.2, length_m=0.28) == \
        pytest.approx(0.22, abs=1e-6)
    assert math.isinf(corridor_clearance_m(rev180, 0.3, 0.0, mount_yaw_deg=0.0, half_width_m=0.2, length_m=0.28))


def test_velocity_and_acceleration_limits_clamp_every_command():
    s = sup(max_v_m_s=0.5, max_omega_rad_s=2.0, max_accel_m_s2=2.0, max_alpha_rad_s2=10.0)
    rev = revolution()
    v = s.decide(10.0, view(), rev, 1, OK_BASE, (9.0, -9.0))
    # first command: from rest over at most 0.25 s -> 0.5 m/s and 2.5 rad/s allowed; the speed limits bite
    assert (v.v_m_s, v.omega_rad_s) == (0.5, -2.0) and v.clamped
    v = s.decide(10.1, view(), revolution(t=10.1), 1, OK_BASE, (0.5, 2.0))
    assert v.omega_rad_s == pytest.approx(-2.0 + 10.0 * 0.1) and v.clamped  # alpha-limited
    v = s.decide(10.2, view(), revolution(t=10.2), 1, OK_BASE, (-0.5, 0.0))
    assert v.v_m_s == pytest.approx(0.5 - 2.0 * 0.1)  # accel-limited
    assert s.clamps == 3


def test_stops_are_counted_once_per_episode():
    s = sup()
    for t in (10.0, 10.1, 10.2):
        s.decide(t + 0.01, view("resyncing"), revolution(t=t), 1, OK_BASE, (0.3, 0.0))
    assert s.stops_by_reason["lidar_resyncing"] == 1
    s.decide(10.31, view(), revolution(t=10.3), 1, OK_BASE, (0.3, 0.0))
    s.decide(10.41, view("resyncing"), revolution(t=10.4), 1, OK_BASE, (0.3, 0.0))
    assert s.stops_by_reason["lidar_resyncing"] == 2


def test_goals_in_order():
    g = Goals([(1.0, 0.0), (1.0, 1.0)], 0.2)
    assert g.current == (1.0, 0.0) and not g.update((0.5, 0.0, 0.0))
    assert g.update((0.9, 0.05, 0.0)) and g.current == (1.0, 1.0) and not g.done
    assert not g.update((0.9, 0.05, 0.0))
    assert g.update((1.0, 0.9, 1.5)) and g.done and g.reached == 2
    assert g.current == (1.0, 1.0)


# -- the table ------------------------------------------------------------------------------------------
REASONS = ["startup", "lidar_starting", "lidar_stale", "lidar_resyncing", "lidar_reconnecting", "lidar_health_error",
           "lidar_closed", "lidar_corrupt", "lidar_blind", "lidar_mismatch", "no_scan", "stale_scan", "base_link_lost",
           "base_link_degraded", "bumper", "cliff", "wheel_drop", "latency_overrun", "policy_fault", "goal_reached",
           "too_close"]


def test_the_reasons_are_todays_strings_and_the_table_has_every_one():
    assert [r.value for r in StopReason] == REASONS
    assert {rule.reason for rule in RULES} == set(StopReason) - {StopReason.STARTUP}  # startup: before any rule
    assert all(isinstance(rule.kind, StopKind) and rule.clears for rule in RULES)
    # the base faults refuse older data; the rows that need a decision come after every other row
    assert [str(r.reason) for r in RULES if r.refuses_older_data] == \
        ["base_link_lost", "base_link_degraded", "bumper", "cliff", "wheel_drop"]
    at = [r.at_decision for r in RULES]
    assert at == sorted(at)


def _docs_stop_table() -> list[tuple[str, str]]:
    text = (Path(__file__).resolve().parents[2] / "docs" / "runtime.md").read_text(encoding="utf-8")
    section = text.split("\n## Stops\n", 1)[1].split("\n## ", 1)[0]
    rows = [ln.split("|")[1:-1] for ln in section.splitlines() if re.match(r"\| \d+ \|", ln)]
    return [(re.fullmatch(r" `(\w+)` ", r[1]).group(1), r[2].strip()) for r in rows]


def test_the_docs_stop_table_is_the_table():
    docs = _docs_stop_table()
    assert docs, "docs/runtime.md has a stop table"
    assert all(reason in {m.value for m in StopReason} for reason, _ in docs)
    assert docs == [(rule.reason.value, rule.kind.value) for rule in RULES]


def test_a_reader_state_no_row_names_still_stops():
    s = sup()
    assert s.hazard(10.01, view("warming_up"), revolution(), 1, OK_BASE) == "lidar_stale"


def test_every_hazard_the_base_reports_is_a_row():
    for flag in ("bumper", "cliff", "wheel_drop"):
        st = BaseState(alive=True, **{flag: True})
        assert sup().hazard(10.01, view(), revolution(), 1, st) == flag
    # two at once: the order of the table (bumper, cliff, wheel_drop) decides
    both = BaseState(alive=True, cliff=True, wheel_drop=True)
    assert sup().hazard(10.01, view(), revolution(), 1, both) == "cliff"


def test_between_revolutions_only_the_rows_that_need_no_decision():
    s = sup()
    ring = revolution([(0.2 * math.cos(a), 0.2 * math.sin(a)) for a in np.radians(range(0, 360, 10))])
    assert s.hazard(10.01, view(), ring, 1, OK_BASE) is None  # too_close needs a command
    assert s.watch(10.01, view("stale"), ring, 1, OK_BASE) == "lidar_stale"
    s.note_stop(StopReason.LIDAR_STALE, 10.01)
    assert s.watch(10.02, view("stale"), ring, 1, OK_BASE) is None  # already in force: nothing to send
    assert s.stops_by_reason == {"lidar_stale": 1}


# -- the stopping distance (issue 11, item 2): physics per decision, on the command as it is sent ---------------
# Defaults: stop_distance_m 0.28 standstill, latency budget 50 ms, stale after 2 periods. At 8 Hz a command stands
# for hold = max(0.125 + 0.05, 2 x 0.125) = 0.25 s; braking at 1.0 m/s^2 (the Kobuki's figure, and the tests').
KOBUKI_DECEL = 1.0


def required(v, *, standstill=0.28, hold=0.25, decel=KOBUKI_DECEL):
    return standstill + v * hold + v * v / (2.0 * decel)


def driving(s: Supervisor, command, t=10.0) -> None:
    """Bring `s` to driving `command` (sent as is: the limits allow it from rest), decided at t + 0.005."""
    v = s.decide(t + 0.005, view(), revolution(t=t), 1, OK_BASE, command, base_decel_m_s2=KOBUKI_DECEL)
    assert not v.is_stop and (v.v_m_s, v.omega_rad_s) == command


def swept_clear(rev: Revolution, command) -> bool:
    """The default corridor of `command`, as long as 0.3 m/s needs, holds no return of `rev`."""
    return math.isinf(corridor_clearance_m(rev, *command, mount_yaw_deg=0.0, half_width_m=0.197,
                                           length_m=required(0.3)))


def test_required_clearance_grows_with_speed_as_the_formula_says():
    m = stopping_model(SupervisorSettings(), now_s=10.0, period_s=PERIOD, base_decel_m_s2=KOBUKI_DECEL)
    assert m.hold_s == pytest.approx(0.25) and m.decel_m_s2 == KOBUKI_DECEL
    for v in (0.0, 0.1, 0.3, 0.5, -0.5):
        assert m.required_m(v) == pytest.approx(required(abs(v)))
    assert m.required_m(0.0) == 0.28 and m.required_m(0.5) == pytest.approx(0.53)
    # a slow lidar: the next decision is farther off, so the command stands longer
    slow = stopping_model(SupervisorSettings(), now_s=10.0, period_s=0.2, base_decel_m_s2=KOBUKI_DECEL)
    assert slow.required_m(0.5) == pytest.approx(required(0.5, hold=0.4))
    # budget longer than a period: hold = period + budget
    late = stopping_model(SupervisorSettings(latency_budget_ms=200.0), now_s=0.0, period_s=PERIOD, base_decel_m_s2=1.0)
    assert late.hold_s == pytest.approx(0.325)
    # the decel: the setting wins over the driver; a driver that states none gets the cautious default
    assert stopping_model(SupervisorSettings(base_decel_m_s2=0.25), now_s=0.0, period_s=PERIOD,
                          base_decel_m_s2=4.0).decel_m_s2 == 0.25
    assert stopping_model(SupervisorSettings(), now_s=0.0, period_s=PERIOD, base_decel_m_s2=None).decel_m_s2 == \
        UNDECLARED_DECEL_M_S2


def test_the_same_return_stops_a_fast_command_and_lets_a_slow_one_drive():
    ahead = revolution([(0.45, 0.0)])  # beyond the standstill clearance, within 0.5 m/s's 0.53 m
    assert required(0.3) < 0.45 - 0.3 * 0.01 and required(0.5) > 0.45
    slow = sup().decide(10.01, view(), ahead, 1, OK_BASE, (0.3, 0.0), base_decel_m_s2=KOBUKI_DECEL)
    fast = sup().decide(10.01, view(), ahead, 1, OK_BASE, (0.5, 0.0), base_decel_m_s2=KOBUKI_DECEL)
    assert not slow.is_stop and fast.stop_reason == "too_close"
    # a base that brakes harder needs less: the driver's figure is used ...
    hard = sup().decide(10.01, view(), ahead, 1, OK_BASE, (0.5, 0.0), base_decel_m_s2=4.0)
    assert not hard.is_stop
    # ... unless the configuration says otherwise
    cfg = sup(base_decel_m_s2=1.0).decide(10.01, view(), ahead, 1, OK_BASE, (0.5, 0.0), base_decel_m_s2=4.0)
    assert cfg.stop_reason == "too_close"


def test_returns_are_judged_where_they_may_be_now_not_where_they_were_measured():
    def rev_measured(age_s, now=10.2):
        r = revolution([(0.70, 0.0)], t=now)
        t_s = r.t_s.copy()
        t_s[-1] = now - age_s
        return Revolution(r.angle_deg, r.distance_mm, r.quality, t_s, now)

    hw = 0.2
    assert corridor_clearance_m(rev_measured(0.5), 0.5, 0.0, mount_yaw_deg=0.0, half_width_m=hw, length_m=0.53,
                                travel_m_s=0.5, now_s=10.2) == pytest.approx(0.70 - 0.25)
    fresh = sup().decide(10.2, view(), rev_measured(0.0), 1, OK_BASE, (0.5, 0.0), base_decel_m_s2=KOBUKI_DECEL)
    old = sup().decide(10.2, view(), rev_measured(0.5), 1, OK_BASE, (0.5, 0.0), base_decel_m_s2=KOBUKI_DECEL)
    assert not fresh.is_stop and old.stop_reason == "too_close"  # 0.70 - 0.5 x 0.5 s = 0.45 < 0.53


def test_the_corridor_is_checked_on_the_command_as_it_is_sent():
    ahead = revolution([(0.45, 0.0)], t=10.125)
    # from rest the acceleration limit sends 0.25 of a proposed 0.5 (2 m/s^2 x 0.125 s): judged at 0.25, it drives
    s = sup()
    s.note_stop(StopReason.GOAL_REACHED, 10.005)
    s._speed_bound = (0.0, 10.005)  # at rest (a goal stop long since braked out)
    v = s.decide(10.13, view(), ahead, 1, OK_BASE, (0.5, 0.0), base_decel_m_s2=KOBUKI_DECEL)
    assert not v.is_stop and v.v_m_s == pytest.approx(0.5 - 2.0 * 0.125) and v.clamped and v.proposed == (0.5, 0.0)
    # already at 0.5 the same proposal is sent as is, and 0.45 m is too close for it
    s2 = sup()
    driving(s2, (0.5, 0.0))
    assert s2.decide(10.13, view(), ahead, 1, OK_BASE, (0.5, 0.0), base_decel_m_s2=KOBUKI_DECEL).stop_reason == \
        "too_close"


def test_a_turn_in_place_goes_out_at_v_0_at_once():
    # driving at 0.5, a turn in place is sent as (0, 0.5) at once, as a stop is (the base brakes as for a
    # stop, and a pure rotation sweeps nothing), not ramped into (0.25, 0.5), which would roll into the return
    s = sup()
    driving(s, (0.5, 0.0))
    v = s.decide(10.13, view(), revolution([(0.30, 0.0)], t=10.125), 1, OK_BASE, (0.0, 0.5),
                 base_decel_m_s2=KOBUKI_DECEL)
    assert not v.is_stop and (v.v_m_s, v.omega_rad_s) == (0.0, 0.5)


def test_a_turn_the_alpha_limit_cuts_short_is_judged_as_sent():
    # driving a hard left, a return straight ahead: the proposed hard right turn would sweep clear of it,
    # but after 0.125 s at 10 rad/s^2 only (0.3, 0.25) can be sent, and that sweeps it
    s = sup()
    driving(s, (0.3, 1.5))
    ahead = revolution([(0.33, 0.0)], t=10.125)
    assert swept_clear(ahead, (0.3, -1.5))
    v = s.decide(10.13, view(), ahead, 1, OK_BASE, (0.3, -1.5), base_decel_m_s2=KOBUKI_DECEL)
    assert v.stop_reason == "too_close"


def test_the_shield_judges_each_alternative_as_it_would_be_sent():
    # turning hard left; a return ahead, a little left. Straight on is blocked; a hard right turn, as
    # proposed, would be clear, but as sent (0.3, 0.25) it sweeps the return too: no alternative, a stop
    s = sup()
    driving(s, (0.3, 1.5))
    rev = revolution([(0.30, 0.05)], t=10.125)
    assert swept_clear(rev, (0.3, -1.5))
    v = s.decide(10.13, view(), rev, 1, OK_BASE, (0.3, 0.0), alternatives=[(0.3, -1.5)],
                 base_decel_m_s2=KOBUKI_DECEL)
    assert v.stop_reason == "too_close" and s.shield_overrides == 0
    # the verdict of a shielded decision: proposed = the network's choice, (v, omega) = what is sent
    s2 = sup()
    driving(s2, (0.3, 0.0))
    v2 = s2.decide(10.13, view(), rev, 1, OK_BASE, (0.3, 0.0), alternatives=[(0.3, -1.5)],
                   base_decel_m_s2=KOBUKI_DECEL)
    assert v2.shielded and v2.clamped and v2.proposed == (0.3, 0.0)
    assert (v2.v_m_s, v2.omega_rad_s) == pytest.approx((0.3, -10.0 * 0.125))


def test_after_a_stop_the_next_command_is_judged_at_the_speed_the_base_may_still_have():
    # stopped from 0.5 m/s 0.125 s ago, braking at 1 m/s^2: the base may still do 0.375 m/s, faster than
    # the 0.25 the acceleration limit lets out now, so 0.41 m ahead is too close (0.25 alone needs 0.374)
    s = sup()
    driving(s, (0.5, 0.0))
    s.note_stop(StopReason.TOO_CLOSE, 10.005)
    rev = revolution([(0.41, 0.0)], t=10.125)
    assert required(0.25) < 0.41 - 0.375 * 0.005 < required(0.375)
    assert s.decide(10.13, view(), rev, 1, OK_BASE, (0.5, 0.0), base_decel_m_s2=KOBUKI_DECEL).stop_reason == \
        "too_close"
    # once the base has braked out, the same return lets 0.25 m/s drive
    s.note_stop(StopReason.TOO_CLOSE, 10.6)
    assert not s.decide(10.73, view(), revolution([(0.41, 0.0)], t=10.725), 1, OK_BASE, (0.5, 0.0),
                        base_decel_m_s2=KOBUKI_DECEL).is_stop


def test_a_near_return_is_judged_at_the_heading_the_arc_has_when_it_gets_there():
    # a hard right turn (radius 0.2 m) passes 0.16 m from a return at (0.20, 0.10): the body (0.177 m)
    # touches it. Turning the whole 0.53 m corridor by the heading reached at its far end (60 deg) would
    # swing the return out of it; at the heading reached 0.22 m on (32 deg) it is still inside.
    rev = revolution([(0.20, 0.10)])
    near = corridor_clearance_m(rev, 0.3, -1.5, mount_yaw_deg=0.0, half_width_m=0.197, length_m=required(0.5))
    assert near < required(0.5)
    # far returns still swing out of a hard turn's way
    assert math.isinf(corridor_clearance_m(revolution([(0.35, 0.25)]), 0.3, -1.5, mount_yaw_deg=0.0,
                                           half_width_m=0.197, length_m=required(0.5)))

# -- a blind lidar, a refused revolution (issue 11, items 1 and 3) ------------------------------------------------
FAR_RING = [(2.0 * math.cos(a), 2.0 * math.sin(a)) for a in np.radians(np.arange(0, 360, 10))]
"""36 returns 2 m away all round: above the A1M8's blind floor (24), nothing in any corridor."""


def test_a_blind_revolution_stops_until_enough_returns_come_back():
    floor = LidarView("ok", 1, PERIOD, 24)
    s = sup()
    blind = revolution()  # 250 samples, every one a zero: a covered lens reads as open space
    v = s.decide(10.01, floor, blind, 1, OK_BASE, (0.3, 0.0))
    assert v.stop_reason == "lidar_blind" and (v.v_m_s, v.omega_rad_s) == (0.0, 0.0)
    assert s.hazard(10.02, floor, blind, 1, OK_BASE) == "lidar_blind"  # between revolutions too: no decision needed
    few = revolution(FAR_RING[:23], t=10.125)  # one return short of the floor
    assert s.decide(10.13, floor, few, 1, OK_BASE, (0.3, 0.0)).stop_reason == "lidar_blind"
    v = s.decide(10.26, floor, revolution(FAR_RING[:24], t=10.25), 1, OK_BASE, (0.3, 0.0))
    assert not v.is_stop and v.v_m_s > 0  # (acceleration-limited from the stop)
    assert s.stops_by_reason == {"lidar_blind": 1}
    # without a floor (a view built without one) nothing is blind
    assert not sup().decide(10.01, view(), blind, 1, OK_BASE, (0.3, 0.0)).is_stop


def test_blind_comes_after_the_base_rows():
    floor = LidarView("ok", 1, PERIOD, 24)
    assert sup().hazard(10.01, floor, revolution(), 1, BaseState(alive=True, bumper=True)) == "bumper"
    assert sup().hazard(10.01, LidarView("stale", 1, PERIOD, 24), revolution(), 1, OK_BASE) == "lidar_stale"


def test_a_refused_revolution_stops_at_once_until_one_is_accepted():
    s = sup()
    rev = revolution(FAR_RING, t=10.0)
    assert not s.decide(10.01, view(), rev, 1, OK_BASE, (0.3, 0.0)).is_stop
    # the reader refused the next revolution ("corrupt"): the newest published one is still fresh, and yet
    assert s.watch(10.13, view("corrupt"), rev, 1, OK_BASE) == "lidar_corrupt"
    s.note_stop(StopReason.LIDAR_CORRUPT, 10.13)
    v = s.decide(10.26, view(), revolution(FAR_RING, t=10.25), 1, OK_BASE, (0.3, 0.0))
    assert not v.is_stop and s.stops_by_reason == {"lidar_corrupt": 1}


def test_the_blind_floor_comes_from_the_config_or_the_device_and_mode_run():
    import dataclasses

    from runtime.config import LidarSettings
    from runtime.lidar.profiles import GENERIC, PROFILES
    from runtime.lidar.setup import assumed_setup
    from runtime.stops import valid_returns_floor

    a1 = PROFILES["A1M8"]
    assert valid_returns_floor(LidarSettings()) == a1.min_valid_returns == round(0.1 * 2000 / 8.4)
    assert valid_returns_floor(LidarSettings(min_valid_returns=60)) == 60
    assert valid_returns_floor(LidarSettings(model="X9")) == GENERIC.min_valid_returns == round(0.1 * 2000 / 15)
    # the reader's setup decides, not lidar.model: an A1M8 in Sensitivity has 4x the samples of Standard
    boost = dataclasses.replace(assumed_setup(LidarSettings()), mode=a1.mode("Sensitivity"))
    assert valid_returns_floor(LidarSettings(model="A2M8"), boost) == round(0.1 * 8000 / 8.4) == 95
    assert valid_returns_floor(LidarSettings(min_valid_returns=60), boost) == 60

    class Reader:
        state, generation, revolution_period_s = "ok", 3, 0.12

    assert LidarView.of(Reader(), valid_returns_floor(LidarSettings(model="A2M8"))) == LidarView("ok", 3, 0.12,
                                                                              PROFILES["A2M8"].min_valid_returns)
    assert LidarView.of(Reader(), 19, True) == LidarView("ok", 3, 0.12, 19, mismatch=True)


def test_a_mismatched_device_stops_at_once_and_until_it_clears_after_the_lidar_states():
    s = sup()
    rev = revolution(FAR_RING, t=10.0)
    bad = LidarView("ok", 1, PERIOD, 0, mismatch=True)
    assert s.hazard(10.01, bad, rev, 1, OK_BASE) == "lidar_mismatch"
    v = s.decide(10.02, bad, rev, 1, OK_BASE, (0.3, 0.0))
    assert v.is_stop and v.stop_reason == "lidar_mismatch" and (v.v_m_s, v.omega_rad_s) == (0.0, 0.0)
    # a reader state not "ok" is said first (it clears by itself; the mismatch does not)
    assert s.hazard(10.03, LidarView("resyncing", 1, PERIOD, 0, mismatch=True), rev, 1, OK_BASE) == "lidar_resyncing"
    assert not s.decide(10.13, view(), revolution(FAR_RING, t=10.125), 1, OK_BASE, (0.3, 0.0)).is_stop
