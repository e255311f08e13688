"""Kobuki serial protocol: frames, sub-payloads (both directions) and a streaming parser.

Frame: ``AA 55 | length u8 | payload | checksum u8``. The payload is a run of sub-payloads
``id u8, len u8, data[len]`` (little-endian fields); the checksum is the XOR of the length byte and
every payload byte, so a valid frame XORs to 0 from its length byte to its checksum byte.
Ids are per direction (1 is BaseControl host->base, BasicSensorData base->host), so every decoder
table here is for one direction: :data:`FEEDBACK_TYPES` (what a base sends) and
:data:`COMMAND_TYPES` (what a host sends).

Facts from ``docs/kobuki.md`` and kobuki_core's packet headers; the code is ours.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, ClassVar

HEADER = b"\xaa\x55"
MAX_PAYLOAD = 255

INT16_MIN, INT16_MAX = -32768, 32767


class CodecError(ValueError):
    """A value cannot be encoded (out of its field's range, payload too long, ...)."""


def _check_range(cls_name: str, name: str, value: int, lo: int, hi: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool):
        raise CodecError(f"{cls_name}.{name} must be an int, got {value!r}")
    if not lo <= value <= hi:
        raise CodecError(f"{cls_name}.{name}={value} is outside [{lo}, {hi}]")


_U8 = (0, 0xFF)
_I8 = (-128, 127)
_U16 = (0, 0xFFFF)
_I16 = (INT16_MIN, INT16_MAX)
_U32 = (0, 0xFFFFFFFF)


class SubPayload:
    """A fixed-layout sub-payload: subclasses set ID, a struct FORMAT and the (field, range) list."""

    ID: ClassVar[int]
    FORMAT: ClassVar[struct.Struct]
    FIELDS: ClassVar[tuple[tuple[str, tuple[int, int]], ...]]

    @classmethod
    def length(cls) -> int:
        return cls.FORMAT.size

    def values(self) -> tuple[int, ...]:
        return tuple(getattr(self, name) for name, _ in self.FIELDS)

    def validate(self) -> None:
        for name, (lo, hi) in self.FIELDS:
            _check_range(type(self).__name__, name, getattr(self, name), lo, hi)

    def encode(self) -> bytes:
        """``id, len, data`` for this sub-payload."""
        self.validate()
        data = self.FORMAT.pack(*self.values())
        return bytes((self.ID, len(data))) + data

    @classmethod
    def decode(cls, data: bytes) -> SubPayload:
        """Decode the data bytes (without id and len)."""
        if len(data) != cls.FORMAT.size:
            raise CodecError(f"{cls.__name__} has {cls.FORMAT.size} data bytes, got {len(data)}")
        return cls(*cls.FORMAT.unpack(data))

    @classmethod
    def decode_from(cls, buf: bytes | bytearray, offset: int, length: int) -> SubPayload:
        """Decode `length` data bytes at buf[offset:] (the parser has checked the length)."""
        return cls(*cls.FORMAT.unpack_from(buf, offset))


# --------------------------------------------------------------------------------------------------
# Host -> base commands
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BaseControl(SubPayload):
    """Drive command: the speed of the wheels in mm/s and the turn radius in mm.

    radius 0 = straight, radius 1 = spin in place (speed = the wheels' speed, CCW positive),
    otherwise an arc of that radius (positive = to the left) with `speed` at the outer wheel
    (see :mod:`firmware_bridge.kobuki.diff_drive`)."""

    speed_mm_s: int = 0
    radius_mm: int = 0

    ID: ClassVar[int] = 1
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<hh")
    FIELDS: ClassVar = (("speed_mm_s", _I16), ("radius_mm", _I16))


@dataclass(frozen=True, slots=True)
class Sound(SubPayload):
    """A tone: note = 1 / (f * 2.75 us), for duration_ms."""

    note: int
    duration_ms: int

    ID: ClassVar[int] = 3
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<HB")
    FIELDS: ClassVar = (("note", _U16), ("duration_ms", _U8))

    @classmethod
    def from_frequency(cls, frequency_hz: float, duration_ms: int) -> Sound:
        if not (math.isfinite(frequency_hz) and frequency_hz > 0):
            raise CodecError(f"Sound frequency_hz must be a positive number, got {frequency_hz!r}")
        note = round(1.0 / (frequency_hz * 2.75e-6))
        return cls(note, duration_ms)

    @property
    def frequency_hz(self) -> float:
        return 1.0 / (self.note * 2.75e-6) if self.note else 0.0


@dataclass(frozen=True, slots=True)
class SoundSequence(SubPayload):
    """One of the base's built-in sequences: 0 on, 1 off, 2 recharge, 3 button, 4 error,
    5 cleaning start, 6 cleaning end."""

    sequence: int

    ID: ClassVar[int] = 4
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<B")
    FIELDS: ClassVar = (("sequence", (0, 6)),)


REQUEST_HARDWARE_VERSION = 0x01
REQUEST_FIRMWARE_VERSION = 0x02
REQUEST_UNIQUE_ID = 0x08


@dataclass(frozen=True, slots=True)
class RequestExtra(SubPayload):
    """Ask for the on-request feedback: flags 0x01 hardware version, 0x02 firmware, 0x08 unique id."""

    flags: int = REQUEST_HARDWARE_VERSION | REQUEST_FIRMWARE_VERSION | REQUEST_UNIQUE_ID

    ID: ClassVar[int] = 9
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<H")
    FIELDS: ClassVar = (("flags", _U16),)


@dataclass(frozen=True, slots=True)
class GeneralPurposeOutput(SubPayload):
    """flags: 0x000F digital outputs, 0x00F0 external power rails, 0x0F00 LEDs."""

    flags: int = 0

    ID: ClassVar[int] = 12
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<H")
    FIELDS: ClassVar = (("flags", _U16),)

    @property
    def digital_out(self) -> int:
        return self.flags & 0x000F

    @property
    def power(self) -> int:
        return (self.flags & 0x00F0) >> 4

    @property
    def leds(self) -> int:
        return (self.flags & 0x0F00) >> 8


@dataclass(frozen=True, slots=True)
class SetControllerGain(SubPayload):
    """Wheel PID gains: type 0 = factory default, 1 = user gains (P, I, D scaled by 1000 on the wire)."""

    type: int
    p_gain: int
    i_gain: int
    d_gain: int

    ID: ClassVar[int] = 13
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<BIII")
    FIELDS: ClassVar = (("type", _U8), ("p_gain", _U32), ("i_gain", _U32), ("d_gain", _U32))


@dataclass(frozen=True, slots=True)
class GetControllerGain(SubPayload):
    """Ask for a ControllerInfo feedback sub-payload."""

    reserved: int = 0

    ID: ClassVar[int] = 14
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<B")
    FIELDS: ClassVar = (("reserved", _U8),)


# --------------------------------------------------------------------------------------------------
# Base -> host feedback
# --------------------------------------------------------------------------------------------------

BUMPER_RIGHT, BUMPER_CENTRE, BUMPER_LEFT = 0x01, 0x02, 0x04
WHEEL_DROP_RIGHT, WHEEL_DROP_LEFT = 0x01, 0x02
CLIFF_RIGHT, CLIFF_CENTRE, CLIFF_LEFT = 0x01, 0x02, 0x04


@dataclass(frozen=True, slots=True)
class BasicSensorData(SubPayload):
    """The core 50 Hz sensor packet. Encoders and timestamp are wrapping u16 counters."""

    timestamp_ms: int = 0
    bumper: int = 0
    wheel_drop: int = 0
    cliff: int = 0
    left_encoder_ticks: int = 0
    right_encoder_ticks: int = 0
    left_pwm: int = 0
    right_pwm: int = 0
    buttons: int = 0
    charger: int = 0
    battery_dv: int = 0
    """Battery voltage in units of 0.1 V (16.7 V full, 14.0 V low)."""
    overcurrent: int = 0

    ID: ClassVar[int] = 1
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<HBBBHHbbBBBB")
    FIELDS: ClassVar = (
        ("timestamp_ms", _U16),
        ("bumper", _U8),
        ("wheel_drop", _U8),
        ("cliff", _U8),
        ("left_encoder_ticks", _U16),
        ("right_encoder_ticks", _U16),
        ("left_pwm", _I8),
        ("right_pwm", _I8),
        ("buttons", _U8),
        ("charger", _U8),
        ("battery_dv", _U8),
        ("overcurrent", _U8),
    )

    @property
    def battery_v(self) -> float:
        return self.battery_dv / 10.0


@dataclass(frozen=True, slots=True)
class DockingIR(SubPayload):
    """Docking-station IR signal bits seen by the right, central and left receivers."""

    right: int = 0
    central: int = 0
    left: int = 0

    ID: ClassVar[int] = 3
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<BBB")
    FIELDS: ClassVar = (("right", _U8), ("central", _U8), ("left", _U8))


@dataclass(frozen=True, slots=True)
class Inertia(SubPayload):
    """Gyro heading (0.01 degree, relative to power-on) and yaw rate (0.01 degree/s)."""

    angle_cdeg: int = 0
    angle_rate_cdeg_s: int = 0
    acc_0: int = 0
    acc_1: int = 0
    acc_2: int = 0

    ID: ClassVar[int] = 4
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<hhBBB")
    FIELDS: ClassVar = (
        ("angle_cdeg", _I16),
        ("angle_rate_cdeg_s", _I16),
        ("acc_0", _U8),
        ("acc_1", _U8),
        ("acc_2", _U8),
    )

    @property
    def angle_rad(self) -> float:
        return math.radians(self.angle_cdeg / 100.0)

    @property
    def angle_rate_rad_s(self) -> float:
        return math.radians(self.angle_rate_cdeg_s / 100.0)


@dataclass(frozen=True, slots=True)
class Cliff(SubPayload):
    """Cliff sensors' raw ADC readings (12 bit)."""

    right_adc: int = 0
    central_adc: int = 0
    left_adc: int = 0

    ID: ClassVar[int] = 5
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<HHH")
    FIELDS: ClassVar = (("right_adc", _U16), ("central_adc", _U16), ("left_adc", _U16))


@dataclass(frozen=True, slots=True)
class Current(SubPayload):
    """Wheel motor currents in units of 10 mA."""

    left_10ma: int = 0
    right_10ma: int = 0

    ID: ClassVar[int] = 6
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<BB")
    FIELDS: ClassVar = (("left_10ma", _U8), ("right_10ma", _U8))

    @property
    def left_a(self) -> float:
        return self.left_10ma / 100.0

    @property
    def right_a(self) -> float:
        return self.right_10ma / 100.0


@dataclass(frozen=True, slots=True)
class HardwareVersion(SubPayload):
    patch: int = 0
    minor: int = 0
    major: int = 0
    unused: int = 0

    ID: ClassVar[int] = 10
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<BBBB")
    FIELDS: ClassVar = (("patch", _U8), ("minor", _U8), ("major", _U8), ("unused", _U8))

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.patch}"


