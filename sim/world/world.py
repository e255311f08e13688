"""Worlds: a walled rectangular room with cylinders and boxes, loaded from TOML (docs/worlds.md).

World frame: origin at the room's centre, x east, y north, metres; yaw counter-clockwise radians.

    [room]
    width = 4.0
    height = 4.0

    [[cylinder]]
    x = 0.6
    y = 0.6
    radius = 0.15

    [[box]]
    x = -1.0
    y = 0.5
    width = 0.4     # along the box's own x axis
    height = 0.2    # along the box's own y axis
    yaw = 0.3       # radians, counter-clockwise

    [[wall]]        # a straight wall: a thin box from (x1, y1) to (x2, y2)
    x1 = -2.0
    y1 = 0.0
    x2 = 0.5
    y2 = 0.0
    thickness = 0.1 # optional, metres (default 0.1)

    [[mover]]       # a circle moving along a polyline on the simulation clock (sim/world/movers.py)
    radius = 0.25
    speed = 0.8     # m/s
    path = [[-1.0, -1.0], [1.0, -1.0]]
    loop = false    # optional: back and forth (default) or round the closed polygon
    start_s = 0.0   # optional phase, seconds
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from runtime.files import InputFileError, InputFileMissing, TomlError, parse_toml, read_bounded
from sim.world.movers import Mover

__all__ = [
    "Box",
    "Cylinder",
    "Mover",
    "Wall",
    "World",
    "WorldError",
    "load_world",
    "paper_world",
    "parse_world",
    "random_world",
]


MAX_WORLD_BYTES = 4 << 20
"""Largest world file read (the paper world is ~0.5 kB); a bigger file, a device or a FIFO is refused unread."""


class WorldError(ValueError):
    """A world file or spec is malformed; the message names the file, line and field."""


@dataclass(frozen=True)
class Cylinder:
    x: float
    y: float
    radius: float


@dataclass(frozen=True)
class Box:
    x: float
    y: float
    width: float
    height: float
    yaw: float = 0.0

    def corners(self) -> np.ndarray:
        """(4, 2) corners, counter-clockwise."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        hw, hh = self.width / 2, self.height / 2
        local = np.array([[-hw, -hh], [hw, -hh], [hw, hh], [-hw, hh]])
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + np.array([self.x, self.y])


DEFAULT_WALL_THICKNESS_M = 0.1


@dataclass(frozen=True)
class Wall:
    """A straight wall segment of some thickness: the thin box whose centre line runs from (x1, y1) to
    (x2, y2); the lidar and the robot see its two faces and its two end caps."""

    x1: float
    y1: float
    x2: float
    y2: float
    thickness: float = DEFAULT_WALL_THICKNESS_M

    @property
    def length_m(self) -> float:
        return math.hypot(self.x2 - self.x1, self.y2 - self.y1)

    def as_box(self) -> Box:
        return Box((self.x1 + self.x2) / 2, (self.y1 + self.y2) / 2, self.length_m, self.thickness,
                   math.atan2(self.y2 - self.y1, self.x2 - self.x1))


