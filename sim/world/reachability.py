"""Grid path search over a world's static geometry: which points a robot of some radius can reach, and how
far it has to drive (the evaluation's "path ratio" = driven length / this shortest path).

The occupancy grid: cells of `res_m`; a cell is free where its centre's clearance from every static
surface (room walls, cylinders, boxes, walls; movers are ignored) is at least the robot's radius plus half a
cell, so a move between two adjacent free cells keeps the robot clear of the geometry to within a few
millimetres. The search is a wavefront over 16 moves (the 8 neighbours and the 8 knight's moves, each
allowed only where the cells it passes are free), relaxed with whole-grid numpy operations until nothing
changes: the distance to every reachable cell at once. 16 moves keep a straight path's length within ~3 %
of its Euclidean length (8 moves: up to 8 %).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from sim.world.world import World, WorldError

__all__ = ["Grid", "StartGoal", "distance_field", "occupancy", "sample_start_goal", "shortest_path_m",
           "static_clearance"]

DEFAULT_RES_M = 0.05


@dataclass(frozen=True)
class Grid:
    """free[i, j]: the cell at x = x0 + j * res, y = y0 + i * res can hold the robot's centre."""

    free: np.ndarray
    x0: float
    y0: float
    res_m: float

    def cell(self, x: float, y: float) -> tuple[int, int]:
        i = int(round((y - self.y0) / self.res_m))
        j = int(round((x - self.x0) / self.res_m))
        return min(max(i, 0), self.free.shape[0] - 1), min(max(j, 0), self.free.shape[1] - 1)

    def centre(self, i: int, j: int) -> tuple[float, float]:
        return self.x0 + j * self.res_m, self.y0 + i * self.res_m


@dataclass(frozen=True)
class StartGoal:
    start_pose: tuple[float, float, float]
    goal: tuple[float, float]
    path_length_m: float
    """Shortest path from start to goal at the robot's radius (grid search)."""


