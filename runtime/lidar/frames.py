"""Frame decoding: one decoder per wire format, each turning the bytes of a scan stream into sample arrays.

Every decoder yields the same `DecodedFrames` (new_scan bool, quality int16, angle_deg float64, distance_mm
float64, plus where the stream first went bad and where the format resynchronised over a gap), which is what
the revolution assembler (runtime/lidar/assembly.py) takes; so a scan mode's wire format is a `FrameDecoder`,
registered in `DECODERS` under its response descriptor's data type, and nothing downstream changes. Here: the
legacy 5-byte SCAN sample (normal mode; docs/rplidar.md, "Wire protocol"); the capsule formats (capsuled, ultra
capsuled, dense capsuled) are in runtime/lidar/capsules.py. A decoder is an object, not a function, so that a
format whose samples depend on the previous frame (a capsule's angles are interpolated to the next capsule's
start angle) keeps that state, and the bytes of a partial frame, between blocks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

from runtime.lidar.protocol import ANGLE_Q6_FULL_TURN, SAMPLE_LEN, TYPE_SCAN

__all__ = ["DecodedFrames", "FrameDecoder", "LegacyScanDecoder", "DECODERS", "decode_frames", "FRAME_LEN",
           "BREAK_CHECKSUM", "BREAK_SYNC", "BREAK_NEW_SCAN"]

FRAME_LEN = SAMPLE_LEN
_FRAME_DTYPE = np.dtype([("b0", np.uint8), ("angle", "<u2"), ("distance", "<u2")])

BREAK_CHECKSUM = "checksum"
"""A frame failed its checksum and was dropped (with the samples that needed it): the revolution in progress
has a gap and is refused as corrupt."""
BREAK_SYNC = "sync"
"""Bytes were skipped to find the next frame's sync (a lost or spurious byte): likewise a gap, refused."""
BREAK_NEW_SCAN = "new scan"
"""The device flagged a frame as a scan's first (its encoder restarted): the revolution in progress is
dropped, as at the start of a stream."""


@dataclass(frozen=True)
class DecodedFrames:
    """Samples decoded from a block of the stream, in order.

    `first_bad` is the index of the first sample that came from a frame the format's checks refuse (for
    the legacy format: the frames `rplidar._process_scan` raises on, 'New scan flags mismatch' and 'Check bit
    not equal to 1', and an angle >= 360 deg, a value no device sends: only a corrupted or misaligned frame
    carries it); len(self) when every frame is good. Samples [0, first_bad) are good; nothing from first_bad
    on may be used (the framing is lost: the stream is restarted). `bad_reason` names why.
    """

    new_scan: np.ndarray  # bool
    quality: np.ndarray  # int16
    angle_deg: np.ndarray  # float64
    distance_mm: np.ndarray  # float64
    first_bad: int
    bad_reason: str
    breaks: tuple[tuple[int, str], ...] = ()
    """(sample index, BREAK_* kind) in order: the format detected a gap before sample index (in [0, len]) and
    resynchronised over it by itself (the capsule formats, which carry a checksum and sync nibbles). Samples
    either side of a break are not one continuous stream. The legacy format has no breaks: its bad frames end
    the stream (`first_bad`)."""
    bad_frames: int = 0
    """Frames of this block the format's own check refused (capsules failing their checksum)."""

    def __len__(self) -> int:
        return int(self.new_scan.shape[0])


class FrameDecoder(Protocol):
    """One wire format's decoder, fed the scan stream block by block."""

    descriptor_type: ClassVar[int]
    """The data type byte of the scan's response descriptor that announces this format."""

    def feed(self, data: bytes) -> DecodedFrames | None:
        """The samples of the whole frames completed by `data` (None if none); a partial frame is kept."""
        ...

    def reset(self) -> None:
        """Forget the kept bytes and any state from earlier frames (the stream was restarted)."""
        ...


def decode_frames(data: bytes | bytearray | memoryview) -> DecodedFrames:
    """Decode the whole legacy 5-byte frames at the start of `data` (a trailing partial frame is ignored),
    exactly as `rplidar._process_scan` decodes each one."""
    n = len(data) // FRAME_LEN
    # one record per frame: byte 0, then the angle word (check bit + q6 << 1) and the distance word (q2),
    # little-endian: fewer array operations than byte by byte (a block's decoding is mostly their overhead)
    rec = np.frombuffer(data, dtype=_FRAME_DTYPE, count=n)
    b0 = rec["b0"]
    s = b0 & 1
    inv = (b0 >> 1) & 1
    flag_bad = s == inv
    angle_word = rec["angle"]
    check_bad = (angle_word & 1) == 0
    q6 = angle_word >> 1
    angle_bad = q6 >= ANGLE_Q6_FULL_TURN
    bad = flag_bad | check_bad | angle_bad
    first_bad, reason = n, ""
    if n and bad.any():
        first_bad = int(np.argmax(bad))
        if flag_bad[first_bad]:
            reason = "new scan flags mismatch"
        elif check_bad[first_bad]:
            reason = "check bit not equal to 1"
        else:
            reason = f"angle {q6[first_bad] / 64.0:.2f} deg out of range"
    return DecodedFrames(
        new_scan=s.astype(bool),
        quality=(b0 >> 2).astype(np.int16),
        angle_deg=q6 / 64.0,
        distance_mm=rec["distance"] / 4.0,
        first_bad=first_bad,
        bad_reason=reason,
    )


class LegacyScanDecoder:
    """The legacy SCAN / FORCE_SCAN stream: 5-byte frames, each one sample, no state beyond a partial frame."""

    descriptor_type: ClassVar[int] = TYPE_SCAN

    def __init__(self) -> None:
        self._pending = b""

    def feed(self, data: bytes) -> DecodedFrames | None:
        buf = self._pending + data if self._pending else data
        n = len(buf) // FRAME_LEN
        self._pending = buf[n * FRAME_LEN:]
        return decode_frames(buf) if n else None

    def reset(self) -> None:
        self._pending = b""


DECODERS: dict[int, type[FrameDecoder]] = {LegacyScanDecoder.descriptor_type: LegacyScanDecoder}
"""Decoder per scan response descriptor data type."""
