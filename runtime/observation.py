"""The observation contract: one lidar revolution plus the goal -> the network's float32 input.

The simulator env and the robot daemon both call these functions, unchanged, on a complete revolution
(exactly the samples `rplidar.RPLidar.iter_measures()` yields for it). Rules (docs/contract.md):

1. A sample at RPLidar angle a (clockwise degrees) lies at robot angle theta = mount_yaw_deg - a
   (counter-clockwise), wrapped to [-180, 180). Bin i covers theta in [c_i - w/2, c_i + w/2) with
   c_i = -fov/2 + i*w; samples outside every bin are ignored.
2. A sample is valid when its distance is finite and > 0 and its quality >= min_quality; 0 means no return.
3. Each bin holds the minimum valid distance (m), clipped to [min_range_m, max_range_m].
4. Empty bins ('nearest' rule): copy the nearest non-empty bin by index; on a tie the smaller distance.
   On a real A1 most of the 181 bins are empty in every revolution; filling them from the neighbours keeps
   a gap between two near returns near (the 'max' rule would read it as free space). With no valid sample
   in the field of view at all, every bin reads max range.
5. Normalise: (d - min_range_m) / (max_range_m - min_range_m), in [0, 1].
6. Goal features: min(distance / max_goal_distance_m, 1) and wrap(bearing - yaw) / pi in [-1, 1].
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from runtime.contract import ObservationSpec

__all__ = [
    "bin_revolution",
    "bin_revolution_reference",
    "goal_features",
    "build_observation",
    "observation_bounds",
]


# --- binning -------------------------------------------------------------------------------------------------
#
# `bin_revolution` is on the daemon's and the env's hot path (~150 us per revolution before, mostly numpy call
# overhead), so it runs the rule in a fixed handful of numpy calls. It must give, to the bit, what the plain
# numpy statement of the rule (`_bin_revolution_exact`) gives: policies are trained on that output. How:
#
# - Angle -> bin. The float64 arithmetic of the rule (`_positions`) maps each angle to a bin through a step
#   function of the angle. `_angle_steps` finds every step of that very arithmetic once per spec, exactly
#   (bisection over doubles), so one `searchsorted` replaces five float ops and reproduces their rounding at
#   every bin boundary. It covers angles in [0, 360), what the driver yields; any other angle (negative, >= 360,
#   NaN) of a valid sample sends the whole revolution to `_bin_revolution_exact`.
# - Distance -> key. A positive double orders like its bit pattern, so `bits(d) - 1` (wrapping) is a uint64
#   key whose minimum is the nearest valid sample: every finite d > 0 gets a key below `_EMPTY` (the key of
#   +inf), while 0, -0, negatives, inf and NaN all land at or above it. One `np.minimum.at` bins them, and
#   no call needs np.errstate.
# - Clipping and normalisation are monotone, so they commute with the per-bin minimum and with the copies of
#   the 'nearest' fill; they run on the bins, not the samples. The 'max' rule's template holds the key of a
#   distance that scales to exactly max_range_m, so its upper clip and its empty bins cost nothing.

# 0-d arrays: numpy binds them to a ufunc faster than Python or numpy scalars (~0.5 us a call here).
_EMPTY = np.array(0x7FEF_FFFF_FFFF_FFFF, dtype=np.uint64)  # bits(+inf) - 1: the key of a bin with no valid sample
_NO_RETURN = np.array(0xFFFF_FFFF_FFFF_FFFF, dtype=np.uint64)
_ONE = np.array(1, dtype=np.uint64)
_MM_TO_M = np.array(0.001)
_LAST_ANGLE = math.nextafter(360.0, 0.0)
_MAX_PLAN_BINS = 1 << 16


def bin_revolution(
    angle_deg: ArrayLike,
    distance_mm: ArrayLike,
    quality: ArrayLike | None,
    spec: ObservationSpec,
) -> np.ndarray:
    """Bin one revolution into `spec.n_bins` normalised ranges (float32, right to left, in [0, 1]).

    Bit for bit the rule of the module docstring, as `bin_revolution_reference` states it.
    """
    a = np.asarray(angle_deg, dtype=np.float64)
    d = np.asarray(distance_mm, dtype=np.float64)
    if a.ndim != 1 or d.ndim != 1:
        a, d = a.ravel(), d.ravel()
    if a.shape != d.shape:
        raise ValueError(f"angle_deg and distance_mm differ in length: {a.shape[0]} != {d.shape[0]}")
    last_spec, plan = _last_plan
    if spec is not last_spec:
        plan = _plan_for(spec)
    if plan is None:
        return _bin_revolution_exact(a, d, quality, spec)
    edges, slot, template, n, nearest, clip_hi, lo, hi, scale = plan.fast
    key = d.view(np.uint64) - _ONE
    if quality is not None and spec.min_quality > 0:
        q = np.asarray(quality, dtype=np.float64).ravel()
        key = np.where(q >= spec.min_quality, key, _NO_RETURN)
    acc = template.copy()
    np.minimum.at(acc, slot.take(edges.searchsorted(a, "right")), key)
    if acc[-1] != _EMPTY:  # the guard: a valid sample at an angle outside [0, 360), or NaN
        return _bin_revolution_exact(a, d, quality, spec)
    if nearest:
        # Slots of the non-empty bins between the two sentinels, which then move far out (see _Plan).
        have = (acc[: n + 2] != _EMPTY).nonzero()[0]
        m = have.size - 2
        if m == 0:
            return plan.all_far.copy()
        k = acc.take(have[1:-1]) if m < n else acc[1 : n + 1]
    else:
        k = acc[1 : n + 1]
    k += _ONE
    x = k.view(np.float64)
    x *= _MM_TO_M
    np.maximum(x, lo, out=x)
    if not clip_hi:
        np.minimum(x, hi, out=x)
    x -= lo
    x *= scale
    y = x.astype(np.float32)
    if not nearest or m == n:
        return y
    # Fill: bin i copies the non-empty bin nearest by index, the smaller of the two on a tie. Give bin i (slot
    # s = i + 1) the two points v = 2s and 2s + 1 of a doubled grid; non-empty slot have[j] is the nearest one for
    # have[j-1] + have[j] < v <= have[j] + have[j+1], so repeat its value that many times. Where bin i lies
    # exactly midway its two points fall to the two neighbours, elsewhere to the same one, and the minimum of the
    # two is the rule. The sentinels, moved to slots 1 - n and 2n + 1, own no point of a bin.
    have[0], have[-1] = 1 - n, 2 * n + 1
    t = y.repeat(have[2:] - have[:-2])
    off = n - have.item(1)
    return np.minimum(t[off : off + 2 * n : 2], t[off + 1 : off + 2 * n : 2])


def _positions(a: np.ndarray, spec: ObservationSpec) -> np.ndarray:
    """The rule's float64 bin position of each angle (bin i holds [i, i + 1)); NaN where the angle is not finite."""
    w = spec.bin_width_deg
    with np.errstate(invalid="ignore", over="ignore"):
        theta = np.mod(spec.mount_yaw_deg - a + 180.0, 360.0) - 180.0
        return (theta + (spec.fov_deg / 2 + w / 2)) / w


