"""Procedural indoor world families, each `NAME:SEED` (docs/worlds.md): rooms, corridor, clutter, maze, crowd.

Every generator is a pure function of its seed (numpy's default_rng). Sizes are for the Kobuki body
(radius 0.177 m, runtime/body.py): the passage widths each family promises are measured in
tests/sim/test_world_families.py with the grid path search (sim/world/reachability.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from runtime.body import KOBUKI
from sim.world.movers import Mover
from sim.world.world import Box, Cylinder, Wall, World

__all__ = ["FAMILIES", "clutter_world", "corridor_world", "crowd_world", "maze_world", "rooms_world"]

ROBOT_RADIUS_M = KOBUKI.radius_m
ROBOT_WIDTH_M = 2 * ROBOT_RADIUS_M
WALL_T_M = 0.1
DOOR_M = (0.75, 1.0)
"""rooms: a doorway's clear width (between the two wall ends)."""
CORRIDOR_M = (1.0, 2.0)
OFFICE_DOOR_M = (0.8, 0.95)
"""corridor: an office's door (narrower than any corridor, 1.0-2.0 m, so the two never read alike)."""
CLUTTER_GAP_M = ROBOT_WIDTH_M + 0.15
"""clutter: the narrowest gap between two obstacles, or an obstacle and a wall it does not touch."""
MAZE_PASSAGE_M = (0.7, 1.0)
MOVER_SPEED_M_S = (0.3, 1.2)
MOVER_COUNT = (2, 6)


@dataclass
class _Door:
    horizontal: bool
    """The wall runs along x (the door is crossed along y)."""
    at: float
    """The wall line's y (horizontal) or x."""
    lo: float
    hi: float

    @property
    def centre(self) -> tuple[float, float]:
        m = (self.lo + self.hi) / 2
        return (m, self.at) if self.horizontal else (self.at, m)


@dataclass
class _Layout:
    width_m: float
    height_m: float
    walls: list[Wall]
    boxes: list[Box]
    regions: list[tuple[float, float, float, float]]
    """Open areas x0, y0, x1, y1 (rooms, offices, corridor strips), inside the walls' faces."""
    doors: list[_Door]


def _line_walls(horizontal: bool, at: float, lo: float, hi: float, gaps: list[tuple[float, float]],
                t: float) -> list[Wall]:
    """Wall pieces along a line from lo to hi, leaving the gaps (lo, hi) open."""
    pieces, start = [], lo
    for g0, g1 in sorted(gaps):
        if g0 - start > 1e-6:
            pieces.append((start, g0))
        start = g1
    if hi - start > 1e-6:
        pieces.append((start, hi))
    return [Wall(a, at, b, at, t) if horizontal else Wall(at, a, at, b, t) for a, b in pieces]


# --- rooms: binary space partition, one doorway in every dividing wall --------------------------------

def _rooms_layout(rng: np.random.Generator, n_rooms: int, width_m: float, height_m: float) -> _Layout:
    hw, hh, t = width_m / 2, height_m / 2, WALL_T_M
    regions = [(-hw, -hh, hw, hh)]
    doors: list[_Door] = []
    walls: list[Wall] = []
    min_side = 1.8
    for _ in range(n_rooms - 1):
        order = sorted(range(len(regions)), key=lambda k: -(regions[k][2] - regions[k][0]) *
                       (regions[k][3] - regions[k][1]))
        for k in order:
            x0, y0, x1, y1 = regions[k]
            vertical = (x1 - x0) >= (y1 - y0)  # split the long side with a wall across it
            lo, hi = (x0, x1) if vertical else (y0, y1)
            if hi - lo < 2 * min_side + t:
                continue
            for _try in range(20):
                c = float(rng.uniform(lo + min_side + t / 2, hi - min_side - t / 2))
                # the new wall's ends must not land in an existing doorway
                ends = (y0, y1) if vertical else (x0, x1)
                if all(not (d.horizontal == vertical and d.lo - 0.3 < c < d.hi + 0.3
                            and min(abs(d.at - e) for e in ends) < t)
                       for d in doors):
                    break
            else:
                continue
            a0, a1 = (y0, y1) if vertical else (x0, x1)
            dw = float(rng.uniform(*DOOR_M))
            d0 = float(rng.uniform(a0 + 0.3, a1 - 0.3 - dw))
            doors.append(_Door(not vertical, c, d0, d0 + dw))
            e0 = a0 if abs(abs(a0) - (hh if vertical else hw)) < 1e-6 else a0 - t / 2
            e1 = a1 if abs(abs(a1) - (hh if vertical else hw)) < 1e-6 else a1 + t / 2
            walls += _line_walls(not vertical, c, e0, e1, [(d0, d0 + dw)], t)
            if vertical:
                regions[k:k + 1] = [(x0, y0, c - t / 2, y1), (c + t / 2, y0, x1, y1)]
            else:
                regions[k:k + 1] = [(x0, y0, x1, c - t / 2), (x0, c + t / 2, x1, y1)]
            break
    return _Layout(width_m, height_m, walls, [], regions, doors)