@dataclass(frozen=True)
class World:
    width_m: float
    height_m: float
    cylinders: tuple[Cylinder, ...] = ()
    boxes: tuple[Box, ...] = ()
    name: str = "world"
    walls: tuple[Wall, ...] = ()
    movers: tuple[Mover, ...] = ()
    """Moving circles; not part of `segments`/`circles` (static geometry): see `mover_centres`."""
    _segments: np.ndarray = field(init=False, repr=False, compare=False)
    _circles: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        hw, hh = self.width_m / 2, self.height_m / 2
        walls = [
            (-hw, -hh, hw, -hh),
            (hw, -hh, hw, hh),
            (hw, hh, -hw, hh),
            (-hw, hh, -hw, -hh),
        ]
        for b in self.solid_boxes:
            c = b.corners()
            for i in range(4):
                a, e = c[i], c[(i + 1) % 4]
                walls.append((a[0], a[1], e[0], e[1]))
        segs = np.array(walls, dtype=np.float64).reshape(-1, 4)
        circ = np.array([(c.x, c.y, c.radius) for c in self.cylinders], dtype=np.float64).reshape(-1, 3)
        segs.setflags(write=False)
        circ.setflags(write=False)
        object.__setattr__(self, "_segments", segs)
        object.__setattr__(self, "_circles", circ)

    @property
    def solid_boxes(self) -> tuple[Box, ...]:
        """The boxes and the walls (each wall as its thin box): every static polygon."""
        return self.boxes + tuple(w.as_box() for w in self.walls)

    @property
    def segments(self) -> np.ndarray:
        """(S, 4) wall and box-edge segments x0, y0, x1, y1 (read-only)."""
        return self._segments

    @property
    def circles(self) -> np.ndarray:
        """(C, 3) cylinders x, y, radius (read-only)."""
        return self._circles

    def clearance_m(self, x: float, y: float) -> float:
        """Distance from a point to the nearest static surface (negative inside an obstacle or outside the
        room); movers are not counted."""
        hw, hh = self.width_m / 2, self.height_m / 2
        d = min(hw - abs(x), hh - abs(y))
        for c in self.cylinders:
            d = min(d, math.hypot(x - c.x, y - c.y) - c.radius)
        for b in self.solid_boxes:
            cs, sn = math.cos(-b.yaw), math.sin(-b.yaw)
            lx = cs * (x - b.x) - sn * (y - b.y)
            ly = sn * (x - b.x) + cs * (y - b.y)
            qx, qy = abs(lx) - b.width / 2, abs(ly) - b.height / 2
            outside = math.hypot(max(qx, 0.0), max(qy, 0.0))
            inside = min(max(qx, qy), 0.0)
            d = min(d, outside + inside)
        return d

    def sample_free_point(self, rng: np.random.Generator, clearance_m: float, tries: int = 10_000) -> tuple:
        """A uniformly drawn point at least clearance_m from every surface."""
        hw, hh = self.width_m / 2, self.height_m / 2
        for _ in range(tries):
            x = float(rng.uniform(-hw, hw))
            y = float(rng.uniform(-hh, hh))
            if self.clearance_m(x, y) >= clearance_m:
                return x, y
        raise WorldError(f"world {self.name!r}: no free point with clearance {clearance_m} m")

    def sample_free_pose(self, rng: np.random.Generator, clearance_m: float) -> tuple[float, float, float]:
        x, y = self.sample_free_point(rng, clearance_m)
        return x, y, float(rng.uniform(-math.pi, math.pi))

    def sample_start_goal(self, rng: np.random.Generator, robot_radius_m: float,
                          max_goal_distance_m: float = 6.0, min_goal_distance_m: float = 0.5, **kw):
        """A start pose and a goal reachable from it at the robot's radius (sim/world/reachability.py
        `sample_start_goal`, its keywords too), with the shortest path's length:
        `StartGoal(start_pose, goal, path_length_m)`."""
        from sim.world.reachability import sample_start_goal

        return sample_start_goal(self, rng, robot_radius_m, max_goal_distance_m, min_goal_distance_m, **kw)

    def mover_centres(self, t_s: np.ndarray) -> np.ndarray:
        """(N, M, 3) x, y, radius of every mover at each of the N times t_s."""
        from sim.world.movers import mover_centres

        return mover_centres(self.movers, t_s)

    def to_toml(self) -> str:
        lines = ["[room]", f"width = {self.width_m!r}", f"height = {self.height_m!r}", ""]
        for c in self.cylinders:
            lines += ["[[cylinder]]", f"x = {c.x!r}", f"y = {c.y!r}", f"radius = {c.radius!r}", ""]
        for b in self.boxes:
            lines += ["[[box]]", f"x = {b.x!r}", f"y = {b.y!r}", f"width = {b.width!r}",
                      f"height = {b.height!r}", f"yaw = {b.yaw!r}", ""]
        for w in self.walls:
            lines += ["[[wall]]", f"x1 = {w.x1!r}", f"y1 = {w.y1!r}", f"x2 = {w.x2!r}", f"y2 = {w.y2!r}",
                      f"thickness = {w.thickness!r}", ""]
        for m in self.movers:
            path = ", ".join(f"[{x!r}, {y!r}]" for x, y in m.path)
            lines += ["[[mover]]", f"radius = {m.radius!r}", f"speed = {m.speed!r}", f"path = [{path}]",
                      f"loop = {'true' if m.loop else 'false'}", f"start_s = {m.start_s!r}", ""]
        return "\n".join(lines)


