"""Vectorised analytic ray casting against a World's segments and circles (numpy).

Checked against pymunk's own segment queries in tests/sim/test_raycast.py; about an order of magnitude faster
than a pymunk query per ray, which is what makes training at many revolutions per second possible.
"""

from __future__ import annotations

import numpy as np

from sim.world.world import World

__all__ = ["cast_rays", "cast_rays_batch", "cast_rays_xy", "pack_worlds"]


def cast_rays(
    world: World, origins: np.ndarray, directions: np.ndarray, max_range_m: float = np.inf
) -> tuple[np.ndarray, np.ndarray]:
    """First hit of each ray. origins, directions: (N, 2), directions unit length.

    Returns (range_m, cos_incidence): range_m is inf where nothing is hit within max_range_m;
    cos_incidence = |cos| of the angle between the ray and the surface normal (1 = head-on, 0 = grazing).
    """
    return cast_rays_xy(world, origins[:, 0], origins[:, 1], directions[:, 0], directions[:, 1], max_range_m)


def cast_rays_xy(
    world: World, ox: np.ndarray, oy: np.ndarray, dx: np.ndarray, dy: np.ndarray, max_range_m: float = np.inf,
    t_s: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """`cast_rays` on coordinate arrays (N,), with as few numpy calls as possible: the lidar model calls
    it for every block of ~20 samples, where per-call overhead, not arithmetic, is the cost.

    t_s (N,): each ray's time; the world's movers are then cast where they are at that time (without it,
    movers are not seen: static geometry only)."""
    n = ox.shape[0]
    rows = np.arange(n)
    ox, oy, dx, dy = ox[:, None], oy[:, None], dx[:, None], dy[:, None]
    segs, circ = world.segments, world.circles
    best = np.full(n, np.inf)
    best_cos = np.zeros(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        if segs.shape[0]:
            ax, ay = segs[:, 0], segs[:, 1]
            sx, sy = segs[:, 2] - ax, segs[:, 3] - ay
            denom = dx * sy - dy * sx
            qx, qy = ax - ox, ay - oy
            t = (qx * sy - qy * sx) / denom
            u = (qx * dy - qy * dx) / denom
            t[~((t >= 0) & (u >= 0) & (u <= 1))] = np.inf
            k = t.argmin(1)
            best = t[rows, k]
            best_cos = np.abs(denom[rows, k]) / np.hypot(sx[k], sy[k])
        if circ.shape[0]:
            cx, cy, rr = circ[:, 0], circ[:, 1], circ[:, 2]
            fx, fy = ox - cx, oy - cy
            b = fx * dx + fy * dy
            c = fx * fx + fy * fy - rr * rr
            disc = b * b - c
            t = -b - np.sqrt(disc)
            t[~((disc >= 0) & (c > 0) & (t >= 0))] = np.inf
            k = t.argmin(1)
            tc = t[rows, k]
            better = tc < best
            if better.any():
                hx = ox[:, 0] + tc * dx[:, 0] - cx[k]
                hy = oy[:, 0] + tc * dy[:, 0] - cy[k]
                cc = np.abs(hx * dx[:, 0] + hy * dy[:, 0]) / rr[k]
                best = np.where(better, tc, best)
                best_cos = np.where(better, cc, best_cos)
        if t_s is not None and world.movers:
            best, best_cos = _cast_movers(world.mover_centres(t_s), ox[:, 0], oy[:, 0], dx[:, 0], dy[:, 0],
                                          best, best_cos)
    if max_range_m != np.inf:
        best = np.where(best <= max_range_m, best, np.inf)
    best_cos[~np.isfinite(best)] = 0.0
    return best, best_cos


def _cast_movers(centres: np.ndarray, ox: np.ndarray, oy: np.ndarray, dx: np.ndarray, dy: np.ndarray,
                 best: np.ndarray, best_cos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearer hits on circles that differ ray by ray: centres (N, M, 3) x, y, radius at each ray's time."""
    cx, cy, rr = centres[..., 0], centres[..., 1], centres[..., 2]
    fx, fy = ox[:, None] - cx, oy[:, None] - cy
    b = fx * dx[:, None] + fy * dy[:, None]
    c = fx * fx + fy * fy - rr * rr
    disc = b * b - c
    t = -b - np.sqrt(disc)
    t[~((disc >= 0) & (c > 0) & (t >= 0))] = np.inf
    k = t.argmin(1)
    rows = np.arange(t.shape[0])
    tc = t[rows, k]
    better = tc < best
    if not better.any():
        return best, best_cos
    hx = ox + tc * dx - cx[rows, k]
    hy = oy + tc * dy - cy[rows, k]
    cc = np.abs(hx * dx + hy * dy) / rr[rows, k]
    return np.where(better, tc, best), np.where(better, cc, best_cos)


def pack_worlds(worlds: list[World]) -> tuple[np.ndarray, np.ndarray]:
    """Pad the geometry of several worlds into (B, S, 4) segments and (B, C, 3) circles (NaN padding)."""
    s_max = max(w.segments.shape[0] for w in worlds)
    c_max = max(max(w.circles.shape[0] for w in worlds), 1)
    segs = np.full((len(worlds), s_max, 4), np.nan)
    circ = np.full((len(worlds), c_max, 3), np.nan)
    for i, w in enumerate(worlds):
        segs[i, : w.segments.shape[0]] = w.segments
        circ[i, : w.circles.shape[0]] = w.circles
    return segs, circ


def cast_rays_batch(
    segments: np.ndarray,
    circles: np.ndarray,
    origins: np.ndarray,
    directions: np.ndarray,
    max_range_m: float = np.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """Batched over B worlds: segments (B, S, 4), circles (B, C, 3), origins/directions (B, N, 2)."""
    ox = origins[..., 0][..., None]  # (B, N, 1)
    oy = origins[..., 1][..., None]
    dx = directions[..., 0][..., None]
    dy = directions[..., 1][..., None]
    best = np.full(origins.shape[:2], np.inf)
    best_cos = np.zeros(origins.shape[:2])
    with np.errstate(divide="ignore", invalid="ignore"):
        if segments.shape[1]:
            ax = segments[:, None, :, 0]  # (B, 1, S)
            ay = segments[:, None, :, 1]
            sx = segments[:, None, :, 2] - ax
            sy = segments[:, None, :, 3] - ay
            denom = dx * sy - dy * sx  # cross(d, s)
            qx, qy = ax - ox, ay - oy
            t = (qx * sy - qy * sx) / denom
            u = (qx * dy - qy * dx) / denom
            hit = (denom != 0) & (t >= 0) & (u >= 0) & (u <= 1)
            t = np.where(hit, t, np.inf)
            k = np.argmin(t, axis=-1)
            ts = np.take_along_axis(t, k[..., None], -1)[..., 0]
            seg_len = np.hypot(sx, sy)
            cos = np.abs(denom) / seg_len  # |cross(d, s)| / |s| = |cos| to the normal
            cs = np.take_along_axis(np.broadcast_to(cos, t.shape), k[..., None], -1)[..., 0]
            better = ts < best
            best = np.where(better, ts, best)
            best_cos = np.where(better, cs, best_cos)
        if circles.shape[1]:
            cx = circles[:, None, :, 0]
            cy = circles[:, None, :, 1]
            rr = circles[:, None, :, 2]
            fx, fy = ox - cx, oy - cy
            b = fx * dx + fy * dy
            c = fx * fx + fy * fy - rr * rr
            disc = b * b - c
            t = -b - np.sqrt(disc)
            hit = (disc >= 0) & (c > 0) & (t >= 0)  # rays starting inside a circle see nothing of it
            t = np.where(hit, t, np.inf)
            k = np.argmin(t, axis=-1)
            tc = np.take_along_axis(t, k[..., None], -1)[..., 0]
            def pick(a: np.ndarray) -> np.ndarray:
                return np.take_along_axis(np.broadcast_to(a, t.shape), k[..., None], -1)[..., 0]

            hx = ox[..., 0] + tc * dx[..., 0] - pick(cx)
            hy = oy[..., 0] + tc * dy[..., 0] - pick(cy)
            rk = pick(rr)
            cc = np.abs(hx * dx[..., 0] + hy * dy[..., 0]) / rk
            better = tc < best
            best = np.where(better, tc, best)
            best_cos = np.where(better, cc, best_cos)
    best = np.where(best <= max_range_m, best, np.inf)
    return best, np.nan_to_num(best_cos)
