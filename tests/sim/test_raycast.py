"""The vectorised caster agrees with pymunk's own segment queries to 1e-9 m."""

import math

import numpy as np
import pymunk
import pytest

from sim.world.raycast import cast_rays, cast_rays_batch, pack_worlds
from sim.world.world import paper_world, random_world


def pymunk_space(world):
    space = pymunk.Space()
    sb = space.static_body
    for x0, y0, x1, y1 in world.segments[:4]:
        space.add(pymunk.Segment(sb, (x0, y0), (x1, y1), 0.0))
    for c in world.circles:
        space.add(pymunk.Circle(sb, c[2], (c[0], c[1])))
    for b in world.boxes:
        space.add(pymunk.Poly(sb, [tuple(p) for p in b.corners()], radius=0.0))
    return space


@pytest.mark.parametrize("world", [paper_world(), random_world(1), random_world(5), random_world(11)],
                         ids=lambda w: w.name)
def test_matches_pymunk_segment_query(world):
    rng = np.random.default_rng(0)
    space = pymunk_space(world)
    origins, dirs = [], []
    while len(origins) < 400:
        x, y = world.sample_free_point(rng, 0.05)
        a = rng.uniform(-math.pi, math.pi)
        origins.append((x, y))
        dirs.append((math.cos(a), math.sin(a)))
    origins, dirs = np.array(origins), np.array(dirs)
    ranges, cos_inc = cast_rays(world, origins, dirs)
    far = 20.0
    for (x, y), (dx, dy), r in zip(origins, dirs, ranges):
        q = space.segment_query_first((x, y), (x + far * dx, y + far * dy), 0.0, pymunk.ShapeFilter())
        assert q is not None and math.isfinite(r)
        assert abs(q.alpha * far - r) < 1e-9, (x, y, dx, dy, q.alpha * far, r)
    assert np.all((cos_inc >= 0) & (cos_inc <= 1 + 1e-12))


def test_incidence_head_on_and_grazing():
    w = paper_world()
    o = np.array([[0.0, 0.0], [-1.9, 1.99]])
    d = np.array([[1.0, 0.0], [math.cos(0.02), math.sin(0.02)]])
    r, c = cast_rays(w, o, d)
    assert r[0] == pytest.approx(2.0) and c[0] == pytest.approx(1.0)
    assert r[1] == pytest.approx(0.01 / math.sin(0.02)) and c[1] == pytest.approx(math.sin(0.02))  # grazing


def test_max_range_and_batch():
    worlds = [paper_world(), random_world(2), random_world(3)]
    segs, circ = pack_worlds(worlds)
    rng = np.random.default_rng(1)
    o = np.zeros((3, 50, 2))
    a = rng.uniform(-math.pi, math.pi, (3, 50))
    d = np.stack([np.cos(a), np.sin(a)], -1)
    rb, _ = cast_rays_batch(segs, circ, o, d)
    for i, w in enumerate(worlds):
        ri, _ = cast_rays(w, o[i], d[i])
        np.testing.assert_allclose(rb[i], ri, atol=1e-12)
    r, _ = cast_rays(paper_world(), np.zeros((1, 2)), np.array([[1.0, 0.0]]), max_range_m=1.0)
    assert np.isinf(r[0])
