"""The decision window: the samples that cover the contract's field of view, closed once its last angle has
been swept. One implementation, for the robot's reader and the simulator alike (docs/contract.md,
"Decision window").

Angles. RPLidar device angles are clockwise degrees from the device's forward mark and increase with time;
the robot frame is counter-clockwise, so a sample at device angle a lies at robot angle mount_yaw_deg - a
(runtime/contract.py). As the device angle grows the beam sweeps the robot frame from left to right: the
field of view (robot angles -fov/2 .. +fov/2) is entered at its left edge, device angle mount - fov/2 (the
window's `open_deg`), and left at its right edge, device angle mount + fov/2 (`close_deg`). A forward mount
with fov 180 gives the arc 270 -> 360/0 -> 90: it crosses the start flag, opens at 270 and closes at 90.

Why a margin past the close angle. The binning (runtime/observation.py) places samples by their REPORTED
angle, and on a triangulating device (A1/A2/A3) that is not the encoder's: a return at distance d is
reported at `encoder - beam_angle + atan(beam_offset / d)` (docs/rplidar.md, "What physical A1 units send"),
up to `beam_angle_deg` (7.9 deg) behind the encoder for far returns, a little ahead of it for the nearest
(A1M8 at 0.15 m: 1.2 deg); below 350 mm real units report anywhere between that law's offset and none; a
zero-distance sample is reported on the encoder's grid. So the last sample that bins into the field of view
can come when the encoder is `beam_angle_deg` past the FOV's edge, and the window must stay open until then.

The close test therefore runs on the SWEPT angle of each sample (`FovWindow.swept_deg`): the encoder angle
the device has surely passed when it sends the sample, from what the stream carries: a zero's reported angle
(on the grid); a return's reported angle plus the offset its distance implies (the law above; below 350 mm
only the part of it that moves the angle back, since the real offset there may be none). For a dToF device
(beam on the axis) the swept angle is the reported one; for a device whose geometry is not given, a return's
reported angle less the widest lead of the known profiles. The window closes at the first sample whose swept
angle passes `close_deg + edge_deg + margin_deg` (`close_at_deg`; edge_deg: half a bin, the binning's own
reach past the last bin centre; margin_deg = the lag + GRID_SLACK_DEG, `close_margin_deg`; A1M8: 7.9 + 0.5 =
8.4 deg). Every sample that bins into the field of view has then arrived: the window never closes early.
The cost is the margin's share of a revolution in data age (A1M8: 8.4 / 360 = 2.3%, 3.0 ms at 7.8 Hz), plus
at most a grid step (1.4 deg) to the first sample past it, or, where that sample is a return nearer than
350 mm, up to the 4 deg of its offset that the law does not guarantee. A dToF device keeps only the slack.

Triangulation also makes reported angles step backwards (docs/rplidar.md: 7-9% of steps, by 4-7 degrees), so
a crossing test on consecutive angles could fire twice per revolution; `WindowCloser` holds the one bit of
state that prevents it: after a close it re-arms only once the stream is REARM_DEG away from the close
threshold. A step backwards smaller than BACKSTEP_MAX_DEG is such a jump, never a forward run of most of a
revolution.

A full 360-degree field of view is the whole revolution: it closes at the start flag (the sample carrying
S = 1), as the revolution rule always did.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.contract import ObservationSpec
from runtime.lidar.integrity import SHORT_RANGE_MM, encoder_angle_deg
from runtime.lidar.profiles import PROFILES, LidarProfile

__all__ = [
    "FovWindow",
    "WindowCloser",
    "close_margin_deg",
    "GRID_SLACK_DEG",
    "BACKSTEP_MAX_DEG",
    "REARM_DEG",
    "WIDEST_MARGIN_DEG",
    "WIDEST_LEAD_DEG",
]

GRID_SLACK_DEG = 0.5
"""Slack on top of the triangulation lag and lead: the encoder grid's jitter (recorded standard deviation
below 0.03 deg), the 1/64-degree quantisation of reported angles and the two A1 units' 0.2-0.4 deg
disagreement on the offset law (docs/rplidar.md)."""
BACKSTEP_MAX_DEG = 45.0
"""A step from one reported angle to the next that goes backwards by less than this is a triangulation jump
(at most ~9 deg), not a forward step of more than 315 deg: it never crosses the close threshold."""
REARM_DEG = 45.0
"""After a close the window re-arms once a sample's angle lies more than this from the close threshold, on
either side: far beyond any backward jump, far short of the next revolution's close."""
SCALAR_BLOCK_MAX = 16
"""`WindowCloser.first_close` takes a block of at most this many samples one by one (`feed`): the array path
costs a fixed ~25 numpy calls whatever the block holds, about as much as 15 samples one by one (measured on the
shared 2-core machine, benchmarks/results/2026-12-17-latency.txt), and the reader's fine reads hold ~8."""

