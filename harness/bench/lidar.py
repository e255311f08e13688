"""`lidarpilot bench lidar`: the lidar model against the recordings, and the caster's speed.

1. The statistics of physical A1 recordings (docs/rplidar.md, "What physical A1 units send") computed on the
   model's output, beside the recorded figures.
2. Lidar-model revolutions/s: one world with the vectorised caster, a batch of worlds in one call, and
   the same rays through pymunk's own segment queries (the baseline), in the same run.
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
    ap.add_argument("--rays", type=int, default=360, help="rays per revolution for the caster benchmark")
    ap.add_argument("--batch", type=int, default=16, help="worlds in the batched caster call")
    args = ap.parse_args(argv)

    revs = []
    poses = [(-1.2, -1.2, 0.3), (1.0, -1.3, 2.0), (0.0, 1.2, -1.0), (-1.3, 0.1, 0.0)]
    for seed, pose in enumerate(poses):
        sim = Simulation(paper_world(), pose, seed=seed)
        revs += [sim.next_revolution() for _ in range(max(args.revolutions // len(poses), 1))]
    stats = revolution_stats(revs)
    print(f"lidar model A1M8, paper room, {len(revs)} revolutions, 4 devices: model vs recorded A1M8-R6")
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


if __name__ == "__main__":
    raise SystemExit(main())
