"""The decision window rule (runtime/lidar/window.py): the FOV's arc in device angles, the close test on a
triangulating device's reported angles (never early, once per revolution), and its figures."""

import dataclasses
import math

import numpy as np
import pytest

from runtime.contract import ContractError, ObservationSpec, PolicyContract
from runtime.lidar.profiles import get_profile
from runtime.lidar.window import (
    GRID_SLACK_DEG,
    WIDEST_MARGIN_DEG,
    FovWindow,
    WindowCloser,
    close_margin_deg,
)
from runtime.observation import bin_revolution

A1 = get_profile("A1M8")
SPEC = ObservationSpec()
FORWARD = FovWindow.for_spec(SPEC, profile=A1)


def test_forward_mount_fov_180_opens_at_270_and_closes_at_90_across_the_start_flag():
    w = FORWARD
    assert (w.open_deg, w.close_deg, w.span_deg) == (270.0, 90.0, 180.0)
    assert w.crosses_start_flag and not w.full
    assert w.edge_deg == 0.5
    assert w.margin_deg == pytest.approx(7.9 + GRID_SLACK_DEG)  # A1M8: the far returns' lag + slack
    assert w.close_at_deg == pytest.approx(90.0 + 0.5 + w.margin_deg)


def test_mount_yaw_moves_the_window():
    back = FovWindow.for_spec(SPEC, 180.0, profile=A1)
    assert (back.open_deg, back.close_deg) == (90.0, 270.0) and not back.crosses_start_flag
    left = FovWindow.for_spec(ObservationSpec(mount_yaw_deg=-30.0), profile=A1)  # the spec's own mount
    assert (left.open_deg, left.close_deg) == (240.0, 60.0) and left.crosses_start_flag
    # the first bin's reach (359.5) lies before the flag: its samples come from two revolutions
    assert FovWindow.for_spec(SPEC, 90.0, profile=A1).crosses_start_flag
    assert not FovWindow.for_spec(ObservationSpec(fov_deg=90.0), 180.0, profile=A1).crosses_start_flag


def test_full_fov_is_the_revolution_closed_by_the_start_flag():
    w = FovWindow.for_spec(ObservationSpec(fov_deg=360.0, n_bins=361), 37.0)
    assert w.full and not w.crosses_start_flag and w.age_fraction_of_oldest() == 1.0
    assert w.contains(np.array([0.0, 123.0, 359.9])).all()
    c = WindowCloser(w)
    angles = np.array([350.0, 355.0, 358.0, 1.0, 3.0])
    flags = np.array([False, False, True, False, False])  # the flag's sample is reported before 360
    assert [c.feed(a, 0.0, f) for a, f in zip(angles, flags)] == [False, False, True, False, False]
    assert WindowCloser(w).first_close(angles, np.zeros(5), flags) == 2


def test_dtof_margin_is_only_the_slack_and_the_default_is_the_widest():
    assert close_margin_deg(get_profile("C1M1")) == pytest.approx(GRID_SLACK_DEG)
    assert pytest.approx(close_margin_deg(A1)) == WIDEST_MARGIN_DEG
    assert FovWindow.for_spec(SPEC).margin_deg == WIDEST_MARGIN_DEG


def test_contains_is_exactly_what_the_binning_places():
    rng = np.random.default_rng(3)
    angles = np.concatenate([rng.integers(0, 360 * 64, 3000) / 64.0,
                             [269.5, 90.5, 269.515625, 90.484375, 0.0, 180.0]])
    for spec, mount in [(SPEC, 0.0), (ObservationSpec(fov_deg=120.0, n_bins=61), 200.0),
                        (ObservationSpec(fov_deg=300.0, n_bins=31), -75.0)]:
        w = FovWindow.for_spec(dataclasses.replace(spec, mount_yaw_deg=mount), profile=A1)
        binned = np.array([bin_revolution([a], [1000.0], None, dataclasses.replace(
            spec, mount_yaw_deg=mount, empty_bin_rule="max")).min() < 1.0 for a in angles])
        np.testing.assert_array_equal(w.contains(angles), binned)




def test_closed_by_crosses_forward_only_with_wrap_around():
    w = FORWARD
    at = w.close_at_deg
    assert not w.closed_by(89.0, 91.0)  # the FOV's last angle swept, the lag not yet
    assert w.closed_by(at - 1.0, at + 0.4)
    assert w.closed_by(at - 1.0, at)  # landing on the threshold is past it
    assert not w.closed_by(at, at + 1.0)  # already past
    assert not w.closed_by(at + 2.0, at - 5.0)  # a triangulation step backwards
    assert not w.closed_by(at - 5.0, at - 5.0)
    wrap = FovWindow(open_deg=170.0, close_deg=355.0, span_deg=185.0, margin_deg=10.0, edge_deg=0.0)
    assert wrap.close_at_deg == pytest.approx(5.0)
    assert wrap.closed_by(359.0, 6.0) and wrap.closed_by(2.0, 5.5) and not wrap.closed_by(6.0, 7.0)
    assert wrap.closed_by(300.0, 100.0)  # a forward gap of 160 deg (lost samples) still closes


