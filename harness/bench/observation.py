"""`lidarpilot bench observation`: microseconds per revolution of the observation binning.

`bin_revolution` (numpy, what the daemon and the env run) beside `bin_revolution_reference` (plain Python, the
same rule, harness/bench/binning_reference.py), for revolutions of 360, 720 and 1450 samples. `--also
FILE[:NAME]` times another implementation beside them, e.g. a previous one from git:
`git show REV:runtime/observation.py > /tmp/old.py`, then `--also /tmp/old.py`. The inputs look like an A1's
(docs/rplidar.md, "What physical A1 units send"): samples on an even encoder grid, about 40% of them zero (in
runs), valid ones shifted by the triangulation offset -7.9 deg + atan(24 mm / d), angles on 1/64 deg and
distances on 1/4 mm, quality 15 (valid) or 0/15 (zero). Seeded; every implementation is checked to agree with
the reference to the bit on every input before anything is timed.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from harness.bench.binning_reference import bin_revolution_reference
from runtime.contract import ObservationSpec
from runtime.observation import bin_revolution

__all__ = ["main", "a1_like_revolution"]

SIZES = (360, 720, 1450)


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


def _load(arg: str) -> tuple[str, Callable]:
    """FILE[:NAME] -> (label, the function NAME (default bin_revolution) of the Python file FILE)."""
    path, _, name = arg.partition(":")
    mod_spec = importlib.util.spec_from_file_location(f"_bench_also_{abs(hash(arg))}", path)
    if mod_spec is None or mod_spec.loader is None:
        raise SystemExit(f"lidarpilot bench observation: cannot load {path!r}")
    mod = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(mod)
    name = name or "bin_revolution"
    return f"{Path(path).name}:{name}", getattr(mod, name)


def run(sizes=SIZES, *, seed: int = 0, min_time_s: float = 0.5, n_inputs: int = 32,
        also: dict[str, Callable] | None = None) -> list[dict]:
    spec = ObservationSpec()
    rng = np.random.default_rng(seed)
    rows = []
    impls = {"bin_revolution": bin_revolution, **(also or {})}
    for n in sizes:
        inputs = [a1_like_revolution(n, rng) for _ in range(n_inputs)]
        ref_inputs = [(a.tolist(), d.tolist(), q.tolist()) for a, d, q in inputs]
        for (a, d, q), (la, ld, lq) in zip(inputs, ref_inputs):  # same rule, same bits, before anything is timed
            ref = np.asarray(bin_revolution_reference(la, ld, lq, spec), dtype=np.float32)
            for label, fn in impls.items():
                if not np.array_equal(fn(a, d, q, spec).view(np.uint32), ref.view(np.uint32)):
                    raise AssertionError(f"{label} and the reference disagree on a {n}-sample revolution")
        t_ref = _time_per_call(lambda a, d, q: bin_revolution_reference(a, d, q, spec), ref_inputs, min_time_s)
        times = {label: _time_per_call(lambda a, d, q, fn=fn: fn(a, d, q, spec), inputs, min_time_s)
                 for label, fn in impls.items()}
        zeros = float(np.mean([np.mean(d == 0) for _, d, _ in inputs]))
        rows.append({"samples": n, "zero_share": round(zeros, 3), "reference_us": round(t_ref * 1e6, 1),
                     "us": {label: round(t * 1e6, 2) for label, t in times.items()},
                     "speedup": round(t_ref / times["bin_revolution"], 1)})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="lidarpilot bench observation", description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--min-time", type=float, default=0.5, metavar="S", help="timing per function and size")
    ap.add_argument("--also", action="append", default=[], metavar="FILE[:NAME]",
                    help="also time function NAME (default bin_revolution) of the Python file FILE; repeatable")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = ap.parse_args(argv)
    also = dict(_load(x) for x in args.also)
    rows = run(seed=args.seed, min_time_s=args.min_time, also=also)
    if args.json:
        print(json.dumps({"rows": rows, "machine": platform.processor() or platform.machine()}))
        return 0
    print("observation binning, us per revolution (best of 5; A1-like input, ~40% zeros, 181 bins)")
    extra = "".join(f"  {label}" for label in also)
    print(f"{'samples':>8} {'zeros':>6} {'bin_revolution':>15} {'reference':>10} {'speedup':>8}{extra}")
    for r in rows:
        cells = "".join(f"  {r['us'][label]:>{len(label) - 3}.1f} us" for label in also)
        print(f"{r['samples']:>8} {r['zero_share']:>6.0%} {r['us']['bin_revolution']:>12.1f} us"
              f" {r['reference_us']:>7.0f} us {r['speedup']:>7.0f}x{cells}")
    return 0