@dataclass(frozen=True, slots=True)
class FirmwareVersion(SubPayload):
    """Firmware version; kobuki_core requires major 1."""

    patch: int = 0
    minor: int = 0
    major: int = 0
    unused: int = 0

    ID: ClassVar[int] = 11
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<BBBB")
    FIELDS: ClassVar = (("patch", _U8), ("minor", _U8), ("major", _U8), ("unused", _U8))

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.patch}"


RAW_GYRO_DEG_S_PER_DIGIT = 0.00875


@dataclass(frozen=True, slots=True)
class RawGyro(SubPayload):
    """Raw 3-axis gyro samples since the last frame: N x (x, y, z) int16 at 0.00875 degree/s per digit.

    Variable length: data = frame_id u8, 3N u8, then 3N int16."""

    frame_id: int = 0
    samples: tuple[tuple[int, int, int], ...] = ()

    ID: ClassVar[int] = 13
    MAX_SAMPLES: ClassVar[int] = 8  # 3 * 8 values: kobuki_core's MAX_DATA_SIZE

    @classmethod
    def length(cls) -> int:  # variable; the parser checks it in decode
        return -1

    def validate(self) -> None:
        _check_range("RawGyro", "frame_id", self.frame_id, *_U8)
        if len(self.samples) > self.MAX_SAMPLES:
            raise CodecError(f"RawGyro has {len(self.samples)} samples, at most {self.MAX_SAMPLES}")
        for i, sample in enumerate(self.samples):
            if len(sample) != 3:
                raise CodecError(f"RawGyro.samples[{i}] must be (x, y, z), got {sample!r}")
            for axis, value in zip("xyz", sample, strict=True):
                _check_range("RawGyro", f"samples[{i}].{axis}", value, *_I16)

    def encode(self) -> bytes:
        self.validate()
        n = 3 * len(self.samples)
        flat = [v for s in self.samples for v in s]
        data = bytes((self.frame_id, n)) + struct.pack(f"<{n}h", *flat)
        return bytes((self.ID, len(data))) + data

    @classmethod
    def decode_from(cls, buf: bytes | bytearray, offset: int, length: int) -> RawGyro:
        return cls.decode(bytes(buf[offset : offset + length]))

    @classmethod
    def decode(cls, data: bytes) -> RawGyro:
        if len(data) < 2:
            raise CodecError(f"RawGyro needs at least 2 data bytes, got {len(data)}")
        frame_id, n = data[0], data[1]
        if n % 3 or len(data) != 2 + 2 * n:
            raise CodecError(f"RawGyro declares {n} values but carries {len(data) - 2} bytes")
        flat = struct.unpack_from(f"<{n}h", data, 2)
        return cls(frame_id, tuple(tuple(flat[i : i + 3]) for i in range(0, n, 3)))

    def rates_deg_s(self) -> tuple[tuple[float, float, float], ...]:
        k = RAW_GYRO_DEG_S_PER_DIGIT
        return tuple((x * k, y * k, z * k) for x, y, z in self.samples)


