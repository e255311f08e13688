"""A bounded latency summary: a fixed log-spaced histogram (after HdrHistogram), O(1) per value.

The daemon records seven latencies per decision (the decision and each stage of it). Keeping every value
grows without bound (~1.6 MB an hour at 8 Hz); this histogram is a fixed array of counts instead, the same
size after a minute as after a month.

Buckets: values from `LOW_MS` (1 us) to `HIGH_MS` (100 s) fall into buckets whose edges grow by the factor
`1 + REL_WIDTH` (1%), 1852 of them (7.4 kB of uint32 counts); below `LOW_MS` one underflow bucket, from
`HIGH_MS` up one overflow bucket. A quantile is read as the geometric middle of its bucket (within 0.5% of
every value in it) and interpolated between neighbouring order statistics the way numpy.percentile's
default ("linear") does; min, max, mean and n are exact. Non-finite values are not added, only counted.
"""

from __future__ import annotations

import math
from array import array

import numpy as np

__all__ = ["LatencyHistogram", "LOW_MS", "HIGH_MS", "REL_WIDTH", "SUMMARY_KEYS"]

LOW_MS = 1e-3
HIGH_MS = 1e5
REL_WIDTH = 0.01
SUMMARY_KEYS = ("n", "p50", "p90", "p99", "max", "mean")
"""The keys of `summary()`: the report's `latency_ms` and each `latency_breakdown_ms` entry."""

_LOG_STEP = math.log1p(REL_WIDTH)
_N_LOG = math.ceil(math.log(HIGH_MS / LOW_MS) / _LOG_STEP)
_N_BUCKETS = _N_LOG + 2  # [0] underflow, [1 .. _N_LOG] log-spaced, [_N_LOG + 1] overflow
_INV_LOG_STEP = 1.0 / _LOG_STEP
_LOG_LOW = math.log(LOW_MS)


class LatencyHistogram:
    """Counts of latencies (ms) in fixed log-spaced buckets, plus exact n, min, max and sum."""

    __slots__ = ("counts", "n", "min", "max", "total", "rejected")

    def __init__(self) -> None:
        self.counts = array("I", bytes(4 * _N_BUCKETS))
        self.n = 0
        self.min = math.inf
        self.max = -math.inf
        self.total = 0.0
        self.rejected = 0
        """Values not added because they were NaN or infinite."""

    def add(self, value_ms: float) -> None:
        """Count one value: O(1), no storage grows."""
        if not math.isfinite(value_ms):
            self.rejected += 1
            return
        if value_ms < LOW_MS:
            i = 0
        elif value_ms >= HIGH_MS:
            i = _N_LOG + 1
        else:
            i = 1 + min(int((math.log(value_ms) - _LOG_LOW) * _INV_LOG_STEP), _N_LOG - 1)
        self.counts[i] += 1
        self.n += 1
        self.total += value_ms
        if value_ms < self.min:
            self.min = value_ms
        if value_ms > self.max:
            self.max = value_ms

    def extend(self, values_ms) -> None:
        for v in values_ms:
            self.add(float(v))

    def _bucket_value(self, i: int) -> float:
        if i == 0:
            return self.min
        if i == _N_LOG + 1:
            return self.max
        return math.exp(_LOG_LOW + (i - 0.5) * _LOG_STEP)  # the bucket's geometric middle

    def quantiles(self, qs) -> list[float | None]:
        """Estimates of the quantiles qs (0..1), numpy.percentile's 'linear' rule on the bucket values."""
        if self.n == 0:
            return [None for _ in qs]
        cum = np.cumsum(np.frombuffer(self.counts, dtype=np.uint32), dtype=np.int64)
        out: list[float | None] = []
        for q in qs:
            h = (self.n - 1) * float(q)
            lo_k = math.floor(h)
            hi_k = min(lo_k + 1, self.n - 1)
            a, b = (self._order_stat(cum, k) for k in (lo_k, hi_k))
            out.append(a + (h - lo_k) * (b - a))
        return out

    def _order_stat(self, cum: np.ndarray, k: int) -> float:
        """The k-th smallest value (0-based), as its bucket's value, within [min, max]."""
        if k == 0:
            return self.min
        if k == self.n - 1:
            return self.max
        i = int(np.searchsorted(cum, k + 1))
        return min(max(self._bucket_value(i), self.min), self.max)

    def summary(self, ndigits: int = 4) -> dict[str, float | int | None]:
        """{n, p50, p90, p99, max, mean} (ms, rounded); None for all but n when empty."""
        if self.n == 0:
            return {"n": 0, "p50": None, "p90": None, "p99": None, "max": None, "mean": None}
        p50, p90, p99 = self.quantiles((0.5, 0.9, 0.99))
        return {
            "n": self.n,
            "p50": round(p50, ndigits),
            "p90": round(p90, ndigits),
            "p99": round(p99, ndigits),
            "max": round(self.max, ndigits),
            "mean": round(self.total / self.n, ndigits),
        }

    def nbytes(self) -> int:
        """Memory held by the counts (fixed)."""
        return self.counts.itemsize * len(self.counts)
