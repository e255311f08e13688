"""One scan stream's bytes -> complete revolutions, each accepted or refused (and why): the frame decoder,
the assembler with its checks, and the line's check-bit record.

`ScanStream.feed(data, t)` is the reader's whole per-block path (runtime/lidar/reader.py publishes, counts and
restarts on what it returns), so benchmarks and tests drive exactly that path without a port
(harness/bench/lidar_integrity.py).

Check-bit statistics: a legacy frame's only checks are S, !S and C, 3 of its 40 bits, so each frame they
refuse stands for about 12 flipped bits they would have missed on the same line. A bad frame ends the stream
(the reader restarts it); the revolutions completed in its block and the next
`lidar.bad_frame_holdoff_revolutions` after it, across the restart (the line is the same), are refused too.
"""

from __future__ import annotations

from dataclasses import dataclass

from runtime.config import LidarSettings
from runtime.lidar.assembly import CORRUPT, Assembler, Completed
from runtime.lidar.frames import FrameDecoder, LegacyScanDecoder
from runtime.lidar.integrity import IntegrityRules

__all__ = ["ScanStream", "Fed"]


@dataclass(frozen=True)
class Fed:
    """What one block completed, in order, and where the stream went bad (None: every frame was good; else
    nothing after the bad frame was used and the stream must be restarted)."""

    completed: list[Completed]
    bad: str | None = None
    used: int = 0
    """Frames of the block that were assembled (all of its whole frames, or those before the bad one)."""


class ScanStream:
    """The decoder, the assembler (with the integrity checks of `settings`' device) and the hold-off."""

    def __init__(self, settings: LidarSettings, decoder: FrameDecoder | None = None):
        self.settings = settings
        self.decoder: FrameDecoder = decoder or LegacyScanDecoder()
        self.assembler = Assembler(settings, IntegrityRules.for_settings(settings))
        self.holdoff = 0
        """Completed revolutions still to be refused after the last bad frame."""

    def restart(self, decoder: FrameDecoder) -> None:
        """A new scan: a fresh decoder for its format, no revolution in progress (the hold-off stays)."""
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
        k = dec.first_bad
        done = self.assembler.push(dec, k, t) if k else []
        if k < len(dec):  # the block's own revolutions are refused, then the next N
            self.assembler.reset()
            self.holdoff = self.settings.bad_frame_holdoff_revolutions
            why = f"frame {k} of a {len(dec)}-frame block: {dec.bad_reason}"
            return Fed([self._refuse(c) for c in done], why, k)
        if self.holdoff:
            done = [self._held(c) for c in done]
        return Fed(done, None, k)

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