@dataclass(frozen=True, slots=True)
class GeneralPurposeInput(SubPayload):
    """Digital inputs (bits 0..3) and four 12-bit analog inputs; three reserved u16 follow."""

    digital_input: int = 0
    analog_0: int = 0
    analog_1: int = 0
    analog_2: int = 0
    analog_3: int = 0
    reserved_0: int = 0
    reserved_1: int = 0
    reserved_2: int = 0

    ID: ClassVar[int] = 16
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<8H")
    FIELDS: ClassVar = tuple(
        (name, _U16)
        for name in (
            "digital_input",
            "analog_0",
            "analog_1",
            "analog_2",
            "analog_3",
            "reserved_0",
            "reserved_1",
            "reserved_2",
        )
    )


@dataclass(frozen=True, slots=True)
class UniqueDeviceID(SubPayload):
    udid0: int = 0
    udid1: int = 0
    udid2: int = 0

    ID: ClassVar[int] = 19
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<III")
    FIELDS: ClassVar = (("udid0", _U32), ("udid1", _U32), ("udid2", _U32))

    def __str__(self) -> str:
        return f"{self.udid0:08x}-{self.udid1:08x}-{self.udid2:08x}"


@dataclass(frozen=True, slots=True)
class ControllerInfo(SubPayload):
    """The answer to GetControllerGain (same layout as SetControllerGain)."""

    type: int = 0
    p_gain: int = 0
    i_gain: int = 0
    d_gain: int = 0

    ID: ClassVar[int] = 21
    FORMAT: ClassVar[struct.Struct] = struct.Struct("<BIII")
    FIELDS: ClassVar = (("type", _U8), ("p_gain", _U32), ("i_gain", _U32), ("d_gain", _U32))


