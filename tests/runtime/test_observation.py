"""The observation contract: binning rule, goal features, and its invariants (hypothesis)."""

import dataclasses
import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from harness.bench.binning_reference import bin_revolution_reference
from runtime.contract import ObservationSpec
from runtime.observation import bin_revolution, build_observation, goal_features, observation_bounds

SPEC = ObservationSpec()

floats_any = st.floats(allow_nan=True, allow_infinity=True, width=64)
angle = st.floats(min_value=0.0, max_value=359.984375, allow_nan=False)
dist = st.floats(min_value=0.0, max_value=16000.0, allow_nan=False)


def _rev(draw_angles, draw_dists):
    return np.asarray(draw_angles, float), np.asarray(draw_dists, float)


def test_bin_layout_right_ahead_left():
    # lidar angles are clockwise: 90 deg cw = the robot's right = bin 0; 270 cw = left = bin 180
    spec = ObservationSpec(empty_bin_rule="max")
    for lidar_angle, expected_bin in [(0.0, 90), (90.0, 0), (270.0, 180), (45.0, 45), (359.0, 91)]:
        b = bin_revolution([lidar_angle], [1000.0], [15], spec)
        assert np.argmin(b) == expected_bin, lidar_angle
        assert b[expected_bin] == pytest.approx((1.0 - 0.15) / (3.5 - 0.15), rel=1e-6)


def test_minimum_valid_distance_per_bin_and_zero_is_no_return():
    b = bin_revolution([0.1, 0.2, 0.3], [2000.0, 0.0, 1500.0], [15, 0, 15], ObservationSpec(empty_bin_rule="max"))
    assert b[90] == pytest.approx((1.5 - 0.15) / 3.35, rel=1e-6)
    assert np.all(np.delete(b, 90) == 1.0)


def test_empty_bin_between_two_near_returns_reads_near():
    # two near returns at bins 80 and 100, nothing between: the gap must not read as free space
    spec = ObservationSpec()
    b = bin_revolution([10.0, 350.0], [500.0, 600.0], None, spec)
    near = (0.5 - 0.15) / 3.35
    assert np.all(b[80:91] <= (0.6 - 0.15) / 3.35 + 1e-6)
    assert b[85] == pytest.approx(near, rel=1e-6)
    assert b[90] == pytest.approx(near, rel=1e-6)  # tie (10 bins each way): the nearer of the two
    assert b.max() <= (0.6 - 0.15) / 3.35 + 1e-6


def test_max_rule_reads_gaps_as_free():
    b = bin_revolution([10.0, 350.0], [500.0, 600.0], None, ObservationSpec(empty_bin_rule="max"))
    assert b[90] == 1.0


def test_clipping_to_range():
    b = bin_revolution([0.0, 90.0], [50.0, 9000.0], None, ObservationSpec(empty_bin_rule="max"))
    assert b[90] == 0.0  # 5 cm -> clipped up to min range -> 0
    assert b[0] == 1.0


def test_empty_revolution_reads_max_range():
    for a, d in [([], []), ([10.0, 20.0], [0.0, 0.0]), ([180.0], [1000.0])]:  # 180 cw is behind the robot
        b = bin_revolution(a, d, None, SPEC)
        assert b.shape == (181,) and np.all(b == 1.0)


def test_quality_threshold():
    spec = ObservationSpec(min_quality=10, empty_bin_rule="max")
    b = bin_revolution([0.0, 1.0], [1000.0, 2000.0], [5, 15], spec)
    assert b[90] == 1.0 and b[89] < 1.0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(angle, dist), max_size=400), st.sampled_from(["nearest", "max"]))
def test_vectorised_equals_reference(samples, rule):
    spec = ObservationSpec(empty_bin_rule=rule)
    a = [s[0] for s in samples]
    d = [s[1] for s in samples]
    np.testing.assert_allclose(bin_revolution(a, d, None, spec), bin_revolution_reference(a, d, None, spec),
                               atol=1e-6)


# --- bit-for-bit: bin_revolution == the plain-Python reference (harness/bench/binning_reference.py) -----------
# Policies are trained on this output, so no change to bin_revolution may move a single bit: not at a bin
# boundary, not for NaN/inf/negative/huge values, not for any spec.


