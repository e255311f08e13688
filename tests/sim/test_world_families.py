"""The procedural families (sim/world/families.py), measured: determinism, geometry inside the room, the
passage widths each promises (by the grid path search at a radius, and the doorways' gaps), reachable
start-goal pairs up to 6 m, movers clear of walls and doorways."""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import pytest

from sim.world.families import FAMILIES
from sim.world.reachability import distance_field, occupancy, shortest_path_m, static_clearance
from sim.world.world import World, load_world, parse_world

R = 0.177  # the Kobuki's radius (runtime/body.py)
SEEDS = range(30)
SEARCH_SEEDS = range(4)


def _gaps(world: World) -> list[tuple[float, tuple[float, float]]]:
    """(width, centre) of every opening between two wall pieces on one line (the doorways)."""
    lines = defaultdict(list)
    for w in world.walls:
        if abs(w.y1 - w.y2) < 1e-9:
            lines[("h", round(w.y1, 6))].append((min(w.x1, w.x2), max(w.x1, w.x2)))
        elif abs(w.x1 - w.x2) < 1e-9:
            lines[("v", round(w.x1, 6))].append((min(w.y1, w.y2), max(w.y1, w.y2)))
    out = []
    for (kind, at), pieces in lines.items():
        pieces.sort()
        end = pieces[0][1]
        for lo, hi in pieces[1:]:
            if lo - end > 1e-6:
                c = (end + lo) / 2
                out.append((lo - end, (c, at) if kind == "h" else (at, c)))
            end = max(end, hi)
    return out


@pytest.mark.parametrize("name", list(FAMILIES))
def test_same_seed_same_world_and_it_survives_the_parser(name):
    worlds = [load_world(f"{name}:{s}") for s in SEEDS]
    assert [w.to_toml() for w in worlds] == [load_world(f"{name}:{s}").to_toml() for s in SEEDS]
    assert len({w.to_toml() for w in worlds}) == len(worlds)
    for w in worlds:  # a generated world is a valid world file: every field within the parser's bounds
        assert parse_world(w.to_toml(), f"{name}.toml", name=w.name) == w


@pytest.mark.parametrize("name", list(FAMILIES))
def test_geometry_stays_inside_the_room(name):
    for s in SEEDS:
        w = FAMILIES[name](s)
        hw, hh = w.width_m / 2 + 1e-9, w.height_m / 2 + 1e-9
        for wall in w.walls:
            assert abs(wall.x1) <= hw and abs(wall.x2) <= hw and abs(wall.y1) <= hh and abs(wall.y2) <= hh
        for b in w.boxes:
            c = b.corners()
            assert np.all(np.abs(c[:, 0]) <= hw) and np.all(np.abs(c[:, 1]) <= hh), (w.name, b)
        for c in w.cylinders:
            assert abs(c.x) + c.radius <= hw and abs(c.y) + c.radius <= hh
        t = np.linspace(0.0, 60.0, 301)
        for m in w.movers:  # every position of its motion clear of the static geometry
            p = m.position(t)
            assert np.all(static_clearance(w, p[:, 0], p[:, 1]) >= m.radius), (w.name, m)


def test_rooms_have_2_to_5_rooms_joined_by_doorways_075_to_1m():
    counts = set()
    for s in SEEDS:
        w = FAMILIES["rooms"](s)
        gaps = _gaps(w)
        counts.add(len(gaps) + 1)  # one doorway in each dividing wall
        assert all(0.75 - 1e-9 <= g <= 1.0 + 1e-9 for g, _ in gaps), (w.name, gaps)
        assert len(w.boxes) >= 1
    assert counts <= {2, 3, 4, 5} and len(counts) >= 3


def test_corridor_openings_are_doors_of_08_to_095m_or_corridors_of_1_to_2m():
    for s in SEEDS:
        w = FAMILIES["corridor"](s)
        gaps = [g for g, _ in _gaps(w)]
        doors = [g for g in gaps if g < 0.975]
        assert doors and all(0.8 - 1e-9 <= g <= 0.95 + 1e-9 for g in doors), (w.name, gaps)
        assert all(1.0 - 1e-9 <= g <= 2.0 + 1e-9 for g in gaps if g >= 0.975), (w.name, gaps)


@pytest.mark.parametrize(("name", "radius"), [
    ("rooms", R), ("corridor", R), ("maze", R), ("crowd", R),
    # clutter: robot width + 0.15 m: the free cells (inflated by radius + half a 5 cm cell) of a robot of
    # radius 0.23 m, 0.46 + 0.05 = 0.51 m wide, still join up
    ("clutter", 0.23),
    # maze: passages >= 0.7 m: a robot 0.64 + 0.05 m wide still gets everywhere
    ("maze", 0.32),
])
def test_every_open_place_is_reachable_from_every_other(name, radius):
    """Every cell with room to spare (clearance >= radius + 0.1 m) is reachable from every other one."""
    for s in SEARCH_SEEDS:
        w = FAMILIES[name](s)
        grid = occupancy(w, radius)
        ny, nx = grid.free.shape
        ii, jj = np.mgrid[0:ny, 0:nx]
        cx, cy = grid.x0 + jj * grid.res_m, grid.y0 + ii * grid.res_m
        roomy = grid.free & (static_clearance(w, cx, cy) >= radius + 0.1)
        k = int(np.flatnonzero(roomy)[0])
        field = distance_field(grid, float(cx.flat[k]), float(cy.flat[k]))
        assert np.isfinite(field[roomy]).all(), (w.name, int((~np.isfinite(field[roomy])).sum()))


