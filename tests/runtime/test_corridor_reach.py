"""runtime.supervisor.corridor_clearance_m drops returns beyond the corridor's reach before its trigonometry
(issue 17, the supervisor's share of a decision): the result must be the one of the plain formula over every
valid return, bit for bit, whatever the revolution holds (near and far returns, no returns, NaN and inf
distances or times, old samples, backward and turning commands)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.lidar.revolution import Revolution
from runtime.supervisor import MAX_CORRIDOR_TURN_RAD, corridor_clearance_m


def oracle_clearance_m(rev, v, omega, *, mount_yaw_deg, half_width_m, length_m, travel_m_s, now_s):
    """The corridor rule over every valid return, one by one (docstring of corridor_clearance_m)."""
    if abs(v) < 1e-3 or length_m <= 0:
        return math.inf
    best = math.inf
    for a, d, t in zip(rev.angle_deg, rev.distance_mm, rev.t_s):
        if not d > 0:
            continue
        r = d * 0.001
        age = 0.0 if now_s is None else max(now_s - t, 0.0)
        theta = math.radians(mount_yaw_deg - a)
        turn = min(max(omega * (r / abs(v)) / 2.0, -MAX_CORRIDOR_TURN_RAD), MAX_CORRIDOR_TURN_RAD)
        if v < 0:
            theta, turn = theta - math.pi, -turn
        x, y = r * math.cos(theta - turn), r * math.sin(theta - turn)
        x_now = x - travel_m_s * age
        if x > 0 and x_now < length_m and abs(y) < half_width_m:
            best = min(best, x_now)
    return best


def random_revolution(rng: np.random.Generator, n: int, *, near_mm: float, t_complete: float = 10.0) -> Revolution:
    angle = np.sort(rng.uniform(0.0, 360.0, n))
    dist = rng.uniform(near_mm, 6000.0, n)
    dist[rng.random(n) < 0.3] = 0.0
    t = t_complete - np.sort(rng.uniform(0.0, 0.3, n))[::-1]
    return Revolution(angle, dist, np.full(n, 15, np.int16), t, t_complete)


@pytest.mark.parametrize("seed", range(40))
def test_clearance_is_the_plain_formula_over_every_return(seed):
    rng = np.random.default_rng(seed)
    rev = random_revolution(rng, int(rng.integers(0, 400)), near_mm=float(rng.choice([50.0, 300.0, 1500.0])))
    v = float(rng.choice([-0.3, -0.05, 0.0, 0.0005, 0.1, 0.3, 0.5]))
    omega = float(rng.uniform(-2.0, 2.0))
    kw = dict(mount_yaw_deg=float(rng.choice([0.0, 90.0, -45.0, 180.0])), half_width_m=0.197,
              length_m=float(rng.uniform(0.0, 1.5)), travel_m_s=float(rng.choice([0.0, abs(v), 0.5])),
              now_s=None if seed % 5 == 0 else 10.0 + float(rng.uniform(0.0, 0.5)))
    got = corridor_clearance_m(rev, v, omega, **kw)
    want = oracle_clearance_m(rev, v, omega, **kw)
    assert got == pytest.approx(want, rel=1e-12, abs=1e-12)


def test_a_return_just_inside_the_reach_of_an_old_sample_counts():
    # a return 2 m ahead measured 1 s ago by a robot going 1.8 m/s: now 0.2 m ahead, inside a 0.5 m corridor
    rev = Revolution(np.array([0.0, 180.0]), np.array([2000.0, 0.0]), np.array([15, 15], np.int16),
                     np.array([9.0, 10.0]), 10.0)
    got = corridor_clearance_m(rev, 0.3, 0.0, mount_yaw_deg=0.0, half_width_m=0.2, length_m=0.5, travel_m_s=1.8,
                               now_s=10.0)
    assert got == pytest.approx(0.2)


@pytest.mark.parametrize("bad", ["nan_distance", "inf_distance", "nan_time", "nan_now"])
def test_non_finite_inputs_give_the_plain_formula_result(bad):
    rev = random_revolution(np.random.default_rng(7), 200, near_mm=100.0)
    now_s = 10.05
    if bad == "nan_distance":
        rev.distance_mm[::7] = np.nan
    elif bad == "inf_distance":
        rev.distance_mm[::7] = np.inf
    elif bad == "nan_time":
        rev.t_s[::5] = np.nan
    else:
        now_s = math.nan
    kw = dict(mount_yaw_deg=0.0, half_width_m=0.197, length_m=0.8, travel_m_s=0.3, now_s=now_s)
    got = corridor_clearance_m(rev, 0.3, 0.4, **kw)
    want = oracle_clearance_m(rev, 0.3, 0.4, **kw)
    assert got == pytest.approx(want, rel=1e-12, abs=1e-12) or (math.isinf(got) and math.isinf(want))