def paper_world() -> World:
    """The paper's room (as docs/paper.md reads it): 4 x 4 m, cylinders of radius 0.15 m at (+-0.6, +-0.6)."""
    cyl = tuple(Cylinder(sx * 0.6, sy * 0.6, 0.15) for sx in (1, -1) for sy in (1, -1))
    return World(4.0, 4.0, cylinders=cyl, name="paper")


def random_world(seed: int, *, robot_radius_m: float = 0.177) -> World:
    """A seeded random arena: room 3-6 m a side, 2-8 cylinders and boxes, with passable gaps."""
    rng = np.random.default_rng(seed)
    w, h = float(rng.uniform(3.0, 6.0)), float(rng.uniform(3.0, 6.0))
    n = int(rng.integers(2, 9))
    gap = 2 * robot_radius_m + 0.15
    cylinders: list[Cylinder] = []
    boxes: list[Box] = []
    placed: list[tuple[float, float, float]] = []  # x, y, bounding radius
    for _ in range(400):
        if len(placed) == n:
            break
        if rng.random() < 0.5:
            r = float(rng.uniform(0.1, 0.3))
            shape = ("c", r)
            bound = r
        else:
            bw, bh = float(rng.uniform(0.2, 0.8)), float(rng.uniform(0.2, 0.8))
            shape = ("b", bw, bh, float(rng.uniform(-math.pi, math.pi)))
            bound = math.hypot(bw, bh) / 2
        x = float(rng.uniform(-w / 2 + bound + gap, w / 2 - bound - gap)) if w / 2 > bound + gap else 0.0
        y = float(rng.uniform(-h / 2 + bound + gap, h / 2 - bound - gap)) if h / 2 > bound + gap else 0.0
        if any(math.hypot(x - px, y - py) < bound + pb + gap for px, py, pb in placed):
            continue
        placed.append((x, y, bound))
        if shape[0] == "c":
            cylinders.append(Cylinder(x, y, shape[1]))
        else:
            boxes.append(Box(x, y, shape[1], shape[2], shape[3]))
    return World(w, h, tuple(cylinders), tuple(boxes), name=f"random:{seed}")


# --- TOML loading with errors that name the file, line and field -------------------------------------

_TABLES = {
    "room": {"width", "height"},
    "cylinder": {"x", "y", "radius"},
    "box": {"x", "y", "width", "height", "yaw"},
    "wall": {"x1", "y1", "x2", "y2", "thickness"},
    "mover": {"radius", "speed", "path", "loop", "start_s"},
}
_OPTIONAL = {"box": {"yaw": 0.0}, "wall": {"thickness": DEFAULT_WALL_THICKNESS_M},
             "mover": {"loop": False, "start_s": 0.0}}
_NOT_NUMBERS = {"mover": {"path", "loop"}}


def family_names() -> tuple[str, ...]:
    """The seeded world families a spec `NAME:SEED` names: 'random' and sim/world/families.py's."""
    from sim.world.families import FAMILIES

    return ("random", *FAMILIES)


def family_world(name: str, seed: int) -> World:
    """World `seed` of family `name` (WorldError naming the known families for an unknown name)."""
    if name == "random":
        return random_world(seed)
    from sim.world.families import FAMILIES

    if name not in FAMILIES:
        raise WorldError(f"world spec {name}:{seed}: unknown world family {name!r} "
                         f"(known: {', '.join(family_names())})")
    return FAMILIES[name](seed)


_FAMILY_SPEC = re.compile(r"^([A-Za-z_][A-Za-z0-9_-]*):(.*)$")