def close_margin_deg(profile: LidarProfile) -> float:
    """Degrees the encoder must be past the FOV's last edge before every sample binning into it has come:
    the largest lag of a reported angle behind its encoder angle (beam_angle_deg, far returns) +
    GRID_SLACK_DEG."""
    return max(profile.beam_angle_deg, 0.0) + GRID_SLACK_DEG


def _lead_deg(profile: LidarProfile) -> float:
    """The most a return's reported angle leads its encoder angle (the nearest return the device gives)."""
    lead = math.degrees(math.atan2(profile.beam_offset_m, profile.min_range_m)) - profile.beam_angle_deg
    return max(lead, 0.0)


WIDEST_MARGIN_DEG = max(close_margin_deg(p) for p in PROFILES.values())
"""The margin that is safe for every known profile (the default when the device is not named)."""
WIDEST_LEAD_DEG = max(_lead_deg(p) for p in PROFILES.values())
"""A return's swept angle when the device's geometry is not given: its reported angle less this."""


@dataclass(frozen=True)
class FovWindow:
    """The field of view as the arc of DEVICE angles the encoder sweeps, from `open_deg` to `close_deg`.

    open_deg / close_deg: device angles (clockwise degrees from the forward mark, in [0, 360)) of the FOV's
    first and last bin centre in sweep order; span_deg: the arc between them (the contract's fov_deg).
    edge_deg: how far past those centres a sample still bins (half a bin width). margin_deg: how far past
    the last edge the encoder must be when the window closes (`close_margin_deg`). A span of 360 is the
    whole revolution (`full`): it opens and closes at the start flag.
    """

    open_deg: float
    close_deg: float
    span_deg: float
    margin_deg: float = WIDEST_MARGIN_DEG
    edge_deg: float = 0.0
    beam_angle_deg: float | None = None
    """The device's triangulation geometry (runtime/lidar/profiles.py), for `swept_deg`; None: not given."""
    beam_offset_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("open_deg", "close_deg", "span_deg", "margin_deg", "edge_deg", "beam_offset_m") + (
                () if self.beam_angle_deg is None else ("beam_angle_deg",)):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f"FovWindow.{name} must be a finite number, got {value!r}")
        if not 0.0 < self.span_deg <= 360.0:
            raise ValueError(f"FovWindow.span_deg must be in (0, 360], got {self.span_deg!r}")
        if self.margin_deg < 0 or self.edge_deg < 0:
            raise ValueError(f"FovWindow margin_deg and edge_deg must be >= 0, got {self.margin_deg!r}, "
                             f"{self.edge_deg!r}")

    @classmethod
    def for_spec(cls, spec: ObservationSpec, mount_yaw_deg: float | None = None, *,
                 profile: LidarProfile | None = None) -> FovWindow:
        """The window of `spec`'s field of view for a lidar mounted at `mount_yaw_deg` (robot frame, CCW
        degrees; None: the spec's own). profile: the device (its triangulation sets the margin; None: the
        widest margin of the known profiles, safe for any)."""
        mount = spec.mount_yaw_deg if mount_yaw_deg is None else float(mount_yaw_deg)
        if not math.isfinite(mount):
            raise ValueError(f"mount_yaw_deg must be finite, got {mount_yaw_deg!r}")
        margin = WIDEST_MARGIN_DEG if profile is None else close_margin_deg(profile)
        beam = {} if profile is None else {"beam_angle_deg": profile.beam_angle_deg,
                                           "beam_offset_m": profile.beam_offset_m}
        fov = float(spec.fov_deg)
        if fov >= 360.0:
            return cls(0.0, 0.0, 360.0, margin_deg=0.0, edge_deg=0.0, **beam)
        half = fov / 2.0
        return cls(open_deg=float(np.mod(mount - half, 360.0)), close_deg=float(np.mod(mount + half, 360.0)),
                   span_deg=fov, margin_deg=margin, edge_deg=spec.bin_width_deg / 2.0, **beam)

    @property
    def full(self) -> bool:
        """The whole revolution: the window closes at the start flag."""
        return self.span_deg >= 360.0

    @property
    def crosses_start_flag(self) -> bool:
        """The arc the field of view bins from (its first edge to its last) contains device angle 0: its
        samples come from two revolutions (a forward mount's do). A full window starts at the flag rather
        than crossing it: False."""
        if self.full:
            return False
        return float(np.mod(self.open_deg - self.edge_deg, 360.0)) + self.span_deg + 2.0 * self.edge_deg > 360.0

    @property
    def close_at_deg(self) -> float:
        """The swept angle whose passing closes the window: close_deg + edge_deg + margin_deg (0 when full)."""
        if self.full:
            return 0.0
        return float(np.mod(self.close_deg + self.edge_deg + self.margin_deg, 360.0))

    def swept_deg(self, angle_deg: float, distance_mm: float) -> float:
        """The encoder angle the device has surely passed when it sends a sample reported at `angle_deg` with
        `distance_mm` (0: no return), not wrapped: see the module docstring."""
        a, d = float(angle_deg), float(distance_mm)
        if not d > 0:  # a zero (or NaN): on the grid
            return a
        if self.beam_angle_deg is None:
            return a - WIDEST_LEAD_DEG
        back = self.beam_angle_deg - math.degrees(math.atan2(self.beam_offset_m * 1000.0, d))
        return a + (back if d >= SHORT_RANGE_MM or back < 0.0 else 0.0)

    def swept_deg_array(self, angle_deg: np.ndarray, distance_mm: np.ndarray) -> np.ndarray:
        """`swept_deg` of a block of samples."""
        a = np.asarray(angle_deg, np.float64)
        d = np.asarray(distance_mm, np.float64)
        valid = d > 0
        if self.beam_angle_deg is None:
            return np.where(valid, a - WIDEST_LEAD_DEG, a)
        enc = encoder_angle_deg(a, np.where(valid, d, 0.0), beam_angle_deg=self.beam_angle_deg,
                                beam_offset_mm=self.beam_offset_m * 1000.0)
        back = enc - a
        return np.where(valid & (d < SHORT_RANGE_MM) & (back > 0.0), a, enc)

    def closed_by(self, prev_deg: float, deg: float) -> bool:
        """The encoder moved forward from `prev_deg` to `deg` (swept angles, `swept_deg`) across the close
        threshold (`close_at_deg`): the sample at `deg` is the first past it. Wrap-around handled; a step
        backwards of less than BACKSTEP_MAX_DEG never crosses. Stateless: `WindowCloser` adds the once-per-
        revolution rule. For a full window this tests the angle passing 0; the reader closes a full window
        at the start flag instead (`WindowCloser`)."""
        return _crosses(prev_deg, deg, self.close_at_deg)

    def contains(self, angle_deg: np.ndarray) -> np.ndarray:
        """Mask of the device angles that bin into the field of view (the binning's own reach: the FOV plus
        half a bin either side, the right edge included and the left excluded, as runtime/observation.py)."""
        a = np.asarray(angle_deg, dtype=np.float64)
        if self.full:
            return np.isfinite(a)
        back = np.mod(self.close_deg + self.edge_deg - a, 360.0)  # NaN for NaN: False below
        return back < self.span_deg + 2.0 * self.edge_deg

    def age_fraction_of_oldest(self) -> float:
        """The nominal age of the oldest FOV sample at the decision, as a fraction of a revolution: the
        encoder's travel from the FOV's first edge to the close threshold, (span + 2 edges + margin) / 360
        (forward mount, fov 180, 181 bins, A1M8 margin: 189.4 / 360 = 0.526; full: 1). The first sample past
        the threshold comes up to a grid step later; a far return at the first edge is measured up to the lag
        later (younger), a near one up to the lead earlier."""
        if self.full:
            return 1.0
        return min((self.span_deg + 2.0 * self.edge_deg + self.margin_deg) / 360.0, 1.0)

    def data_age_ms(self, window_samples_t_s: np.ndarray, t_decision_s: float) -> float:
        """Age (ms) at `t_decision_s` of the oldest of the given sample times (pass the times of the window's
        samples that lie in the field of view: `t_s[window.contains(angle_deg)]`); NaN when there are none."""
        t = np.asarray(window_samples_t_s, dtype=np.float64)
        if t.size == 0:
            return math.nan
        return (float(t_decision_s) - float(np.min(t))) * 1000.0


