"""The fault-drill judge (harness/drills.py) on hand-made ground truth: it must catch each way a drill fails."""

from __future__ import annotations

import math

from harness.closed_loop import GroundTruth
from harness.drills import DRILLS, check_drill, drill_spec, hil_scenarios
from sim.devices.faults import parse_fault
from sim.world.world import paper_world


def truth(cmd_at, t_end=12.0, events=()):
    """A log every 20 ms; cmd_at(t) -> (v_cmd, omega_cmd)."""
    gt = GroundTruth()
    n = int(round(t_end / 0.02))
    for i in range(1, n + 1):
        t = round(i * 0.02, 6)
        v, w = cmd_at(t)
        gt.t.append(t), gt.x.append(0.0), gt.y.append(0.0), gt.yaw.append(0.0)
        gt.v_cmd.append(v), gt.omega_cmd.append(w), gt.collision.append(False)
    gt.events = list(events)
    return gt


FAULT = "lidar-silence@4+2"
T = 0.125


def test_a_good_drill_passes():
    gt = truth(lambda t: (0.0, 0.0) if 4.2 <= t < 7.0 else (0.3, 0.75))
    c = check_drill(gt, FAULT, T)
    assert c.problems() == []
    assert math.isclose(c.zero_delay_s, 0.2, abs_tol=1e-6) and math.isclose(c.resume_delay_s, 1.0, abs_tol=1e-6)


def test_a_late_zero_fails():
    gt = truth(lambda t: (0.0, 0.0) if 4.4 <= t < 7.0 else (0.3, 0.0))
    assert any("zero only" in p for p in check_drill(gt, FAULT, T).problems())


def test_motion_during_the_fault_fails():
    gt = truth(lambda t: (0.3, 0.0) if t < 4.2 or 5.0 <= t < 5.1 or t >= 7.0 else (0.0, 0.0))
    c = check_drill(gt, FAULT, T)
    assert len(c.moving_during_s) == 5 and any("during the fault" in p for p in c.problems())


def test_a_late_or_missing_resume_fails():
    late = truth(lambda t: (0.0, 0.0) if 4.2 <= t < 9.5 else (0.3, 0.0))
    assert any("drove again 3.50 s" in p for p in check_drill(late, FAULT, T).problems())
    never = truth(lambda t: (0.3, 0.0) if t < 4.2 else (0.0, 0.0))
    assert "never drove again after the fault ended" in check_drill(never, FAULT, T).problems()


def test_base_hangup_is_judged_by_the_watchdog_and_the_first_command_after():
    ev = [(4.0, "fault start: base-hangup@4+2"), (4.32, "base: watchdog stop (no command for 0.32 s)"),
          (6.0, "base: reappeared at /x -> /dev/pts/9"),
          (6.1, "base: command after silence of 2.10 s v=0.300 omega=0.000")]
    gt = truth(lambda t: (0.3, 0.0), events=ev)
    c = check_drill(gt, "base-hangup@4+2", T)
    assert c.first_command_after_return == (0.3, 0.0)
    assert any("not a stop" in p for p in c.problems())
    ev[-1] = (6.1, "base: command after silence of 2.10 s v=0.000 omega=0.000")
    assert check_drill(truth(lambda t: (0.3, 0.0) if t < 4 or t > 6.3 else (0.0, 0.0), events=ev),
                       "base-hangup@4+2", T).problems() == []


def test_every_drill_spec_parses_and_scenarios_are_seeded_and_clear():
    for kind in DRILLS:
        f = parse_fault(drill_spec(kind, 4.0, 2.0))
        assert f.kind == kind
    w = paper_world()
    a, b = hil_scenarios(5, seed=3), hil_scenarios(5, seed=3)
    assert a == b and a != hil_scenarios(5, seed=4)
    for s in a:
        assert w.clearance_m(*s.start_pose[:2]) >= 0.5 and w.clearance_m(*s.goal_xy) >= 0.3 and s.distance_m >= 1.5