def _ulps(x: float, k: int) -> float:
    for _ in range(abs(k)):
        x = math.nextafter(x, math.inf if k > 0 else -math.inf)
    return x


@st.composite
def specs(draw):
    n = draw(st.one_of(st.just(181), st.integers(min_value=2, max_value=400)))
    fov = draw(st.one_of(st.sampled_from([180.0, 360.0, 90.0, 270.0, 359.5, 1.0]),
                         st.floats(min_value=0.5, max_value=360.0)))
    mount = draw(st.one_of(st.sampled_from([0.0, 180.0, -90.0, 90.0, 7.9, -180.0, 540.0, 1e9 + 0.1, -36000.3]),
                           st.floats(min_value=-720.0, max_value=720.0)))
    lo, hi = draw(st.sampled_from([(0.15, 3.5), (0.0, 12.0), (0.2, 6.0), (0.1, 0.35), (1.0 / 3.0, 2.0 / 3.0)]))
    return ObservationSpec(n_bins=n, fov_deg=fov, mount_yaw_deg=mount, min_range_m=lo, max_range_m=hi,
                           empty_bin_rule=draw(st.sampled_from(["nearest", "max"])),
                           min_quality=draw(st.sampled_from([0, 0, 10])))


@st.composite
def adversarial_angle(draw, spec, wild):
    """Angles where rounding decides: bin boundaries of this spec (a few ulps either side), 1/64 deg and
    half-degree grids, 0 and just below 360; `wild` adds anything else a float can be (negative, >= 360, NaN)."""
    w = spec.bin_width_deg
    k = draw(st.integers(min_value=-1, max_value=spec.n_bins + 1))
    boundary = (spec.mount_yaw_deg - (k * w - spec.fov_deg / 2 - w / 2)) % 360.0
    tame = [
        st.integers(min_value=-64, max_value=64).map(lambda u: _ulps(boundary, u)).filter(lambda x: 0 <= x < 360),
        st.integers(min_value=0, max_value=360 * 64 - 1).map(lambda q: q / 64),
        st.integers(min_value=0, max_value=719).map(lambda h: h / 2),
        st.sampled_from([0.0, -0.0, _ulps(360.0, -1), 5e-324]),
        st.floats(min_value=0.0, max_value=360.0, exclude_max=True),
    ]
    extra = [floats_any, st.sampled_from([360.0, -5e-324, -0.5, 720.25, 1e300])] if wild else []
    return draw(st.one_of(*tame, *extra))


adversarial_dist = st.one_of(
    st.integers(min_value=0, max_value=16000 * 4).map(lambda q: q / 4),  # the driver's 1/4 mm grid
    st.sampled_from([0.0, -0.0, 150.0, 3500.0, 6000.0, 12000.0, 1e300, 5e-324, -1.0, math.inf, -math.inf, math.nan]),
    st.tuples(st.sampled_from([150.0, 3500.0, 100.0, 350.0, 200.0]), st.integers(-3, 3)).map(lambda t: _ulps(*t)),
    floats_any,
)
adversarial_quality = st.one_of(st.integers(min_value=0, max_value=63), st.floats(allow_nan=True))


@st.composite
def revolutions(draw):
    spec = draw(specs())
    wild = draw(st.booleans())
    size = draw(st.sampled_from([0, 1, 2, 5, 40, 200, 400]))
    samples = draw(st.lists(st.tuples(adversarial_angle(spec, wild), adversarial_dist, adversarial_quality),
                            min_size=min(size, 5), max_size=size))
    with_quality = draw(st.booleans())
    return spec, samples, with_quality, wild


def _assert_same_bits(a, d, q, spec):
    got = bin_revolution(a, d, q, spec)
    ref = np.asarray(bin_revolution_reference(a, d, q, spec), dtype=np.float32)
    assert got.dtype == np.float32 and got.shape == (spec.n_bins,)
    np.testing.assert_array_equal(got.view(np.uint32), ref.view(np.uint32))