COMMAND_TYPES: dict[int, type[SubPayload]] = {
    c.ID: c
    for c in (BaseControl, Sound, SoundSequence, RequestExtra, GeneralPurposeOutput, SetControllerGain,
              GetControllerGain)
}
"""Host -> base sub-payloads by id."""

FEEDBACK_TYPES: dict[int, type[SubPayload]] = {
    c.ID: c
    for c in (BasicSensorData, DockingIR, Inertia, Cliff, Current, HardwareVersion, FirmwareVersion, RawGyro,
              GeneralPurposeInput, UniqueDeviceID, ControllerInfo)
}
"""Base -> host sub-payloads by id."""


# --------------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------------


def xor_checksum(data: bytes | bytearray | memoryview) -> int:
    """XOR of all bytes, by folding one big integer (much faster than a Python loop over bytes)."""
    n = len(data)
    if n == 0:
        return 0
    x = int.from_bytes(data, "little")
    width = 8
    while width < 8 * n:
        width *= 2
    while width > 8:
        width //= 2
        x = (x >> width) ^ (x & ((1 << width) - 1))
    return x


def encode_frame(*sub_payloads: SubPayload) -> bytes:
    """One frame ``AA 55 len payload checksum`` carrying the given sub-payloads in order."""
    if not sub_payloads:
        raise CodecError("a frame needs at least one sub-payload")
    payload = b"".join(p.encode() for p in sub_payloads)
    if len(payload) > MAX_PAYLOAD:
        raise CodecError(f"payload of {len(payload)} bytes exceeds the {MAX_PAYLOAD}-byte frame limit")
    body = bytes((len(payload),)) + payload
    return HEADER + body + bytes((xor_checksum(body),))