def _bin_revolution_exact(a: np.ndarray, d: np.ndarray, quality: ArrayLike | None, spec: ObservationSpec) -> np.ndarray:
    """The rule in plain numpy (the previous `bin_revolution`): the fallback of the fast path, and its definition."""
    n = spec.n_bins
    lo, hi = spec.min_range_m, spec.max_range_m
    pos = _positions(a, spec)
    with np.errstate(invalid="ignore", over="ignore"):
        valid = (d > 0) & np.isfinite(d) & np.isfinite(pos) & (pos >= 0) & (pos < n)
        if quality is not None and spec.min_quality > 0:
            q = np.asarray(quality, dtype=np.float64).ravel()
            valid &= q >= spec.min_quality
    idx = pos[valid].astype(np.intp)
    dist_m = np.clip(d[valid] * 0.001, lo, hi)
    bins = np.full(n, np.inf)
    if idx.size:
        # Write farthest first so the nearest sample of each bin is the one that stays.
        order = np.argsort(-dist_m, kind="stable")
        bins[idx[order]] = dist_m[order]
    filled = _fill_empty(bins, spec.empty_bin_rule, hi)
    return ((filled - lo) * (1.0 / (hi - lo))).astype(np.float32)


def _fill_empty(bins: np.ndarray, rule: str, max_range_m: float) -> np.ndarray:
    have = np.isfinite(bins)
    if have.all():
        return bins
    if rule == "max" or not have.any():
        return np.where(have, bins, max_range_m)
    n = bins.size
    ar = np.arange(n)
    left = np.maximum.accumulate(np.where(have, ar, -1))  # nearest non-empty at or left of i
    right = np.minimum.accumulate(np.where(have, ar, n)[::-1])[::-1]  # ... at or right of i
    dl = np.where(left >= 0, ar - left, n + 1)
    dr = np.where(right < n, right - ar, n + 1)
    vl = bins[np.clip(left, 0, n - 1)]
    vr = bins[np.clip(right, 0, n - 1)]
    return np.where(dl < dr, vl, np.where(dr < dl, vr, np.minimum(vl, vr)))