@settings(max_examples=400, deadline=None)
@given(revolutions())
def test_bit_identical_to_reference_on_adversarial_input(rev):
    spec, samples, with_quality, wild = rev
    a = [s[0] for s in samples]
    d = [s[1] for s in samples]
    q = [s[2] for s in samples] if with_quality else None
    _assert_same_bits(a, d, q, spec)  # lists, as the reference takes them
    arrays = [np.asarray(a, float), np.asarray(d, float)] + ([np.asarray(q, float)] if with_quality else [None])
    before = [None if x is None else x.copy() for x in arrays]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # it warns about nothing, whatever the input
        got = bin_revolution(*arrays, spec)
    ref = np.asarray(bin_revolution_reference(a, d, q, spec), dtype=np.float32)
    np.testing.assert_array_equal(got.view(np.uint32), ref.view(np.uint32))  # float64 arrays, as the env passes
    for x, x0 in zip(arrays, before):  # and it leaves the caller's arrays alone
        assert x is None or np.array_equal(x, x0, equal_nan=True)


@pytest.mark.parametrize("spec", [
    ObservationSpec(),
    ObservationSpec(empty_bin_rule="max"),
    ObservationSpec(n_bins=37, fov_deg=250.0, mount_yaw_deg=33.3),
    ObservationSpec(n_bins=361, fov_deg=360.0, mount_yaw_deg=-90.0),
    ObservationSpec(n_bins=2, fov_deg=360.0, mount_yaw_deg=-200.7, empty_bin_rule="max"),
    ObservationSpec(n_bins=240, fov_deg=359.0, mount_yaw_deg=180.0, min_range_m=0.0, max_range_m=12.0),
])
def test_every_bin_boundary_is_bit_identical(spec):
    # The lidar angle of each bin edge (and of the edges just outside the field of view), a few ulps either
    # side: where the rule's rounding decides the bin. One sample per revolution, so each lands in a bin alone.
    w = spec.bin_width_deg
    edges = [(spec.mount_yaw_deg - (k * w - spec.fov_deg / 2 - w / 2)) % 360.0 for k in range(-1, spec.n_bins + 2)]
    angles = sorted({_ulps(e, u) for e in edges for u in range(-3, 4)})
    max_spec = dataclasses.replace(spec, empty_bin_rule="max")  # same bins; the reference's fill is O(n^2)
    nearest_spec = dataclasses.replace(spec, empty_bin_rule="nearest")
    for x in angles:
        _assert_same_bits([x], [1234.5], None, max_spec)
        # 'nearest' with one sample: every bin copies it (or reads max range if it is out of view)
        alone = bin_revolution([x], [1234.5], None, max_spec)
        np.testing.assert_array_equal(bin_revolution([x], [1234.5], None, nearest_spec),
                                      np.full(spec.n_bins, alone.min()))


@pytest.mark.parametrize("rule", ["nearest", "max"])
def test_invalid_samples_and_odd_angles_match_the_reference(rule):
    spec = ObservationSpec(empty_bin_rule=rule, min_quality=10)
    # the first 8 are invalid: no return, negative, NaN, inf distances, quality 9 and NaN (below min_quality)
    a = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 30.0, -20.0, 400.0, math.nan, math.inf, 360.0, -0.0, 8.0]
    d = [0.0, -0.0, -5.0, math.nan, math.inf, -math.inf, 800.0, 900.0, 1500.0, 700.0, 900.0, 300.0, 300.0, 640.0,
         2500.0, 1e-320]
    q = [15, 15, 15, 15, 15, 15, 9, math.nan, 10, 15, 15, 15, 15, 15, 15, 15]
    _assert_same_bits(a, d, q, spec)
    _assert_same_bits(a, d, None, spec)
    nothing = bin_revolution(a[:8], d[:8], q[:8], spec)  # no valid sample at all
    assert np.all(nothing == 1.0)
    _assert_same_bits(a[:8], d[:8], q[:8], spec)


def test_angles_outside_0_360_follow_the_rule():
    spec = ObservationSpec(empty_bin_rule="max")
    for a in ([400.0, 10.0], [-30.0, 10.0], [math.nan, 10.0], [360.0, 10.0], [-0.0, 10.0]):
        _assert_same_bits(a, [1000.0, 2000.0], None, spec)
    b = bin_revolution([400.0], [1000.0], None, spec)  # 400 cw = 40 cw: the robot's right, bin 50
    assert np.argmin(b) == 50


