"""The policy contract: everything a model file must agree on with the robot it runs on.

One serialisable value (`PolicyContract`) holds the observation spec, the action table, the decision
rate and the lidar the policy was trained on (model, scan mode, that mode's sample rate, the device's range).
Training writes it into the ONNX file's `metadata_props`; the runtime reads it back from there, so nothing
about bins, ranges or actions is configured twice. See docs/contract.md.

Files written before the scan mode was recorded carry only `lidar_model`: they were trained on the
profile's Standard mode (legacy SCAN), and read as such, the mode's sample rate and the device's range
filled in from runtime/lidar/profiles.py. runtime/compat.py compares these facts with the device found.

The body trained for (`base_kind`, `base_radius_m`, `base_wheel_track_m`; runtime/body.py) is recorded the
same way: a file without it was trained for the Kobuki, the body the simulator always had.

Angle conventions: RPLidar angles are clockwise degrees from the device's forward mark; the robot frame
is x forward, y left, counter-clockwise. `mount_yaw_deg` is the direction of the lidar's forward mark in
the robot frame (counter-clockwise degrees), so a sample at lidar angle a lies at robot angle
`mount_yaw_deg - a`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
from dataclasses import dataclass, field
from typing import Any

from runtime.body import BODIES, KOBUKI
from runtime.lidar.profiles import PROFILES, STANDARD

CONTRACT_VERSION = 1
"""Unchanged by the lidar facts (lidar_mode, lidar_sample_rate_hz, lidar_min/max_range_m): they are added
keys, a file without them reads as trained in Standard mode, and a version-1 reader ignores them. So are the
body facts (base_kind, base_radius_m, base_wheel_track_m): a file without them reads as trained for the Kobuki."""

EMPTY_BIN_RULES = ("nearest", "max")
MAX_BINS = 100_000
"""Most range bins a contract may ask for (the paper uses 181; no lidar gives more samples a revolution)."""
MAX_QUALITY = 255
"""RPLidar quality values fit a byte (6 bits in the legacy scan); a higher min_quality would refuse every sample."""
MAX_ACTIONS = 4096
"""Longest action table a contract may carry (the paper's has 5)."""
DECISION_WINDOWS = ("revolution", "fov")
"""When a decision is taken (`PolicyContract.decision_window`): 'revolution' at the start flag (the whole
revolution; every file without the key), 'fov' when the field of view's window closes (runtime/lidar/window.py)."""


class ContractError(ValueError):
    """A contract is missing, malformed or does not match what it is checked against."""


@dataclass(frozen=True)
class ObservationSpec:
    """How one lidar revolution plus the goal becomes the network's float32 input.

    Output layout: `n_bins` range bins ordered right to left (bin 0 = -fov/2 = right, the middle bin =
    straight ahead, the last = left), then goal distance and goal heading.
    """

    n_bins: int = 181
    """Range bins across the field of view (paper: 181, one per degree)."""
    fov_deg: float = 180.0
    """Field of view covered by the bin centres, centred on the robot's heading (paper: -90..+90)."""
    mount_yaw_deg: float = 0.0
    """Direction of the lidar's forward mark in the robot frame, counter-clockwise degrees."""
    min_range_m: float = 0.15
    """Valid returns nearer than this are clipped up to it (A1: 0.15 m)."""
    max_range_m: float = 3.5
    """Returns farther than this are clipped to it (paper preset 3.5 m)."""
    empty_bin_rule: str = "nearest"
    """What an empty bin reads: 'nearest' copies its nearest non-empty bin (the smaller of the two on a
    tie), so a gap between two near returns reads as near; 'max' reads max range (unsafe on a real A1,
    kept for comparison). A revolution with no valid sample in the field of view reads max range."""
    min_quality: int = 0
    """Samples with quality below this are treated as no return."""
    max_goal_distance_m: float = 6.0
    """Goal distance normalisation: the feature is min(distance / this, 1)."""

    def __post_init__(self) -> None:
        _set(self, "n_bins", _integer(self.n_bins, "observation.n_bins", 2, MAX_BINS))
        for name in ("fov_deg", "mount_yaw_deg", "min_range_m", "max_range_m", "max_goal_distance_m"):
            _set(self, name, _real(getattr(self, name), f"observation.{name}"))
        _set(self, "min_quality", _integer(self.min_quality, "observation.min_quality", 0, MAX_QUALITY))
        if not (0.0 < self.fov_deg <= 360.0):
            raise ContractError(f"observation.fov_deg must be in (0, 360], got {self.fov_deg!r}")
        if not (0.0 <= self.min_range_m < self.max_range_m):
            raise ContractError(
                f"observation.min_range_m/max_range_m must satisfy 0 <= min < max, "
                f"got {self.min_range_m!r}, {self.max_range_m!r}"
            )
        if not (isinstance(self.empty_bin_rule, str) and self.empty_bin_rule in EMPTY_BIN_RULES):
            raise ContractError(
                f"observation.empty_bin_rule must be one of {EMPTY_BIN_RULES}, got {self.empty_bin_rule!r}"
            )
        if not self.max_goal_distance_m > 0:
            raise ContractError(f"observation.max_goal_distance_m must be > 0, got {self.max_goal_distance_m!r}")

    @property
    def bin_width_deg(self) -> float:
        return self.fov_deg / (self.n_bins - 1)

    @property
    def obs_size(self) -> int:
        """Bins plus the two goal features."""
        return self.n_bins + 2

    def bin_centres_deg(self) -> list[float]:
        """Robot-frame angle (counter-clockwise degrees) of each bin's centre, right to left."""
        w = self.bin_width_deg
        return [-self.fov_deg / 2 + i * w for i in range(self.n_bins)]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["bin_order"] = "right_to_left"
        d["bin_rule"] = "min_valid_distance"
        d["normalisation"] = {
            "bins": "(clip(d, min_range_m, max_range_m) - min_range_m) / (max_range_m - min_range_m)",
            "goal_distance": "min(distance_m / max_goal_distance_m, 1)",
            "goal_heading": "wrap(atan2(dy, dx) - yaw) / pi, in [-1, 1], robot frame, CCW positive",
        }
        d["goal_features"] = ["goal_distance", "goal_heading"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ObservationSpec:
        return _from_dict(cls, d, "observation")


@dataclass(frozen=True)
class ActionTable:
    """Discrete actions: action i drives (v_m_s[i], omega_rad_s[i]). Omega is counter-clockwise positive."""

    v_m_s: tuple[float, ...] = (0.3, 0.3, 0.3, 0.3, 0.3)
    omega_rad_s: tuple[float, ...] = (1.5, 0.75, 0.0, -0.75, -1.5)

    def __post_init__(self) -> None:
        _set(self, "v_m_s", _reals(self.v_m_s, "actions.v_m_s"))
        _set(self, "omega_rad_s", _reals(self.omega_rad_s, "actions.omega_rad_s"))
        if len(self.v_m_s) != len(self.omega_rad_s) or not self.v_m_s:
            raise ContractError(
                f"actions.v_m_s and actions.omega_rad_s must be non-empty and of equal length, got "
                f"{len(self.v_m_s)} and {len(self.omega_rad_s)}"
            )

    @property
    def n(self) -> int:
        return len(self.v_m_s)

    def command(self, action: int) -> tuple[float, float]:
        """(v_m_s, omega_rad_s) for an action index."""
        return self.v_m_s[action], self.omega_rad_s[action]

    def to_dict(self) -> dict[str, Any]:
        return {"v_m_s": list(self.v_m_s), "omega_rad_s": list(self.omega_rad_s)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ActionTable:
        return _from_dict(cls, d, "actions")


@dataclass(frozen=True)
class PolicyContract:
    """The whole contract that travels inside a model file."""

    observation: ObservationSpec = field(default_factory=ObservationSpec)
    actions: ActionTable = field(default_factory=ActionTable)
    decision_rate_hz: float = 8.0
    """Decisions per second the policy was trained at: one per lidar revolution."""
    lidar_model: str = "A1M8"
    """The lidar profile the policy was trained on (a name in runtime/lidar/profiles.py PROFILES)."""
    goal_radius_m: float = 0.2
    """Distance at which a goal counts as reached (paper preset, see docs/paper.md)."""
    lidar_mode: str = STANDARD
    """The scan mode trained in (a mode of the lidar_model's profile; files without it: Standard)."""
    lidar_sample_rate_hz: float | None = None
    """Samples per second in that mode; None: the profile's figure for lidar_mode. It stays None only for a
    lidar_model the profiles do not know (the sample-rate comparison at start-up is then skipped)."""
    lidar_min_range_m: float | None = None
    """Nearest return the trained-on device measures (None: the profile's); a device that cannot see as
    near would hide what the policy learnt to see there (an unsafe difference, runtime/compat.py)."""
    lidar_max_range_m: float | None = None
    """Farthest return the trained-on device measures in that mode (None: the lesser of the profile's
    range and the mode's max distance)."""
    base_kind: str = KOBUKI.kind
    """The base whose body the policy was trained for (runtime/body.py; files without it: the Kobuki)."""
    base_radius_m: float | None = None
    """That body's footprint radius (None: the kind's, runtime/body.py BODIES)."""
    base_wheel_track_m: float | None = None
    """That body's wheel track (None: the kind's)."""
    decision_window: str = "revolution"
    """When the policy decides (DECISION_WINDOWS): 'revolution', at the start flag, on the last whole
    revolution (files without the key); 'fov', once the field of view's last angle has been swept, on the
    samples of the 360 degrees ending there (runtime/lidar/window.py, docs/contract.md "Decision window")."""

    def __post_init__(self) -> None:
        if not isinstance(self.observation, ObservationSpec):
            raise ContractError(f"observation must be an ObservationSpec, got {type(self.observation).__name__}")
        if not isinstance(self.actions, ActionTable):
            raise ContractError(f"actions must be an ActionTable, got {type(self.actions).__name__}")
        for name in ("decision_rate_hz", "goal_radius_m"):
            value = _real(getattr(self, name), name, finite=False)
            if not (math.isfinite(value) and value > 0):
                raise ContractError(f"{name} must be a finite number > 0, got {value!r}")
            _set(self, name, value)
        if not (isinstance(self.lidar_model, str) and self.lidar_model):
            raise ContractError(f"lidar_model must be a non-empty string, got {self.lidar_model!r}")
        self._lidar_facts()
        self._base_facts()
        if not (isinstance(self.decision_window, str) and self.decision_window in DECISION_WINDOWS):
            raise ContractError(f"decision_window must be one of {DECISION_WINDOWS}, got {self.decision_window!r}")

    def _base_facts(self) -> None:
        """Check base_kind and the body's figures; fill the missing ones in from the kind's body. A kind
        runtime/body.py does not know keeps only the figures given (no default to take)."""
        if not (isinstance(self.base_kind, str) and self.base_kind):
            raise ContractError(f"base_kind must be a non-empty string, got {self.base_kind!r}")
        body = BODIES.get(self.base_kind)
        for name, attr in (("base_radius_m", "radius_m"), ("base_wheel_track_m", "wheel_track_m")):
            value = getattr(self, name)
            if value is None:
                _set(self, name, getattr(body, attr) if body is not None else None)
                continue
            value = _real(value, name, finite=False)
            if not (math.isfinite(value) and value > 0):
                raise ContractError(f"{name} must be a finite number > 0, got {value!r}")
            _set(self, name, value)

    def _lidar_facts(self) -> None:
        """Check lidar_mode and the lidar figures; fill the missing ones in from the profile."""
        if not (isinstance(self.lidar_mode, str) and self.lidar_mode):
            raise ContractError(f"lidar_mode must be a non-empty string, got {self.lidar_mode!r}")
        profile = PROFILES.get(self.lidar_model)
        mode = profile.scan_mode(self.lidar_mode) if profile is not None else None
        if profile is not None and mode is None:
            raise ContractError(
                f"lidar_mode: {self.lidar_model} has no scan mode {self.lidar_mode!r} (modes: "
                f"{', '.join(m.name for m in profile.scan_modes)})")
        derived = {"lidar_sample_rate_hz": None, "lidar_min_range_m": None, "lidar_max_range_m": None}
        if profile is not None and mode is not None:
            derived = {"lidar_sample_rate_hz": mode.sample_rate_hz, "lidar_min_range_m": profile.min_range_m,
                       "lidar_max_range_m": profile.range_limit_m(mode)}
        for name, default in derived.items():
            value = getattr(self, name)
            if value is None:
                _set(self, name, default)
                continue
            value = _real(value, name, finite=False)
            positive = name != "lidar_min_range_m"
            if not (math.isfinite(value) and (value > 0 if positive else value >= 0)):
                raise ContractError(f"{name} must be a finite number {'>' if positive else '>='} 0, got {value!r}")
            _set(self, name, value)
        lo, hi = self.lidar_min_range_m, self.lidar_max_range_m
        if lo is not None and hi is not None and not lo < hi:
            raise ContractError(f"lidar_min_range_m/lidar_max_range_m must satisfy min < max, got {lo!r}, {hi!r}")

    def to_metadata(self, extra: dict[str, Any] | None = None) -> dict[str, str]:
        """ONNX `metadata_props` entries (string -> string). `extra` adds JSON-encoded keys."""
        md = {
            "lidarpilot.contract_version": str(CONTRACT_VERSION),
            "lidarpilot.observation": json.dumps(self.observation.to_dict(), sort_keys=True),
            "lidarpilot.actions": json.dumps(self.actions.to_dict(), sort_keys=True),
            "lidarpilot.decision_rate_hz": repr(float(self.decision_rate_hz)),
            "lidarpilot.lidar_model": self.lidar_model,
            "lidarpilot.goal_radius_m": repr(float(self.goal_radius_m)),
            "lidarpilot.lidar_mode": self.lidar_mode,
            "lidarpilot.base_kind": self.base_kind,
            "lidarpilot.decision_window": self.decision_window,
        }
        for name in _LIDAR_FIGURES + _BASE_FIGURES:
            value = getattr(self, name)
            if value is not None:
                md[f"lidarpilot.{name}"] = repr(float(value))
        for k, v in (extra or {}).items():
            md[f"lidarpilot.{k}"] = json.dumps(v, sort_keys=True)
        return md

    @classmethod
    def from_metadata(cls, md: dict[str, str]) -> PolicyContract:
        """Parse the contract from metadata; raises ContractError naming the missing or bad key.

        Every value is type-checked (a string where a list of numbers belongs is refused, never iterated
        into characters); the documentation-only keys of the observation entry are ignored. A file without
        lidar_mode was trained in Standard mode; missing lidar figures come from the profile. A file without
        base_kind was trained for the Kobuki; missing body figures come from the kind's body. A file without
        decision_window decides once a revolution, at the start flag."""
        if not isinstance(md, dict):
            raise ContractError(f"model metadata must be an object, got {type(md).__name__}")
        required = [
            "lidarpilot.contract_version",
            "lidarpilot.observation",
            "lidarpilot.actions",
            "lidarpilot.decision_rate_hz",
            "lidarpilot.lidar_model",
        ]
        missing = [k for k in required if k not in md]
        if missing:
            raise ContractError(f"model metadata is missing the contract key(s): {', '.join(missing)}")
        version = md["lidarpilot.contract_version"]
        if version != str(CONTRACT_VERSION):
            raise ContractError(
                f"lidarpilot.contract_version is {version!r}; this runtime reads version {CONTRACT_VERSION}"
            )
        return cls(
            observation=ObservationSpec.from_dict(_json_entry(md, "lidarpilot.observation")),
            actions=ActionTable.from_dict(_json_entry(md, "lidarpilot.actions")),
            decision_rate_hz=_number_entry(md, "lidarpilot.decision_rate_hz"),
            lidar_model=md["lidarpilot.lidar_model"],
            goal_radius_m=_number_entry(md, "lidarpilot.goal_radius_m", default=0.2),
            lidar_mode=md.get("lidarpilot.lidar_mode", STANDARD),
            base_kind=md.get("lidarpilot.base_kind", KOBUKI.kind),
            decision_window=md.get("lidarpilot.decision_window", "revolution"),
            **{name: _number_entry(md, f"lidarpilot.{name}") if f"lidarpilot.{name}" in md else None
               for name in _LIDAR_FIGURES + _BASE_FIGURES},
        )

    def to_json(self) -> str:
        return json.dumps(self.to_metadata(), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> PolicyContract:
        return cls.from_metadata(json.loads(text))


_LIDAR_FIGURES = ("lidar_sample_rate_hz", "lidar_min_range_m", "lidar_max_range_m")
"""The lidar's numbers in the metadata, one key each (`lidarpilot.NAME`, a number as a string)."""
_BASE_FIGURES = ("base_radius_m", "base_wheel_track_m")
"""The body's numbers in the metadata, the same way."""


def _from_dict(cls: type, d: dict[str, Any], where: str):
    """Build a frozen dataclass from a dict, ignoring documentation-only keys, naming bad fields (the
    dataclass's own checks type-check every value)."""
    if not isinstance(d, dict):
        raise ContractError(f"{where} must be an object, got {type(d).__name__}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in d:
            raise ContractError(f"{where}.{f.name} is missing")
        kwargs[f.name] = d[f.name]
    return cls(**kwargs)


def _json_entry(md: dict[str, Any], key: str) -> Any:
    text = md[key]
    if not isinstance(text, str):
        raise ContractError(f"{key} must be a JSON string, got {type(text).__name__}")
    try:
        return json.loads(text)
    except (ValueError, RecursionError) as e:  # JSONDecodeError, an over-long integer, nesting too deep
        raise ContractError(f"model metadata: contract entry {key} is not valid JSON: {e}") from None


def _number_entry(md: dict[str, Any], key: str, default: float | None = None) -> float:
    """A metadata number: a string holding one (ONNX metadata_props are strings) or, from JSON, a number."""
    value = md.get(key, default)
    name = key.removeprefix("lidarpilot.")
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            raise ContractError(f"{name} must be a number, got {value!r}") from None
    return _real(value, name, finite=False)


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)  # frozen dataclasses normalise their own fields in __post_init__


def _integer(value: Any, name: str, lo: int, hi: int) -> int:
    """An integer (a Python or numpy int; not a bool, a float or a string) in [lo, hi]."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ContractError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if not lo <= value <= hi:
        raise ContractError(f"{name} must be >= {lo} and <= {hi}, got {value!r}")
    return value


def _real(value: Any, name: str, *, finite: bool = True) -> float:
    """A real number (int or float, numpy's too; not a bool or a string), finite unless told otherwise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ContractError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if finite and not math.isfinite(value):
        raise ContractError(f"{name} must be finite, got {value!r}")
    return value


def _reals(value: Any, name: str) -> tuple[float, ...]:
    """A list (tuple, 1-D array) of finite numbers, at most MAX_ACTIONS long; a string is not a list."""
    if getattr(value, "ndim", None) == 1:
        value = list(value)  # a numpy vector from training code
    if not isinstance(value, (list, tuple)):
        raise ContractError(f"{name} must be a list of numbers, got {value!r}")
    if len(value) > MAX_ACTIONS:
        raise ContractError(f"{name} has {len(value)} entries, at most {MAX_ACTIONS} are allowed")
    return tuple(_real(v, f"{name}[{i}]") for i, v in enumerate(value))
