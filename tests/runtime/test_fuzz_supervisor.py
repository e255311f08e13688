"""Fuzzing the supervisor (harness/fuzz/supervisor.py states the properties): damaged revolutions under every
reader state, base fault and command never give a non-finite, unlimited or stopped-but-moving command, and a
revolution without a single return never drives."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from firmware_bridge.base import BaseState
from harness.fuzz import supervisor
from harness.fuzz.lidar import LIDAR
from harness.fuzz.supervisor import COMMANDS, STATES
from runtime.config import SupervisorSettings
from runtime.lidar.revolution import Revolution
from runtime.stops import valid_returns_floor
from runtime.supervisor import LidarView, Supervisor
from tests.fuzzing import check, fuzz, revolutions

TARGET = supervisor.TARGETS[0]


@st.composite
def supervisor_cases(draw):
    angle, dist, quality = draw(revolutions())
    n = len(angle)
    return {
        "angle": angle, "dist": dist, "quality": np.zeros(n, np.int64) if quality is None else quality,
        "state": draw(st.sampled_from(STATES)),
        "base": BaseState(alive=draw(st.booleans()), link_degraded=draw(st.booleans()), bumper=draw(st.booleans())),
        "proposed": draw(st.none() | st.sampled_from([tuple(c) for c in COMMANDS])),
        "alternatives": draw(st.permutations([tuple(c) for c in COMMANDS])),
        "age_s": draw(st.sampled_from([0.001, 0.05, 0.3, 10.0])),
        "goal_reached": draw(st.booleans()),
    }


@fuzz(300)
@given(supervisor_cases())
def test_supervisor_commands_are_finite_and_limited_whatever_the_revolution(case):
    assert check(TARGET, case) == "ok"


nothing = st.sampled_from([0.0, -0.0, -1.0, math.nan, -math.inf, -1e300])


@fuzz(100)
@given(st.integers(150, 450).flatmap(lambda n: st.lists(nothing, min_size=n, max_size=n)),
       st.sampled_from([tuple(c) for c in COMMANDS[:-1]]))
def test_a_revolution_without_a_return_never_drives(dist, proposed):
    """A covered lens (every sample 0) or samples that are none (NaN, negative) with the lidar otherwise fine:
    plausible angles, a fresh revolution, a healthy base. Before the lidar_blind rule this drove at 0.3 m/s."""
    n = len(dist)
    angle = np.arange(n) * (360.0 / n)
    rev = Revolution(angle, np.asarray(dist), np.full(n, 15, np.int16), np.full(n, 10.0), 10.0)
    sup = Supervisor(SupervisorSettings())
    view = LidarView("ok", 1, 0.125, valid_returns_floor(LIDAR))
    with np.errstate(all="ignore"):
        v = sup.decide(10.01, view, rev, 1, BaseState(alive=True), proposed, alternatives=[proposed])
    assert v.is_stop and (v.v_m_s, v.omega_rad_s) == (0.0, 0.0)
