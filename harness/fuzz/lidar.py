"""Fuzz targets on the lidar path: frame decoder, revolution assembler, observation builder.

The byte targets start from a real stream: three revolutions of the simulated A1M8 in the paper room,
encoded as the device sends them (legacy 5-byte frames), then mutated; the arrays targets draw revolutions
whose samples include NaN, infinities, negative, zero and huge values.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from harness.fuzz.mutate import blocks, random_stream_case
from harness.fuzz.targets import Target, mutation_count
from runtime.config import LidarSettings
from runtime.contract import ObservationSpec
from runtime.lidar.assembly import Completed, validate_revolution
from runtime.lidar.frames import DECODERS, FRAME_LEN, DecodedFrames, decode_frames
from runtime.lidar.protocol import TYPE_SCAN
from runtime.lidar.stream import ScanStream
from runtime.observation import build_observation, observation_bounds

__all__ = ["TARGETS", "lidar_stream", "check_decoder", "check_assembler", "check_observation", "SPECS", "LIDAR",
           "SAMPLE_EXTREMES", "draw_revolution"]

LIDAR = LidarSettings(device="fuzz")
SAMPLE_EXTREMES = (0.0, -0.0, -1.0, math.nan, math.inf, -math.inf, 1e300, -1e300, 5e-324, 359.999, 360.0, 720.0)
"""Values a sample's angle or distance is drawn from beside ordinary ones."""

SPECS = (
    ObservationSpec(),
    ObservationSpec(n_bins=2, fov_deg=360.0, empty_bin_rule="max", min_quality=63),
    ObservationSpec(n_bins=37, fov_deg=1e-9, mount_yaw_deg=-359.5, min_range_m=0.0, max_range_m=1e300),
    ObservationSpec(n_bins=360, fov_deg=359.0, mount_yaw_deg=90.0, min_range_m=0.0, max_range_m=5e-324,
                    max_goal_distance_m=5e-324),
    ObservationSpec(n_bins=5, min_range_m=1.0, max_range_m=1.0 + 2**-40, max_goal_distance_m=1e300),
)
"""Observation specs a contract accepts, the default and edge ones (one bin per side, a subnormal range)."""


# --- the stream --------------------------------------------------------------------------------------------

@lru_cache(maxsize=1)
def lidar_stream() -> bytes:
    """Three simulated A1M8 revolutions as the device sends them, plus the start flag that completes the third."""
    from sim.body.simulation import Simulation
    from sim.devices.rplidar_protocol import encode_samples
    from sim.world.world import paper_world

    sim = Simulation(paper_world(), (-1.0, -1.2, 0.4), seed=0)
    sim.set_command(0.2, 0.3)
    parts = []
    for _ in range(3):
        rev = sim.next_revolution()
        flags = np.zeros(len(rev), bool)
        flags[0] = True
        parts.append(encode_samples(flags, rev.quality, rev.angle_deg, rev.distance_mm))
    parts.append(parts[0][:FRAME_LEN])
    return b"".join(parts)


def draw_stream_case(rng: np.random.Generator) -> tuple[bytes, list[int]]:
    return random_stream_case(rng, lidar_stream(), mutation_count(rng), 700)


def _check_good_samples(dec: DecodedFrames) -> None:
    n = len(dec)
    assert dec.quality.shape == dec.angle_deg.shape == dec.distance_mm.shape == (n,)
    assert 0 <= dec.first_bad <= n and bool(dec.bad_reason) == (dec.first_bad < n)
    k = dec.first_bad
    a, d, q = dec.angle_deg[:k], dec.distance_mm[:k], dec.quality[:k]
    assert np.all((a >= 0) & (a < 360.0)), "a good frame carries an angle outside [0, 360)"
    assert np.all(np.isfinite(d) & (d >= 0) & (d < 16384.0)), "a good frame carries a distance outside the field"
    assert np.all((q >= 0) & (q <= 63))


def check_decoder(case: tuple[bytes, list[int]]) -> None:
    """Fed in any blocks, the decoder gives the frames of the whole stream, each sample as `decode_frames` does,
    and every sample it calls good is one a device can send."""
    data, cuts = case
    decoder = DECODERS[TYPE_SCAN]()
    got = []
    for block in blocks(data, cuts):
        out = decoder.feed(block)
        if out is not None:
            _check_good_samples(out)
            got.append(out)
    whole = decode_frames(data)
    assert sum(len(g) for g in got) == len(whole) == len(data) // FRAME_LEN
    if got:
        for name in ("new_scan", "quality", "angle_deg", "distance_mm"):
            assert np.array_equal(np.concatenate([getattr(g, name) for g in got]), getattr(whole, name))


def _check_completed(c: Completed, t: float) -> None:
    if c.revolution is None:
        assert isinstance(c.why, str) and c.why
        return
    rev = c.revolution
    n = len(rev)
    assert rev.distance_mm.shape == rev.quality.shape == rev.t_s.shape == (n,)
    why = validate_revolution(rev.angle_deg, LIDAR)
    assert why is None, f"published an implausible revolution: {why}"
    assert np.all(np.isfinite(rev.distance_mm) & (rev.distance_mm >= 0))
    assert np.all(rev.t_s <= rev.t_complete_s) and rev.t_complete_s == t