@dataclass(frozen=True, slots=True)
class UnknownSubPayload:
    """A sub-payload whose id this direction's table does not know: skipped by its length."""

    id: int
    data: bytes


@dataclass(frozen=True, slots=True)
class Frame:
    """One valid frame's decoded sub-payloads, in wire order (unknown ids and bad ones left out)."""

    sub_payloads: tuple[SubPayload, ...]

    def get(self, cls: type[SubPayload]) -> Any:
        """The first sub-payload of this type, or None."""
        for p in self.sub_payloads:
            if type(p) is cls:
                return p
        return None


@dataclass(slots=True)
class ParserStats:
    """What a FrameParser has seen. bytes_received = bytes in frames + bytes_dropped + bytes pending."""

    bytes_received: int = 0
    frames: int = 0
    bytes_in_frames: int = 0
    bytes_dropped: int = 0
    """Bytes discarded while hunting for a header (garbage, or the start of a rejected frame)."""
    bad_checksums: int = 0
    """Header candidates rejected because the XOR did not come to 0 (corrupt or truncated frames)."""
    malformed_frames: int = 0
    """Checksum-valid candidates whose sub-payload ids/lengths do not tile the payload exactly."""
    unknown_sub_payloads: int = 0
    skipped_sub_payloads: int = 0
    """Known ids the parser was told not to decode (`only=`)."""
    bad_sub_payloads: int = 0
    """Known ids with the wrong length (skipped by their length; the rest of the frame is kept)."""
    by_id: dict[int, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "bytes_received": self.bytes_received,
            "frames": self.frames,
            "bytes_in_frames": self.bytes_in_frames,
            "bytes_dropped": self.bytes_dropped,
            "bad_checksums": self.bad_checksums,
            "malformed_frames": self.malformed_frames,
            "unknown_sub_payloads": self.unknown_sub_payloads,
            "skipped_sub_payloads": self.skipped_sub_payloads,
            "bad_sub_payloads": self.bad_sub_payloads,
        }


