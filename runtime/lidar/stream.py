"""One scan stream's bytes -> complete revolutions, each accepted or refused (and why): the frame decoder of
the mode's wire format, the assembler with the checks of that format, and the line's check-bit record.

`ScanStream.feed(data, t)` is the reader's whole per-block path (runtime/lidar/reader.py publishes, counts and
restarts on what it returns), so benchmarks and tests drive exactly that path without a port
(harness/bench/lidar_integrity.py).

Per format (`configure`): the decoder of the setup's answer type (runtime/lidar/setup.py `make_decoder`),
the plausibility bounds of its mode (runtime/lidar/setup.py `stream_settings`), and the integrity checks of
runtime/lidar/integrity.py for legacy frames only.

Legacy frames, check bits: a legacy frame's only checks are S, !S and C, 3 of its 40 bits, so each frame
they refuse stands for about 12 flipped bits they would have missed on the same line. A bad frame ends the
stream (the reader restarts it); the revolutions completed in its block and the next
`lidar.bad_frame_holdoff_revolutions` after it, across the restart (the line is the same), are refused too.

Capsule formats, breaks: their decoders check each frame's checksum and sync nibbles and resynchronise by
themselves, marking where (`DecodedFrames.breaks`). A checksum or sync break leaves a gap in the revolution
in progress: it is refused at once (`BAD_CHECKSUM`, `RESYNC`) and the next revolution starts at the next
start flag; a new-scan break (the device restarted its scan) drops the revolution in progress silently.

Decision windows (`set_window`, runtime/lidar/assembly.py): the windows a block closes come with its
revolutions (`Fed.windows`). A block whose frames went bad, or whose revolution in progress is refused at a
break, keeps none of them (their samples include that revolution's); during the hold-off they are refused
with the revolutions.
"""

from __future__ import annotations

from dataclasses import dataclass

from runtime.config import LidarSettings
from runtime.lidar.assembly import CORRUPT, WINDOW_REFUSED, Assembler, Completed
from runtime.lidar.frames import (
    BREAK_CHECKSUM,
    BREAK_NEW_SCAN,
    BREAK_SYNC,
    DecodedFrames,
    FrameDecoder,
    LegacyScanDecoder,
)
from runtime.lidar.integrity import IntegrityRules
from runtime.lidar.setup import LidarSetup, assumed_setup, stream_settings
from runtime.lidar.window import FovWindow

__all__ = ["ScanStream", "Fed", "BAD_CHECKSUM", "RESYNC"]

BAD_CHECKSUM = "lidar_bad_checksum"
"""The fault kind of a revolution refused for a frame that failed its checksum (capsule formats)."""
RESYNC = "lidar_resync"
"""The fault kind of a revolution refused for bytes skipped to find the next frame (capsule formats)."""
_BREAK_KINDS = {BREAK_CHECKSUM: BAD_CHECKSUM, BREAK_SYNC: RESYNC}


@dataclass(frozen=True)
class Fed:
    """What one block completed, in order, and where the stream went bad (None: every frame was good; else
    nothing after the bad frame was used and the stream must be restarted)."""

    completed: list[Completed]
    bad: str | None = None
    used: int = 0
    """Frames of the block that were assembled (all of its whole frames, or those before the bad one)."""
    windows: tuple[Completed, ...] = ()
    """The decision windows the block closed, in order (window mode only)."""


