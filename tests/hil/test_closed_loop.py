"""The whole robot closed over emulated serial devices: seeded start/goal pairs in the paper world."""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import pytest

from harness.closed_loop import run_closed_loop
from harness.drills import hil_scenarios

from .hil_config import GOAL_RADIUS_M, JOBS, SPEED, tail

SCENARIOS = hil_scenarios(10, seed=1000, world="paper")
EMULATED_LIMIT_S = 60.0
"""Emulated time a run may take (the training episode limit is 200 decisions, ~25 s)."""


@pytest.fixture(scope="module")
def runs(model, tmp_path_factory):
    root = tmp_path_factory.mktemp("hil-goals")

    def one(sc):
        return run_closed_loop(model, [sc.goal_xy], world="paper", start_pose=sc.start_pose, seed=sc.seed,
                               speed=SPEED, timeout_s=EMULATED_LIMIT_S / SPEED + 15, goal_radius_m=GOAL_RADIUS_M,
                               workdir=root / f"seed{sc.seed}")

    with ThreadPoolExecutor(JOBS) as ex:
        return dict(zip((s.seed for s in SCENARIOS), ex.map(one, SCENARIOS)))


def test_scenarios_are_seeded_and_clear():
    again = hil_scenarios(10, seed=1000, world="paper")
    assert again == SCENARIOS
    assert len({s.start_pose for s in SCENARIOS}) == 10
    assert all(s.distance_m >= 1.5 for s in SCENARIOS)


@pytest.mark.parametrize("sc", SCENARIOS, ids=lambda s: f"seed{s.seed}")
def test_goal_reached_without_collision(runs, sc):
    r = runs[sc.seed]
    rep = r.report
    assert r.daemon_rc == 0, f"daemon exit {r.daemon_rc}:\n{tail(r.daemon_stderr)}"
    assert rep.get("exit_reason", "").startswith("exit_on_goal"), rep.get("exit_reason")
    # the ground truth, not the daemon's belief: the true pose came within the goal radius
    closest = min(math.hypot(x - sc.goal_xy[0], y - sc.goal_xy[1]) for x, y in zip(r.truth.x, r.truth.y))
    assert r.goals_reached == 1, f"closest true approach {closest:.3f} m (radius {GOAL_RADIUS_M} m)"
    assert r.truth.collisions == 0
    assert rep["goals_reached"] == r.goals_reached  # the report agrees with the truth
    # the robot moved only because the daemon's bytes said so: it is at rest, commanded zero, at the end
    assert r.truth.v_cmd[-1] == 0.0 and r.truth.omega_cmd[-1] == 0.0
    # every decision's latency was measured, and the overruns the supervisor counted are those measured
    # (how long a decision takes is the host's wall clock, so its value is benchmarked, never asserted)
    lat = rep["latency_ms"]
    assert lat["n"] == rep["decisions"] == rep["commands_sent"] > 0
    assert 0 <= rep["budget_overruns"] <= lat["n"]
    assert (rep["budget_overruns"] > 0) == (lat["max"] > rep["budget_ms"])
