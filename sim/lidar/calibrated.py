"""Calibrated lidar profiles: a TOML file (`lidarpilot calibrate RECORD --out my-lidar.toml`) that refines a
device profile with the values fitted on one device's records, loaded back as what the simulator takes.

    [lidar]
    base = "A1M8"              # the profile it refines (runtime/lidar/profiles.py)
    scan_rate_hz = 6.5         # LidarOptions field names (sim/lidar/model.py) ...
    rate_jitter_rel = 0.005
    dropout_rate = 0.30
    dropout_run_samples = 8.0
    zero_quality_share = 0.5
    low_quality_share = 0.05
    beam_offset_mm = 30.0      # ... plus the beam geometry (LidarProfile.beam_offset_m, beam_angle_deg)
    beam_angle_deg = 7.9

    [fit]                      # what the fit saw: informational, never read into the simulator
    revolutions = 2000
    [fit.se]                   # standard error of each fitted value
    scan_rate_hz = 0.0004

Every [lidar] key but `base` is optional (a missing one keeps the base profile's or LidarOptions' default).
`load_lidar_profile` refuses a malformed file, an unknown key or an out-of-range value with one line naming
the file and the key (`LidarProfileError`). docs/calibrate.md describes the fit and the file.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from runtime.files import InputFileError, TomlError, parse_toml, read_bounded
from runtime.lidar.profiles import PROFILES, LidarProfile
from sim.lidar.model import LidarOptions

__all__ = ["LidarProfileError", "load_lidar_profile", "profile_from_values", "OPTION_BOUNDS", "GEOMETRY_BOUNDS"]


class LidarProfileError(ValueError):
    """A calibrated profile file that cannot be used: one line naming the file and the key."""


OPTION_BOUNDS: dict[str, tuple[float, float]] = {
    "scan_rate_hz": (1.0, 30.0),
    "rate_jitter_rel": (0.0, 0.1),
    "dropout_rate": (0.0, 0.99),
    "dropout_run_samples": (1.0, 1000.0),
    "zero_quality_share": (0.0, 1.0),
    "low_quality_share": (0.0, 1.0),
    "grazing_deg": (0.0, 89.0),
    "range_noise_scale": (0.0, 100.0),
    "mount_yaw_error_deg": (-180.0, 180.0),
}
"""The LidarOptions fields a profile may set, with the closed range each must lie in."""

GEOMETRY_BOUNDS: dict[str, tuple[float, float]] = {
    "beam_offset_mm": (0.0, 100.0),
    "beam_angle_deg": (-45.0, 45.0),
}
"""The beam geometry (LidarProfile.beam_offset_m in mm, beam_angle_deg) a profile may set."""

_TEXT_KEYS = ("base", "mode")
MAX_PROFILE_BYTES = 64 * 1024
"""A profile file is a few dozen lines; anything larger is not one."""


def profile_from_values(values: dict, where: str = "profile") -> tuple[LidarProfile, LidarOptions]:
    """The base profile refined by `values` (a [lidar] table) and the LidarOptions they set.

    LidarProfileError naming `where` and the key for an unknown key, a wrong type or an out-of-range value.
    The returned profile keeps the base's name (a device of that model, with this unit's geometry); its
    scan-rate range is widened to hold a fitted scan rate outside it.
    """
    unknown = [k for k in values if k not in OPTION_BOUNDS and k not in GEOMETRY_BOUNDS and k not in _TEXT_KEYS]
    if unknown:
        known = ", ".join([*_TEXT_KEYS, *OPTION_BOUNDS, *GEOMETRY_BOUNDS])
        raise LidarProfileError(f"{where}: [lidar] {unknown[0]}: unknown key (known: {known})")
    base = values.get("base")
    if not isinstance(base, str):
        raise LidarProfileError(f"{where}: [lidar] base: required, a device profile name "
                                f"({', '.join(PROFILES)})")
    if base not in PROFILES:
        raise LidarProfileError(f"{where}: [lidar] base: unknown profile {base!r} (known: {', '.join(PROFILES)})")
    profile = PROFILES[base]
    mode = values.get("mode")
    if mode is not None and (not isinstance(mode, str) or profile.scan_mode(mode) is None):
        raise LidarProfileError(f"{where}: [lidar] mode: {mode!r} is not a scan mode of {base} "
                                f"({', '.join(m.name for m in profile.scan_modes)})")
    nums: dict[str, float] = {}
    for key, (lo, hi) in {**OPTION_BOUNDS, **GEOMETRY_BOUNDS}.items():
        if key not in values:
            continue
        v = values[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise LidarProfileError(f"{where}: [lidar] {key}: expected a number, got {v!r}")
        if not lo <= v <= hi:
            raise LidarProfileError(f"{where}: [lidar] {key} = {v!r}: outside [{lo:g}, {hi:g}]")
        nums[key] = float(v)
    changes: dict = {}
    if "beam_offset_mm" in nums:
        changes["beam_offset_m"] = nums.pop("beam_offset_mm") / 1000.0
    if "beam_angle_deg" in nums:
        changes["beam_angle_deg"] = nums.pop("beam_angle_deg")
    rate = nums.get("scan_rate_hz")
    if rate is not None:
        lo, hi = profile.scan_rate_range_hz
        changes["scan_rate_range_hz"] = (min(lo, rate), max(hi, rate))
    return dataclasses.replace(profile, **changes), LidarOptions(**nums)


def load_lidar_profile(path: str | Path) -> tuple[LidarProfile, LidarOptions]:
    """Read a calibrated profile file: (the refined LidarProfile, the LidarOptions for the simulator).

    The scan mode a profile was fitted in (`mode`, informational) is not applied: the simulator runs the mode
    it is told. LidarProfileError (one line, naming the file and the key) for anything that cannot be used.
    """
    where = str(path)
    try:
        text = read_bounded(path, MAX_PROFILE_BYTES, "MAX_PROFILE_BYTES").decode("utf-8")
    except InputFileError as e:
        raise LidarProfileError(f"{where}: lidar profile: {e}") from None
    except UnicodeDecodeError as e:
        raise LidarProfileError(f"{where}: lidar profile: not UTF-8 text (byte {e.start})") from None
    try:
        doc = parse_toml(text)
    except TomlError as e:
        raise LidarProfileError(f"{where}: not valid TOML: {e}") from None
    extra = [k for k in doc if k not in ("lidar", "fit")]
    if extra:
        raise LidarProfileError(f"{where}: [{extra[0]}]: unknown table (a lidar profile has [lidar] and [fit])")
    lidar = doc.get("lidar")
    if not isinstance(lidar, dict):
        raise LidarProfileError(f"{where}: [lidar]: missing (a lidar profile needs [lidar] with base = \"A1M8\" "
                                "or another profile)")
    if "fit" in doc and not isinstance(doc["fit"], dict):
        raise LidarProfileError(f"{where}: fit: expected a table")
    return profile_from_values(lidar, where)
