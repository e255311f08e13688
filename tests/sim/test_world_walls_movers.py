"""[[wall]] and [[mover]] in world files: parsing and its errors, the ray cast (a wall's faces and end caps, a
mover where it is at each sample's time), collisions with movers counted apart from static ones, determinism."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from sim.body.robot import RobotParams
from sim.body.simulation import Simulation
from sim.lidar.model import LidarOptions
from sim.world.movers import Mover
from sim.world.raycast import cast_rays_xy
from sim.world.world import Wall, World, WorldError, load_world, parse_world

GOOD = """[room]
width = 6.0
height = 4.0

[[wall]]
x1 = 0.0
y1 = -2.0
x2 = 0.0
y2 = 1.0

[[wall]]
x1 = 1.0
y1 = 1.0
x2 = 2.5
y2 = 1.0
thickness = 0.2

[[mover]]
radius = 0.25
speed = 0.8
path = [[-2.0, -1.0], [-2.0, 1.0]]

[[mover]]
radius = 0.3
speed = 1.2
path = [[1.0, -1.0], [2.0, -1.0], [2.0, 0.0]]
loop = true
start_s = 3.5
"""


def test_parse_walls_and_movers_with_defaults():
    w = parse_world(GOOD, "w.toml")
    assert w.walls == (Wall(0.0, -2.0, 0.0, 1.0, 0.1), Wall(1.0, 1.0, 2.5, 1.0, 0.2))
    assert w.movers[0] == Mover(0.25, 0.8, ((-2.0, -1.0), (-2.0, 1.0)), loop=False, start_s=0.0)
    assert w.movers[1].loop and w.movers[1].start_s == 3.5
    # each wall is a thin box: 4 more segments each, beside the room's 4
    assert w.segments.shape == (4 + 8, 4)


def test_to_toml_round_trip():
    w = parse_world(GOOD, "w.toml", name="w")
    again = parse_world(w.to_toml(), "again.toml", name="w")
    assert again == w
    assert np.array_equal(again.segments, w.segments)


BAD = [
    ("[[wall]]\nx1 = 0.0\ny1 = 0.0\nx2 = 0.0\ny2 = 0.0\n", 4, "wall[0].x2", "zero length"),
    ("[[wall]]\nx1 = 0.0\ny1 = 0.0\nx2 = 1.0\ny2 = 0.0\nthickness = 0.0\n", 6, "wall[0].thickness", "> 0"),
    ("[[wall]]\nx1 = 0.0\ny1 = 0.0\nx2 = 1.0\ny2 = 0.0\nthickness = -0.1\n", 6, "wall[0].thickness", "> 0"),
    ("[[wall]]\nx1 = 0.0\ny1 = 0.0\nx2 = 3.5\ny2 = 0.0\n", 4, "wall[0].x2", "outside the room"),
    ("[[wall]]\nx1 = 0.0\ny1 = 'a'\nx2 = 1.0\ny2 = 0.0\n", 3, "wall[0].y1", "finite number"),
    ("[[wall]]\nx1 = 0.0\ny1 = 0.0\nx2 = 1.0\ny2 = 0.0\nthick = 0.1\n", 6, "wall[0].thick", "unknown field"),
    ("[[wall]]\nx1 = 0.0\ny1 = 0.0\nx2 = 1.0\n", 1, "wall[0]", "missing field 'y2'"),
    ("[[mover]]\nradius = 0.2\nspeed = 1.0\npath = []\n", 4, "mover[0].path", "at least 2 points"),
    ("[[mover]]\nradius = 0.2\nspeed = 1.0\npath = [[0.0, 0.0]]\n", 4, "mover[0].path", "at least 2 points"),
    ("[[mover]]\nradius = 0.2\nspeed = -1.0\npath = [[0.0, 0.0], [1.0, 0.0]]\n", 3, "mover[0].speed", ">= 0"),
    ("[[mover]]\nradius = 0.0\nspeed = 1.0\npath = [[0.0, 0.0], [1.0, 0.0]]\n", 2, "mover[0].radius", "> 0"),
    ("[[mover]]\nradius = 0.2\nspeed = 1.0\npath = [[0.0, 0.0], [1.0, 2.5]]\n", 4, "mover[0].path",
     "point 1 (1.0, 2.5) lies outside the room"),
    ("[[mover]]\nradius = 0.2\nspeed = 1.0\npath = [[0.0, 0.0], [1.0]]\n", 4, "mover[0].path", "point 1 must be"),
    ("[[mover]]\nradius = 0.2\nspeed = 1.0\npath = 'here'\n", 4, "mover[0].path", "at least 2 points"),
    ("[[mover]]\nradius = 0.2\nspeed = 1.0\npath = [[0.0, 0.0], [1.0, 0.0]]\nloop = 1\n", 5, "mover[0].loop",
     "true or false"),
    ("[[mover]]\nradius = 0.2\nspeed = 'fast'\npath = [[0.0, 0.0], [1.0, 0.0]]\n", 3, "mover[0].speed",
     "finite number"),
    ("[[mover]]\nradius = 0.2\nspeed = 1.0\npath = [[0.0, 0.0], [1.0, 0.0]]\nphase = 1\n", 5, "mover[0].phase",
     "unknown field"),
    ("[wall]\nx1 = 0.0\n", 1, "wall", "array of tables"),
]


@pytest.mark.parametrize(("body", "line", "where", "what"), BAD)
def test_bad_walls_and_movers_are_one_line_errors_naming_the_field(body, line, where, what):
    text = "[room]\nwidth = 6.0\nheight = 4.0\n" + body
    with pytest.raises(WorldError) as e:
        parse_world(text, "bad.toml")
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(f"bad.toml:{line + 3}: {where}: "), msg
    assert what in msg


@pytest.mark.parametrize(("spec", "what"), [
    ("nosuch:3", "unknown world family 'nosuch' (known: random, rooms, corridor, clutter, maze, crowd"),
    ("rooms:abc", "the seed after 'rooms:' must be an integer, got 'abc'"),
    ("maze:1.5", "the seed after 'maze:' must be an integer"),
])
def test_bad_family_specs(spec, what):
    with pytest.raises(WorldError, match=None) as e:
        load_world(spec)
    assert what in str(e.value) and "\n" not in str(e.value)


def test_ray_cast_sees_a_walls_faces_and_end_caps():
    w = World(6.0, 4.0, walls=(Wall(1.0, -1.0, 1.0, 1.0, 0.2),))
    ox = np.array([0.0, 2.0, 1.0, 1.0, 0.0])
    oy = np.array([0.0, 0.0, -1.8, 1.8, 1.5])
    dx = np.array([1.0, -1.0, 0.0, 0.0, 1.0])
    dy = np.array([0.0, 0.0, 1.0, -1.0, 0.0])
    r, cos = cast_rays_xy(w, ox, oy, dx, dy)
    # the near face (x = 0.9), the far face (x = 1.1), the end caps (y = -1, y = +1), past the end: the room
    np.testing.assert_allclose(r, [0.9, 0.9, 0.8, 0.8, 3.0])
    np.testing.assert_allclose(cos, 1.0)


def test_ray_cast_sees_a_mover_where_it_is_at_each_rays_time():
    m = Mover(0.2, 1.0, ((-1.0, 1.0), (1.0, 1.0)))  # at x = -1 + t for t in [0, 2], then back
    w = World(6.0, 4.0, movers=(m,))
    t = np.array([0.0, 1.0, 3.0, 2.0])
    ones, zeros = np.ones(4), np.zeros(4)
    r, _ = cast_rays_xy(w, zeros, zeros, zeros, ones, t_s=t)
    # t=0: mover at x=-1, the ray up x=0 misses it: the room wall at 2 m; t=1, 3: at x=0 (there, and back): 0.8
    np.testing.assert_allclose(r, [2.0, 0.8, 0.8, 2.0])
    static, _ = cast_rays_xy(w, zeros, zeros, zeros, ones)
    np.testing.assert_allclose(static, 2.0)  # without times: static geometry only


def test_lidar_samples_see_the_mover_at_their_own_time():
    """A fast mover crossing in front of a standing robot: every valid sample's range is the cast at its own
    time; casting the whole revolution at one time would be wrong for some of them."""
    m = Mover(0.25, 1.2, ((-2.0, 1.0), (2.0, 1.0)))
    w = World(6.0, 4.0, movers=(m,))
    opts = LidarOptions(dropout_rate=0.0, range_noise_scale=0.0, scan_rate_hz=5.5, zero_quality_share=0.0)
    sim = Simulation(w, (0.0, 0.0, 0.0), seed=3, lidar_options=opts)
    rev = sim.next_revolution()
    for _ in range(3):
        rev = sim.next_revolution()
    valid = rev.distance_mm > 0
    t = rev.t_s[valid]
    # the device's reported angle is clockwise from the forward mark: the world direction is -angle
    phi = -np.radians(rev.angle_deg[valid])
    n = t.shape[0]
    exp, _ = cast_rays_xy(w, np.zeros(n), np.zeros(n), np.cos(phi), np.sin(phi), t_s=t)
    got = rev.distance_mm[valid] / 1000.0
    seen = exp < 1.9  # rays on the mover
    assert seen.sum() >= 5
    np.testing.assert_allclose(got[seen], exp[seen], atol=0.03)
    frozen, _ = cast_rays_xy(w, np.zeros(n), np.zeros(n), np.cos(phi), np.sin(phi), t_s=np.full(n, t[0]))
    assert np.any(np.abs(frozen - got) > 0.3)


def test_a_mover_walking_into_a_standing_robot_is_a_mover_collision():
    m = Mover(0.25, 0.5, ((-2.0, 0.0), (2.0, 0.0)))
    sim = Simulation(World(6.0, 4.0, movers=(m,)), (0.5, 0.0, 0.0), seed=1)
    sim.set_command(0.0, 0.0)
    touched = False
    for _ in range(500):
        sim.advance(0.01)
        touched |= sim.in_collision
    assert touched
    assert sim.collisions_mover == 1 and sim.collisions_static == 0 and sim.collisions == 1
    assert sim.pose[:2] == (0.5, 0.0)  # not pushed: a mover never moves the robot (nor through a wall)


def test_the_robot_driving_into_a_standing_mover_is_stopped_and_counted_as_a_mover_collision():
    m = Mover(0.25, 0.0, ((1.0, 0.0), (1.5, 0.0)))
    sim = Simulation(World(6.0, 4.0, movers=(m,)), (0.0, 0.0, 0.0), seed=1)
    sim.set_command(0.3, 0.0)
    for _ in range(400):
        sim.advance(0.01)
    assert sim.collisions_mover == 1 and sim.collisions_static == 0
    r = RobotParams().radius_m
    assert sim.pose[0] <= 1.0 - 0.25 - r + 1e-9  # stopped at the mover, never into it
    assert sim.in_collision


def test_static_collision_with_a_wall_is_static():
    w = World(6.0, 4.0, walls=(Wall(1.0, -1.0, 1.0, 1.0, 0.2),))
    sim = Simulation(w, (0.0, 0.0, 0.0), seed=1)
    sim.set_command(0.3, 0.0)
    for _ in range(400):
        sim.advance(0.01)
    assert sim.collisions_static == 1 and sim.collisions_mover == 0
    assert sim.pose[0] <= 0.9 - RobotParams().radius_m + 1e-9


def test_mover_positions_are_a_pure_function_of_time_and_phase():
    m = Mover(0.2, 0.7, ((0.0, 0.0), (1.0, 0.0), (1.0, 2.0)), loop=True)
    shifted = Mover(0.2, 0.7, m.path, loop=True, start_s=1.3)
    t = np.linspace(0.0, 40.0, 501)
    np.testing.assert_array_equal(m.position(t), m.position(t))
    np.testing.assert_allclose(shifted.position(t), m.position(t + 1.3))
    np.testing.assert_allclose([m.position_at(float(x)) for x in t], m.position(t))
    # loop: round the closed polygon (perimeter 1 + 2 + sqrt 5) back to the start
    np.testing.assert_allclose(m.position(m.length_m / 0.7), [0.0, 0.0], atol=1e-9)
    back = Mover(0.2, 1.0, ((0.0, 0.0), (2.0, 0.0)))
    np.testing.assert_allclose(back.position(np.array([1.0, 2.0, 3.0, 4.0])), [[1, 0], [2, 0], [1, 0], [0, 0]])
    assert math.isclose(m.length_m, 3 + math.sqrt(5))


def test_env_info_reports_a_mover_collision(tmp_path):
    from training.env import LidarNavEnv
    from training.presets import PaperPreset

    p = tmp_path / "crossing.toml"
    p.write_text("[room]\nwidth = 6.0\nheight = 4.0\n\n[[mover]]\nradius = 0.3\nspeed = 1.0\n"
                 "path = [[0.0, -1.8], [0.0, 1.8]]\n")
    env = LidarNavEnv(str(p), PaperPreset(), one_goal=True, domain_randomisation=False)
    env.reset(seed=0, options={"start_pose": (0.0, 1.0, -math.pi / 2), "goal": (2.5, 1.0)})
    info = {}
    for _ in range(40):
        _, _, term, trunc, info = env.step(2)
        if term or trunc:
            break
    assert info["collision"] and info["collision_mover"]
    assert env.sim.collisions_static == 0


def test_emulate_starts_in_a_maze():
    w = load_world("maze:1")
    sg = w.sample_start_goal(np.random.default_rng(0), RobotParams().radius_m)
    pose = ",".join(f"{v:.3f}" for v in sg.start_pose)
    out = subprocess.run([sys.executable, "-m", "sim.devices.cli", "--world", "maze:1", "--pose", pose,
                          "--duration", "1", "--speed", "4", "--no-base"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "lidar" in json.loads(out.stdout.splitlines()[0])


def test_the_live_scene_draws_walls_and_movers_where_they_are():
    from sim.devices.live_truth import MOVER_RGBA, SCENE_UPDATE, WALL_RGBA, scene_update
    from tests.runtime.test_live import check_schema

    w = parse_world(GOOD, "w.toml", name="w")
    msg = scene_update(w, 123, t_s=2.0)
    check_schema(msg, SCENE_UPDATE)
    world, movers = msg["entities"]
    walls = [c for c in world["cubes"] if c["color"] == WALL_RGBA][4:]  # after the room's four
    assert [(c["pose"]["position"]["x"], c["pose"]["position"]["y"], c["size"]["x"], c["size"]["y"])
            for c in walls] == [(0.0, -0.5, 3.0, 0.1), (1.75, 1.0, 1.5, 0.2)]
    got = [(c["pose"]["position"]["x"], c["pose"]["position"]["y"]) for c in movers["cylinders"]]
    assert got == [tuple(m.position_at(2.0)) for m in w.movers]
    assert all(c["color"] == MOVER_RGBA for c in movers["cylinders"])
    assert len(scene_update(World(4.0, 4.0), 1)["entities"]) == 1  # no movers: the world alone, as before
