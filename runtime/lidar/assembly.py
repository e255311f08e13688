"""Revolution assembly from decoded samples, and the one plausibility check a complete revolution must pass.

The rules are stated once, in `plausibility`, over three numbers (`AngleStats`: sample count, largest angle
step, total angular travel). `validate_revolution` computes them from a whole revolution's angles; the
`Assembler` folds them in while the revolution arrives, block by block, so completing one costs a few
comparisons and one copy, not a pass over the whole revolution. Both give the numbers to `plausibility`.
Given `IntegrityRules`, the Assembler also checks a plausible revolution's samples for flipped bits
(runtime/lidar/integrity.py): one vectorised pass over ~250 samples when it completes.
Given a `FovWindow` (runtime/lidar/window.py: a contract whose decision_window is "fov"), the Assembler also
closes decision windows: the last 360 degrees of samples, from one window close to the next (`WindowCloser`:
the sample whose swept angle passes the field of view's close angle is the first of the next window). The
start-flag revolution stays the unit of the checks and of the period; a window is made of the tail of the
revolution before (from its close on) and the head of the one in progress, kept in two buffers that swap at
each start flag (no copy until a window is made). A window is kept only if the revolution it began in was
accepted, the one in progress has no angle step beyond max_angle_step_deg so far, and its field of view has
at least its share of min_samples_per_revolution (`Completed` with kind WINDOW_REFUSED / WINDOW_SHORT
otherwise). The revolution in progress is judged whole at its start flag: refused then, the next window
(which holds the rest of it) is refused too.
Hazards (docs/rplidar.md, "Driver hazards"): 4 (a misaligned stream that passes the frame checks is caught
here), 7 (every sample is kept, so empty revolutions are delivered) and 8 (what comes before the first start
flag is dropped; a revolution is complete when the next start flag arrives).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.config import LidarSettings
from runtime.lidar.frames import DecodedFrames
from runtime.lidar.integrity import IntegrityRules, check_integrity
from runtime.lidar.revolution import Revolution
from runtime.lidar.setup import resolve
from runtime.lidar.window import FovWindow, WindowCloser

__all__ = ["AngleStats", "Assembler", "Completed", "plausibility", "validate_revolution", "wrapped_steps",
           "IMPLAUSIBLE", "CORRUPT", "WINDOW_REFUSED", "WINDOW_SHORT"]

IMPLAUSIBLE = "lidar_bad_revolution"
"""The fault kind of a revolution `plausibility` refuses (a lost start flag, a misaligned stream)."""
CORRUPT = "lidar_corrupt_revolution"
"""The fault kind of a plausible revolution whose samples show flipped bits (or that came too soon after a
frame that failed its check bits, runtime/lidar/stream.py)."""
WINDOW_REFUSED = "lidar_window_refused"
"""A decision window not decided on: the revolution it began in was refused (or there was none: a gap, a
restart), or the revolution in progress has an implausible angle step."""
WINDOW_SHORT = "lidar_window_short"
"""A decision window whose field of view holds fewer samples than its share of min_samples_per_revolution."""


@dataclass(frozen=True)
class AngleStats:
    """What plausibility is judged on: the sample count, the largest |angle step| and the sum of the steps."""

    count: int
    max_step: float
    travel: float


def wrapped_steps(angle_deg: np.ndarray, prev: float) -> np.ndarray:
    """Steps between consecutive angles, wrapped into [-180, 180); the first is taken from `prev`."""
    return np.mod(np.diff(angle_deg, prepend=prev) + 180.0, 360.0) - 180.0


def plausibility(stats: AngleStats, settings: LidarSettings) -> str | None:
    """Why a complete revolution is implausible, or None. Zeros count: they carry their grid angle.

    - its sample count is outside [min, max]_samples_per_revolution (a lost or spurious start flag);
    - two consecutive angles jump by more than max_angle_step_deg (a corrupted angle);
    - its total angular travel (sum of the wrapped steps) is not about one turn: one step short of 360 deg
      give or take the triangulation swing; two merged revolutions travel ~720 deg, a split one ~180.
    """
    if not (settings.min_samples_per_revolution and settings.max_samples_per_revolution):
        settings = resolve(settings)  # "0 = the mode's": for the device assumed (runtime/lidar/setup.py)
    n = stats.count
    if n < settings.min_samples_per_revolution or n > settings.max_samples_per_revolution:
        return (
            f"{n} samples (plausible: {settings.min_samples_per_revolution}-"
            f"{settings.max_samples_per_revolution})"
        )
    if stats.max_step > settings.max_angle_step_deg:
        return f"angle jump of {stats.max_step:.1f} deg (plausible: <= {settings.max_angle_step_deg:g})"
    lo, hi = 360.0 - 2 * settings.max_angle_step_deg, 360.0 + settings.max_angle_step_deg
    if not lo <= stats.travel <= hi:
        return f"angular travel {stats.travel:.0f} deg (plausible: {lo:.0f}-{hi:.0f})"
    return None


def angle_stats(angle_deg: np.ndarray) -> AngleStats:
    """The statistics of a whole revolution's angles (its first step is the one into its second sample)."""
    if angle_deg.shape[0] < 2:
        return AngleStats(int(angle_deg.shape[0]), 0.0, 0.0)
    steps = wrapped_steps(angle_deg[1:], float(angle_deg[0]))
    return AngleStats(int(angle_deg.shape[0]), float(np.max(np.abs(steps))), float(steps.sum()))