class _Plan:
    """What `bin_revolution` precomputes for one spec (see the notes above `bin_revolution`).

    The accumulator holds [sentinel, bins 0..n-1, sentinel, out of view, guard]. The sentinels never read
    empty, so the non-empty slots come out framed by two extra entries; moved n slots out, those own no bin,
    and the 'nearest' fill needs no end cases.
    """

    __slots__ = ("fast", "all_far")


_last_plan: tuple[ObservationSpec | None, _Plan | None] = (None, None)


def _plan_for(spec: ObservationSpec) -> _Plan | None:
    global _last_plan
    plan = _build_plan(spec) if isinstance(spec, ObservationSpec) else None
    _last_plan = (spec, plan)  # the common case, one spec object for a whole run, then skips hashing the spec
    return plan


@functools.lru_cache(maxsize=64)
def _build_plan(spec: ObservationSpec) -> _Plan | None:
    """The fast path's tables for `spec`, or None where it keeps to `_bin_revolution_exact` (odd specs)."""
    n = spec.n_bins
    lo, hi = spec.min_range_m, spec.max_range_m
    if n > _MAX_PLAN_BINS or not all(math.isfinite(v) for v in (spec.fov_deg, spec.mount_yaw_deg, lo, hi)):
        return None
    steps = _angle_steps(spec)
    if steps is None:
        return None
    edges, slot_of_step = steps
    size = n + 4  # [sentinel, bins 0..n-1, sentinel, out of view, guard]
    slot = np.where(slot_of_step < n, slot_of_step + 1, np.where(slot_of_step == n, size - 2, size - 1))
    template = np.full(size, _EMPTY)
    nearest = spec.empty_bin_rule == "nearest"
    d_hi = None if nearest else _mm_scaling_to(float(hi))
    if nearest:
        template[[0, n + 1]] = 0
    elif d_hi is not None:
        template[1 : n + 1] = np.array(d_hi).view(np.uint64) - _ONE
    f64 = functools.partial(np.asarray, dtype=np.float64)
    consts = (f64(lo), f64(hi), f64(1.0 / (hi - lo)))
    for arr in (edges, slot, template, *consts):
        arr.flags.writeable = False
    p = _Plan()
    p.fast = (edges, slot, template, n, nearest, d_hi is not None, *consts)
    p.all_far = ((np.full(n, consts[1]) - lo) * (1.0 / (hi - lo))).astype(np.float32)
    return p


def _mm_scaling_to(v_m: float) -> float | None:
    """A distance d > 0 (mm) with d * 0.001 == v_m exactly in float64, if there is one."""
    d = v_m / 0.001
    below = above = d
    for _ in range(64):
        for c in (below, above):
            if c > 0 and math.isfinite(c) and c * 0.001 == v_m:
                return c
        below, above = math.nextafter(below, -math.inf), math.nextafter(above, math.inf)
    return None


