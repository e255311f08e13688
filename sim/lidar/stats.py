"""The statistics of physical A1 recordings (docs/rplidar.md, "What physical A1 units send"), computed on any
stream of iter_measures() revolutions.

Used by the test that holds the lidar model to the recordings and by `lidarpilot bench lidar`, which prints
them beside the recorded figures.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from runtime.lidar.revolution import Revolution

# (low, high) bands around the recorded figures (two physical A1M8-R6 units, docs/rplidar.md)
RECORDED = {
    "samples_per_revolution": (250.0, 261.0),
    "zero_fraction": (0.42, 0.48),
    "quality_15_share": (0.82, 0.84),
    "quality_0_share": (0.14, 0.17),
    "quality_8_14_share": (0.005, 0.015),
    "zero_with_quality_share": (0.6, 0.72),
    "negative_step_share": (0.07, 0.09),
    "median_step_deg": (1.39, 1.44),
    "zero_step_std_deg": (0.0, 0.03),
    "start_flag_angle_deg": (354.0, 359.0),
    "offset_at_0.55m_deg": (-5.1 - 0.4, -5.1 + 0.4),
    "offset_at_0.95m_deg": (-6.4 - 0.4, -6.4 + 0.4),
    "offset_at_2m_deg": (-7.2 - 0.4, -7.2 + 0.4),
}


def revolution_stats(revs: Sequence[Revolution]) -> dict[str, float]:
    n = np.array([len(r) for r in revs], float)
    a = np.concatenate([r.angle_deg for r in revs])
    d = np.concatenate([r.distance_mm for r in revs])
    q = np.concatenate([r.quality for r in revs])
    steps = np.concatenate([np.diff(r.angle_deg) for r in revs])
    zero = d == 0
    zero_steps = []
    offsets_d, offsets = [], []
    flag_angles = []
    for r in revs:
        z = np.flatnonzero(r.distance_mm == 0)
        if z.size >= 10:
            # the encoder grid, from the zero-distance samples (they sit on it)
            slope, icpt = np.polyfit(z, r.angle_deg[z], 1)
            zz = np.diff(r.angle_deg[z]) / np.diff(z)
            zero_steps.append(zz[np.diff(z) == 1])
            v = np.flatnonzero(r.distance_mm > 0)
            enc = icpt + slope * v
            off = (r.angle_deg[v] - enc + 180.0) % 360.0 - 180.0
            offsets.append(off)
            offsets_d.append(r.distance_mm[v])
        if r.distance_mm[0] > 0:
            flag_angles.append(r.angle_deg[0])
    zs = np.concatenate(zero_steps) if zero_steps else np.zeros(0)
    od = np.concatenate(offsets_d) if offsets_d else np.zeros(0)
    of = np.concatenate(offsets) if offsets else np.zeros(0)

    def offset_at(dist_mm: float) -> float:
        sel = np.abs(od - dist_mm) < 0.05 * dist_mm
        return float(np.median(of[sel])) if sel.any() else math.nan

    return {
        "samples_per_revolution": float(n.mean()),
        "samples_per_revolution_p01": float(np.percentile(n, 1)),
        "samples_per_revolution_p99": float(np.percentile(n, 99)),
        "zero_fraction": float(zero.mean()),
        "quality_15_share": float(np.mean(q == 15)),
        "quality_0_share": float(np.mean(q == 0)),
        "quality_8_14_share": float(np.mean((q >= 8) & (q <= 14))),
        "quality_max": float(q.max()),
        "zero_with_quality_share": float(np.mean(q[zero] > 0)) if zero.any() else math.nan,
        "negative_step_share": float(np.mean(steps < 0)),
        "median_step_deg": float(np.median(steps)),
        "zero_step_std_deg": float(np.std(zs)) if zs.size else math.nan,
        "start_flag_angle_deg": float(np.median(flag_angles)) if flag_angles else math.nan,
        "offset_at_0.55m_deg": offset_at(550.0),
        "offset_at_0.95m_deg": offset_at(950.0),
        "offset_at_2m_deg": offset_at(2000.0),
        "angles_on_q6_grid": float(np.all(np.mod(a * 64, 1) == 0)),
        "distances_on_q2_grid": float(np.all(np.mod(d * 4, 1) == 0)),
    }
