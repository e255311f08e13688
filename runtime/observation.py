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

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from runtime.contract import ObservationSpec

__all__ = [
    "bin_revolution",
    "goal_features",
    "build_observation",
    "observation_bounds",
]


def bin_revolution(
    angle_deg: ArrayLike,
    distance_mm: ArrayLike,
    quality: ArrayLike | None,
    spec: ObservationSpec,
) -> np.ndarray:
    """Bin one revolution into `spec.n_bins` normalised ranges (float32, right to left, in [0, 1]).

    The rules of the module docstring, step by step. Empty bins hold +inf until the end: clipping to
    max_range_m then turns them into max range, which is the 'max' rule and the no-valid-sample rule.
    Clipping and normalisation are non-decreasing, so applying them to the bins rather than to the samples
    (after the per-bin minimum and the 'nearest' copies) gives the same bits.
    """
    a = np.asarray(angle_deg, dtype=np.float64).ravel()
    d = np.asarray(distance_mm, dtype=np.float64).ravel()
    if a.shape != d.shape:
        raise ValueError(f"angle_deg and distance_mm differ in length: {a.shape[0]} != {d.shape[0]}")
    q = None if quality is None else np.asarray(quality, dtype=np.float64).ravel()
    if q is not None and q.shape != a.shape:
        raise ValueError(f"quality and angle_deg differ in length: {q.shape[0]} != {a.shape[0]}")
    n, w = spec.n_bins, spec.bin_width_deg
    lo, hi = spec.min_range_m, spec.max_range_m

    # Rule 2: valid samples (a finite angle too, so that the arithmetic below never meets inf or NaN).
    valid = (d > 0) & (d < np.inf) & np.isfinite(a)
    if q is not None and spec.min_quality > 0:
        valid &= q >= spec.min_quality
    a, d = a[valid], d[valid]

    # Rule 1: robot angle, wrapped to [-180, 180), then the bin position; bin i holds positions [i, i + 1).
    pos = np.mod(spec.mount_yaw_deg - a + 180.0, 360.0) - 180.0
    pos += spec.fov_deg / 2 + w / 2
    pos /= w
    inside = (pos >= 0) & (pos < n)

    # Rule 3: the minimum distance of each bin (m); +inf where a bin has no sample.
    bins = np.full(n, np.inf)
    np.minimum.at(bins, pos[inside].astype(np.intp), d[inside] * 0.001)

    # Rule 4, 'nearest': bin i copies the non-empty bin nearest by index. Between two non-empty bins j < k, bin
    # i belongs to j where 2i < j + k and to k where 2i > j + k; at 2i == j + k (a tie) searchsorted's 'left'
    # and 'right' give the two of them, and the minimum of the pair is the tie rule. Elsewhere both agree.
    if spec.empty_bin_rule == "nearest":
        have = np.flatnonzero(bins < np.inf)
        if 0 < have.size < n:
            vals = bins[have]
            mid2 = have[:-1] + have[1:]
            two_i = np.arange(0, 2 * n, 2)
            bins = np.minimum(vals[mid2.searchsorted(two_i, "left")], vals[mid2.searchsorted(two_i, "right")])

    # Rules 3 and 5: clip, normalise. Multiplying by the reciprocal keeps the result within [0, 1] (rounding is
    # monotonic and span * (1 / span) rounds to at most 1), except for a span so small (subnormal) that the
    # reciprocal overflows: 0 * inf would be NaN, so such a span is divided by instead.
    np.maximum(bins, lo, out=bins)
    np.minimum(bins, hi, out=bins)
    bins -= lo
    span = hi - lo
    scale = 1.0 / span
    if math.isfinite(scale):
        bins *= scale
    else:
        bins /= span
    return bins.astype(np.float32)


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