def load_world(spec: str | Path) -> World:
    """'paper', a family 'NAME' (seed 0) or 'NAME:SEED' (random, rooms, corridor, clutter, maze, crowd:
    docs/worlds.md), or the path of a TOML world file."""
    s = str(spec)
    if s == "paper":
        return paper_world()
    m = _FAMILY_SPEC.match(s)
    if s in family_names() or (m and not Path(s).exists()):
        name, seed_text = (s, "0") if m is None else (m.group(1), m.group(2))
        if name not in family_names():
            raise WorldError(f"world spec {s!r}: unknown world family {name!r} (known: {', '.join(family_names())}"
                             f"; or 'paper', or a TOML file)")
        try:
            seed = int(seed_text)
        except ValueError:
            raise WorldError(f"world spec {s!r}: the seed after '{name}:' must be an integer, "
                             f"got {_short(seed_text)}") from None
        return family_world(name, seed)
    path = Path(s)
    try:
        text = read_bounded(path, MAX_WORLD_BYTES, "MAX_WORLD_BYTES").decode("utf-8")
    except InputFileMissing:
        raise WorldError(f"{path}: world file not found (use 'paper', 'random:SEED' or a TOML file)") from None
    except InputFileError as e:
        raise WorldError(f"{path}: cannot read world file: {e}") from None
    except UnicodeDecodeError as e:
        raise WorldError(f"{path}: cannot read world file: not UTF-8 text (byte {e.start})") from None
    return parse_world(text, str(path), name=path.stem)


def parse_world(text: str, filename: str = "<world>", name: str = "world") -> World:
    try:
        data = parse_toml(text)
    except TomlError as e:  # a syntax error, an integer of > 4300 digits, arrays nested too deep
        m = re.search(r"line (\d+)", str(e))
        line = m.group(1) if m else "?"
        raise WorldError(f"{filename}:{line}: TOML syntax error: {e}") from None

    def err(table: str, index: int | None, fld: str | None, msg: str) -> WorldError:
        line = _locate(text, table, index, fld)
        where = table if index is None else f"{table}[{index}]"
        if fld:
            where += f".{fld}"
        return WorldError(f"{filename}:{line}: {where}: {msg}")

    for key in data:
        if key not in _TABLES:
            raise err(key, None, None, f"unknown table (expected one of: {', '.join(_TABLES)})")
    if "room" not in data:
        raise WorldError(f"{filename}:1: room: missing [room] table with width and height")
    room = data["room"]
    if not isinstance(room, dict):
        raise err("room", None, None, "must be a table [room], not an array")

    def fields(table: str, index: int | None, entry: object) -> dict[str, float]:
        if not isinstance(entry, dict):
            raise err(table, index, None, "must be a table")
        for k in entry:
            if k not in _TABLES[table]:
                raise err(table, index, k, f"unknown field (expected: {', '.join(sorted(_TABLES[table]))})")
        out = {}
        for k in sorted(_TABLES[table]):
            if k not in entry:
                if k in _OPTIONAL.get(table, {}):
                    out[k] = _OPTIONAL[table][k]
                    continue
                raise err(table, index, None, f"missing field {k!r}")
            v = entry[k]
            if k in _NOT_NUMBERS.get(table, set()):
                out[k] = v
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not _finite(v):
                raise err(table, index, k, f"must be a finite number, got {_short(v)}")
            out[k] = float(v)
        return out

    r = fields("room", None, room)
    if r["width"] <= 0 or r["height"] <= 0:
        bad = "width" if r["width"] <= 0 else "height"
        raise err("room", None, bad, f"must be > 0, got {r[bad]}")
    hw, hh = r["width"] / 2, r["height"] / 2
    cylinders, boxes = [], []
    for key, cls in (("cylinder", Cylinder), ("box", Box)):
        entries = data.get(key, [])
        if not isinstance(entries, list):
            raise err(key, None, None, f"must be an array of tables [[{key}]]")
        for i, entry in enumerate(entries):
            f = fields(key, i, entry)
            for size in ("radius", "width", "height"):
                if size in f and f[size] <= 0:
                    raise err(key, i, size, f"must be > 0, got {f[size]}")
            if not (-hw < f["x"] < hw):
                raise err(key, i, "x", f"centre {f['x']} lies outside the room (|x| < {hw})")
            if not (-hh < f["y"] < hh):
                raise err(key, i, "y", f"centre {f['y']} lies outside the room (|y| < {hh})")
            if cls is Cylinder:
                cylinders.append(Cylinder(f["x"], f["y"], f["radius"]))
            else:
                boxes.append(Box(f["x"], f["y"], f["width"], f["height"], f["yaw"]))
    walls = [_parse_wall(fields("wall", i, e), i, hw, hh, err) for i, e in enumerate(_array(data, "wall", err))]
    movers = [_parse_mover(fields("mover", i, e), i, hw, hh, err) for i, e in enumerate(_array(data, "mover", err))]
    return World(r["width"], r["height"], tuple(cylinders), tuple(boxes), name=name, walls=tuple(walls),
                 movers=tuple(movers))