def _wrapped(a: np.ndarray, spec: ObservationSpec) -> np.ndarray:
    """The rule's wrap, mod(mount_yaw_deg - a + 180, 360): non-increasing in a, except for a jump up at each wrap."""
    return np.mod(spec.mount_yaw_deg - a + 180.0, 360.0)


def _bin_class(a: np.ndarray, spec: ObservationSpec) -> np.ndarray:
    """-1 below bin 0, the bin index, or n_bins above the last bin: monotone in the rule's position."""
    pos = _positions(a, spec)
    n = spec.n_bins
    inside = (pos >= 0) & (pos < n)
    out = np.where(pos >= n, n, -1)
    out[inside] = pos[inside].astype(np.intp)
    return out


def _first_where(lo: np.ndarray, hi: np.ndarray, pred) -> np.ndarray:
    """Per pair, the smallest double x in (lo, hi] with pred(x) true, where pred is false at lo, true at hi and
    true from some x on (lo >= 0: non-negative doubles order like their bit patterns, so bisect the bits)."""
    lo_b, hi_b = lo.view(np.int64).copy(), hi.view(np.int64).copy()
    while True:
        open_ = hi_b - lo_b > 1
        if not open_.any():
            return hi_b.view(np.float64)
        mid = lo_b + (hi_b - lo_b) // 2
        t = pred(mid.view(np.float64))
        hi_b = np.where(open_ & t, mid, hi_b)
        lo_b = np.where(open_ & ~t, mid, lo_b)


def _angle_steps(spec: ObservationSpec) -> tuple[np.ndarray, np.ndarray] | None:
    """(edges, slot): the rule maps angle a in [0, 360) to bin slot[searchsorted(edges, a, 'right')].

    slot is n_bins out of view and n_bins + 1 (the guard) for angles outside [0, 360) or NaN. Between two wraps
    the rule's position is monotone in the angle, so the angles where the bin changes are found exactly by
    bisection against `_positions` itself; each interval is then checked to hold one bin at both of its ends
    and no wrap, which with monotonicity means one bin throughout. None if a check fails.
    """
    n = spec.n_bins
    step = min(spec.bin_width_deg / 2, 360.0 / 64)
    probes = np.unique(np.append(np.linspace(0.0, 360.0, min(int(360.0 / step) + 1, 1 << 15), endpoint=False),
                                 _LAST_ANGLE))
    m = _wrapped(probes, spec)
    j = np.flatnonzero(m[1:] > m[:-1])
    wraps = _first_where(probes[j], probes[j + 1], lambda x, m0=m[j]: _wrapped(x, spec) > m0)
    probes = np.unique(np.concatenate([probes, wraps, np.nextafter(wraps, 0.0)]))
    found = [wraps, np.arange(45.0, 360.0, 45.0)]  # the fixed splits keep every interval short for the check
    lo, hi = probes[:-1], probes[1:]
    c_lo, c_hi = _bin_class(lo, spec), _bin_class(hi, spec)
    todo = c_lo != c_hi
    lo, hi, c_lo, c_hi = lo[todo], hi[todo], c_lo[todo], c_hi[todo]
    budget = 4 * n + 64
    while lo.size:
        b = _first_where(lo, hi, lambda x, c0=c_lo: _bin_class(x, spec) != c0)
        found.append(b)
        budget -= b.size
        if budget < 0:
            return None
        c_b = _bin_class(b, spec)
        todo = c_b != c_hi
        lo, hi, c_lo, c_hi = b[todo], hi[todo], c_b[todo], c_hi[todo]
    inner = np.unique(np.concatenate(found))
    edges = np.concatenate([[0.0], inner[(inner > 0.0) & (inner < 360.0)], [360.0]])
    first, last = edges[:-1], np.nextafter(edges[1:], 0.0)
    c_first = _bin_class(first, spec)
    if not (np.array_equal(c_first, _bin_class(last, spec)) and np.all(_wrapped(first, spec) >= _wrapped(last, spec))):
        return None
    slot = np.full(edges.size + 1, n + 1, dtype=np.intp)
    slot[1:-1] = np.where(c_first >= 0, np.minimum(c_first, n), n)
    return edges, slot


