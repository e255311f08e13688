"""The stopping distance in the closed loop: a policy that only ever drives at the speed limit, a wall across
its way, the real daemon and drivers on the emulated lidar and Kobuki. The supervisor must stop it before
the wall from its own physics (docs/runtime.md, "Stopping distance"), judged by the emulator's ground truth.

With the old rule (a fixed 0.28 m from the lidar centre, checked on the proposal) the robot hit the wall at
about 0.3 m/s: a stop that late leaves too little room to brake from 0.5 m/s.
"""

from __future__ import annotations

import math

from firmware_bridge.base import UNDECLARED_DECEL_M_S2, BaseDriver
from firmware_bridge.kobuki.driver import KobukiDriver
from harness.closed_loop import run_closed_loop
from runtime.contract import ActionTable, PolicyContract
from sim.body.robot import RobotParams

from ..policy_models import make_mlp_model
from .hil_config import tail

SPEED_M_S = 0.5
WALL_FACE_X_M = 0.45
"""The wall's near face (world frame): a box 0.1 m thick across the whole room at x = 0.5."""
WORLD = f"""\
# 4 x 2 m, a wall across the room at x = 0.5: the goal beyond it cannot be reached
[room]
width = 4.0
height = 2.0

[[box]]
x = {WALL_FACE_X_M + 0.05}
y = 0.0
width = 0.1
height = 2.0
"""
START = (-1.5, 0.0, 0.0)
"""Facing the wall, 1.77 m of free run from the body's front to it: the speed limit is reached long before."""
RUN_S = 8.0


def test_the_kobuki_figure_is_no_more_than_the_simulated_base_brakes():
    # the supervisor's stopping distance assumes the driver's figure; the emulator brakes as the simulator
    # does, so a driver figure above it would stop the robot too late in every closed-loop test
    kobuki = KobukiDriver("/dev/null")
    assert 0 < kobuki.max_decel_m_s2 <= RobotParams().max_accel_m_s2
    assert BaseDriver.max_decel_m_s2.fget(kobuki) == UNDECLARED_DECEL_M_S2 < kobuki.max_decel_m_s2


def test_a_policy_at_the_speed_limit_stops_before_the_wall(tmp_path):
    world = tmp_path / "wall.toml"
    world.write_text(WORLD, encoding="utf-8")
    contract = PolicyContract(actions=ActionTable(v_m_s=(SPEED_M_S,), omega_rad_s=(0.0,)))
    model = make_mlp_model(tmp_path / "full-speed.onnx", contract)
    config = tmp_path / "lidarpilot.toml"
    config.write_text(f"[supervisor]\nmax_v_m_s = {SPEED_M_S}\n", encoding="utf-8")
    r = run_closed_loop(model, [(1.5, 0.0)], world=str(world), start_pose=START, seed=7, exit_on_goal=False,
                        stop_after_s=RUN_S, timeout_s=RUN_S + 20, daemon_args=["--config", str(config)],
                        workdir=tmp_path / "run")
    assert r.daemon_rc == 0, f"daemon exit {r.daemon_rc}:\n{tail(r.daemon_stderr)}"
    truth = r.truth
    assert truth.t, f"no ground truth:\n{tail(r.emulator_stderr)}"
    # it drove at the limit toward the wall ...
    assert max(truth.v_cmd) == SPEED_M_S
    speeds = [math.hypot(x1 - x0, y1 - y0) / (t1 - t0) for t0, x0, y0, t1, x1, y1 in
              zip(truth.t, truth.x, truth.y, truth.t[1:], truth.x[1:], truth.y[1:]) if t1 - t0 > 1e-6]
    assert max(speeds) > 0.9 * SPEED_M_S
    # ... was stopped for the corridor, and never touched the wall
    assert r.report["stops_by_reason"].get("too_close", 0) >= 1, r.report.get("stops_by_reason")
    assert truth.collisions == 0, f"collided; closest body front {max(truth.x) + 0.177:.3f} m, wall at {WALL_FACE_X_M}"
    front_m = max(truth.x) + RobotParams().radius_m
    assert front_m < WALL_FACE_X_M
    assert front_m > WALL_FACE_X_M - 0.6  # it did come up to the wall: not stopped at the start