class ScanStream:
    """The decoder, the assembler (with the integrity checks of the device and format) and the hold-off.

    setup: the device and mode (None: `assumed_setup(settings)`, legacy SCAN); decoder: the frame decoder
    (None: a fresh one of the setup's answer type, the legacy one where there is none)."""

    def __init__(self, settings: LidarSettings, decoder: FrameDecoder | None = None, *,
                 setup: LidarSetup | None = None):
        self.base_settings = settings
        self.holdoff = 0
        """Completed revolutions still to be refused after the last bad frame."""
        self.bad_frames = 0
        """Frames the format's own checks refused (capsule checksums), over the stream's life."""
        self.setup: LidarSetup | None = None
        self.window: FovWindow | None = None
        self.configure(setup or assumed_setup(settings), decoder or LegacyScanDecoder())

    def set_window(self, window: FovWindow | None) -> None:
        """Close decision windows of `window` from now on (None: revolutions only); the revolution in progress
        goes on. Kept across a change of setup."""
        self.window = window
        self.assembler.set_window(window)

    def configure(self, setup: LidarSetup, decoder: FrameDecoder) -> None:
        """A scan of `setup`'s mode starts: its decoder, its bounds and checks, nothing in progress (the hold-off
        stays). The assembler is rebuilt only when the setup changed."""
        self.decoder = decoder
        if setup != self.setup:
            self.setup = setup
            self.settings = stream_settings(self.base_settings, setup)
            rules = IntegrityRules.for_format(setup.profile, setup.answer_type, self.settings,
                                              setup.mode.max_distance_m)
            self.assembler = Assembler(self.settings, rules, self.window)
        self.assembler.reset()

    def degrees_to_next_event(self) -> float | None:
        """Reported degrees from the last sample to the next point where something is due: the start flag at
        0 (a revolution completes; its time measures the period) and, with a window, its close threshold (a
        decision), in [0, 360); None before the first sample of a stream."""
        a = self.assembler.last_angle_deg
        if a is None:
            return None
        to_flag = (0.0 - a) % 360.0
        if self.window is None or self.window.full:
            return to_flag
        return min(to_flag, (self.window.close_at_deg - a) % 360.0)

    def restart(self, decoder: FrameDecoder) -> None:
        """A new scan of the same mode: a fresh decoder, no revolution in progress (the hold-off stays)."""
        self.decoder = decoder
        self.assembler.reset()

    def drop(self) -> None:
        """Drop the revolution in progress (the stream is about to be restarted)."""
        self.assembler.reset()

    def feed(self, data: bytes, t: float) -> Fed:
        """Decode a block received at t and assemble its good frames."""
        dec = self.decoder.feed(data)
        if dec is None:
            return Fed([])
        self.bad_frames += dec.bad_frames
        k = dec.first_bad
        done = self._assemble(dec, k, t)  # also with no sample: a block may hold only a break
        windows = self._take_windows()
        if k < len(dec):  # the block's own revolutions are refused, then the next N
            self.assembler.reset()
            self.holdoff = self.settings.bad_frame_holdoff_revolutions
            why = f"frame {k} of a {len(dec)}-frame block: {dec.bad_reason}"
            return Fed([self._refuse(c) for c in done], why, k, tuple(_unused(w, why) for w in windows))
        if windows and (self.holdoff or any(c.kind in _BREAK_KINDS.values() for c in done)):
            why = "within the hold-off of a bad frame" if self.holdoff else "the revolution in progress had a gap"
            windows = [_unused(w, why) for w in windows]
        if self.holdoff:
            done = [self._held(c) for c in done]
            if any(c.held_off for c in done):  # the window in progress began in a revolution refused here
                self.assembler.forget_window()
        return Fed(done, None, k, tuple(windows))

    def _take_windows(self) -> list[Completed]:
        asm = self.assembler
        if not asm.windows:
            return []
        windows, asm.windows = asm.windows, []
        return windows

    def _assemble(self, dec: DecodedFrames, k: int, t: float) -> list[Completed]:
        """Samples [0, k) into the assembler, split at the format's breaks (a break at k, the block's end, is
        before the next block's first sample)."""
        done: list[Completed] = []
        lo = 0
        for i, kind in dec.breaks:
            if i > k:
                break
            if i > lo:
                done += self.assembler.push(dec, i, t, lo)
            lo = i
            refused = self._break(kind, i, len(dec))
            if refused is not None:
                done.append(refused)
        if k > lo:
            done += self.assembler.push(dec, k, t, lo)
        return done

    def _break(self, kind: str, i: int, n: int) -> Completed | None:
        """A gap before sample i: the revolution in progress is refused (a checksum or sync break) or dropped
        (a new scan); the next one starts at the next start flag."""
        asm = self.assembler
        in_progress = asm.started and asm.count > 0
        asm.reset()
        fault = _BREAK_KINDS.get(kind)
        if fault is None or not in_progress:
            if kind != BREAK_NEW_SCAN and fault is None:  # pragma: no cover - a kind frames.py does not define
                raise ValueError(f"unknown break kind {kind!r}")
            return None
        what = "a frame failed its checksum" if kind == BREAK_CHECKSUM else "bytes were skipped to resynchronise"
        return Completed(None, f"{what} before sample {i} of a {n}-sample block: the revolution has a gap", fault)

    def _held(self, c: Completed) -> Completed:
        if self.holdoff <= 0:
            return c
        self.holdoff -= 1
        return self._refuse(c)

    def _refuse(self, c: Completed) -> Completed:
        if c.revolution is None:
            return c
        n = self.settings.bad_frame_holdoff_revolutions
        return Completed(None, f"within {n} revolutions of a frame that failed its check bits", CORRUPT,
                         held_off=True)


def _unused(window: Completed, why: str) -> Completed:
    """A window not decided on for what its block held (its own verdict kept when it had one)."""
    if window.revolution is None:
        return window
    return Completed(None, why, WINDOW_REFUSED)
