"""Fuzzing the Kobuki feedback parser and the odometry it feeds (harness/fuzz/kobuki.py states the properties):
mutated and random streams, cut anywhere, never raise; every frame returned holds valid sub-payloads; the pose
stays finite."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from firmware_bridge.kobuki.codec import FrameParser
from harness.fuzz import kobuki
from tests.fuzzing import check, cuts, fuzz, mutated_bytes

TARGET = kobuki.TARGETS[0]
STREAM = kobuki.kobuki_stream()


def test_the_valid_stream_parses_whole():
    parser = FrameParser()
    frames = parser.feed(STREAM)
    assert len(frames) == 10 and parser.stats.bytes_dropped == 0 and parser.stats.bad_sub_payloads == 0


@fuzz(600)
@given(mutated_bytes(STREAM, max_ops=8), cuts())
def test_mutated_feedback_streams(data, blocks):
    assert check(TARGET, (data, blocks)) == "ok"


@fuzz(100)
@given(st.binary(max_size=1500), cuts())
def test_random_bytes(data, blocks):
    assert check(TARGET, (data, blocks)) == "ok"
