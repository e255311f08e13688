"""Mover motion: a circle (a person, another robot) moving along a polyline on the simulation clock.

A mover's position is a pure function of time: it walks its path at constant speed, back and forth from
the first point to the last (or round the closed polygon with `loop`), starting `start_s` seconds into
that motion at t = 0. Vectorised over time, so the lidar model gets every sample's own positions in a few
numpy calls (sim/world/raycast.py).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Mover", "mover_centres"]


@dataclass(frozen=True)
class Mover:
    radius: float
    speed: float
    """m/s along the path (0: stands at the path's first point)."""
    path: tuple[tuple[float, float], ...]
    loop: bool = False
    start_s: float = 0.0
    _xy: np.ndarray = field(init=False, repr=False, compare=False)
    _s: np.ndarray = field(init=False, repr=False, compare=False)
    _xy_list: list = field(init=False, repr=False, compare=False)
    _s_list: list = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pts = [tuple(map(float, p)) for p in self.path]
        object.__setattr__(self, "path", tuple(pts))
        xy = np.array(pts + ([pts[0]] if self.loop else []), dtype=np.float64).reshape(-1, 2)
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        object.__setattr__(self, "_xy", xy)
        object.__setattr__(self, "_s", s)
        object.__setattr__(self, "_xy_list", [tuple(p) for p in xy.tolist()])
        object.__setattr__(self, "_s_list", s.tolist())

    @property
    def length_m(self) -> float:
        """Path length (the closed polygon's perimeter with loop)."""
        return float(self._s[-1])

    def position_at(self, t_s: float) -> tuple[float, float]:
        """`position` for one time, in plain Python (the robot's collision check, every physics step)."""
        length = float(self._s[-1])
        if length <= 0.0 or self.speed <= 0.0:
            return self.path[0]
        d = self.speed * (t_s + self.start_s)
        if self.loop:
            d = d % length
        else:
            d = d % (2.0 * length)
            if d > length:
                d = 2.0 * length - d
        s = self._s_list
        k = min(max(bisect.bisect_right(s, d) - 1, 0), len(s) - 2)
        seg = s[k + 1] - s[k]
        u = (d - s[k]) / seg if seg > 0 else 0.0
        (x0, y0), (x1, y1) = self._xy_list[k], self._xy_list[k + 1]
        return x0 + u * (x1 - x0), y0 + u * (y1 - y0)

    def position(self, t_s: np.ndarray | float) -> np.ndarray:
        """(..., 2) centre at time(s) t_s (seconds of simulation time)."""
        t = np.asarray(t_s, dtype=np.float64)
        length = self.length_m
        if length <= 0.0 or self.speed <= 0.0:
            return np.broadcast_to(self._xy[0], t.shape + (2,)).copy()
        d = self.speed * (t + self.start_s)
        if self.loop:
            d = np.mod(d, length)
        else:
            d = np.mod(d, 2.0 * length)
            d = np.where(d > length, 2.0 * length - d, d)
        return np.stack([np.interp(d, self._s, self._xy[:, 0]), np.interp(d, self._s, self._xy[:, 1])], axis=-1)


def mover_centres(movers: tuple[Mover, ...], t_s: np.ndarray) -> np.ndarray:
    """(N, M, 3) x, y, radius of every mover at each of the N times."""
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    out = np.empty((t.shape[0], len(movers), 3))
    for j, m in enumerate(movers):
        out[:, j, :2] = m.position(t)
        out[:, j, 2] = m.radius
    return out