def _crosses(prev_deg: float, deg: float, at_deg: float) -> bool:
    fwd = (deg - prev_deg) % 360.0
    if fwd == 0.0 or fwd > 360.0 - BACKSTEP_MAX_DEG:
        return False
    to_at = (at_deg - prev_deg) % 360.0
    return 0.0 < to_at <= fwd


class WindowCloser:
    """Finds, sample by sample, the sample that closes each window: the first past the close threshold, once
    per revolution (re-armed REARM_DEG away from it); for a full window, the sample carrying the start flag.

    The closing sample is the first sample of the NEXT window (as the start flag's sample begins the next
    revolution); its arrival time is the decision's. `feed` is the scalar path (the reader), `first_close`
    the block path (the simulator); both keep the same state and agree sample for sample."""

    def __init__(self, window: FovWindow) -> None:
        self.window = window
        self._at = window.close_at_deg
        self._prev: float | None = None
        self._armed = True
        self.closes = 0
        """Windows closed so far."""

    @property
    def armed(self) -> bool:
        """The window of the revolution in progress has not closed yet."""
        return self._armed

    def reset(self) -> None:
        """Forget the stream (a restart): the next sample crosses nothing; armed."""
        self._prev = None
        self._armed = True

    def feed(self, angle_deg: float, distance_mm: float = 0.0, new_scan: bool = False) -> bool:
        """One sample (reported angle, distance; 0: no return); True when it closes the window."""
        a = self.window.swept_deg(angle_deg, distance_mm)
        if not math.isfinite(a):
            return False  # a garbage angle neither closes nor moves the state
        prev, self._prev = self._prev, a
        if self.window.full:
            closed = bool(new_scan)
        elif not self._armed:
            away = (a - self._at) % 360.0
            self._armed = REARM_DEG < away < 360.0 - REARM_DEG
            closed = False
        else:
            closed = prev is not None and _crosses(prev, a, self._at)
        if closed:
            self._armed = False
            self.closes += 1
        return closed

    def first_close(self, angle_deg: np.ndarray, distance_mm: np.ndarray,
                    new_scan: np.ndarray | None = None) -> int:
        """Index of the first sample of the block that closes the window, or -1. The state advances through
        that sample (or the whole block when none closes): feed the rest of the block again to go on."""
        raw_a = np.asarray(angle_deg, np.float64).ravel()
        raw_d = np.asarray(distance_mm, np.float64).ravel()
        n = raw_a.shape[0]
        if n <= SCALAR_BLOCK_MAX:  # a few samples (the reader's fine reads): the per-sample path is cheaper
            return self._first_close_scalar(raw_a, raw_d, None if new_scan is None else
                                            np.asarray(new_scan, bool).ravel())
        a = self.window.swept_deg_array(raw_a, raw_d)
        flags = np.zeros(n, bool) if new_scan is None else np.asarray(new_scan, bool).ravel()
        if not np.isfinite(a).all():  # rare (garbage): the scalar path skips them exactly as feed does
            return self._first_close_scalar(raw_a, raw_d, flags)
        if self.window.full:
            hits = np.flatnonzero(flags)
            k = int(hits[0]) if hits.size else -1
        else:
            prev = np.empty(n)
            prev[0] = a[0] if self._prev is None else self._prev
            prev[1:] = a[:-1]
            fwd = np.mod(a - prev, 360.0)
            to_at = np.mod(self._at - prev, 360.0)
            cross = (fwd > 0.0) & (fwd <= 360.0 - BACKSTEP_MAX_DEG) & (to_at > 0.0) & (to_at <= fwd)
            if self._prev is None:
                cross[0] = False
            first = 0
            if not self._armed:
                away = np.mod(a - self._at, 360.0)
                rearm = np.flatnonzero((away > REARM_DEG) & (away < 360.0 - REARM_DEG))
                if rearm.size == 0:
                    self._prev = float(a[-1])
                    return -1
                first = int(rearm[0]) + 1  # the re-arming sample itself cannot cross (it is far away)
                self._armed = True
            hits = np.flatnonzero(cross[first:])
            k = first + int(hits[0]) if hits.size else -1
        if k < 0:
            self._prev = float(a[-1])
            return -1
        self._prev = float(a[k])
        self._armed = False
        self.closes += 1
        return k

    def _first_close_scalar(self, a: np.ndarray, d: np.ndarray, flags: np.ndarray | None) -> int:
        feed = self.feed
        for i, (ai, di) in enumerate(zip(a.tolist(), d.tolist())):
            if feed(ai, di, False if flags is None else bool(flags[i])):
                return i
        return -1
