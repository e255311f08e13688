"""The bounded latency summary (runtime/latency.py): numpy's quantiles within 1%, exact extremes and mean,
fixed memory however many values it has counted."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from runtime.latency import HIGH_MS, LOW_MS, SUMMARY_KEYS, LatencyHistogram

pytestmark = pytest.mark.timeout(60)


@pytest.mark.parametrize("seed,draw", [
    (0, lambda r, n: r.lognormal(0.0, 1.0, n)),  # around 1 ms, a long tail
    (1, lambda r, n: r.uniform(0.2, 60.0, n)),
    (2, lambda r, n: np.concatenate([r.normal(1.5, 0.1, n - n // 50), r.uniform(40, 400, n // 50)])),  # spikes
    (3, lambda r, n: r.exponential(0.01, n) + 0.002),  # microseconds (a stage of the decision)
])
@pytest.mark.parametrize("n", [7, 1000, 50_000])
def test_quantiles_are_within_one_percent_of_numpy_and_extremes_exact(seed, draw, n):
    values = np.abs(draw(np.random.default_rng(seed), n))
    h = LatencyHistogram()
    h.extend(values)
    got = h.quantiles((0.5, 0.9, 0.99))
    want = np.percentile(values, [50, 90, 99])
    assert np.allclose(got, want, rtol=0.01, atol=0), (got, want)
    assert h.n == n and h.min == values.min() and h.max == values.max()
    assert h.total / h.n == pytest.approx(values.mean(), rel=1e-12)


def test_summary_keeps_the_report_keys_and_rounding():
    h = LatencyHistogram()
    assert h.summary() == {"n": 0, "p50": None, "p90": None, "p99": None, "max": None, "mean": None}
    h.extend([1.0, 2.0, 3.0, 4.0])
    s = h.summary()
    assert tuple(s) == SUMMARY_KEYS
    assert s["n"] == 4 and s["max"] == 4.0 and s["mean"] == 2.5
    assert s["p50"] == pytest.approx(2.5, rel=0.01) and s["p99"] == pytest.approx(3.97, rel=0.01)
    one = LatencyHistogram()
    one.add(1.2345678)
    assert one.summary() == {k: (1 if k == "n" else 1.2346) for k in SUMMARY_KEYS}


def test_out_of_range_and_non_finite_values():
    h = LatencyHistogram()
    for v in (0.0, -0.5, LOW_MS / 10, HIGH_MS * 3, float("nan"), float("inf")):
        h.add(v)
    assert h.n == 4 and h.rejected == 2
    assert h.min == -0.5 and h.max == HIGH_MS * 3
    assert h.quantiles((0.0, 1.0)) == [-0.5, HIGH_MS * 3]
    lo, hi = h.quantiles((0.4, 0.99))
    assert -0.5 <= lo <= hi <= HIGH_MS * 3


def test_memory_is_fixed_however_many_values_are_added():
    h = LatencyHistogram()
    size = h.nbytes()
    assert size < 8 * 1024, "a few kB"
    rng = np.random.default_rng(5)
    values = [float(v) for v in rng.lognormal(0.0, 2.0, 100_000)]
    h.extend(values[:1000])
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        for v in values:
            h.add(v)
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename")
                if s.traceback[0].filename.endswith("latency.py"))
    assert grown < 1024, f"{grown} bytes allocated and kept by 100k adds"
    assert h.nbytes() == size and h.n == 101_000