def validate_revolution(angle_deg: np.ndarray, settings: LidarSettings) -> str | None:
    """`plausibility` of a whole revolution, from its angles."""
    return plausibility(angle_stats(angle_deg), settings)


@dataclass(frozen=True)
class Completed:
    """A revolution completed by a start flag: the revolution, or (then None) why it is refused and the
    fault kind that counts it (IMPLAUSIBLE or CORRUPT)."""

    revolution: Revolution | None
    why: str | None
    kind: str = ""
    held_off: bool = False
    """Refused only for coming too soon after a bad frame (its own samples passed every check)."""


class Assembler:
    """The revolution being assembled: preallocated sample arrays plus its running `AngleStats`.

    Owns everything between decoded samples and complete revolutions: the arrays, whether a start flag has
    been seen since the last reset, and the last angle of the previous block (for the step into the next).
    integrity: the checks for flipped bits a plausible revolution must also pass (None: plausibility only)."""

    def __init__(self, settings: LidarSettings, integrity: IntegrityRules | None = None,
                 window: FovWindow | None = None):
        self.settings = settings = resolve(settings)
        self.integrity = integrity
        self.capacity = settings.max_samples_per_revolution + 1
        self.angle, self.distance, self.quality, self.t = self._buffers()
        self.windows: list[Completed] = []
        """Decision windows closed since the caller last took them (window mode only)."""
        self.set_window(window)
        self.reset()

    def _buffers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        c = self.capacity
        return np.empty(c), np.empty(c), np.empty(c, dtype=np.int16), np.empty(c)

    def set_window(self, window: FovWindow | None) -> None:
        """Close decision windows of `window` from now on (None or a full window: revolutions only); the
        revolution in progress goes on (the first window is the one that begins at the next close)."""
        self.window = None if window is None or window.full else window
        self._closer = None if self.window is None else WindowCloser(self.window)
        self._prev = self._buffers() if self.window is not None else None
        self._min_fov_samples = 0 if self.window is None else int(
            self.settings.min_samples_per_revolution * self.window.span_deg / 360.0)
        self._forget_windows()

    def _forget_windows(self) -> None:
        self._prev_n = 0
        self._prev_close: int | None = None
        """Where the window in progress began in the previous revolution's buffers (None: no window began in
        the revolution before, or it was refused)."""
        self._cur_close: int | None = None

    def reset(self) -> None:
        """Drop the revolution in progress: the next one starts at the next start flag."""
        self._restart(started=False)
        self._last_angle: float | None = None
        self._forget_windows()
        if self._closer is not None:
            self._closer.reset()

    def _restart(self, *, started: bool) -> None:
        self.started = started
        """A start flag has been seen: the samples are a revolution from its beginning (hazard 8)."""
        self.n = 0  # stored (at most capacity)
        self.count = 0  # received
        self.max_step = 0.0
        self.travel = 0.0

    @property
    def last_angle_deg(self) -> float | None:
        """The reported angle of the last sample pushed (None after a reset)."""
        return self._last_angle

    @property
    def stats(self) -> AngleStats:
        return AngleStats(self.count, self.max_step, self.travel)

    def push(self, dec: DecodedFrames, k: int, t: float, start: int = 0) -> list[Completed]:
        """Append samples [start, k) of a block (k > start) received at t; return the revolutions they complete
        (and, in window mode, add the windows they close to `windows`).

        The angle steps are computed once per block (the first against the previous block's last angle)
        and folded into the running statistics."""
        angles = dec.angle_deg[start:k]
        prev = angles[0] if self._last_angle is None else self._last_angle
        w = wrapped_steps(angles, prev)
        absw = np.abs(w)
        self._last_angle = float(angles[-1])
        done: list[Completed] = []
        lo = start
        flags = (np.flatnonzero(dec.new_scan[start:k]) + start).tolist()
        if self._closer is None:
            events = flags
        else:  # a close (tagged -1 - index) comes after a start flag at the same sample
            events = sorted(flags + [-1 - c for c in self._closes(dec, start, k)], key=lambda e: (e, 1) if e >= 0
                            else (-1 - e, 2))
        for j in events:
            i = j if j >= 0 else -1 - j
            if i > lo:
                if self.started:
                    self._add(dec, lo, i, t, w, absw, start)
                lo = i
            if j < 0:
                if self.started:
                    self._close_window(t)
                continue
            if self.started and self.count:
                done.append(self._complete(t))
                if self._prev is not None:
                    self._swap(done[-1].revolution is not None)
            self._restart(started=True)
        if self.started and k > lo:
            self._add(dec, lo, k, t, w, absw, start)
        return done

    def _closes(self, dec: DecodedFrames, start: int, k: int) -> list[int]:
        """Indices in [start, k) of the samples that close a window (WindowCloser: in order, each once)."""
        closes: list[int] = []
        s = start
        while s < k:
            i = self._closer.first_close(dec.angle_deg[s:k], dec.distance_mm[s:k], dec.new_scan[s:k])
            if i < 0:
                break
            closes.append(s + i)
            s += i + 1
        return closes

    def forget_window(self) -> None:
        """The revolution the window in progress began in was refused after all (a hold-off): it is not decided
        on when it closes."""
        self._prev_close = None

    def _swap(self, accepted: bool) -> None:
        """A revolution completed: its buffers become the previous revolution's, where the window in progress
        began (if it began there and the revolution was accepted)."""
        cur = (self.angle, self.distance, self.quality, self.t)
        self.angle, self.distance, self.quality, self.t = self._prev
        self._prev = cur
        self._prev_n = self.n
        self._prev_close = self._cur_close if accepted else None
        self._cur_close = None

    def _close_window(self, t: float) -> None:
        """The sample at the current position closes a window: the samples from the last close to here, if the
        window may be decided on (`windows` gets the verdict)."""
        p0, n = self._prev_close, self.n
        self._cur_close = n
        self._prev_close = None  # a second close in this revolution would begin in it, not in the one before
        if p0 is None:
            self.windows.append(Completed(None, "the window began in a refused or missing revolution",
                                          WINDOW_REFUSED))
            return
        if self.max_step > self.settings.max_angle_step_deg:
            self.windows.append(Completed(None, f"angle jump of {self.max_step:.1f} deg in the revolution in "
                                          f"progress", WINDOW_REFUSED))
            return
        pa, pd, pq, pt = self._prev
        m = self._prev_n
        angle = np.concatenate((pa[p0:m], self.angle[:n]))
        in_fov = int(np.count_nonzero(self.window.contains(angle)))
        if in_fov < self._min_fov_samples:
            self.windows.append(Completed(None, f"{in_fov} samples in the field of view (at least "
                                          f"{self._min_fov_samples})", WINDOW_SHORT))
            return
        self.windows.append(Completed(Revolution(
            angle_deg=angle, distance_mm=np.concatenate((pd[p0:m], self.distance[:n])),
            quality=np.concatenate((pq[p0:m], self.quality[:n])), t_s=np.concatenate((pt[p0:m], self.t[:n])),
            t_complete_s=t), None))

    def _complete(self, t: float) -> Completed:
        why = plausibility(self.stats, self.settings)
        if why is not None:
            return Completed(None, why, IMPLAUSIBLE)
        n = self.n
        if self.integrity is not None:
            why = check_integrity(self.angle[:n], self.distance[:n], self.quality[:n], self.integrity)
            if why is not None:
                return Completed(None, why, CORRUPT)
        return Completed(self._revolution(t), None)

    def _add(self, dec: DecodedFrames, lo: int, hi: int, t: float, w: np.ndarray, absw: np.ndarray,
             base: int) -> None:
        """Samples [lo, hi) of a block; w/absw are the wrapped angle steps of its samples from `base` on
        (w[i - base] = a[i] - a[i-1])."""
        c = min(hi - lo, self.capacity - self.n)
        if c > 0:
            n = self.n
            self.angle[n:n + c] = dec.angle_deg[lo:lo + c]
            self.distance[n:n + c] = dec.distance_mm[lo:lo + c]
            self.quality[n:n + c] = dec.quality[lo:lo + c]
            self.t[n:n + c] = t
            self.n = n + c
        # the step into sample lo belongs to this revolution only if it continues one from an earlier block
        s0 = lo if self.count else lo + 1
        self.count += hi - lo
        if hi > s0:
            self.max_step = max(self.max_step, float(absw[s0 - base:hi - base].max()))
            self.travel += float(w[s0 - base:hi - base].sum())

    def _revolution(self, t_complete: float) -> Revolution:
        n = self.n
        return Revolution(
            angle_deg=self.angle[:n].copy(),
            distance_mm=self.distance[:n].copy(),
            quality=self.quality[:n].copy(),
            t_s=self.t[:n].copy(),
            t_complete_s=t_complete,
        )