def _a1_stream(rng, n_revs, *, rate_hz=(7.8, 7.8), dist_mm=None, start_deg=0.0, near_offset=True):
    """Legacy-scan samples as an A1 sends them: an even encoder grid, zeros on it, returns reported at
    encoder - 7.9 + atan(24 / d) (below 350 mm: that, or with near_offset=False none, as real units may); the
    scan rate per revolution drawn from rate_hz. (encoder, reported, flag, distance)."""
    sr = 2000.0
    enc = []
    e = start_deg
    for _ in range(n_revs):
        step = 360.0 * rng.uniform(*rate_hz) / sr
        while e < 360.0:
            enc.append(e)
            e += step
        e -= 360.0
    enc = np.asarray(enc)
    flags = np.zeros(enc.size, bool)
    flags[1:] = np.diff(enc) < 0  # the sample where the encoder passes 0
    n = enc.size
    d = dist_mm if dist_mm is not None else np.where(rng.random(n) < 0.45, 0.0, rng.uniform(150.0, 12000.0, n))
    d = np.broadcast_to(d, (n,)).astype(float)
    off = np.where(d > 0, -7.9 + np.degrees(np.arctan2(24.0, np.where(d > 0, d, 1.0))), 0.0)
    if not near_offset:
        off[d < 350.0] = 0.0
    rep = np.mod(np.round((enc + off) * 64.0) / 64.0, 360.0)
    return enc, rep, flags, d


CASES = {  # seed, distances, scan rates, offset below 350 mm
    "mixed": (1, None, (7.8, 7.8), True),
    "near": (2, 150.0, (7.8, 7.8), True),
    "near-no-offset": (3, 300.0, (7.8, 7.8), False),
    "far": (4, 12000.0, (7.8, 7.8), True),
    "drift": (5, None, (5.0, 11.0), True),
}


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("geometry", ["A1M8", "unknown"])
def test_a1_stream_closes_once_a_revolution_never_early_and_little_late(case, geometry):
    seed, dist, rate, near_offset = CASES[case]
    rng = np.random.default_rng(seed)
    enc, rep, _, d = _a1_stream(rng, 40, rate_hz=rate, dist_mm=dist, start_deg=rng.uniform(0, 360),
                                near_offset=near_offset)
    w = FORWARD if geometry == "A1M8" else FovWindow.for_spec(SPEC)
    c = WindowCloser(w)
    closes = [i for i in range(rep.size) if c.feed(rep[i], d[i])]
    revs = np.count_nonzero(np.diff(enc) < 0)
    assert revs - 1 <= len(closes) <= revs + 1 and len(closes) >= 38
    in_fov = w.contains(rep)
    step_deg = 360.0 * rate[1] / 2000.0
    # what the swept angle may miss of the encoder's: nothing but the slack for a zero or a return beyond
    # 350 mm with the A1's geometry; a near return's unguaranteed offset (up to 4 deg); the lead when unknown
    late_deg = 4.0 if (dist is None or dist < 350.0) else 0.0
    if geometry == "unknown":
        late_deg = max(late_deg, 7.9 + 1.2)
    for k in closes:
        # never early: no sample at or after the close bins into the FOV, until the rear
        assert not in_fov[k:k + 60].any(), (case, k)
        # and little late: the closing sample's encoder angle past the last edge
        past = (enc[k] - (w.close_deg + w.edge_deg)) % 360.0
        assert w.margin_deg - GRID_SLACK_DEG <= past <= w.margin_deg + late_deg + step_deg + 0.1, (case, past)
    for k0, k in zip(closes, closes[1:]):
        theta = np.mod(180.0 - rep[k0:k][in_fov[k0:k]], 360.0) - 180.0  # robot angles (forward mount)
        assert theta.min() < -80.0 and theta.max() > 80.0  # the window holds the whole FOV (grid, lag)


