"""`lidarpilot bench lidar`: the lidar model against the recordings, and the caster's speed.

1. The statistics of physical A1 recordings (docs/rplidar.md, "What physical A1 units send") computed on the
   model's output, beside the recorded figures.
2. Lidar-model revolutions/s: one world with the vectorised caster, a batch of worlds in one call, and
   the same rays through pymunk's own segment queries (the baseline), in the same run.

With `--clean-revolutions N` and/or `--corrupt-rate R`, instead: the reader's refusals of corrupted
revolutions, offline (harness/bench/lidar_integrity.py): how many of N clean revolutions are refused (must
be under 1 in 10,000), and under `lidar-corrupt:R` how many corrupted revolutions are refused and how much of
the fault window the robot could drive on corrupted data, beside the reader without the checks.

With `--modes`, instead: every profile's scan modes through the real reader against the emulator at the
profile's baud rate (harness/bench/lidar_modes.py): samples/s held, the reader thread's CPU share (the legacy
A1M8 Standard reader beside the A1M8's typical mode) and the share of empty observation bins per revolution.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import pymunk

from sim.body.simulation import Simulation
from sim.lidar.stats import RECORDED, revolution_stats
from sim.world.raycast import cast_rays, cast_rays_batch, pack_worlds
from sim.world.world import paper_world, random_world


def _rays(world, n, rng):
    x, y = world.sample_free_point(rng, 0.3)
    a = np.linspace(0, 2 * math.pi, n, endpoint=False) + rng.uniform(0, 1)
    o = np.column_stack([np.full(n, x), np.full(n, y)])
    return o, np.column_stack([np.cos(a), np.sin(a)])


def _timeit(fn, min_s=0.5) -> float:
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        el = time.perf_counter() - t0
        if el >= min_s:
            return n / el


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="lidarpilot bench lidar", description=__doc__)
    ap.add_argument("--revolutions", type=int, default=160, help="revolutions for the statistics")
    ap.add_argument("--profile", metavar="FILE.toml",
                    help="the statistics of this calibrated lidar profile (lidarpilot calibrate) instead of the "
                    "default model's, beside the recorded figures")
    ap.add_argument("--rays", type=int, default=360, help="rays per revolution for the caster benchmark")
    ap.add_argument("--batch", type=int, default=16, help="worlds in the batched caster call")
    ap.add_argument("--clean-revolutions", type=int, default=0, metavar="N",
                    help="refusals among N clean revolutions through the reader's path (offline)")
    ap.add_argument("--corrupt-rate", type=float, default=0.0, metavar="R",
                    help="lidar-corrupt:R over a fault window: refusals and driving on corrupted data")
    ap.add_argument("--window-s", type=float, default=10.0, help="fault window per world (s)")
    ap.add_argument("--worlds", type=int, default=8, help="seeded worlds (paper room and random arenas)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--modes", action="store_true",
                    help="every profile's scan modes through the reader: samples/s, CPU share, empty bins")
    ap.add_argument("--seconds", type=float, default=10.0, help="--modes: measured seconds per mode (default 10)")
    ap.add_argument("--models", default="", metavar="A,B",
                    help="--modes: the profiles to run (default: every one)")
    args = ap.parse_args(argv)
    if args.modes:
        return _modes(ap, args)
    if args.clean_revolutions < 0 or not 0.0 <= args.corrupt_rate <= 1.0 or args.worlds < 1 or args.window_s <= 0:
        ap.error("--clean-revolutions >= 0, --corrupt-rate in [0, 1], --worlds >= 1, --window-s > 0")
    if args.clean_revolutions or args.corrupt_rate:
        return _integrity(args)

    revs = []
    poses = [(-1.2, -1.2, 0.3), (1.0, -1.3, 2.0), (0.0, 1.2, -1.0), (-1.3, 0.1, 0.0)]
    profile, options, label = None, None, "lidar model A1M8"
    if args.profile:
        from sim.lidar.calibrated import LidarProfileError, load_lidar_profile

        try:
            profile, options = load_lidar_profile(args.profile)
        except LidarProfileError as e:
            ap.exit(2, f"lidarpilot bench lidar: --profile {e}\n")
        label = f"calibrated profile {args.profile} ({profile.name})"
    for seed, pose in enumerate(poses):
        sim = Simulation(paper_world(), pose, seed=seed, lidar_model=profile.name if profile else "A1M8",
                         lidar_options=options)
        if profile is not None:
            sim.lidar.profile = profile  # its beam geometry
        revs += [sim.next_revolution() for _ in range(max(args.revolutions // len(poses), 1))]
    stats = revolution_stats(revs)
    print(f"{label}, paper room, {len(revs)} revolutions, 4 devices: model vs recorded A1M8-R6")
    for k, v in stats.items():
        rec = RECORDED.get(k)
        rec_s = f"{rec[0]:g} .. {rec[1]:g}" if rec else ""
        print(f"  {k:28s} {v:10.4f}   recorded {rec_s}")

    rng = np.random.default_rng(0)
    world = paper_world()
    o, d = _rays(world, args.rays, rng)
    vec = _timeit(lambda: cast_rays(world, o, d))
    worlds = [random_world(i) for i in range(args.batch)]
    segs, circ = pack_worlds(worlds)
    ob = np.stack([_rays(w, args.rays, rng)[0] for w in worlds])
    db = np.stack([_rays(w, args.rays, rng)[1] for w in worlds])
    batch = _timeit(lambda: cast_rays_batch(segs, circ, ob, db)) * args.batch
    space = pymunk.Space()
    sb = space.static_body
    for x0, y0, x1, y1 in world.segments:
        space.add(pymunk.Segment(sb, (x0, y0), (x1, y1), 0.0))
    for c in world.circles:
        space.add(pymunk.Circle(sb, c[2], (c[0], c[1])))
    flt = pymunk.ShapeFilter()
    ends = [((float(a), float(b)), (float(a + 20 * u), float(b + 20 * v))) for (a, b), (u, v) in zip(o, d)]

    def pm():
        for s, e in ends:
            space.segment_query_first(s, e, 0.0, flt)

    pym = _timeit(pm)
    sim = Simulation(paper_world(), (-1.0, -1.0, 0.0), seed=0)
    sim.set_command(0.3, 0.5)
    full = _timeit(lambda: sim.next_revolution())
    print(f"ray casting, {args.rays} rays per revolution (revolutions/s):")
    print(f"  pymunk segment queries (baseline)   {pym:10.0f}")
    print(f"  vectorised numpy, one world         {vec:10.0f}   ({vec / pym:.1f}x)")
    print(f"  vectorised numpy, batch of {args.batch:<3d}      {batch:10.0f}   ({batch / pym:.1f}x)")
    print(f"  full lidar model + physics, A1M8    {full:10.0f}   (~250 samples, robot moving)")
    return 0


def _modes(ap: argparse.ArgumentParser, args) -> int:
    from harness.bench.lidar_modes import run
    from runtime.lidar.profiles import PROFILES

    models = [m.strip() for m in args.models.split(",") if m.strip()] or list(PROFILES)
    unknown = [m for m in models if m not in PROFILES]
    if unknown:
        ap.error(f"--models: unknown lidar model {unknown[0]!r} (known: {', '.join(PROFILES)})")
    if not (math.isfinite(args.seconds) and args.seconds > 0):
        ap.error(f"--seconds must be a positive number of seconds, got {args.seconds:g}")
    return run(models, seconds=args.seconds)


def _integrity(args) -> int:
    from harness.bench.lidar_integrity import clean_revolutions, corrupt_window, report, timed

    bad = False
    if args.clean_revolutions:
        run, wall = timed(clean_revolutions, args.clean_revolutions, args.seed, worlds=args.worlds)
        print(f"clean stream: {args.worlds} worlds (paper room, random arenas), seed {args.seed}, {wall:.1f} s")
        for line in report(run):
            print("  " + line)
        rate = run.clean_refused / max(run.completed, 1)
        bad = rate >= 1e-4
        print(f"  clean refusal rate {rate:.2e} (bound 1e-4): {'FAIL' if bad else 'ok'}")
        for why in run.refusals[:5]:
            print(f"    refused: {why}")
    if args.corrupt_rate:
        print(f"lidar-corrupt:{args.corrupt_rate:g}, {args.window_s:g} s window in each of {args.worlds} worlds")
        for checks, name in ((False, "without the checks (plausibility only)"), (True, "with the checks")):
            run, wall = timed(corrupt_window, args.corrupt_rate, window_s=args.window_s, seed=args.seed,
                              worlds=args.worlds, checks=checks)
            print(f" {name} ({wall:.1f} s):")
            for line in report(run):
                print("  " + line)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