def _array(data: dict, key: str, err) -> list:
    entries = data.get(key, [])
    if not isinstance(entries, list):
        raise err(key, None, None, f"must be an array of tables [[{key}]]")
    return entries


def _inside(x: float, y: float, hw: float, hh: float) -> bool:
    """Inside the room or on its walls (a wall or a path may run along the room's wall)."""
    return abs(x) <= hw + 1e-9 and abs(y) <= hh + 1e-9


def _parse_wall(f: dict, i: int, hw: float, hh: float, err) -> Wall:
    if f["thickness"] <= 0:
        raise err("wall", i, "thickness", f"must be > 0, got {f['thickness']}")
    for fx, fy in (("x1", "y1"), ("x2", "y2")):
        if not _inside(f[fx], f[fy], hw, hh):
            bad = fx if abs(f[fx]) > hw + 1e-9 else fy
            raise err("wall", i, bad, f"end ({f[fx]}, {f[fy]}) lies outside the room (|x| <= {hw}, |y| <= {hh})")
    wall = Wall(f["x1"], f["y1"], f["x2"], f["y2"], f["thickness"])
    if wall.length_m <= 1e-9:
        raise err("wall", i, "x2", f"zero length: (x1, y1) = (x2, y2) = ({f['x1']}, {f['y1']})")
    return wall


def _parse_mover(f: dict, i: int, hw: float, hh: float, err) -> Mover:
    if f["radius"] <= 0:
        raise err("mover", i, "radius", f"must be > 0, got {f['radius']}")
    if f["speed"] < 0:
        raise err("mover", i, "speed", f"must be >= 0 m/s, got {f['speed']}")
    if not isinstance(f["loop"], bool):
        raise err("mover", i, "loop", f"must be true or false, got {_short(f['loop'])}")
    path = f["path"]
    if not isinstance(path, list) or len(path) < 2:
        got = f"{len(path)} point(s)" if isinstance(path, list) else _short(path)
        raise err("mover", i, "path", f"must be a list of at least 2 points [[x, y], ...], got {got}")
    points = []
    for k, pt in enumerate(path):
        if not (isinstance(pt, list) and len(pt) == 2 and all(
                not isinstance(v, bool) and isinstance(v, (int, float)) and _finite(v) for v in pt)):
            raise err("mover", i, "path", f"point {k} must be [x, y] (two finite numbers), got {_short(pt)}")
        x, y = float(pt[0]), float(pt[1])
        if not _inside(x, y, hw, hh):
            raise err("mover", i, "path", f"point {k} ({x}, {y}) lies outside the room (|x| <= {hw}, |y| <= {hh})")
        points.append((x, y))
    return Mover(f["radius"], f["speed"], tuple(points), loop=f["loop"], start_s=f["start_s"])


def _finite(v: int | float) -> bool:
    """A finite float, or an int a float can hold (TOML integers are unbounded in tomllib)."""
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _short(v: object) -> str:
    text = repr(v)
    return text if len(text) <= 40 else f"{text[:20]}... ({len(text)} characters)"


def _locate(text: str, table: str, index: int | None, fld: str | None) -> int:
    """1-based line of `table[index].fld` in the TOML text (best effort; the table header otherwise)."""
    lines = text.splitlines()
    header = re.compile(rf"^\s*\[\[?\s*{re.escape(table)}\s*\]\]?\s*(#.*)?$")
    any_header = re.compile(r"^\s*\[")
    seen = -1
    start = None
    for n, line in enumerate(lines):
        if header.match(line):
            seen += 1
            if index is None or seen == index:
                start = n
                break
    if start is None:
        return 1
    if fld:
        key = re.compile(rf"^\s*{re.escape(fld)}\s*=")
        for n in range(start + 1, len(lines)):
            if any_header.match(lines[n]):
                break
            if key.match(lines[n]):
                return n + 1
    return start + 1
