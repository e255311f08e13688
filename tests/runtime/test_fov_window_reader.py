"""The reader side of the field-of-view decision window (issue 17): runtime/lidar/assembly.py closes a window of
the last 360 degrees when the encoder passes the FOV's close angle (runtime/lidar/window.py's rule), the
start-flag revolution stays the unit of the checks, a window that began in a refused revolution is never
published, a window with too few samples in its field of view is counted and skipped; and the real reader on a
scripted device over a pty publishes windows once asked to."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from runtime.config import LidarSettings
from runtime.contract import PolicyContract
from runtime.lidar.assembly import WINDOW_REFUSED, WINDOW_SHORT, Assembler
from runtime.lidar.frames import LegacyScanDecoder
from runtime.lidar.profiles import get_profile
from runtime.lidar.reader import LidarReader
from runtime.lidar.stream import ScanStream
from runtime.lidar.window import FovWindow
from sim.devices.rplidar_protocol import encode_samples
from tests.runtime.lidar_scripted import ScriptedLidar

SPEC = PolicyContract().observation  # 181 bins over 180 degrees
A1M8 = get_profile("A1M8")
BLOCK = 25
"""Bytes per block fed (5 legacy samples: about what the reader gets per 2 ms read)."""


def revolutions(n: int, step_deg: float = 1.0, *, start_deg: float = 0.3, dist_mm: float = 1500.0,
                steps: np.ndarray | None = None):
    """n clean revolutions of (new_scan, quality, angle, distance): angles step_deg apart (or the given steps
    of one revolution), the start flag on the first sample of each."""
    one = np.arange(start_deg, 360.0, step_deg) if steps is None else start_deg + np.concatenate(([0.0],
                                                                                                  np.cumsum(steps)))
    angle = np.tile(one, n)
    flags = np.zeros(angle.shape[0], bool)
    flags[::one.shape[0]] = True
    return flags, np.full(angle.shape[0], 15), angle, np.full(angle.shape[0], dist_mm)


def feed(stream: ScanStream, flags, quality, angle, dist, *, bytes_per_s: float = 11520.0):
    """Feed the encoded samples in BLOCK-byte blocks; each block's time is its last byte's line time. Returns
    (revolution verdicts, window verdicts) in order."""
    data = encode_samples(flags, quality, angle, dist)
    revs, wins = [], []
    for i in range(0, len(data), BLOCK):
        fed = stream.feed(data[i:i + BLOCK], (i + BLOCK) / bytes_per_s)
        revs += fed.completed
        wins += fed.windows
    return revs, wins


def fov_stream(mount_yaw_deg: float = 0.0) -> tuple[ScanStream, FovWindow]:
    window = FovWindow.for_spec(SPEC, mount_yaw_deg, profile=A1M8)
    stream = ScanStream(LidarSettings(device="x"))
    stream.set_window(window)
    return stream, window


def test_without_a_window_the_stream_completes_revolutions_only():
    stream = ScanStream(LidarSettings(device="x"))
    revs, wins = feed(stream, *revolutions(4))
    assert [r.revolution is not None for r in revs] == [True] * 3
    assert wins == []
    stream.set_window(FovWindow.for_spec(SPEC.__class__(fov_deg=360.0, n_bins=360), 0.0))  # a full window
    revs, wins = feed(stream, *revolutions(3))
    assert len(revs) == 3 and wins == []  # the revolution in progress went on


@pytest.mark.parametrize("mount", [0.0, 90.0, 180.0, -45.0])
def test_a_window_is_the_last_360_degrees_closed_just_past_the_fovs_last_angle(mount):
    stream, window = fov_stream(mount)
    revs, wins = feed(stream, *revolutions(5))
    assert all(r.revolution is not None for r in revs)
    assert wins[0].kind == WINDOW_REFUSED  # the first close: no window began before it
    good = [w.revolution for w in wins[1:]]
    assert len(good) >= 3 and all(w is not None for w in good)
    for w in good:
        # 360 samples of 1 degree: one full turn, from the close before to this one
        assert len(w) == 360
        # by swept angle (the encoder's, runtime/lidar/window.py): the first past the close threshold, and
        # the last short of it
        first, last = (window.swept_deg(a, 1500.0) for a in (w.angle_deg[0], w.angle_deg[-1]))
        assert 0.0 < (first - window.close_at_deg) % 360.0 <= 1.0
        assert 0.0 < (window.close_at_deg - last) % 360.0 <= 1.0
        assert int(np.count_nonzero(window.contains(w.angle_deg))) == 181
        # its oldest field-of-view sample is about (span + margins) / 360 of a revolution old, not 0.75 + ...
        m = window.contains(w.angle_deg)
        age = (w.t_complete_s - w.t_s[m].min()) / (w.t_complete_s - w.t_s.min())
        assert age == pytest.approx(window.age_fraction_of_oldest(), abs=0.03)


def test_the_forward_windows_oldest_sample_is_half_a_revolution_old_where_the_revolutions_is_three_quarters():
    stream, window = fov_stream(0.0)
    assert window.crosses_start_flag
    revs, wins = feed(stream, *revolutions(4))
    w = wins[-1].revolution
    rev = revs[-1].revolution
    def age(r): return (r.t_complete_s - r.t_s[window.contains(r.angle_deg)].min()) / (r.t_complete_s - r.t_s.min())
    assert age(w) < 0.55
    assert age(rev) > 0.74  # the start-flag revolution's right-front samples (device 270..360)


def test_a_window_that_began_in_a_refused_revolution_is_never_published():
    stream, window = fov_stream(0.0)
    flags, q, angle, dist = revolutions(6)
    # revolution 2 (samples 720..1079) has a corrupted angle at device ~200 deg (31 deg forward, then 29 back:
    # no close threshold crossed): it is refused at its flag
    angle = angle.copy()
    angle[720 + 200] = 230.0
    revs, wins = feed(stream, flags, q, angle, dist)
    verdicts = [r.revolution is not None for r in revs]
    assert verdicts == [True, True, False, True, True]
    # windows close at ~92 deg (reported) of each revolution: the one closed in revolution 3 began in the
    # refused revolution 2 and is refused; the one closed in revolution 2 was published before revolution 2
    # was judged (only its first ~92 degrees were in, and they passed their checks)
    kinds = ["ok" if w.revolution is not None else w.kind for w in wins]
    assert kinds == [WINDOW_REFUSED, "ok", "ok", WINDOW_REFUSED, "ok", "ok"]


def test_an_angle_jump_in_the_revolution_in_progress_refuses_its_window_at_once():
    stream, window = fov_stream(0.0)
    flags, q, angle, dist = revolutions(4)
    angle = angle.copy()
    angle[360 * 2 + 40] = 80.0  # revolution 2, before its close: a jump of 41 deg forward, then back
    _, wins = feed(stream, flags, q, angle, dist)
    assert wins[2].revolution is None and wins[2].kind == WINDOW_REFUSED
    assert "angle jump" in wins[2].why


def test_a_window_with_too_few_samples_in_its_field_of_view_is_counted_not_decided_on():
    # sparse in the field of view (5 deg steps over device 270..90), dense elsewhere: a plausible revolution
    # of 396 samples, 38 of them bin into the field of view (36, and one dense one at each edge's half bin;
    # the window's floor: 150 x 180 / 360 = 75). The legacy
    # format's grid check would refuse the 5 deg steps, so the assembler runs without integrity rules (as for
    # the capsule formats)
    one = np.concatenate((np.arange(0.1, 90.0, 5.0), np.arange(90.1, 270.0, 0.5), np.arange(270.1, 360.0, 5.0)))
    window = FovWindow.for_spec(SPEC, 0.0, profile=A1M8)
    asm = Assembler(LidarSettings(device="x"), None, window)
    dec = LegacyScanDecoder().feed(encode_samples(*revolutions(4, steps=np.diff(one), start_deg=0.1)))
    revs = asm.push(dec, len(dec), 1.0)
    assert len(revs) == 3 and all(r.revolution is not None for r in revs)
    wins = asm.windows
    assert len(wins) == 4 and [w.kind for w in wins[1:]] == [WINDOW_SHORT] * 3
    assert "38 samples in the field of view (at least 75)" in wins[-1].why


def test_a_bad_frame_drops_the_blocks_windows_and_holds_off_the_next():
    stream, window = fov_stream(0.0)
    flags, q, angle, dist = revolutions(16)
    data = bytearray(encode_samples(flags, q, angle, dist))
    close_sample = 360 * 3 + 92  # the sample that closes revolution 3's window (reported 92.3, swept 99.3)
    data[close_sample * 5 + 1] ^= 0x01  # its check bit C: a bad frame in the closing block
    wins = []
    for i in range(0, len(data), BLOCK):
        fed = stream.feed(bytes(data[i:i + BLOCK]), i / 11520.0)
        wins += fed.windows
        if fed.bad is not None:  # the reader restarts the stream here: a fresh decoder
            stream.restart(type(stream.decoder)())
    # published: the windows closed in revolutions 1 and 2; none from the bad block through the 8 revolutions
    # held off after it (nor the one that began in the last of them); then again
    ok = [w.revolution is not None for w in wins]
    assert ok[:3] == [False, True, True]
    assert not any(ok[3:3 + 9])
    assert all(ok[3 + 10:]) and len(ok) > 3 + 10


# -- the reader on a scripted device ----------------------------------------------------------------------------
def test_the_reader_publishes_windows_once_asked_and_counts_them():
    with ScriptedLidar("A1M8") as dev:
        published = threading.Event()
        r = LidarReader(LidarSettings(device=dev.path, command_timeout_s=0.3, mode="Standard"))
        r.start()
        try:
            assert r.wait_ready(10.0)
            window = FovWindow.for_spec(SPEC, 0.0, profile=A1M8)
            got = []

            def on_publish(upd):
                got.append(upd)
                if r.windows["published"] >= 4:
                    published.set()

            r.set_on_publish(on_publish)
            r.set_decision_window(window)
            assert published.wait(10.0)
            stats = r.stats()
        finally:
            r.close()
    assert r.decision_window is window and stats["decision_window"] == "fov"
    assert stats["windows"]["published"] >= 4
    # revolutions (ending at the start flag) until the first window, with no gap between; then windows only
    def is_window(upd):
        return (window.close_at_deg - upd.revolution.angle_deg[-1]) % 360.0 < 15.0
    kinds = [is_window(u) for u in got]
    first = kinds.index(True)
    assert first <= 3 and not any(kinds[:first]) and all(kinds[first:])
    assert all(b.t_published_s - a.t_published_s < 2.5 * r.revolution_period_s for a, b in zip(got, got[1:]))
    for upd in got[first:]:
        rev = upd.revolution
        # a window ends just short of the close threshold and holds a whole turn of samples
        assert window.contains(rev.angle_deg).sum() > 0.3 * len(rev)
        assert rev.t_s.max() <= rev.t_complete_s <= upd.t_published_s <= time.monotonic()
    seqs = [u.seq for u in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_a_drifting_scan_rate_still_closes_one_window_per_revolution():
    # the rate drifts: 420 samples a turn down to 250 (the angle step grows), windows close by angle
    window = FovWindow.for_spec(SPEC, 0.0, profile=A1M8)
    asm = Assembler(LidarSettings(device="x"), None, window)
    turns = [np.arange(0.3, 360.0, step) for step in np.linspace(360 / 420, 360 / 250, 8)]
    angle = np.concatenate(turns)
    flags = np.zeros(angle.shape[0], bool)
    flags[np.cumsum([0] + [len(t) for t in turns[:-1]])] = True
    dec = LegacyScanDecoder().feed(encode_samples(flags, np.full(angle.shape[0], 15), angle,
                                                  np.full(angle.shape[0], 1500.0)))
    revs = asm.push(dec, len(dec), 1.0)
    assert len(revs) == 7 and all(r.revolution is not None for r in revs)
    wins = asm.windows
    assert len(wins) == 8 and wins[0].kind == WINDOW_REFUSED
    for w, before, after in zip(wins[1:], turns, turns[1:]):
        # the tail of one turn from the close on, the head of the next up to it
        assert w.revolution is not None
        at = window.close_at_deg
        swept_before = window.swept_deg_array(before, np.full(len(before), 1500.0))
        swept_after = window.swept_deg_array(after, np.full(len(after), 1500.0))
        assert len(w.revolution) == int(np.count_nonzero(swept_before > at)) + int(np.count_nonzero(swept_after <= at))