def check_assembler(case: tuple[bytes, list[int]]) -> None:
    """The reader's whole per-block path (runtime/lidar/stream.py `ScanStream`: decoder, assembler with its
    plausibility and integrity checks, the hold-off after a bad frame), restarted at a bad frame as the reader
    restarts the scan. Every revolution it accepts is plausible by the one check; a refusal says why."""
    data, cuts = case
    stream = ScanStream(LIDAR)
    t = 0.0
    for block in blocks(data, cuts):
        t += 0.002
        fed = stream.feed(block, t)
        for c in fed.completed:
            _check_completed(c, t)
        if fed.bad is not None:
            assert fed.used >= 0
            stream.restart(DECODERS[TYPE_SCAN]())


# --- revolutions as arrays -----------------------------------------------------------------------------------

def _values(rng: np.random.Generator, n: int, ordinary: np.ndarray) -> np.ndarray:
    """`ordinary` with a random share of its entries swapped for SAMPLE_EXTREMES."""
    out = ordinary.astype(np.float64)
    if n and rng.random() < 0.7:
        k = int(rng.integers(0, n + 1))
        idx = rng.integers(0, n, size=k)
        out[idx] = np.asarray(SAMPLE_EXTREMES)[rng.integers(0, len(SAMPLE_EXTREMES), size=k)]
    return out


def draw_revolution(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(angle_deg, distance_mm, quality): on the device grid or anywhere, with zeros, NaN, infinities, ..."""
    n = int(rng.integers(0, 800)) if rng.random() < 0.3 else int(rng.integers(150, 451))
    grid = np.sort(rng.integers(0, 360 * 64, size=n)) / 64.0 if rng.random() < 0.6 else rng.uniform(-720, 720, n)
    angle = _values(rng, n, grid)
    dist = _values(rng, n, rng.uniform(0, 16000, n) * (rng.random(n) < rng.random()))
    quality = rng.integers(0, 64, size=n)
    return angle, dist, quality


def _pose(rng: np.random.Generator) -> list[float]:
    v = rng.normal(0, 3, 3)
    if rng.random() < 0.3:
        v[int(rng.integers(3))] = SAMPLE_EXTREMES[int(rng.integers(len(SAMPLE_EXTREMES)))]
    return [float(x) for x in v]


def draw_observation_case(rng: np.random.Generator) -> tuple:
    angle, dist, quality = draw_revolution(rng)
    if rng.random() < 0.02:
        dist = dist[: max(len(dist) - 1, 0)] if rng.random() < 0.5 else np.append(dist, 1.0)
    q = None if rng.random() < 0.2 else quality
    return angle, dist, q, _pose(rng), _pose(rng)[:2], SPECS[int(rng.integers(len(SPECS)))]


def _valid_samples(angle, dist, quality, spec: ObservationSpec) -> np.ndarray:
    """The contract's rule 2 (runtime/observation.py): finite distance > 0, finite angle, quality high enough."""
    ok = np.isfinite(dist) & (dist > 0) & np.isfinite(angle)
    if quality is not None and spec.min_quality > 0:
        ok &= np.asarray(quality) >= spec.min_quality
    return ok


def check_observation(case: tuple) -> None:
    """Whatever the samples and the pose, the network's input is finite float32 within its bounds, and the
    invalid samples (NaN, infinite, zero, negative) change nothing: dropping them gives the same bits.
    Arrays of different lengths are the one documented refusal (ValueError)."""
    angle, dist, quality, pose, goal, spec = case
    lengths = {len(angle), len(dist)} | (set() if quality is None else {len(quality)})
    if len(lengths) > 1:
        build_observation(angle, dist, quality, pose, goal, spec)
        raise AssertionError(f"arrays of lengths {sorted(lengths)} were accepted")
    try:
        obs = build_observation(angle, dist, quality, pose, goal, spec)
    except ValueError as e:
        raise AssertionError(f"ValueError on arrays of one length: {e}") from e
    low, high = observation_bounds(spec)
    assert obs.dtype == np.float32 and obs.shape == (spec.obs_size,)
    assert np.all(np.isfinite(obs)), "NaN or infinity reaches the network"
    assert np.all((obs >= low) & (obs <= high)), "an observation entry outside its bounds"
    ok = _valid_samples(angle, dist, quality, spec)
    kept = build_observation(angle[ok], dist[ok], None if quality is None else quality[ok], pose, goal, spec)
    assert np.array_equal(obs, kept), "an invalid sample changed the observation"


TARGETS = (
    Target("lidar_decoder", "legacy 5-byte scan frames, fed in random blocks", (), draw_stream_case, check_decoder),
    Target("lidar_assembler", "scan stream -> revolutions (runtime/lidar/stream.py, the reader's path)", (),
           draw_stream_case, check_assembler),
    Target("observation", "build_observation on revolutions with NaN/inf/negative/huge samples and poses",
           (ValueError,), draw_observation_case, check_observation),
)