class FrameParser:
    """Streaming frame parser: feed() it bytes in any chunking and get the complete valid frames.

    On a bad checksum (a corrupt frame, or a truncated one whose declared length ran into the next
    frame) or a payload that does not split into sub-payloads, it drops only the candidate's first
    header byte and hunts for the next ``AA 55`` from there, so a valid frame that started inside the
    rejected span is still found. Nothing here is thread-safe: one parser per reader.

    `types` is the direction's decoder table (:data:`FEEDBACK_TYPES` by default, :data:`COMMAND_TYPES`
    for a base emulator). With keep_unknown=True unknown sub-payloads are returned as
    :class:`UnknownSubPayload` instead of being skipped silently (they are counted either way).
    only: decode just these ids (a reader that needs a few saves the rest's cost); the others are still
    length-checked as part of the frame, then skipped and counted in `stats.skipped_sub_payloads`.
    """

    def __init__(
        self,
        types: dict[int, type[SubPayload]] | None = None,
        *,
        keep_unknown: bool = False,
        only: Iterable[int] | None = None,
    ):
        self._types = FEEDBACK_TYPES if types is None else types
        self._lengths = {i: t.length() for i, t in self._types.items()}
        if only is not None:
            only = set(only)
            missing = only - set(self._types)
            if missing:
                raise ValueError(f"FrameParser only={sorted(missing)}: not ids of this direction's table")
            self._skip = frozenset(set(self._types) - only)
        else:
            self._skip = frozenset()
        self._keep_unknown = keep_unknown
        self._buf = bytearray()
        self.stats = ParserStats()

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any partial frame (after a reconnect); the stats keep counting."""
        self.stats.bytes_dropped += len(self._buf)
        self._buf.clear()

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        stats = self.stats
        stats.bytes_received += len(data)
        buf = self._buf
        buf += data
        frames: list[Frame] = []
        pos = 0
        n = len(buf)
        while True:
            h = buf.find(HEADER, pos)
            if h < 0:
                # keep a trailing 0xAA: it may be the first half of a header split across chunks
                keep = 1 if n and buf[n - 1] == 0xAA else 0
                stats.bytes_dropped += n - keep - pos
                pos = n - keep
                break
            stats.bytes_dropped += h - pos
            pos = h
            if n - h < 3:
                break
            length = buf[h + 2]
            end = h + 4 + length
            if end > n:
                break
            if xor_checksum(buf[h + 2 : end]) != 0:
                stats.bad_checksums += 1
            else:
                frame = self._decode_payload(h + 3, h + 3 + length)
                if frame is not None:
                    frames.append(frame)
                    stats.frames += 1
                    stats.bytes_in_frames += end - h
                    pos = end
                    continue
                stats.malformed_frames += 1
            # rejected: drop the first header byte only, hunt again from the next byte
            stats.bytes_dropped += 1
            pos = h + 1
        if pos:
            del buf[:pos]
        return frames

    def _decode_payload(self, start: int, end: int) -> Frame | None:
        buf = self._buf
        if end - start < 2:
            return None
        # first pass: the (id, len) chain must tile the payload exactly
        i = start
        while i < end:
            if end - i < 2:
                return None
            i += 2 + buf[i + 1]
        if i != end:
            return None
        out: list[Any] = []
        stats = self.stats
        types = self._types
        lengths = self._lengths
        skip = self._skip
        i = start
        while i < end:
            sid, slen = buf[i], buf[i + 1]
            at = i + 2
            i = at + slen
            cls = types.get(sid)
            if cls is None or sid in skip:
                if cls is not None:
                    stats.skipped_sub_payloads += 1
                    continue
                stats.unknown_sub_payloads += 1
                if self._keep_unknown:
                    out.append(UnknownSubPayload(sid, bytes(buf[at:i])))
                continue
            expect = lengths[sid]
            if expect >= 0 and slen != expect:
                stats.bad_sub_payloads += 1
                continue
            try:
                out.append(cls.decode_from(buf, at, slen))
            except (CodecError, struct.error):
                stats.bad_sub_payloads += 1
                continue
            stats.by_id[sid] = stats.by_id.get(sid, 0) + 1
        return Frame(tuple(out))