def bin_revolution_reference(
    angle_deg: Sequence[float],
    distance_mm: Sequence[float],
    quality: Sequence[float] | None,
    spec: ObservationSpec,
) -> list[float]:
    """Plain-Python statement of the same rule (the benchmark's baseline and the tests' oracle).

    It rounds as `bin_revolution` does, so the two agree to the bit: the offset fov/2 + w/2 is added in one
    step and normalisation multiplies by 1 / (max - min), as the numpy code always has.
    """
    n, w = spec.n_bins, spec.bin_width_deg
    lo, hi = spec.min_range_m, spec.max_range_m
    bins: list[float | None] = [None] * n
    for k, (a, d) in enumerate(zip(angle_deg, distance_mm)):
        if quality is not None and spec.min_quality > 0 and not quality[k] >= spec.min_quality:
            continue
        if not (math.isfinite(a) and math.isfinite(d) and d > 0):
            continue
        theta = math.fmod(spec.mount_yaw_deg - a + 180.0, 360.0)
        theta = (theta + 360.0 if theta < 0 else theta) - 180.0
        pos = (theta + (spec.fov_deg / 2 + w / 2)) / w
        if not (0 <= pos < n):
            continue
        i = int(pos)
        dm = min(max(d * 0.001, lo), hi)
        if bins[i] is None or dm < bins[i]:
            bins[i] = dm
    if all(b is None for b in bins) or spec.empty_bin_rule == "max":
        out = [hi if b is None else b for b in bins]
    else:
        out = []
        for i in range(n):
            if bins[i] is not None:
                out.append(bins[i])
                continue
            best = None
            for off in range(1, n):
                cands = [bins[j] for j in (i - off, i + off) if 0 <= j < n and bins[j] is not None]
                if cands:
                    best = min(cands)
                    break
            out.append(best)
    scale = 1.0 / (hi - lo)
    return [(b - lo) * scale for b in out]


def goal_features(
    pose: Sequence[float], goal_xy: Sequence[float], spec: ObservationSpec
) -> np.ndarray:
    """[distance, heading] to the goal from pose (x_m, y_m, yaw_rad), normalised (float32).

    Heading is the goal's bearing in the robot frame (counter-clockwise positive, 0 = straight ahead),
    wrapped to [-pi, pi) and divided by pi. Non-finite inputs give the neutral value 1.0 / 0.0.
    """
    x, y, yaw = (float(v) for v in pose[:3])
    gx, gy = float(goal_xy[0]), float(goal_xy[1])
    dx, dy = gx - x, gy - y
    dist = math.hypot(dx, dy)
    heading = math.atan2(dy, dx) - yaw
    heading = (heading + math.pi) % (2 * math.pi) - math.pi
    dist_f = min(dist / spec.max_goal_distance_m, 1.0) if math.isfinite(dist) else 1.0
    head_f = heading / math.pi if math.isfinite(heading) else 0.0
    return np.array([dist_f, head_f], dtype=np.float32)


def build_observation(
    angle_deg: ArrayLike,
    distance_mm: ArrayLike,
    quality: ArrayLike | None,
    pose: Sequence[float],
    goal_xy: Sequence[float],
    spec: ObservationSpec,
) -> np.ndarray:
    """The whole network input: bins then goal features, float32[n_bins + 2]."""
    out = np.empty(spec.obs_size, dtype=np.float32)
    out[: spec.n_bins] = bin_revolution(angle_deg, distance_mm, quality, spec)
    out[spec.n_bins :] = goal_features(pose, goal_xy, spec)
    return out


def observation_bounds(spec: ObservationSpec) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of every observation entry, for a Gymnasium Box."""
    low = np.zeros(spec.obs_size, dtype=np.float32)
    high = np.ones(spec.obs_size, dtype=np.float32)
    low[-1] = -1.0
    return low, high