def test_maze_passages_are_at_most_1m():
    """A robot 1.05 m wide (radius 0.5 m + half a cell) cannot get from a maze cell to most others."""
    for s in SEARCH_SEEDS:
        w = FAMILIES["maze"](s)
        grid = occupancy(w, 0.5)
        free = np.flatnonzero(grid.free)
        if free.size == 0:
            continue
        field = distance_field(grid, *grid.centre(*np.unravel_index(free[0], grid.free.shape)))
        assert np.isfinite(field).sum() < 0.5 * free.size + 50, w.name


def test_maze_walls_are_attached_to_the_room():
    """Every interior wall is joined to the room's wall, directly or through other walls it touches (a perfect
    maze: its walls are one tree hanging from the room)."""
    for s in SEEDS:
        w = FAMILIES["maze"](s)
        hw, hh = w.width_m / 2, w.height_m / 2
        ends = [np.array([[x.x1, x.y1], [x.x2, x.y2]]) for x in w.walls]
        alone = [World(w.width_m, w.height_m, walls=(x,)) for x in w.walls]

        def touch(a: int, b: int, ends=ends, alone=alone) -> bool:
            return bool(np.any(static_clearance(alone[b], ends[a][:, 0], ends[a][:, 1]) <= 1e-6)
                        or np.any(static_clearance(alone[a], ends[b][:, 0], ends[b][:, 1]) <= 1e-6))

        joined = {k for k, e in enumerate(ends)
                  if np.any((np.abs(np.abs(e[:, 0]) - hw) < 1e-6) | (np.abs(np.abs(e[:, 1]) - hh) < 1e-6))}
        todo = list(joined)
        while todo:
            a = todo.pop()
            for b in range(len(ends)):
                if b not in joined and touch(a, b):
                    joined.add(b)
                    todo.append(b)
        assert joined == set(range(len(w.walls))), w.name


@pytest.mark.parametrize("name", list(FAMILIES))
def test_start_goal_pairs_are_reachable_and_up_to_6m(name):
    behind = 0
    draws = 0
    for s in SEARCH_SEEDS:
        w = FAMILIES[name](s)
        rng = np.random.default_rng(s)
        for draw in range(2):
            sg = w.sample_start_goal(rng, R)
            draws += 1
            (x, y, _), (gx, gy) = sg.start_pose, sg.goal
            straight = math.hypot(gx - x, gy - y)
            assert 0.5 <= straight <= 6.0 + 1e-9
            assert math.isfinite(sg.path_length_m) and sg.path_length_m >= straight - 0.05
            assert w.clearance_m(x, y) >= R + 0.1 - 1e-9 and w.clearance_m(gx, gy) >= R
            if draw == 0:  # the path length is the search's own, found again from scratch
                assert shortest_path_m(w, (x, y), (gx, gy), R) == pytest.approx(sg.path_length_m)
            behind += sg.path_length_m >= 1.2 * straight
    if name in ("rooms", "corridor", "maze"):
        assert behind >= draws // 4  # often behind a wall


def test_crowd_has_2_to_6_movers_at_walking_speeds_clear_of_doorways():
    counts = set()
    for s in SEEDS:
        w = FAMILIES["crowd"](s)
        counts.add(len(w.movers))
        for m in w.movers:
            assert 0.3 <= m.speed <= 1.2 and 0.2 <= m.radius <= 0.3
            pts = np.array(list(m.path) + ([m.path[0]] if m.loop else []))
            for _, (dx, dy) in _gaps(w):  # the doorway never on a mover's way
                for a, b in zip(pts[:-1], pts[1:], strict=True):
                    u = np.clip(np.dot([dx, dy] - a, b - a) / max(np.dot(b - a, b - a), 1e-12), 0.0, 1.0)
                    assert math.dist((dx, dy), a + u * (b - a)) >= m.radius + 0.6 - 1e-9, (w.name, m)
    assert counts <= set(range(2, 7)) and len(counts) >= 3


def test_crowd_worlds_start_clear_of_every_movers_path():
    for s in SEARCH_SEEDS:
        w = FAMILIES["crowd"](s)
        x, y, _ = w.sample_start_goal(np.random.default_rng(s), R).start_pose
        t = np.linspace(0.0, 120.0, 2401)
        for m in w.movers:
            p = m.position(t)
            assert np.min(np.hypot(p[:, 0] - x, p[:, 1] - y)) >= R + m.radius + 0.3 - 1e-9


def test_the_env_takes_a_family_like_random():
    """'maze' draws a fresh maze every episode, 'maze:3' keeps one; starts and goals are reachable."""
    from training.env import LidarNavEnv
    from training.presets import PaperPreset

    fresh = LidarNavEnv("maze", PaperPreset(), one_goal=True)
    names = {fresh.reset(seed=s)[1]["world"] for s in range(3)}
    assert len(names) == 3 and all(n.startswith("maze:") for n in names)
    fixed = LidarNavEnv("maze:3", PaperPreset(), one_goal=True)
    for s in range(2):
        _, info = fixed.reset(seed=s)
        assert info["world"] == "maze:3"
        start, goal = fixed.start_pose, tuple(info["goal"])
        assert info["shortest_path_m"] == pytest.approx(shortest_path_m(fixed.world, start[:2], goal, R))
    assert fresh.reset(seed=1)[1]["world"] == LidarNavEnv("maze", PaperPreset()).reset(seed=1)[1]["world"]