def test_feed_and_first_close_agree_over_any_chunking():
    rng = np.random.default_rng(7)
    _, rep, flags, d = _a1_stream(rng, 20, rate_hz=(6.0, 9.0))
    rep = rep.copy()
    rep[rng.integers(0, rep.size, 30)] = np.nan  # garbage angles neither close nor move the state
    for window in (FORWARD, FovWindow.for_spec(SPEC, 180.0, profile=A1),
                   FovWindow.for_spec(ObservationSpec(fov_deg=360.0), 0.0)):
        a = WindowCloser(window)
        expected = [i for i in range(rep.size) if a.feed(rep[i], d[i], flags[i])]
        b = WindowCloser(window)
        got, i = [], 0
        while i < rep.size:
            j = min(rep.size, i + int(rng.integers(1, 400)))
            while i < j:
                k = b.first_close(rep[i:j], d[i:j], flags[i:j])
                if k < 0:
                    i = j
                    break
                got.append(i + k)
                i += k + 1
        assert got == expected and b.closes == a.closes == len(expected)


def test_swept_angle_is_the_encoder_angle_the_device_has_surely_passed():
    w = FORWARD
    assert w.swept_deg(100.0, 0.0) == 100.0  # a zero: on the grid
    assert w.swept_deg(100.0, 2000.0) == pytest.approx(100.0 + 7.9 - math.degrees(math.atan(24 / 2000)))
    assert w.swept_deg(100.0, 300.0) == 100.0  # below 350 mm the offset may be none: not counted
    lead = math.degrees(math.atan(24 / 150)) - 7.9
    assert w.swept_deg(100.0, 150.0) == pytest.approx(100.0 - lead)  # a near return may lead its encoder
    unknown = FovWindow.for_spec(SPEC)
    assert unknown.swept_deg(100.0, 2000.0) == pytest.approx(100.0 - lead)
    dtof = FovWindow.for_spec(SPEC, profile=get_profile("C1M1"))
    assert dtof.swept_deg(100.0, 2000.0) == 100.0
    a = np.array([100.0, 100.0, 100.0, 100.0, 5.0])
    d = np.array([0.0, 2000.0, 300.0, 150.0, 800.0])
    for win in (w, unknown, dtof):
        np.testing.assert_allclose(win.swept_deg_array(a, d), [win.swept_deg(x, y) for x, y in zip(a, d)])


def test_reset_forgets_the_stream():
    c = WindowCloser(FORWARD)
    at = FORWARD.close_at_deg
    c.feed(at - 1.0, 0.0)
    c.reset()
    assert not c.feed(at + 1.0, 0.0)  # no previous sample: nothing crossed


def test_age_fraction_and_data_age():
    assert FORWARD.age_fraction_of_oldest() == pytest.approx((180.0 + 1.0 + FORWARD.margin_deg) / 360.0)
    assert FORWARD.age_fraction_of_oldest() == pytest.approx(189.4 / 360.0)
    assert FovWindow.for_spec(SPEC, profile=get_profile("C1M1")).age_fraction_of_oldest() == pytest.approx(
        181.5 / 360.0)
    assert FORWARD.data_age_ms(np.array([1.25, 1.2, 1.3]), 1.264) == pytest.approx(64.0)
    assert math.isnan(FORWARD.data_age_ms(np.array([]), 1.0))


@pytest.mark.parametrize("kw,match", [
    (dict(open_deg=0.0, close_deg=0.0, span_deg=0.0), "span_deg"),
    (dict(open_deg=math.nan, close_deg=0.0, span_deg=10.0), "open_deg"),
    (dict(open_deg=0.0, close_deg=10.0, span_deg=10.0, margin_deg=-1.0), "margin_deg"),
])
def test_bad_windows_are_refused_by_name(kw, match):
    with pytest.raises(ValueError, match=match):
        FovWindow(**kw)


def test_non_finite_mount_is_refused():
    with pytest.raises(ValueError, match="mount_yaw_deg"):
        FovWindow.for_spec(SPEC, math.inf)


# -- the contract records the window -------------------------------------------------------------------------
def test_contract_records_the_decision_window_and_files_without_it_decide_per_revolution():
    fov = PolicyContract(decision_window="fov")
    md = fov.to_metadata()
    assert md["lidarpilot.decision_window"] == "fov"
    assert PolicyContract.from_metadata(md) == fov
    old = dict(PolicyContract().to_metadata())
    assert old.pop("lidarpilot.decision_window") == "revolution"
    assert PolicyContract.from_metadata(old).decision_window == "revolution"  # every file written before


@pytest.mark.parametrize("value", ["start_flag", "", 3, None])
def test_a_bad_decision_window_is_one_error_naming_the_key(value):
    md = {**PolicyContract().to_metadata(), "lidarpilot.decision_window": value}
    with pytest.raises(ContractError, match=r"^decision_window must be one of \('revolution', 'fov'\), got "):
        PolicyContract.from_metadata(md)
