"""Fuzzing the lidar path: frame decoder, revolution assembler, observation builder (harness/fuzz/lidar.py states
each property; here hypothesis draws the inputs, a bounded derandomised number per test)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from harness.fuzz import lidar
from harness.fuzz.lidar import SPECS, lidar_stream
from runtime.contract import ObservationSpec
from runtime.lidar.stream import ScanStream
from runtime.observation import build_observation
from tests.fuzzing import check, cuts, fuzz, mutated_bytes, revolutions, special

T = {t.name: t for t in lidar.TARGETS}
STREAM = lidar_stream()


def test_the_valid_stream_gives_three_plausible_revolutions():
    """The seed every mutation starts from is a real stream: the checks see accepted revolutions, not only
    refusals (through the reader's own path, integrity checks included)."""
    fed = ScanStream(lidar.LIDAR).feed(STREAM, 1.0)
    assert fed.bad is None and [c.why for c in fed.completed] == [None, None, None]


@fuzz(300)
@given(mutated_bytes(STREAM), cuts())
def test_decoder_on_mutated_streams(data, blocks):
    assert check(T["lidar_decoder"], (data, blocks)) == "ok"


@fuzz(100)
@given(st.binary(max_size=3000), cuts())
def test_decoder_on_random_bytes(data, blocks):
    assert check(T["lidar_decoder"], (data, blocks)) == "ok"


@fuzz(300)
@given(mutated_bytes(STREAM), cuts())
def test_assembler_publishes_only_plausible_revolutions(data, blocks):
    assert check(T["lidar_assembler"], (data, blocks)) == "ok"


# --- observation ----------------------------------------------------------------------------------------------

poses = st.lists(special, min_size=3, max_size=3)


@fuzz(400)
@given(revolutions(), poses, poses, st.sampled_from(SPECS))
def test_observation_is_finite_and_in_range_whatever_the_samples(rev, pose, goal, spec):
    """No NaN reaches the network: NaN, infinite, zero, negative and huge distances and angles, non-finite
    poses, on the default spec and on edge specs (one bin per side, a subnormal range)."""
    angle, dist, quality = rev
    assert check(T["observation"], (angle, dist, quality, pose, goal[:2], spec)) == "ok"


def test_a_subnormal_range_span_gives_no_infinity():
    """Regression (found by this fuzzing): with max_range_m - min_range_m subnormal, 1 / span overflowed and an
    empty revolution read +inf in every bin (0 * inf: NaN, for a bin at min range)."""
    spec = ObservationSpec(min_range_m=0.0, max_range_m=5e-324)
    for dist in ([0.0], [100.0]):
        obs = build_observation([10.0], dist, None, (0.0, 0.0, 0.0), (1.0, 0.0), spec)
        assert np.all(np.isfinite(obs)) and np.all((obs[:-1] >= 0) & (obs[:-1] <= 1))


def test_arrays_of_different_lengths_are_the_one_refusal():
    spec = ObservationSpec()
    with pytest.raises(ValueError, match="angle_deg and distance_mm differ"):
        build_observation([1.0, 2.0], [500.0], None, (0, 0, 0), (1, 0), spec)
    with pytest.raises(ValueError, match="quality and angle_deg differ in length: 1 != 2"):
        build_observation([1.0, 2.0], [500.0, 600.0], [15], (0, 0, 0), (1, 0), spec)