def _rect_gap(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> float:
    dx = max(b[0] - a[2], a[0] - b[2], 0.0)
    dy = max(b[1] - a[3], a[1] - b[3], 0.0)
    return math.hypot(dx, dy)


def _furnish(rng: np.random.Generator, lay: _Layout, per_region: tuple[int, int]) -> None:
    """Furniture against the walls: axis-aligned boxes flush with a region's side, their long side along it,
    kept out of every doorway's approach (1 m deep, 0.3 m beyond its ends) and >= 0.6 m from each other."""
    placed: list[tuple[float, float, float, float]] = []
    keep_out = []
    for d in lay.doors:
        if d.horizontal:
            keep_out.append((d.lo - 0.3, d.at - 1.0, d.hi + 0.3, d.at + 1.0))
        else:
            keep_out.append((d.at - 1.0, d.lo - 0.3, d.at + 1.0, d.hi + 0.3))
    for x0, y0, x1, y1 in lay.regions:
        n = int(rng.integers(per_region[0], per_region[1] + 1))
        for _ in range(n * 15):
            if n == 0:
                break
            side = int(rng.integers(4))
            along = (x1 - x0) if side in (0, 2) else (y1 - y0)
            depth = float(rng.uniform(0.35, min(0.6, 0.22 * min(x1 - x0, y1 - y0))))
            length = float(rng.uniform(0.6, min(1.6, along - 0.4)))
            pos = float(rng.uniform(0.0, along - length))
            if side == 0:
                r = (x0 + pos, y0, x0 + pos + length, y0 + depth)
            elif side == 2:
                r = (x0 + pos, y1 - depth, x0 + pos + length, y1)
            elif side == 1:
                r = (x1 - depth, y0 + pos, x1, y0 + pos + length)
            else:
                r = (x0, y0 + pos, x0 + depth, y0 + pos + length)
            if any(_rect_gap(r, k) <= 0.0 for k in keep_out) or any(_rect_gap(r, p) < 0.6 for p in placed):
                continue
            # touching a perpendicular side, or a robot's passage from it
            ends = (r[0] - x0, x1 - r[2]) if side in (0, 2) else (r[1] - y0, y1 - r[3])
            if any(1e-9 < e < CLUTTER_GAP_M for e in ends):
                continue
            placed.append(r)
            n -= 1
    lay.boxes += [Box((a + c) / 2, (b + d) / 2, c - a, d - b) for a, b, c, d in placed]


def _world(lay: _Layout, name: str, cylinders: tuple[Cylinder, ...] = (), movers: tuple[Mover, ...] = ()) -> World:
    return World(lay.width_m, lay.height_m, cylinders, tuple(lay.boxes), name=name, walls=tuple(lay.walls),
                 movers=movers)


def rooms_world(seed: int) -> World:
    """A home: 2-5 rooms (each >= 1.8 m a side) divided by 0.1 m walls, one doorway 0.75-1.0 m wide in each
    dividing wall (every room reachable), 0-3 pieces of furniture against each room's walls."""
    rng = np.random.default_rng([seed, 1])
    n = int(rng.integers(2, 6))
    lay = _rooms_layout(rng, n, float(rng.uniform(5.0, 6.0 + n)), float(rng.uniform(4.0, 5.0 + 0.5 * n)))
    _furnish(rng, lay, (0, 3))
    return _world(lay, f"rooms:{seed}")


# --- corridor: an office floor --------------------------------------------------------------------------

def corridor_world(seed: int) -> World:
    """An office: a corridor along the floor and 1-2 corridors off it (up, down or both: T and + junctions,
    an L corner where the main corridor ends at one), each 1.0-2.0 m wide between the walls' faces; the
    offices between them walled off, each wall towards a corridor with a door 0.8-0.95 m wide (a side
    opening), every office reachable; a large office (one rectangle >= 3.6 m along) most often divided in two, a door of
    the same width between them."""
    rng = np.random.default_rng([seed, 2])
    t = WALL_T_M
    width, height = float(rng.uniform(8.0, 12.0)), float(rng.uniform(6.0, 9.0))
    hw, hh = width / 2, height / 2
    w_main = float(rng.uniform(*CORRIDOR_M))
    yc = float(rng.uniform(-hh + 1.8 + w_main / 2, hh - 1.8 - w_main / 2))
    n_branch = int(rng.integers(1, 3))
    xs = np.sort(rng.uniform(-hw + 2.5, hw - 2.5, n_branch))
    if n_branch == 2 and xs[1] - xs[0] < 4.0:
        xs = xs[:1]
    branches = []
    for x in xs:
        wb = float(rng.uniform(*CORRIDOR_M))
        branches.append((float(x) - wb / 2, float(x) + wb / 2, int(rng.integers(3))))  # 0 up, 1 down, 2 both
    main_x1 = branches[-1][1] if rng.random() < 0.5 else hw  # the main corridor ends at a corner or the wall
    # corridor cells on the grid the strips' edges cut
    cx = sorted({-hw, hw, *(b[0] for b in branches), *(b[1] for b in branches), main_x1})
    cy = sorted({-hh, hh, yc - w_main / 2, yc + w_main / 2})

    def corridor(i: int, j: int) -> bool:
        mx, my = (cx[i] + cx[i + 1]) / 2, (cy[j] + cy[j + 1]) / 2
        if abs(my - yc) < w_main / 2 and mx < main_x1:
            return True
        for b0, b1, d in branches:
            if b0 < mx < b1 and (abs(my - yc) < w_main / 2 or (my > yc and d in (0, 2)) or (my < yc and d in (1, 2))):
                return True
        return False

    nx, ny = len(cx) - 1, len(cy) - 1
    is_c = [[corridor(i, j) for j in range(ny)] for i in range(nx)]
    # offices: connected non-corridor cells
    label = [[-1] * ny for _ in range(nx)]
    n_off = 0
    for i in range(nx):
        for j in range(ny):
            if is_c[i][j] or label[i][j] >= 0:
                continue
            stack = [(i, j)]
            label[i][j] = n_off
            while stack:
                a, b = stack.pop()
                for da, db in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                    p, q = a + da, b + db
                    if 0 <= p < nx and 0 <= q < ny and not is_c[p][q] and label[p][q] < 0:
                        label[p][q] = n_off
                        stack.append((p, q))
            n_off += 1
    # corridor/office edges: (horizontal, at, lo, hi, office, side of the office: +1 above/right of line)
    edges = []
    for i in range(nx):
        for j in range(ny):
            if not is_c[i][j]:
                continue
            for dj in (-1, 1):
                q = j + dj
                if 0 <= q < ny and not is_c[i][q]:
                    at = cy[j] if dj < 0 else cy[j + 1]
                    edges.append((True, at, cx[i], cx[i + 1], label[i][q], dj))
            for di in (-1, 1):
                p = i + di
                if 0 <= p < nx and not is_c[p][j]:
                    at = cx[i] if di < 0 else cx[i + 1]
                    edges.append((False, at, cy[j], cy[j + 1], label[p][j], di))
    walls: list[Wall] = []
    doors: list[_Door] = []
    has_door = set()
    for m in rng.permutation(len(edges)):
        hor, at, lo, hi, office, side = edges[int(m)]
        line = at + side * t / 2  # inside the office, so the corridor keeps its width; [lo, hi] closes corners
        gaps = []
        if hi - lo >= 1.6 and (office not in has_door or rng.random() < 0.35):
            dw = float(rng.uniform(*OFFICE_DOOR_M))
            d0 = float(rng.uniform(lo + 0.3, hi - 0.3 - dw))
            gaps.append((d0, d0 + dw))
            doors.append(_Door(hor, line, d0, d0 + dw))
            has_door.add(office)
        walls += _line_walls(hor, line, lo, hi, gaps, t)
    missing = set(range(n_off)) - has_door
    if missing:
        raise RuntimeError(f"corridor:{seed}: offices {sorted(missing)} without a door")  # never: tested
    # a large office of one cell (>= 3.6 m along) divided in two, a door between them
    cells_of = [sum(label[i][j] == k for i in range(nx) for j in range(ny)) for k in range(n_off)]
    for i in range(nx):
        for j in range(ny):
            if is_c[i][j] or cells_of[label[i][j]] != 1:
                continue
            x0, x1, y0, y1 = cx[i], cx[i + 1], cy[j], cy[j + 1]
            vertical = x1 - x0 >= y1 - y0  # a wall across the long side
            lo, hi = (x0, x1) if vertical else (y0, y1)
            a0, a1 = (y0, y1) if vertical else (x0, x1)
            if hi - lo < 3.6 or a1 - a0 < 1.6 or rng.random() < 0.3:
                continue
            for _try in range(10):
                c = float(rng.uniform(lo + 1.5, hi - 1.5))
                if all(not (d.horizontal == vertical and d.lo - 0.3 < c < d.hi + 0.3
                            and min(abs(d.at - a0), abs(d.at - a1)) <= t) for d in doors):
                    break
            else:
                continue
            dw = float(rng.uniform(*OFFICE_DOOR_M))
            d0 = float(rng.uniform(a0 + 0.3, a1 - 0.3 - dw))
            doors.append(_Door(not vertical, c, d0, d0 + dw))
            walls += _line_walls(not vertical, c, a0, a1, [(d0, d0 + dw)], t)
    regions = [(cx[i], cy[j], cx[i + 1], cy[j + 1]) for i in range(nx) for j in range(ny)]
    lay = _Layout(width, height, walls, [], regions, doors)
    world = _world(lay, f"corridor:{seed}")
    return world


# --- clutter: dense furniture ---------------------------------------------------------------------------

def clutter_world(seed: int) -> World:
    """Dense furniture in a room 4-7 m a side: 10-18 boxes and cylinders, any two >= robot width + 0.15 m
    apart (their bounding circles), each either against a room wall or that far from it."""
    rng = np.random.default_rng([seed, 3])
    w, h = float(rng.uniform(4.0, 7.0)), float(rng.uniform(4.0, 7.0))
    hw, hh = w / 2, h / 2
    n = int(rng.integers(10, 19))
    gap = CLUTTER_GAP_M + 0.01
    cylinders: list[Cylinder] = []
    boxes: list[Box] = []
    placed: list[tuple[float, float, float]] = []
    for _ in range(600):
        if len(placed) == n:
            break
        kind = rng.random()
        if kind < 0.3:
            r = float(rng.uniform(0.1, 0.3))
            x = float(rng.uniform(-hw + r + gap, hw - r - gap))
            y = float(rng.uniform(-hh + r + gap, hh - r - gap))
            shape, bound = Cylinder(x, y, r), r
        else:
            bw, bh = float(rng.uniform(0.3, 1.0)), float(rng.uniform(0.3, 0.7))
            bound = math.hypot(bw, bh) / 2
            if kind < 0.65:  # against a wall, flush
                side = int(rng.integers(4))
                if side in (0, 2):
                    x = float(rng.uniform(-hw + bw / 2, hw - bw / 2))
                    y = (-hh + bh / 2) if side == 0 else (hh - bh / 2)
                else:
                    bw, bh = bh, bw
                    x = (-hw + bw / 2) if side == 3 else (hw - bw / 2)
                    y = float(rng.uniform(-hh + bh / 2, hh - bh / 2))
                # the ends touch a corner or leave a passage
                if any(1e-9 < e < gap for e in (x - bw / 2 + hw, hw - x - bw / 2, y - bh / 2 + hh, hh - y - bh / 2)):
                    continue
                shape = Box(x, y, bw, bh, 0.0)
            else:
                x = float(rng.uniform(-hw + bound + gap, hw - bound - gap))
                y = float(rng.uniform(-hh + bound + gap, hh - bound - gap))
                shape = Box(x, y, bw, bh, float(rng.uniform(-math.pi, math.pi)))
        if any(math.hypot(x - px, y - py) < bound + pb + gap for px, py, pb in placed):
            continue
        placed.append((x, y, bound))
        (cylinders if isinstance(shape, Cylinder) else boxes).append(shape)
    return World(w, h, tuple(cylinders), tuple(boxes), name=f"clutter:{seed}")


# --- maze: a perfect maze of thin walls -----------------------------------------------------------------

def maze_world(seed: int) -> World:
    """A maze of thin walls (0.05-0.1 m) on a grid of 5-8 x 5-7 cells, passages 0.7-1.0 m between wall faces:
    a perfect maze (one path between any two cells), so every interior wall is attached, through others,
    to the room's walls."""
    rng = np.random.default_rng([seed, 4])
    t = float(rng.uniform(0.05, 0.1))
    passage = float(rng.uniform(MAZE_PASSAGE_M[0] + 0.01, MAZE_PASSAGE_M[1] - 0.01))
    cell = passage + t
    cols, rows = int(rng.integers(5, 9)), int(rng.integers(5, 8))
    w, h = cols * cell, rows * cell
    # walls between cells: east[c][r] (between (c, r) and (c+1, r)), north[c][r] (between (c, r) and (c, r+1))
    east = np.ones((cols - 1, rows), dtype=bool)
    north = np.ones((cols, rows - 1), dtype=bool)
    seen = np.zeros((cols, rows), dtype=bool)
    stack = [(int(rng.integers(cols)), int(rng.integers(rows)))]
    seen[stack[0]] = True
    while stack:
        c, r = stack[-1]
        nbrs = [(c + dc, r + dr) for dc, dr in ((1, 0), (-1, 0), (0, 1), (0, -1))
                if 0 <= c + dc < cols and 0 <= r + dr < rows and not seen[c + dc, r + dr]]
        if not nbrs:
            stack.pop()
            continue
        nc, nr = nbrs[int(rng.integers(len(nbrs)))]
        if nc != c:
            east[min(c, nc), r] = False
        else:
            north[c, min(r, nr)] = False
        seen[nc, nr] = True
        stack.append((nc, nr))
    x0, y0 = -w / 2, -h / 2
    # the room's walls (no thickness) t/2 inside the outer cells' edges: the outer passages are as wide as
    # the inner ones (cell - t)
    hw, hh = (w - t) / 2, (h - t) / 2
    walls: list[Wall] = []

    def runs(mask: np.ndarray) -> list[tuple[int, int]]:
        out, start = [], None
        for k, v in enumerate([*mask.tolist(), False]):
            if v and start is None:
                start = k
            elif not v and start is not None:
                out.append((start, k))
                start = None
        return out

    for c in range(cols - 1):  # vertical walls at x = x0 + (c + 1) * cell, over rows
        for a, b in runs(east[c]):
            ya = y0 + a * cell - t / 2 if a > 0 else -hh  # through the junction, or to the room's wall
            yb = y0 + b * cell + t / 2 if b < rows else hh
            walls.append(Wall(x0 + (c + 1) * cell, ya, x0 + (c + 1) * cell, yb, t))
    for r in range(rows - 1):
        for a, b in runs(north[:, r]):
            xa = x0 + a * cell - t / 2 if a > 0 else -hw
            xb = x0 + b * cell + t / 2 if b < cols else hw
            walls.append(Wall(xa, y0 + (r + 1) * cell, xb, y0 + (r + 1) * cell, t))
    return World(w - t, h - t, walls=tuple(walls), name=f"maze:{seed}")


# --- crowd: movers ----------------------------------------------------------------------------------------

def _segment_clear(world: World, a: tuple[float, float], b: tuple[float, float], clearance_m: float) -> bool:
    n = max(int(math.hypot(b[0] - a[0], b[1] - a[1]) / 0.05), 1) + 1
    return all(world.clearance_m(a[0] + (b[0] - a[0]) * k / (n - 1), a[1] + (b[1] - a[1]) * k / (n - 1))
               >= clearance_m for k in range(n))


def crowd_world(seed: int) -> World:
    """An arena (5-8 x 4-7 m, up to 3 pieces of furniture) or a home of 2-4 rooms, with 2-6 movers (radius
    0.2-0.3 m, 0.3-1.2 m/s) walking back and forth or round a loop on paths inside one open area, clear of
    the static geometry by 0.05 m and of every doorway by 0.6 m (no mover blocks a doorway)."""
    rng = np.random.default_rng([seed, 5])
    if rng.random() < 0.5:
        lay = _Layout(float(rng.uniform(5.0, 8.0)), float(rng.uniform(4.0, 7.0)), [], [], [], [])
        lay.regions = [(-lay.width_m / 2, -lay.height_m / 2, lay.width_m / 2, lay.height_m / 2)]
        _furnish(rng, lay, (0, 3))
    else:
        n = int(rng.integers(2, 5))
        lay = _rooms_layout(rng, n, float(rng.uniform(6.0, 6.0 + n)), float(rng.uniform(5.0, 5.0 + 0.5 * n)))
        _furnish(rng, lay, (0, 1))
    static = _world(lay, "static")
    door_centres = [d.centre for d in lay.doors]
    movers: list[Mover] = []
    n_movers = int(rng.integers(MOVER_COUNT[0], MOVER_COUNT[1] + 1))
    for _ in range(n_movers * 40):
        if len(movers) == n_movers:
            break
        radius = float(rng.uniform(0.2, 0.3))
        x0, y0, x1, y1 = lay.regions[int(rng.integers(len(lay.regions)))]
        if min(x1 - x0, y1 - y0) < 2 * radius + 0.4:
            continue
        k = int(rng.integers(2, 5))
        pts = [(float(rng.uniform(x0 + radius + 0.1, x1 - radius - 0.1)),
                float(rng.uniform(y0 + radius + 0.1, y1 - radius - 0.1))) for _ in range(k)]
        loop = k >= 3 and rng.random() < 0.5
        legs = list(zip(pts, pts[1:] + ([pts[0]] if loop else []), strict=False))
        if sum(math.dist(a, b) for a, b in legs) < 1.0:
            continue
        if not all(_segment_clear(static, a, b, radius + 0.05) for a, b in legs):
            continue
        if any(_point_segment_m(dc, a, b) < radius + 0.6 for dc in door_centres for a, b in legs):
            continue
        movers.append(Mover(radius, float(rng.uniform(*MOVER_SPEED_M_S)), tuple(pts), loop=loop,
                            start_s=float(rng.uniform(0.0, 30.0))))
    return _world(lay, f"crowd:{seed}", movers=tuple(movers))


def _point_segment_m(p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
    vx, vy = b[0] - a[0], b[1] - a[1]
    L2 = vx * vx + vy * vy
    u = 0.0 if L2 == 0 else min(max(((p[0] - a[0]) * vx + (p[1] - a[1]) * vy) / L2, 0.0), 1.0)
    return math.hypot(p[0] - a[0] - u * vx, p[1] - a[1] - u * vy)


FAMILIES: dict[str, Callable[[int], World]] = {
    "rooms": rooms_world,
    "corridor": corridor_world,
    "clutter": clutter_world,
    "maze": maze_world,
    "crowd": crowd_world,
}


def _render(out_dir: str, seeds: list[int]) -> None:
    """docs/worlds/NAME.png: each family's worlds of these seeds, with one reachable start-goal pair each."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sim.world.draw import draw_world

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, make in FAMILIES.items():
        fig, axes = plt.subplots(1, len(seeds), figsize=(4.6 * len(seeds), 4.2), squeeze=False)
        for ax, seed in zip(axes[0], seeds, strict=True):
            world = make(seed)
            draw_world(ax, world)
            sg = world.sample_start_goal(np.random.default_rng(seed), ROBOT_RADIUS_M)
            ax.plot(*sg.start_pose[:2], "o", color="tab:blue")
            ax.plot(*sg.goal, "*", color="tab:green", ms=12)
            ax.set_title(f"{world.name}  ({world.width_m:.1f} x {world.height_m:.1f} m; "
                         f"path {sg.path_length_m:.1f} m)", fontsize=9)
        fig.tight_layout()
        fig.savefig(out / f"{name}.png", dpi=90)
        plt.close(fig)
        print(out / f"{name}.png")


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="Render each world family to PNG (docs/worlds/).")
    ap.add_argument("--out", default="docs/worlds")
    ap.add_argument("--seeds", default="1,2,3")
    a = ap.parse_args()
    _render(a.out, [int(s) for s in a.seeds.split(",")])
