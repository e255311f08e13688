"""`lidarpilot bench observation`: microseconds per revolution of the observation binning.

`bin_revolution` (numpy, what the daemon and the env run) beside its previous implementation (the plain numpy
version, `observation._bin_revolution_exact`, which the fast path falls back to) and `bin_revolution_reference`
(plain Python, the same rule), for revolutions of 360, 720 and 1450 samples. The inputs look like an A1's
(see ../shared/reference/rplidar-real-data.md): samples on an even encoder grid, about 40% of them zero (in
runs), valid ones shifted by the triangulation offset -7.9 deg + atan(24 mm / d), angles on 1/64 deg and
distances on 1/4 mm, quality 15 (valid) or 0/15 (zero). Seeded; the three are checked to agree to the bit on
every input before they are timed. Target: under 20 us per 360-sample revolution.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time

import numpy as np

from runtime.contract import ObservationSpec
from runtime.observation import _bin_revolution_exact, bin_revolution, bin_revolution_reference

__all__ = ["main", "a1_like_revolution"]

SIZES = (360, 720, 1450)
TARGET_US_360 = 20.0


def _bin_revolution_v0(angle_deg, distance_mm, quality, spec: ObservationSpec) -> np.ndarray:
    """The previous implementation, which the fast path falls back to and is checked against."""
    a = np.asarray(angle_deg, dtype=np.float64).ravel()
    d = np.asarray(distance_mm, dtype=np.float64).ravel()
    return _bin_revolution_exact(a, d, quality, spec)


def a1_like_revolution(n: int, rng: np.random.Generator, zero_share: float = 0.42):
    """(angle_deg, distance_mm, quality) of one A1-like revolution with n samples."""
    start = rng.uniform(354.0, 359.0)
    grid = (start + np.arange(n) * (360.0 / n)) % 360.0
    # zeros in runs (mean length 5), stationary share zero_share: a two-state Markov chain
    p_leave_zero = 1.0 / 5.0
    p_enter_zero = p_leave_zero * zero_share / (1.0 - zero_share)
    zero = np.empty(n, dtype=bool)
    state = rng.random() < zero_share
    u = rng.random(n)
    for i in range(n):
        zero[i] = state
        state = (u[i] >= p_leave_zero) if state else (u[i] < p_enter_zero)
    # a room-like range profile: smooth walls 0.3-4 m with a few near obstacles
    phase = rng.uniform(0, 2 * np.pi, 3)
    k = np.arange(n) * (2 * np.pi / n)
    d_m = 1.8 + 0.9 * np.sin(k + phase[0]) + 0.5 * np.sin(3 * k + phase[1]) + 0.3 * np.sin(7 * k + phase[2])
    d_m = np.clip(d_m, 0.3, 4.0)
    d_mm = np.round(d_m * 1000.0 * 4) / 4
    offset = -7.9 + np.degrees(np.arctan(24.0 / d_mm))
    angle = np.where(zero, grid, (grid + offset) % 360.0)
    angle = np.round(angle * 64) / 64 % 360.0
    dist = np.where(zero, 0.0, d_mm)
    quality = np.where(zero, np.where(rng.random(n) < 1 / 3, 0, 15), 15).astype(np.int16)
    return angle, dist, quality


def _time_per_call(fn, inputs, min_time_s: float) -> float:
    """Seconds per call: the best of 5 batches, each cycling over the inputs for at least min_time_s / 5."""
    best = math.inf
    for _ in range(5):
        calls = 0
        t0 = time.perf_counter()
        while True:
            for a, d, q in inputs:
                fn(a, d, q)
            calls += len(inputs)
            dt = time.perf_counter() - t0
            if dt >= min_time_s / 5:
                break
        best = min(best, dt / calls)
    return best


def run(sizes=SIZES, *, seed: int = 0, min_time_s: float = 0.5, n_inputs: int = 32) -> list[dict]:
    spec = ObservationSpec()
    rng = np.random.default_rng(seed)
    rows = []
    for n in sizes:
        inputs = [a1_like_revolution(n, rng) for _ in range(n_inputs)]
        for a, d, q in inputs:  # same rule, same bits, before anything is timed
            fast = bin_revolution(a, d, q, spec)
            ref = np.asarray(bin_revolution_reference(a.tolist(), d.tolist(), q.tolist(), spec), dtype=np.float32)
            if not (np.array_equal(fast, ref) and np.array_equal(fast, _bin_revolution_v0(a, d, q, spec))):
                raise AssertionError(f"bin_revolution, its previous version and the reference disagree on a "
                                     f"{n}-sample revolution")
        ref_inputs = [(a.tolist(), d.tolist(), q.tolist()) for a, d, q in inputs]
        t_fast = _time_per_call(lambda a, d, q: bin_revolution(a, d, q, spec), inputs, min_time_s)
        t_v0 = _time_per_call(lambda a, d, q: _bin_revolution_v0(a, d, q, spec), inputs, min_time_s)
        t_ref = _time_per_call(lambda a, d, q: bin_revolution_reference(a, d, q, spec), ref_inputs, min_time_s)
        zeros = float(np.mean([np.mean(d == 0) for _, d, _ in inputs]))
        rows.append({"samples": n, "zero_share": round(zeros, 3), "vectorised_us": round(t_fast * 1e6, 2),
                     "previous_us": round(t_v0 * 1e6, 1), "reference_us": round(t_ref * 1e6, 1),
                     "speedup": round(t_ref / t_fast, 1), "speedup_vs_previous": round(t_v0 / t_fast, 1)})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="lidarpilot bench observation", description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--min-time", type=float, default=0.5, metavar="S", help="timing per function and size")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = ap.parse_args(argv)
    rows = run(seed=args.seed, min_time_s=args.min_time)
    r360 = next(r for r in rows if r["samples"] == 360)
    ok = r360["vectorised_us"] < TARGET_US_360
    if args.json:
        print(json.dumps({"rows": rows, "target_us_360": TARGET_US_360, "met": ok,
                          "machine": platform.processor() or platform.machine()}))
        return 0
    print("observation binning, us per revolution (best of 5; A1-like input, ~40% zeros, 181 bins)")
    print(f"{'samples':>8} {'zeros':>6} {'bin_revolution':>15} {'reference':>10} {'speedup':>8} {'previous':>9}"
          f" {'gain':>6}")
    for r in rows:
        print(f"{r['samples']:>8} {r['zero_share']:>6.0%} {r['vectorised_us']:>12.1f} us {r['reference_us']:>7.0f} us"
              f" {r['speedup']:>7.0f}x {r['previous_us']:>6.1f} us {r['speedup_vs_previous']:>5.1f}x")
    verdict = "met" if ok else "NOT met"
    print(f"target: < {TARGET_US_360:g} us for 360 samples: {verdict} ({r360['vectorised_us']:.1f} us)")
    return 0