def test_nearest_fill_ties_and_edges():
    spec = ObservationSpec()
    lo, span = spec.min_range_m, spec.max_range_m - spec.min_range_m
    # bins 10 and 14 non-empty (lidar angles 80 and 76): bin 12 is a tie and takes the nearer of the two
    b = bin_revolution([80.0, 76.0], [2000.0, 1000.0], None, spec)
    assert b[12] == np.float32((1.0 - lo) * (1.0 / span))
    assert np.all(b[:12] == b[10]) and np.all(b[13:] == b[14])
    _assert_same_bits([80.0, 76.0], [2000.0, 1000.0], None, spec)
    _assert_same_bits([90.0], [500.0], None, spec)  # one sample at bin 0: every bin copies it
    _assert_same_bits([270.0, 269.5, 90.5], [500.0, 700.0, 800.0], None, spec)  # the last bin, both edges


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(angle, dist), min_size=1, max_size=300), st.randoms(use_true_random=False))
def test_sample_order_never_matters(samples, rnd):
    a = np.array([s[0] for s in samples])
    d = np.array([s[1] for s in samples])
    perm = list(range(len(samples)))
    rnd.shuffle(perm)
    np.testing.assert_array_equal(bin_revolution(a, d, None, SPEC), bin_revolution(a[perm], d[perm], None, SPEC))


@settings(max_examples=150, deadline=None)
@given(
    st.lists(st.tuples(angle, dist), max_size=300),
    st.integers(min_value=-720, max_value=720),
)
def test_mount_rotation_maps_consistently(samples, k):
    # Turning the lidar k degrees counter-clockwise on the robot makes the same world point appear k
    # degrees further clockwise: spec(mount=k) on angles+k == spec(mount=0) on angles.
    a = np.array([s[0] for s in samples])
    d = np.array([s[1] for s in samples])
    base = bin_revolution(a, d, None, ObservationSpec(mount_yaw_deg=0.0))
    rotated = bin_revolution(np.mod(a + k, 360.0), d, None, ObservationSpec(mount_yaw_deg=float(k)))
    np.testing.assert_allclose(rotated, base, atol=1e-6)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(floats_any, floats_any, floats_any), max_size=200))
def test_output_always_finite_and_in_range(samples):
    a = [s[0] for s in samples]
    d = [s[1] for s in samples]
    q = [s[2] for s in samples]
    for spec in (SPEC, ObservationSpec(min_quality=5)):
        b = bin_revolution(a, d, q, spec)
        assert b.dtype == np.float32 and b.shape == (181,)
        assert np.all(np.isfinite(b)) and np.all((b >= 0) & (b <= 1))


@settings(max_examples=300, deadline=None)
@given(st.tuples(floats_any, floats_any, floats_any), st.tuples(floats_any, floats_any))
def test_goal_features_finite_and_in_range(pose, goal):
    g = goal_features(pose, goal, SPEC)
    assert g.dtype == np.float32 and np.all(np.isfinite(g))
    assert 0.0 <= g[0] <= 1.0 and -1.0 <= g[1] <= 1.0


def test_goal_features_robot_frame():
    # goal 1 m ahead-left at 45 deg of a robot facing north
    g = goal_features((0.0, 0.0, math.pi / 2), (-1.0, 1.0), SPEC)
    assert g[0] == pytest.approx(math.sqrt(2) / SPEC.max_goal_distance_m, rel=1e-6)
    assert g[1] == pytest.approx(0.25, rel=1e-6)  # +45 deg (left, CCW) / 180
    g = goal_features((0.0, 0.0, 0.0), (0.0, -2.0), SPEC)
    assert g[1] == pytest.approx(-0.5, rel=1e-6)  # to the right
    assert goal_features((0, 0, 0), (100.0, 0), SPEC)[0] == 1.0


def test_build_observation_layout_and_bounds():
    obs = build_observation([0.0], [1000.0], [15], (0, 0, 0), (1.0, 0.0), SPEC)
    low, high = observation_bounds(SPEC)
    assert obs.shape == (183,) and obs.dtype == np.float32
    assert np.all(obs >= low) and np.all(obs <= high)
    assert obs[181] == pytest.approx(1 / SPEC.max_goal_distance_m) and obs[182] == 0.0


def test_mismatched_lengths_rejected():
    with pytest.raises(ValueError, match="differ in length"):
        bin_revolution([1.0, 2.0], [1.0], None, SPEC)
