"""Kobuki codec: sub-payload round trips, the streaming parser's recovery, and the BaseControl mapping."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from firmware_bridge.kobuki import codec
from firmware_bridge.kobuki.codec import (
    COMMAND_TYPES,
    FEEDBACK_TYPES,
    BaseControl,
    BasicSensorData,
    CodecError,
    FrameParser,
    Inertia,
    RawGyro,
    RequestExtra,
    Sound,
    UnknownSubPayload,
    encode_frame,
    xor_checksum,
)
from firmware_bridge.kobuki.diff_drive import (
    base_control_to_velocity,
    clamp_velocity,
    velocity_to_base_control,
)

ALL_TYPES = sorted({*COMMAND_TYPES.values(), *FEEDBACK_TYPES.values()}, key=lambda c: c.__name__)


def _strategy(cls) -> st.SearchStrategy:
    if cls is RawGyro:
        i16 = st.integers(-32768, 32767)
        return st.builds(RawGyro, st.integers(0, 255),
                         st.lists(st.tuples(i16, i16, i16), max_size=RawGyro.MAX_SAMPLES).map(tuple))
    return st.builds(cls, **{name: st.integers(lo, hi) for name, (lo, hi) in cls.FIELDS})


def _frame_strategy(types: dict) -> st.SearchStrategy:
    """A frame of 1-4 sub-payloads of one direction, under the 255-byte payload limit."""
    sub = st.one_of(*(_strategy(c) for c in types.values()))
    return st.lists(sub, min_size=1, max_size=4).filter(
        lambda subs: sum(len(s.encode()) for s in subs) <= codec.MAX_PAYLOAD
    )


# -- sub-payloads --------------------------------------------------------------------------------------


def test_every_documented_sub_payload_has_a_codec():
    # docs/kobuki.md's tables (plus ControllerInfo, the answer to GetControllerGain)
    assert {i: c.__name__ for i, c in COMMAND_TYPES.items()} == {
        1: "BaseControl", 3: "Sound", 4: "SoundSequence", 9: "RequestExtra", 12: "GeneralPurposeOutput",
        13: "SetControllerGain", 14: "GetControllerGain",
    }
    assert {i: c.__name__ for i, c in FEEDBACK_TYPES.items()} == {
        1: "BasicSensorData", 3: "DockingIR", 4: "Inertia", 5: "Cliff", 6: "Current", 10: "HardwareVersion",
        11: "FirmwareVersion", 13: "RawGyro", 16: "GeneralPurposeInput", 19: "UniqueDeviceID",
        21: "ControllerInfo",
    }
    lengths = {c.__name__: c.length() for c in ALL_TYPES if c is not RawGyro}
    assert lengths == {
        "BaseControl": 4, "Sound": 3, "SoundSequence": 1, "RequestExtra": 2, "GeneralPurposeOutput": 2,
        "SetControllerGain": 13, "GetControllerGain": 1, "BasicSensorData": 15, "DockingIR": 3, "Inertia": 7,
        "Cliff": 6, "Current": 2, "HardwareVersion": 4, "FirmwareVersion": 4, "GeneralPurposeInput": 16,
        "UniqueDeviceID": 12, "ControllerInfo": 13,
    }


@pytest.mark.parametrize("cls", ALL_TYPES, ids=lambda c: c.__name__)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_sub_payload_round_trip(cls, data):
    obj = data.draw(_strategy(cls))
    wire = obj.encode()
    assert wire[0] == cls.ID and wire[1] == len(wire) - 2
    assert cls.decode(wire[2:]) == obj
    types = COMMAND_TYPES if COMMAND_TYPES.get(cls.ID) is cls else FEEDBACK_TYPES
    frames = FrameParser(types).feed(encode_frame(obj))
    assert [f.sub_payloads for f in frames] == [(obj,)]


def test_known_byte_layouts():
    # little-endian fields, in the order of docs/kobuki.md's tables
    assert BaseControl(-300, 400).encode() == bytes([1, 4]) + struct.pack("<hh", -300, 400)
    b = BasicSensorData(0x1234, 1, 2, 4, 0xFFFE, 3, -5, 6, 7, 2, 167, 0)
    assert b.encode() == bytes([1, 15, 0x34, 0x12, 1, 2, 4, 0xFE, 0xFF, 3, 0, 0xFB, 6, 7, 2, 167, 0])
    assert b.battery_v == pytest.approx(16.7)
    assert Inertia(-9000, 100).angle_rad == pytest.approx(-math.pi / 2)
    g = RawGyro(7, ((1, -2, 3), (4, 5, -6)))
    assert g.encode() == bytes([13, 14, 7, 6]) + struct.pack("<6h", 1, -2, 3, 4, 5, -6)
    assert RequestExtra().flags == 0x0B
    # a frame: AA 55, length, payload, XOR of length and payload
    f = encode_frame(BaseControl(0, 0))
    assert f == bytes([0xAA, 0x55, 6, 1, 4, 0, 0, 0, 0, 6 ^ 1 ^ 4])
    assert xor_checksum(f[2:]) == 0


def test_encode_rejects_out_of_range_values_by_name():
    with pytest.raises(CodecError, match="speed_mm_s"):
        BaseControl(40000, 0).encode()
    with pytest.raises(CodecError, match="duration_ms"):
        Sound(100, 300).encode()
    with pytest.raises(CodecError, match="samples"):
        RawGyro(0, tuple((0, 0, 0) for _ in range(9))).encode()
    with pytest.raises(CodecError, match="255-byte"):
        encode_frame(*[BasicSensorData()] * 16)
    with pytest.raises(CodecError, match="at least one"):
        encode_frame()
    with pytest.raises(CodecError, match="frequency"):
        Sound.from_frequency(0.0, 10)
    assert Sound.from_frequency(440.0, 100).frequency_hz == pytest.approx(440.0, rel=1e-3)


@given(st.binary(max_size=300))
def test_xor_checksum_matches_the_plain_loop(data):
    x = 0
    for b in data:
        x ^= b
    assert xor_checksum(data) == x


# -- parser --------------------------------------------------------------------------------------------

FEEDBACK_FRAME = _frame_strategy(FEEDBACK_TYPES)


def _tiles(payload: bytes) -> bool:
    i = 0
    while i < len(payload):
        if len(payload) - i < 2:
            return False
        i += 2 + payload[i + 1]
    return i == len(payload) and len(payload) >= 2


def _false_frame_possible(stream: bytes, spans: list[tuple[int, int]]) -> bool:
    """Could a header inside a damaged span pass as a frame (the 1-in-256 luck of an XOR checksum)?"""
    for a, b in spans:
        h = stream.find(codec.HEADER, a)
        while 0 <= h < b:
            if h + 3 <= len(stream):
                end = h + 4 + stream[h + 2]
                if end <= len(stream) and xor_checksum(stream[h + 2 : end]) == 0 and _tiles(stream[h + 3 : end - 1]):
                    return True
            h = stream.find(codec.HEADER, h + 1)
    return False


garbage = st.binary(max_size=40).map(lambda b: b.replace(b"\xaa", b"\x00"))  # no header can start in it

segment = st.one_of(
    st.tuples(st.just("frame"), FEEDBACK_FRAME),
    st.tuples(st.just("garbage"), garbage),
    st.tuples(st.just("truncated"), FEEDBACK_FRAME, st.floats(0.0, 0.999)),
    st.tuples(st.just("corrupt"), FEEDBACK_FRAME, st.integers(2, 10_000), st.integers(0, 7)),
)


def _build(segments) -> tuple[bytes, list[tuple], list[tuple[int, int]], int]:
    out = bytearray()
    expected, damaged = [], []
    n_corrupt = 0
    for seg in segments:
        kind = seg[0]
        if kind == "garbage":
            out += seg[1]
            continue
        wire = encode_frame(*seg[1])
        start = len(out)
        if kind == "frame":
            expected.append(tuple(seg[1]))
            out += wire
        elif kind == "truncated":
            cut = 1 + int(seg[2] * (len(wire) - 1))
            out += wire[:cut]
            damaged.append((start, len(out)))
        else:  # flip one bit anywhere past the header (the length byte included)
            pos = 2 + seg[2] % (len(wire) - 2)
            bad = bytearray(wire)
            bad[pos] ^= 1 << seg[3]
            out += bad
            damaged.append((start, len(out)))
            n_corrupt += 1
    out += bytes(260)  # the stream goes on: no frame is left pending at the end
    return bytes(out), expected, damaged, n_corrupt


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(segment, max_size=12))
def test_parser_recovers_every_undamaged_frame(segments):
    stream, expected, damaged, n_corrupt = _build(segments)
    assume(not _false_frame_possible(stream, damaged))
    p = FrameParser()
    got = [f.sub_payloads for f in p.feed(stream)]
    assert got == expected
    s = p.stats
    assert s.frames == len(expected)
    assert s.bytes_received == len(stream) == s.bytes_in_frames + s.bytes_dropped + p.pending
    assert s.bad_checksums + s.malformed_frames >= n_corrupt


@settings(max_examples=100, deadline=None)
@given(st.lists(segment, max_size=8), st.lists(st.integers(0, 2000), max_size=30))
def test_parser_is_chunking_invariant(segments, cuts):
    stream = _build(segments)[0]
    whole = FrameParser()
    expect = [f.sub_payloads for f in whole.feed(stream)]
    pieces = FrameParser()
    got = []
    bounds = sorted({0, len(stream), *(c % (len(stream) + 1) for c in cuts)})
    for a, b in zip(bounds, bounds[1:], strict=False):
        got += [f.sub_payloads for f in pieces.feed(stream[a:b])]
    assert got == expect
    assert pieces.stats == whole.stats and pieces.pending == whole.pending


def test_parser_byte_at_a_time_and_counters():
    frame = encode_frame(BasicSensorData(timestamp_ms=5), Inertia(100, 0))
    corrupt = bytearray(frame)
    corrupt[8] ^= 0x10
    garbage_bytes = bytes(range(20, 31))
    stream = garbage_bytes + frame + bytes(corrupt) + frame
    p = FrameParser()
    got = []
    for b in stream:
        got += p.feed(bytes([b]))
    assert len(got) == 2 and got[0].get(BasicSensorData).timestamp_ms == 5
    assert p.stats.bad_checksums == 1
    assert p.stats.bytes_dropped == len(garbage_bytes) + len(frame)
    assert p.pending == 0


def test_truncated_frame_then_valid_frame_is_recovered():
    a = encode_frame(BasicSensorData(timestamp_ms=1, left_encoder_ticks=7))
    b = encode_frame(BasicSensorData(timestamp_ms=2), Inertia(-50, 3))
    p = FrameParser()
    frames = p.feed(a[:9] + b + b)
    assert [f.get(BasicSensorData).timestamp_ms for f in frames] == [2, 2]
    assert p.stats.bad_checksums == 1 and p.stats.bytes_dropped == 9


def test_parser_skips_unknown_and_bad_sub_payloads_and_keeps_the_rest():
    unknown = bytes([200, 3, 1, 2, 3])
    bad_len = bytes([4, 2, 9, 9])  # Inertia must be 7 bytes
    payload = unknown + BasicSensorData(timestamp_ms=9).encode() + bad_len + Inertia(1, 2).encode()
    body = bytes([len(payload)]) + payload
    frame = codec.HEADER + body + bytes([xor_checksum(body)])
    p = FrameParser()
    (f,) = p.feed(frame)
    assert f.sub_payloads == (BasicSensorData(timestamp_ms=9), Inertia(1, 2))
    assert p.stats.unknown_sub_payloads == 1 and p.stats.bad_sub_payloads == 1
    (g,) = FrameParser(keep_unknown=True).feed(frame)
    assert g.sub_payloads[0] == UnknownSubPayload(200, b"\x01\x02\x03")


def test_checksum_valid_frame_whose_sub_payloads_do_not_tile_is_rejected():
    payload = bytes([1, 15, 0, 0])  # declares 15 data bytes, carries 2
    body = bytes([len(payload)]) + payload
    bogus = codec.HEADER + body + bytes([xor_checksum(body)])
    good = encode_frame(Inertia(5, 5))
    p = FrameParser()
    frames = p.feed(bogus + good)
    assert [f.sub_payloads for f in frames] == [(Inertia(5, 5),)]
    assert p.stats.malformed_frames == 1


def test_header_split_across_chunks():
    frame = encode_frame(BaseControl(100, 0))
    p = FrameParser(COMMAND_TYPES)
    assert p.feed(b"\x01\x02\xaa") == []
    (f,) = p.feed(frame[1:])
    assert f.sub_payloads == (BaseControl(100, 0),)


# -- BaseControl mapping -------------------------------------------------------------------------------

B = 0.230


def _kobuki_core(v: float, w: float) -> tuple[int, int]:
    """docs/kobuki.md's formulas, written out independently, with kobuki_core's bound (truncate, saturate)."""

    def bound(x: float) -> int:
        return 32767 if x > 32767 else -32768 if x < -32768 else int(x)

    if abs(w) < 1e-4:
        return bound(1000 * v), 0
    r = 1000 * v / w
    if abs(v) < 1e-4 or abs(r) <= 1.0:
        return bound(1000 * B * w / 2), 1
    speed = (r + 500 * B) * w if r > 0 else (r - 500 * B) * w
    return bound(speed), bound(r)


@pytest.mark.parametrize(
    ("v", "w", "expect"),
    [
        (0.0, 0.0, (0, 0)),
        (0.3, 0.0, (300, 0)),
        (-0.25, 5e-5, (-250, 0)),  # |omega| < 1e-4: straight
        (0.0, 1.0, (115, 1)),  # spin in place, CCW positive
        (0.0, -2.0, (-230, 1)),
        (5e-5, 1.0, (115, 1)),  # |v| < 1e-4: spin
        (0.0009, 1.0, (115, 1)),  # R = 0.9 mm <= 1 mm: spin
        (0.2, 0.5, (257, 400)),  # (400 + 115) * 0.5 = 257.5, truncated toward zero
        (0.2, -0.5, (257, -400)),  # turning right: (R - 115) * omega, still forward
        (-0.2, 0.5, (-257, -400)),  # reversing
        (0.7, 1e-3, (700, 32767)),  # R = 700 m saturates
        (40.0, 0.0, (32767, 0)),
    ],
)
def test_base_control_special_cases(v, w, expect):
    c = velocity_to_base_control(v, w)
    assert (c.speed_mm_s, c.radius_mm) == expect == _kobuki_core(v, w)


@given(st.floats(-1.0, 1.0), st.floats(-4.0, 4.0))
def test_base_control_matches_kobuki_core_formulas(v, w):
    c = velocity_to_base_control(v, w)
    assert (c.speed_mm_s, c.radius_mm) == _kobuki_core(v, w)
    c.encode()  # always packable


@given(st.floats(-0.7, 0.7), st.floats(-3.0, 3.0))
@example(0.005859375, 3.0)  # a radius of 1.95 mm is sent as the spin code 1
def test_base_control_inverse_recovers_the_velocity(v, w):
    c = velocity_to_base_control(v, w)
    assume(abs(c.radius_mm) < 32767)
    v2, w2 = base_control_to_velocity(c.speed_mm_s, c.radius_mm)
    # quantisation: 1 mm/s of speed, 1 mm of radius
    assert abs(v2 - v) <= 0.006
    if c.radius_mm == 1:
        # radius 1 is the protocol's spin-in-place code: kobuki_core's int16 cast sends it for every radius in
        # (1, 2) mm too, which the base then turns about its centre a little faster (by up to 2 mm / (b/2))
        assert abs(v) * 1000.0 < 2.0 * max(abs(w), 1e-9) and v2 == 0.0
        assert abs(w2 - w) <= abs(w) * 2.0 / 115.0 + 0.01
    else:
        assert abs(w2 - w) <= 0.035


def test_clamp_velocity_and_bad_input():
    assert clamp_velocity(2.0, -9.0, 0.7, 3.0) == (0.7, -3.0)
    assert clamp_velocity(0.1, 0.2, 0.7, 3.0) == (0.1, 0.2)
    with pytest.raises(ValueError, match="v_m_s"):
        velocity_to_base_control(math.nan, 0.0)
    with pytest.raises(ValueError, match="omega_rad_s"):
        clamp_velocity(0.0, math.inf, 0.7, 3.0)


def test_parser_can_decode_a_subset():
    frame = encode_frame(BasicSensorData(timestamp_ms=3), Inertia(1, 1), RawGyro(0, ((1, 2, 3),)))
    p = FrameParser(only={BasicSensorData.ID})
    (f,) = p.feed(frame)
    assert f.sub_payloads == (BasicSensorData(timestamp_ms=3),)
    assert p.stats.skipped_sub_payloads == 2 and p.stats.unknown_sub_payloads == 0
    with pytest.raises(ValueError, match="only"):
        FrameParser(only={99})
