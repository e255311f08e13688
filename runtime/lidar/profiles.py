"""RPLidar device profiles: what one device model is, as the simulator, the emulator and the runtime see it.

A profile holds the facts of one model: what GET_INFO reports (model byte, firmware, hardware), the baud
rate, the scan modes and their sample rates, the scan-rate range, the range limits and the beam geometry.
The datasheet figures are in docs/rplidar.md, "Devices"; the recorded ones (the scan rates units really
spin at, the beam's offset and angle) in docs/rplidar.md, "What physical A1 units send".

Scan modes: `scan_modes` lists a model's modes, the legacy SCAN mode (`STANDARD`, what this project
streams) first. A model with more modes (Boost, Sensitivity, DenseBoost, ...) lists them after it; fields a
mode needs beyond its sample rate are added to `ScanMode` with defaults, so the profiles here stay valid.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ScanMode", "LidarProfile", "PROFILES", "STANDARD", "EXPRESS", "get_profile", "BLIND_VALID_FRACTION"]

STANDARD = "Standard"
"""The legacy SCAN / FORCE_SCAN mode: 5-byte normal samples."""
EXPRESS = "Express"
"""The legacy EXPRESS_SCAN mode (capsules); GET_SAMPLERATE reports its sample period beside STANDARD's."""
BLIND_VALID_FRACTION = 0.1
"""The default blind floor as a share of a revolution's samples. Physical A1s return on 52-58% of their samples
in a room (docs/rplidar.md); the simulator's worlds at the training randomisation's highest dropout (55%) never
gave fewer than 58 of ~235; a covered lens or nothing within 12 m gives none."""


@dataclass(frozen=True)
class ScanMode:
    """One way a device scans."""

    name: str
    sample_rate_hz: float
    """Samples per second in this mode."""


@dataclass(frozen=True, kw_only=True)
class LidarProfile:
    """Datasheet and recorded facts for one device model."""

    name: str
    model_id: int
    """The GET_INFO model byte."""
    firmware: tuple[int, int]
    """(major, minor) as GET_INFO reports them."""
    hardware: int
    baudrate: int
    scan_modes: tuple[ScanMode, ...]
    """The model's scan modes, the legacy SCAN mode (`STANDARD`) first."""
    scan_rate_range_hz: tuple[float, float]
    """Each device instance spins at a rate drawn from this range (recorded units, not the datasheet)."""
    scan_rate_randomisation_hz: tuple[float, float]
    """The wider range used for domain randomisation."""
    min_range_m: float = 0.15
    max_range_m: float = 12.0
    beam_offset_m: float = 0.024
    """Lateral offset of the laser from the rotation centre (fitted on two A1 units)."""
    beam_angle_deg: float = 7.9
    """The beam points this far behind the encoder mark."""
    range_noise_mm: float = 0.5
    range_noise_rel: float = 0.002
    """Range noise sigma = range_noise_mm + range_noise_rel * distance."""
    beam_geometry_recorded: bool = False
    """beam_offset_m and beam_angle_deg were fitted on real units of this model: the reader may check each
    revolution's angles against the encoder grid they imply (runtime/lidar/integrity.py). Otherwise they are
    a guess the simulator uses, and the check is off."""
    max_quality: int | None = None
    """The highest quality real units of this model send in a legacy SCAN sample (None: not recorded); a
    sample above it can only be a corrupted one."""
    blind_valid_fraction: float = BLIND_VALID_FRACTION
    """A revolution with fewer valid returns than this share of the samples a revolution has at the top of
    `scan_rate_range_hz` is blind (`min_valid_returns`)."""

    def __post_init__(self) -> None:
        names = [m.name for m in self.scan_modes]
        if not names or names[0] != STANDARD or len(set(names)) != len(names):
            raise ValueError(f"{self.name}: scan modes must start with {STANDARD!r} and be distinct, got {names}")

    @property
    def sample_rate_hz(self) -> float:
        """Normal-mode (legacy SCAN) samples per second."""
        return self.scan_modes[0].sample_rate_hz

    @property
    def min_valid_returns(self) -> int:
        """The default blind floor: fewer valid returns (distance > 0) in a complete revolution is a
        `lidar_blind` stop (runtime/stops.py). Taken from the fewest samples a revolution has (at the top of
        the recorded scan-rate range), so that a fast-spinning unit is not judged on a count it cannot reach."""
        return max(1, round(self.blind_valid_fraction * self.sample_rate_hz / self.scan_rate_range_hz[1]))

    def scan_mode(self, name: str) -> ScanMode | None:
        """The mode called `name`, or None where the model has no such mode."""
        return next((m for m in self.scan_modes if m.name == name), None)


PROFILES: dict[str, LidarProfile] = {
    "A1M8": LidarProfile(
        name="A1M8",
        model_id=0x18,
        firmware=(1, 29),
        hardware=7,
        baudrate=115200,
        scan_modes=(ScanMode(STANDARD, 2000.0), ScanMode(EXPRESS, 4000.0)),
        scan_rate_range_hz=(7.7, 8.4),
        scan_rate_randomisation_hz=(5.5, 8.5),
        beam_geometry_recorded=True,
        max_quality=15,
    ),
    "A2M8": LidarProfile(
        name="A2M8",
        model_id=0x28,
        firmware=(1, 27),
        hardware=5,
        baudrate=115200,
        scan_modes=(ScanMode(STANDARD, 2000.0), ScanMode(EXPRESS, 8000.0)),
        scan_rate_range_hz=(9.5, 10.5),
        scan_rate_randomisation_hz=(5.0, 15.0),
    ),
}


def get_profile(name: str) -> LidarProfile:
    """The profile of the model called `name` (a key of PROFILES); ValueError naming the known ones if none."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown lidar model {name!r} (known: {', '.join(PROFILES)})") from None
