"""The driver-faithful RPLidar model: the sample stream a real device produces, not an ideal ray sensor.

What it reproduces (docs/rplidar.md, "Wire protocol" and "What physical A1 units send"):
- samples at the sample rate of the scan mode the device runs (Standard unless told; `set_mode`), each at
  its own time and so its own robot pose;
- an even encoder grid: the encoder angle advances 360 * scan_rate / sample_rate per sample; the scan rate
  is drawn per device (A1M8: 7.7-8.4 Hz recorded) and jitters per revolution, so samples per revolution vary;
- triangulation geometry: each beam leaves 24 mm beside the rotation centre, pointing 7.9 deg behind the
  encoder mark; the hit is reported as angle and range about the centre, so reported angles within a
  revolution are not monotonic (every switch between a zero and a valid sample jumps by 4-7 deg);
  dToF models (C and S series: no offset, no beam angle) report every sample at its encoder angle;
- no-return samples at the grid angle with distance 0: beyond / below range, grazing surfaces, and
  dropouts that come in runs (a two-state Markov chain, which reproduces the recorded share of negative
  angle steps); the recorded quality mix; range noise;
- angles clockwise from the device's forward mark, mount yaw applied, quantised to 1/64 deg and distance to
  1/4 mm exactly as the wire format carries them; the S flag on the sample where the encoder passes 0.

Output: `LidarSamples` arrays whose rows are exactly `rplidar.RPLidar.iter_measures()` tuples
`(new_scan, quality, angle_deg, distance_mm)`, plus each sample's time and encoder angle. Those are the
legacy format's fields in every mode; a capsule format carries less of them (sim/devices/rplidar_capsules.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from runtime.lidar.profiles import PROFILES, STANDARD, LidarProfile, ScanMode
from sim.world.raycast import cast_rays_xy
from sim.world.world import World

__all__ = ["LidarOptions", "LidarModel", "LidarSamples"]


@dataclass(frozen=True)
class LidarOptions:
    """Per-instance behaviour; the defaults reproduce the recorded A1 statistics in a typical room.

    The domain-randomisation knobs of the training env map onto these fields.
    """

    scan_rate_hz: float | None = None
    """Fixed scan rate; None draws one per instance from `scan_rate_range_hz` (or the profile's)."""
    scan_rate_range_hz: tuple[float, float] | None = None
    """Override of the profile's range to draw the scan rate from (e.g. the randomisation range)."""
    rate_jitter_rel: float = 0.002
    """Relative standard deviation of the scan rate from one revolution to the next."""
    dropout_rate: float = 0.42
    """Stationary share of samples lost to dark/absorbing surfaces (before geometric zeros)."""
    dropout_run_samples: float = 5.0
    """Mean length of a run of dropped samples (recorded: ~8% negative angle steps with ~45% zeros)."""
    grazing_deg: float = 75.0
    """Beyond this incidence angle the chance of a return falls linearly to zero at 89 deg."""
    range_noise_scale: float = 1.0
    """Multiplies the profile's range noise."""
    mount_yaw_error_deg: float = 0.0
    """True mount yaw minus the nominal one (a calibration error the policy must tolerate)."""
    zero_quality_share: float = 1 / 3
    """Share of zero-distance samples reported with quality 0 (recorded: ~1/3; the rest report 15)."""
    low_quality_share: float = 0.015
    """Share of valid samples with quality 8-14 instead of 15."""


@dataclass
class LidarSamples:
    """A block of samples in arrival order. Rows are iter_measures() tuples plus the sample time."""

    t_s: np.ndarray
    new_scan: np.ndarray
    quality: np.ndarray
    angle_deg: np.ndarray
    distance_mm: np.ndarray
    encoder_deg: np.ndarray | None = None
    """Each sample's encoder angle (clockwise degrees from the forward mark, in [0, 360), unquantised): what a
    capsule format carries as its start angle (sim/devices/rplidar_capsules.py). None where unknown."""

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    @classmethod
    def empty(cls) -> LidarSamples:
        return cls(np.zeros(0), np.zeros(0, bool), np.zeros(0, np.int16), np.zeros(0), np.zeros(0), np.zeros(0))

    @classmethod
    def concat(cls, parts: list[LidarSamples]) -> LidarSamples:
        if not parts:
            return cls.empty()
        fields = [np.concatenate([getattr(p, f) for p in parts]) for f in
                  ("t_s", "new_scan", "quality", "angle_deg", "distance_mm")]
        enc = None if any(p.encoder_deg is None for p in parts) else np.concatenate([p.encoder_deg for p in parts])
        return cls(*fields, enc)

    def select(self, keep: np.ndarray) -> LidarSamples:
        """The samples where `keep` (a bool mask or an index array) selects."""
        return LidarSamples(self.t_s[keep], self.new_scan[keep], self.quality[keep], self.angle_deg[keep],
                            self.distance_mm[keep], None if self.encoder_deg is None else self.encoder_deg[keep])

    def measures(self) -> list[tuple[bool, int, float, float]]:
        """Exactly what `RPLidar.iter_measures()` yields for these samples."""
        return [(bool(s), int(q), float(a), float(d)) for s, q, a, d in
                zip(self.new_scan, self.quality, self.angle_deg, self.distance_mm)]


PoseFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""Maps sample times (N,) to robot poses x (N,), y (N,), yaw (N,) in the world frame."""


@dataclass
class LidarModel:
    """One simulated device in one world, producing samples in time order (seeded).

    mode: the scan mode the device runs (a name of one of the profile's modes, or None for Standard); after
    construction `mode` is that `ScanMode`. The sample rate, and with it the encoder step between two samples,
    is the mode's; the scan rate is the device's whatever the mode. `set_mode` switches it, as the emulator
    does when a client starts a scan in another mode (sim/devices/rplidar_emulator.py).
    """

    world: World
    profile: LidarProfile = field(default_factory=lambda: PROFILES["A1M8"])
    mount_yaw_deg: float = 0.0
    """Nominal mount yaw: the forward mark's direction in the robot frame, counter-clockwise degrees."""
    options: LidarOptions = field(default_factory=LidarOptions)
    seed: int = 0
    t_start_s: float = 0.0
    mode: ScanMode | str | None = None

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        o, p = self.options, self.profile
        if o.scan_rate_hz is not None:
            self.base_scan_rate_hz = float(o.scan_rate_hz)
        else:
            lo, hi = o.scan_rate_range_hz or p.scan_rate_range_hz
            self.base_scan_rate_hz = float(self.rng.uniform(lo, hi))
        self.set_mode(self.mode)
        self._t_next = self.t_start_s + self.sample_period_s
        self._phase_deg = float(self.rng.uniform(0.0, 360.0))  # encoder angle of the next sample
        self._rev_rate_hz = self._draw_rev_rate()
        self._dropped = False  # Markov dropout state
        self._flag_next = False

    # -- mode -------------------------------------------------------------------------------------------
    def set_mode(self, mode: ScanMode | str | None) -> None:
        """Run in `mode` (a ScanMode or a mode name of the profile; None: Standard) from the next sample on.

        The next sample keeps its time; the ones after it follow at the new mode's sample period. ValueError
        (naming the profile's modes) for a mode the profile does not have.
        """
        name = mode.name if isinstance(mode, ScanMode) else (mode or STANDARD)
        self.mode = self.profile.mode(name)
        self.sample_period_s = 1.0 / self.mode.sample_rate_hz

    @property
    def sample_rate_hz(self) -> float:
        """Samples per second in the current mode."""
        return self.mode.sample_rate_hz

    @property
    def max_range_m(self) -> float:
        """The longest range reported: the profile's, or the mode's maximum distance where that is shorter."""
        return self.profile.range_limit_m(self.mode)

    # -- timing -------------------------------------------------------------------------------------
    def _draw_rev_rate(self) -> float:
        return self.base_scan_rate_hz * (1.0 + self.options.rate_jitter_rel * float(self.rng.standard_normal()))

    @property
    def next_sample_time_s(self) -> float:
        return self._t_next

    def time_of_next_scan_start_s(self) -> float:
        """Time of the next sample that will carry the start flag (the encoder passing 0)."""
        step = 360.0 * self._rev_rate_hz / self.mode.sample_rate_hz
        k = 0 if self._flag_next else math.ceil((360.0 - self._phase_deg) / step)
        return self._t_next + k * self.sample_period_s

    def skip_until(self, t_s: float) -> None:
        """Advance the encoder without producing samples (motor running, nobody listening)."""
        self.generate(t_s, None)

    # -- samples ------------------------------------------------------------------------------------
    def generate(self, t_end_s: float, pose_fn: PoseFn | None) -> LidarSamples:
        """Every sample with time <= t_end_s not produced yet. pose_fn None: advance silently."""
        times, phases, flags = [], [], []
        sr = self.mode.sample_rate_hz
        while self._t_next <= t_end_s + 1e-12:
            step = 360.0 * self._rev_rate_hz / sr
            if self._flag_next:
                # this sample is the first of a new revolution
                flags.append(np.array([True]))
                times.append(np.array([self._t_next]))
                phases.append(np.array([self._phase_deg]))
                self._flag_next = False
                self._phase_deg += step
                self._t_next += self.sample_period_s
                continue
            n_avail = int(math.floor((t_end_s + 1e-12 - self._t_next) / self.sample_period_s)) + 1
            n_rev = max(int(math.ceil((360.0 - self._phase_deg) / step)), 0)
            k = min(n_avail, n_rev)
            if k > 0:
                idx = np.arange(k)
                times.append(self._t_next + idx * self.sample_period_s)
                phases.append(self._phase_deg + idx * step)
                flags.append(np.zeros(k, bool))
                self._t_next += k * self.sample_period_s
                self._phase_deg += k * step
            if self._phase_deg >= 360.0 - 1e-9:
                self._phase_deg -= 360.0
                self._rev_rate_hz = self._draw_rev_rate()
                self._flag_next = True
        if not times:
            return LidarSamples.empty()
        t = np.concatenate(times)
        phase = np.concatenate(phases)
        flag = np.concatenate(flags)
        if pose_fn is None:
            return LidarSamples.empty()
        return self._measure(t, phase, flag, pose_fn)

    @np.errstate(invalid="ignore", over="ignore")
    def _measure(self, t: np.ndarray, enc_deg: np.ndarray, flag: np.ndarray, pose_fn: PoseFn) -> LidarSamples:
        p, o = self.profile, self.options
        n = t.shape[0]
        x, y, yaw = pose_fn(t)
        mount = math.radians(self.mount_yaw_deg + o.mount_yaw_error_deg)
        # beam direction, device clockwise angle enc - beam_angle  ->  world CCW angle
        beam_dev = np.radians(enc_deg - p.beam_angle_deg)
        phi = yaw + mount - beam_dev
        ux, uy = np.cos(phi), np.sin(phi)
        # origin: beam_offset to the clockwise side of the beam (so reported = beam + atan(off / r))
        ox = x + p.beam_offset_m * np.cos(phi - math.pi / 2)
        oy = y + p.beam_offset_m * np.sin(phi - math.pi / 2)
        r, cos_inc = cast_rays_xy(self.world, ox, oy, ux, uy, t_s=t)  # movers where they are at t
        hx, hy = ox + r * ux, oy + r * uy
        dist_m = np.hypot(hx - x, hy - y)
        valid = np.isfinite(r) & (dist_m >= p.min_range_m) & (dist_m <= self.max_range_m)
        # grazing incidence: the return fades out between grazing_deg and 89 deg
        inc_deg = np.degrees(np.arccos(np.clip(cos_inc, 0.0, 1.0)))
        keep_p = np.clip((89.0 - inc_deg) / max(89.0 - o.grazing_deg, 1e-6), 0.0, 1.0)
        u = self.rng.random(n)
        valid &= u < keep_p
        valid &= ~self._markov_dropouts(n)
        # reported angle: direction of the hit about the centre, device clockwise from the forward mark
        if p.beam_offset_m == 0.0 and p.beam_angle_deg == 0.0:
            # dToF: the beam is on the axis, so a hit lies at the encoder angle; taking it from the geometry
            # would only add the float error of the round trip through the world frame.
            rep_dev = enc_deg
        else:
            rep_dev = np.degrees(yaw + mount - np.arctan2(hy - y, hx - x))
        sigma_mm = o.range_noise_scale * (p.range_noise_mm + p.range_noise_rel * dist_m * 1000.0)
        d_mm = dist_m * 1000.0 + sigma_mm * self.rng.standard_normal(n)
        valid &= d_mm > 0  # False for NaN (no hit)
        angle = np.where(valid, rep_dev, enc_deg)
        angle_q6 = np.mod(np.round(np.mod(angle, 360.0) * 64.0).astype(np.int64), 360 * 64)
        d_mm[~valid] = 0.0
        dist_q2 = np.where(valid, np.clip(np.round(d_mm * 4.0), 1, 65535), 0).astype(np.int64)
        quality = np.where(
            valid,
            np.where(self.rng.random(n) < o.low_quality_share, self.rng.integers(8, 15, n), 15),
            np.where(self.rng.random(n) < o.zero_quality_share, 0, 15),
        ).astype(np.int16)
        return LidarSamples(
            t_s=t,
            new_scan=flag.astype(bool),
            quality=quality,
            angle_deg=angle_q6 / 64.0,
            distance_mm=dist_q2 / 4.0,
            encoder_deg=np.mod(enc_deg, 360.0),
        )

    def _markov_dropouts(self, n: int) -> np.ndarray:
        """A two-state chain: runs of dropped samples with mean length dropout_run_samples."""
        o = self.options
        pd = min(max(o.dropout_rate, 0.0), 0.999)
        if pd == 0.0:
            self._dropped = False
            return np.zeros(n, bool)
        p_leave = 1.0 / max(o.dropout_run_samples, 1.0)  # dropped -> kept
        p_enter = min(pd / (1.0 - pd) * p_leave, 1.0)  # kept -> dropped
        u = self.rng.random(n)
        out = np.empty(n, bool)
        state = self._dropped
        for i in range(n):  # n is one block (~250); a tight loop over floats
            state = (u[i] >= p_leave) if state else (u[i] < p_enter)
            out[i] = state
        self._dropped = state
        return out
