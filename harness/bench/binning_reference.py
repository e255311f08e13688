"""The plain-Python statement of the observation binning rule: the tests' oracle and the benchmark's baseline.

`runtime.observation.bin_revolution` is held to this, to the bit, by tests/runtime/test_observation.py, and
`lidarpilot bench observation` times the two side by side. It lives in harness/ rather than in the robot's
package because nothing on the robot runs it, and rather than in tests/ because the benchmark (harness) must
not depend on the tests; the tests may import the harness. The rule itself: docs/contract.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from runtime.contract import ObservationSpec

__all__ = ["bin_revolution_reference"]


def bin_revolution_reference(
    angle_deg: Sequence[float],
    distance_mm: Sequence[float],
    quality: Sequence[float] | None,
    spec: ObservationSpec,
) -> list[float]:
    """The binning rule of `runtime.observation`, one sample and one bin at a time (list of n_bins floats).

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