def static_clearance(world: World, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """`World.clearance_m` vectorised over points (any shape): distance to the nearest static surface."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    d = np.minimum(world.width_m / 2 - np.abs(x), world.height_m / 2 - np.abs(y))
    for c in world.cylinders:
        d = np.minimum(d, np.hypot(x - c.x, y - c.y) - c.radius)
    for b in world.solid_boxes:
        cs, sn = math.cos(-b.yaw), math.sin(-b.yaw)
        lx = cs * (x - b.x) - sn * (y - b.y)
        ly = sn * (x - b.x) + cs * (y - b.y)
        qx, qy = np.abs(lx) - b.width / 2, np.abs(ly) - b.height / 2
        sd = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0)) + np.minimum(np.maximum(qx, qy), 0.0)
        d = np.minimum(d, sd)
    return d


@functools.lru_cache(maxsize=16)
def occupancy(world: World, robot_radius_m: float, res_m: float = DEFAULT_RES_M) -> Grid:
    """The free cells for a robot of this radius (static geometry only; read-only, kept for the last 16
    worlds: an episode's start, goal and next goals share one)."""
    nx = int(math.floor(world.width_m / res_m)) + 1
    ny = int(math.floor(world.height_m / res_m)) + 1
    x0 = -(nx - 1) * res_m / 2
    y0 = -(ny - 1) * res_m / 2
    xs = x0 + np.arange(nx) * res_m
    ys = y0 + np.arange(ny) * res_m
    gx, gy = np.meshgrid(xs, ys)
    free = static_clearance(world, gx, gy) >= robot_radius_m + res_m / 2
    free.setflags(write=False)
    return Grid(free, x0, y0, res_m)


_MOVES: list[tuple[int, int, float, tuple[tuple[int, int], ...]]] = []
"""(di, dj, cost in cells, cells passed on the way, relative to the source) for the 16 moves."""
for _di, _dj in ((0, 1), (1, 0), (0, -1), (-1, 0)):
    _MOVES.append((_di, _dj, 1.0, ()))
for _di, _dj in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
    _MOVES.append((_di, _dj, math.sqrt(2.0), ((_di, 0), (0, _dj))))
for _di, _dj in ((1, 2), (2, 1), (-1, 2), (-2, 1), (1, -2), (2, -1), (-1, -2), (-2, -1)):
    _si, _sj = int(math.copysign(1, _di)), int(math.copysign(1, _dj))
    _via = ((0, _sj), (_si, _sj), (_si, 0)) if abs(_dj) == 2 else ((_si, 0), (_si, _sj), (0, _sj))
    _MOVES.append((_di, _dj, math.sqrt(5.0), _via))


def _sl(d: int, n: int) -> slice:
    return slice(max(d, 0), n + min(d, 0))


def _move_costs(free: np.ndarray) -> list[tuple[slice, slice, slice, slice, np.ndarray]]:
    """Per move: the target and source slices and the move's cost (cells) where it is allowed, inf elsewhere."""
    ny, nx = free.shape
    out = []
    for di, dj, cost, via in _MOVES:
        ti, tj, si, sj = _sl(di, ny), _sl(dj, nx), _sl(-di, ny), _sl(-dj, nx)
        ok = free[ti, tj] & free[si, sj]
        for vi, vj in via:  # the cell source + (vi, vj), for each target cell of the slice
            ok = ok & free[ti.start - di + vi:ti.stop - di + vi, tj.start - dj + vj:tj.stop - dj + vj]
        out.append((ti, tj, si, sj, np.where(ok, np.float32(cost), np.float32(np.inf))))
    return out


def distance_field(grid: Grid, x: float, y: float) -> np.ndarray:
    """Shortest path length (m) from (x, y) to every cell; inf where unreachable (also from a point whose
    own cell is not free)."""
    free = grid.free
    d = np.full(free.shape, np.inf, dtype=np.float32)
    i, j = grid.cell(x, y)
    if not free[i, j]:
        return d.astype(np.float64)
    d[i, j] = 0.0
    moves = _move_costs(free)
    reached = 1
    while True:
        for ti, tj, si, sj, cost in moves:  # in place: what one move finds, the next one extends
            np.minimum(d[ti, tj], d[si, sj] + cost, out=d[ti, tj])
        now = int(np.count_nonzero(np.isfinite(d)))
        if now == reached:
            break
        reached = now
    # the frontier is complete; shorter paths to cells already reached settle in a few more rounds
    while True:
        before = d.copy()
        for ti, tj, si, sj, cost in moves:
            np.minimum(d[ti, tj], d[si, sj] + cost, out=d[ti, tj])
        if np.array_equal(before, d):
            return d.astype(np.float64) * grid.res_m


def shortest_path_m(world: World, start_xy: tuple[float, float], goal_xy: tuple[float, float],
                    robot_radius_m: float, res_m: float = DEFAULT_RES_M) -> float:
    """Shortest path length at the robot's radius (inf: unreachable)."""
    grid = occupancy(world, robot_radius_m, res_m)
    return float(distance_field(grid, *start_xy)[grid.cell(*goal_xy)])


def _near_mover_path(world: World, x: np.ndarray, y: np.ndarray, margin_m: float) -> np.ndarray:
    """Points within margin_m of a mover's swept path (its radius included)."""
    near = np.zeros(np.shape(x), dtype=bool)
    for m in world.movers:
        pts = list(m.path) + ([m.path[0]] if m.loop else [])
        for (ax, ay), (bx, by) in zip(pts[:-1], pts[1:], strict=True):
            vx, vy = bx - ax, by - ay
            L2 = vx * vx + vy * vy
            t = np.clip(((x - ax) * vx + (y - ay) * vy) / L2, 0.0, 1.0) if L2 > 0 else np.zeros(np.shape(x))
            near |= np.hypot(x - (ax + t * vx), y - (ay + t * vy)) < m.radius + margin_m
    return near


def sample_start_goal(world: World, rng: np.random.Generator, robot_radius_m: float,
                      max_goal_distance_m: float = 6.0, min_goal_distance_m: float = 0.5,
                      *, start_clearance_m: float | None = None, behind_walls_share: float = 0.5,
                      res_m: float = DEFAULT_RES_M) -> StartGoal:
    """A start pose (clearance >= start_clearance_m, default radius + 0.1 m, clear of every mover's path by
    0.3 m) and a goal reachable
    from it at the robot's radius, min..max_goal_distance_m away in a straight line; with probability
    behind_walls_share the goal is one whose shortest path is >= 1.2 x the straight line (behind a wall or
    round furniture) where the world has any."""
    grid = occupancy(world, robot_radius_m, res_m)
    ny, nx = grid.free.shape
    ii, jj = np.mgrid[0:ny, 0:nx]
    cx, cy = grid.x0 + jj * res_m, grid.y0 + ii * res_m
    clear = static_clearance(world, cx, cy)
    start_min = robot_radius_m + 0.1 if start_clearance_m is None else start_clearance_m
    start_ok = (clear >= start_min) & ~_near_mover_path(world, cx, cy, robot_radius_m + 0.3)
    goal_ok = grid.free & (clear >= robot_radius_m + 0.05)
    starts = np.flatnonzero(start_ok)
    if starts.size == 0:
        raise WorldError(f"world {world.name!r}: no free start for a robot of radius {robot_radius_m} m")
    for _ in range(50):
        k = int(starts[rng.integers(starts.size)])
        sx, sy = float(cx.flat[k]), float(cy.flat[k])
        field = distance_field(grid, sx, sy)
        straight = np.hypot(cx - sx, cy - sy)
        cand = goal_ok & np.isfinite(field) & (straight >= min_goal_distance_m) & (straight <= max_goal_distance_m)
        if not cand.any():
            continue
        behind = cand & (field >= 1.2 * straight)
        pick = behind if behind.any() and rng.random() < behind_walls_share else cand
        g = np.flatnonzero(pick)
        kg = int(g[rng.integers(g.size)])
        return StartGoal((sx, sy, float(rng.uniform(-math.pi, math.pi))),
                         (float(cx.flat[kg]), float(cy.flat[kg])), float(field.flat[kg]))
    raise WorldError(f"world {world.name!r}: no reachable goal {min_goal_distance_m}-{max_goal_distance_m} m "
                     f"from 50 starts")


def sample_goal(world: World, rng: np.random.Generator, start_xy: tuple[float, float], robot_radius_m: float,
                max_goal_distance_m: float = 6.0, min_goal_distance_m: float = 0.5,
                res_m: float = DEFAULT_RES_M) -> tuple[tuple[float, float], float]:
    """A goal reachable from start_xy (e.g. the next goal where the robot stands): (goal, path length);
    the farthest reachable one within max where none lies min..max away; WorldError where none at all."""
    grid = occupancy(world, robot_radius_m, res_m)
    ny, nx = grid.free.shape
    ii, jj = np.mgrid[0:ny, 0:nx]
    cx, cy = grid.x0 + jj * res_m, grid.y0 + ii * res_m
    field = distance_field(grid, *start_xy)
    ok = grid.free & np.isfinite(field) & (static_clearance(world, cx, cy) >= robot_radius_m + 0.05)
    straight = np.hypot(cx - start_xy[0], cy - start_xy[1])
    cand = ok & (straight >= min_goal_distance_m) & (straight <= max_goal_distance_m)
    if not cand.any():
        cand = ok & (straight <= max_goal_distance_m)
        if not cand.any():
            raise WorldError(f"world {world.name!r}: no goal reachable from ({start_xy[0]:.2f}, {start_xy[1]:.2f})")
        k = int(np.argmax(np.where(cand, straight, -1.0)))
    else:
        g = np.flatnonzero(cand)
        k = int(g[rng.integers(g.size)])
    return (float(cx.flat[k]), float(cy.flat[k])), float(field.flat[k])
