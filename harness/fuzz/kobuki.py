"""Fuzz target: the Kobuki feedback stream (firmware_bridge/kobuki/codec.py) and the odometry it feeds.

The valid stream is ten 50 Hz feedback frames as a base sends them (BasicSensorData, Inertia, DockingIR, Cliff,
Current, RawGyro, GeneralPurposeInput, and once the version answers), with the wheels and gyro turning.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from firmware_bridge.kobuki.codec import (
    FEEDBACK_TYPES,
    BasicSensorData,
    Cliff,
    CodecError,
    Current,
    DockingIR,
    FirmwareVersion,
    FrameParser,
    GeneralPurposeInput,
    HardwareVersion,
    Inertia,
    RawGyro,
    SubPayload,
    UniqueDeviceID,
    encode_frame,
)
from firmware_bridge.kobuki.diff_drive import TICKS_PER_M, WHEELBASE_M
from firmware_bridge.odometry import WheelOdometry
from harness.fuzz.mutate import blocks, random_stream_case
from harness.fuzz.targets import Target, mutation_count

__all__ = ["TARGETS", "kobuki_stream", "check_kobuki"]

MAX_STEP_M = 0.05
"""The most a wheel may move between two frames before odometry refuses the step (the driver's own bound is
smaller; any finite bound shows the same thing: no reading makes the pose non-finite)."""


@lru_cache(maxsize=1)
def kobuki_stream() -> bytes:
    frames = []
    for k in range(10):
        subs: list[SubPayload] = [
            BasicSensorData(timestamp_ms=(65500 + 20 * k) & 0xFFFF, left_encoder_ticks=(65530 + 12 * k) & 0xFFFF,
                            right_encoder_ticks=(100 + 15 * k) & 0xFFFF, battery_dv=160, bumper=int(k == 7)),
            DockingIR(1, 2, 4),
            Inertia(angle_cdeg=-17990 + 40 * k if k < 5 else 17990 - 40 * k, angle_rate_cdeg_s=300),
            Cliff(900, 950, 1000),
            Current(3, 4),
            RawGyro(k & 0xFF, ((1, -2, 3), (100, -200, 300))),
            GeneralPurposeInput(digital_input=k & 0xF),
        ]
        if k == 0:
            subs += [HardwareVersion(0, 4, 1), FirmwareVersion(2, 4, 1), UniqueDeviceID(1, 2, 3)]
        frames.append(encode_frame(*subs))
    return b"".join(frames)


def draw_kobuki_case(rng: np.random.Generator) -> tuple[bytes, list[int]]:
    return random_stream_case(rng, kobuki_stream(), mutation_count(rng), 120)


def check_kobuki(case: tuple[bytes, list[int]]) -> None:
    """The parser never raises, whatever the bytes and however they are cut, and gives the same frames however
    they are cut; every sub-payload it returns is a valid one (its fields in range: it encodes again to the
    same bytes), its counters add up, and the odometry fed from the frames stays finite. A sub-payload's own
    decode refuses bad data with CodecError."""
    data, cuts = case
    parser = FrameParser()
    odom = WheelOdometry(wheelbase_m=WHEELBASE_M, ticks_per_m=TICKS_PER_M)
    got = []
    for block in blocks(data, cuts):
        for frame in parser.feed(block):
            got.append(frame)
            basic = inertia = None
            for p in frame.sub_payloads:
                assert type(p) in FEEDBACK_TYPES.values()
                assert FEEDBACK_TYPES[p.ID].decode(p.encode()[2:]) == p
                basic = p if type(p) is BasicSensorData else basic
                inertia = p if type(p) is Inertia else inertia
            if basic is not None:
                x, y, yaw = odom.update(basic.left_encoder_ticks, basic.right_encoder_ticks,
                                        None if inertia is None else inertia.angle_rad,
                                        max_step_m=MAX_STEP_M, max_step_rad=1.0)
                assert math.isfinite(x) and math.isfinite(y) and -math.pi < yaw <= math.pi
    assert got == FrameParser().feed(data), "the frames depend on how the stream was cut"
    st = parser.stats
    assert st.bytes_received == len(data) == st.bytes_in_frames + st.bytes_dropped + parser.pending
    for cls in FEEDBACK_TYPES.values():
        try:
            p = cls.decode(data[:cls.length()] if cls.length() >= 0 else data[:50])
        except CodecError:
            continue
        p.validate()


TARGETS = (
    Target("kobuki", "Kobuki feedback frames, mutated and cut anywhere, into the parser and odometry", (),
           draw_kobuki_case, check_kobuki),
)
