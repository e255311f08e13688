"""The daemon's configuration: one TOML file for everything the `lidarpilot run` flags set, and more.

`load_config(path, overrides)` reads the file with `tomllib`, lays the flag values over it, validates every
key (unknown keys, wrong types and out-of-range values are errors that name the key) and returns a frozen
`DaemonConfig`. Nothing about the observation or the actions is configured here: those travel inside the
model file (runtime/contract.py) and are only *checked* against the lidar described here. See
docs/runtime.md for every key.

Layout (every section and key optional except where the daemon needs a value; flags override):

    model = "models/paper-room.onnx"     # --model
    goals = [[1.0, 0.5], [0.0, 0.0]]     # --goal X,Y (repeatable), odometry frame at start-up
    exit_on_goal = false                 # --exit-on-goal
    report = "/var/log/lidarpilot/report.json"   # --report
    record = "/var/log/lidarpilot/flight.mcap"  # --record
    log_level = "info"                   # --log-level
    startup_timeout_s = 30.0             # --startup-timeout
    max_decisions = 0                    # --max-decisions (0: no limit)
    live = ""                            # --live [HOST:]PORT (the Foxglove live view; "": off)
    live_rate_hz = 10.0                  # messages per channel per second at most, in the live view

    [lidar]   device, baudrate, model, mount_yaw_deg, ...   (LidarSettings)
    [base]    device, kind, wheel_track_m, ...                (BaseSettings)
    [supervisor] stale_revolutions, stop_distance_m, ...      (SupervisorSettings)
    [realtime] enabled, priority, cpus, gc                    (RealtimeSettings)
"""

from __future__ import annotations

import dataclasses
import math
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runtime.files import InputFileError, TomlError, file_kind, parse_toml, read_bounded

__all__ = [
    "ConfigError",
    "LidarSettings",
    "BaseSettings",
    "SupervisorSettings",
    "RealtimeSettings",
    "DaemonConfig",
    "load_config",
    "config_from_dict",
    "LOG_LEVELS",
    "RECORD_ERROR_ACTIONS",
    "MAX_CONFIG_BYTES",
    "check_output_paths",
]

LOG_LEVELS = ("debug", "info", "warning", "error")
GC_MODES = ("normal", "freeze", "disable")
RECORD_ERROR_ACTIONS = ("continue", "stop")
"""`on_record_error`: a flight record that fails to write is closed and counted and the robot goes on
('continue'), or the daemon stops cleanly ('stop')."""

# Upper bounds. Every time, count and size has one (tests/runtime/test_config.py walks every field), chosen
# so that no value in range can overflow a thread primitive or an allocation: threading's waits refuse
# timeouts above threading.TIMEOUT_MAX (~292 years), numpy refuses arrays beyond memory, and the reader's
# back-off doubles only up to backoff_max_s.
MAX_WAIT_S = 60.0
"""Timeouts and back-offs of the devices' I/O threads."""
MAX_STARTUP_S = 3600.0
"""startup_timeout_s: waiting an hour for the devices to appear is already a deployment problem."""
MAX_SAMPLES = 100_000
"""Samples a revolution (an A1M8 gives ~250, the fastest RPLidar modes ~4000): the reader preallocates this many."""
MAX_DECISIONS = 10**12
"""max_decisions: about 4000 years at 8 Hz."""
MAX_CPU = 1024
"""CPU numbers for realtime.cpus are below this (the kernel's default CPU_SETSIZE) and this machine's count."""
MIN_BAUDRATE = 1200
"""A set lidar.baudrate below this is no RPLidar's (the slowest runs at 115200)."""
MAX_CONFIG_BYTES = 1 << 20
"""Largest configuration file read (a full one is ~2 kB); a device such as /dev/zero is refused unread."""


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range (the message names it)."""


def _num(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, integer: bool = False):
    """Field metadata: a number (int accepted for float fields), optionally bounded."""
    return {"kind": "int" if integer else "float", "lo": lo, "hi": hi, "lo_open": lo_open}


@dataclass(frozen=True)
class LidarSettings:
    """The RPLidar fitted to this robot and how the reader treats its stream (runtime/lidar/reader.py)."""

    device: str = ""
    """Serial device path, e.g. /dev/ttyUSB0 or /dev/rplidar (udev link) or an emulator's pty link."""
    baudrate: int = field(default=0, metadata=_num(0, 4_000_000, integer=True))
    """0: found at start-up, by trying the baud rates of the device profiles (the configured model's first:
    A1M8/A2M8 115200, A2M12/A3M1 256000, C1M1 460800, S2M1 1000000; docs/rplidar.md, "Devices") and keeping
    the first at which the device answers GET_INFO. Set, it is the only one tried."""
    model: str = ""
    """"": the device is identified from its GET_INFO model byte (runtime/lidar/profiles.py). Set (a profile
    name), only its baud rate is tried first; a device that says it is another model is run as what it
    says, with a warning. The contract's lidar is compared with the device found (runtime/compat.py)."""
    mode: str = ""
    """The scan mode to run ("": the device's typical mode, as GET_LIDAR_CONF names it, or its profile's).
    A mode the device does not list is a start-up error naming the modes it lists."""
    mount_yaw_deg: float = field(default=0.0, metadata=_num(-360.0, 360.0))
    """Direction of the lidar's forward mark in the robot frame (CCW degrees); must equal the contract's."""
    min_range_m: float = field(default=0.15, metadata=_num(0.0, 100.0))
    """Nearest valid return the device measures (A1M8: 0.15 m). The contract's min_range_m may not be below it."""
    max_range_m: float = field(default=12.0, metadata=_num(0.0, 100.0, lo_open=True))
    """Farthest valid return the device measures (A1M8: 12 m). The contract's max_range_m may not exceed it."""
    sample_rate_hz: float = field(default=0.0, metadata=_num(0.0, 100_000.0))
    """Samples per second in the scan mode run; 0: the mode's own (GET_LIDAR_CONF's sample duration, or the
    profile's). It bounds the measured revolution period (max_samples_per_revolution / this), and so how
    long a revolution stays fresh: a rate near 0 would make that bound huge (inf for a denormal), so a set
    rate is at least 100 samples/s."""
    scan_rate_hz: float = field(default=0.0, metadata=_num(0.0, 100.0))
    """Expected revolutions per second before any is measured; 0: the middle of the profile's recorded
    scan-rate range (A1M8: 7.7-8.4). A set rate is 1-100."""
    min_samples_per_revolution: int = field(default=0, metadata=_num(0, MAX_SAMPLES, integer=True))
    """A complete revolution with fewer samples (zeros included) is implausible: rejected. 0: the mode's
    `plausible_samples` (its sample rate over the profile's plausible scan rates; A1M8 Standard: 150)."""
    max_samples_per_revolution: int = field(default=0, metadata=_num(0, MAX_SAMPLES, integer=True))
    """... or with more samples (two revolutions merged by a lost start flag read ~500). 0: the mode's
    (A1M8 Standard: 450)."""
    max_angle_step_deg: float = field(default=30.0, metadata=_num(0.0, 360.0, lo_open=True))
    """Largest plausible jump between consecutive sample angles (A1: about 1.4 deg plus the 4-9 deg
    triangulation offset swing); a larger one marks a corrupted sample and the revolution is rejected."""
    angle_grid_tolerance_deg: float = field(default=1.5, metadata=_num(0.0, 30.0))
    """Each sample's angle, less the triangulation offset its distance implies, must sit on the encoder's even
    grid within this (emulator: within 0.25 deg); off it, the revolution is refused as corrupt
    (runtime/lidar/integrity.py). 0 turns the check off; so does a profile without recorded beam geometry."""
    bad_frame_holdoff_revolutions: int = field(default=8, metadata=_num(0, 1000, integer=True))
    """After a frame fails its check bits (each flip they catch stands for ~12 they miss), this many
    completed revolutions are refused as corrupt, across the stream's restart (docs/rplidar.md)."""
    min_valid_returns: int = field(default=0, metadata=_num(0, 10000, integer=True))
    """A complete revolution with fewer valid returns (distance > 0) is a `lidar_blind` stop; 0 = the device
    profile's floor in the mode run (runtime/lidar/profiles.py `min_valid_returns_for`: 10% of a
    revolution's samples, 24 for an A1M8 in Standard mode, 95 in Sensitivity)."""
    read_interval_ms: float = field(default=2.0, metadata=_num(0.0, 100.0))
    """The reader takes bytes from the OS at most this often (fewer wake-ups than the driver's 1 ms loop;
    a sample may wait up to this long in the OS buffer before it is timestamped)."""
    command_timeout_s: float = field(default=1.0, metadata=_num(0.0, MAX_WAIT_S, lo_open=True))
    """Bound on every request/response exchange with the device (the driver's own loop has none)."""
    silence_timeout_s: float = field(default=0.5, metadata=_num(0.0, MAX_WAIT_S, lo_open=True))
    """No byte for this long while scanning: the stream is restarted (STOP, health, SCAN)."""
    restarts_before_reconnect: int = field(default=3, metadata=_num(1, 1000, integer=True))
    """Failed stream restarts in a row before the port is closed and a fresh driver object opened."""
    backoff_initial_s: float = field(default=0.2, metadata=_num(0.0, MAX_WAIT_S, lo_open=True))
    backoff_max_s: float = field(default=2.0, metadata=_num(0.0, MAX_WAIT_S, lo_open=True))
    """Retry delays (doubling) while the device is missing or will not start."""


BASE_KINDS = ("kobuki", "arduino")
"""The bases `[base] kind` names (firmware_bridge/factory.py opens them; docs/bases.md)."""
ARDUINO_KEYS = ("wheel_diameter_m", "wheel_track_m", "ticks_per_wheel_rev", "pid_rate_hz", "max_v_m_s",
                "max_omega_rad_s", "accel_m_s2", "baudrate", "radius_m")
"""The [base] keys of the arduino kind: its geometry and limits (firmware_bridge/arduino/protocol.py
`ArduinoRobot`), passed to its driver when set (0: the reference robot's)."""


def _kind_prefix(device: str) -> str:
    """The base kind a `KIND:DEVICE` string starts with ("" when its prefix names none: a URL scheme)."""
    prefix = device.split(":", 1)[0].strip().lower() if ":" in device else ""
    return prefix if prefix in BASE_KINDS else ""


@dataclass(frozen=True)
class BaseSettings:
    """The mobile base (firmware_bridge/). The arduino kind's geometry keys are 0 = the reference robot's
    (firmware_bridge/arduino/protocol.py `REFERENCE_ROBOT`, docs/bases.md); another kind may not set them."""

    device: str = ""
    """`KIND:DEVICE`, e.g. kobuki:/dev/kobuki, arduino:/dev/ttyACM0 (a path, a pty, or any pyserial URL); the
    prefix may be left out when `kind` is set."""
    kind: str = ""
    """"kobuki" or "arduino" (BASE_KINDS); "": the device's KIND: prefix. Both given, they must agree."""
    wheel_diameter_m: float = field(default=0.0, metadata=_num(0.0, 2.0))
    """Reference robot: 0.146."""
    wheel_track_m: float = field(default=0.0, metadata=_num(0.0, 5.0))
    """Distance between the two wheels' contact points (reference robot: 0.2969)."""
    ticks_per_wheel_rev: int = field(default=0, metadata=_num(0, 10_000_000, integer=True))
    """Encoder counts per wheel revolution, after the gearbox (reference robot: 8384)."""
    pid_rate_hz: float = field(default=0.0, metadata=_num(0.0, 1000.0))
    """The firmware's PID_RATE: `m` targets are ticks per 1 / pid_rate_hz s (reference: 30)."""
    max_v_m_s: float = field(default=0.0, metadata=_num(0.0, 10.0))
    """Reference robot: 0.5."""
    max_omega_rad_s: float = field(default=0.0, metadata=_num(0.0, 50.0))
    """Reference robot: 2.0."""
    accel_m_s2: float = field(default=0.0, metadata=_num(0.0, 100.0))
    """The wheels' acceleration limit; also the braking the supervisor's stopping distance assumes (1.0)."""
    baudrate: int = field(default=0, metadata=_num(0, 4_000_000, integer=True))
    """The firmware's BAUDRATE (57600); set, at least MIN_BAUDRATE."""
    radius_m: float = field(default=0.0, metadata=_num(0.0, 5.0))
    """The body's footprint radius, compared with the body the model was trained for (reference: 0.2)."""

    @property
    def protocol(self) -> str:
        """The base kind opened: the device's KIND: prefix when it names one, else `kind` ("" if neither)."""
        return _kind_prefix(self.device) or self.kind

    @property
    def spec(self) -> str:
        """What `open_base` takes: the device, with `kind:` in front when the device has no prefix."""
        return self.device if _kind_prefix(self.device) or not self.kind else f"{self.kind}:{self.device}"

    def driver_options(self) -> dict[str, Any]:
        """The keyword options of the base's driver (`open_base(spec, **options)`): the arduino kind's keys."""
        if self.protocol != "arduino":
            return {}
        return {k: getattr(self, k) for k in ARDUINO_KEYS if getattr(self, k)}


@dataclass(frozen=True)
class SupervisorSettings:
    """The safety supervisor (runtime/supervisor.py); it never consults the network."""

    stale_revolutions: float = field(default=2.0, metadata=_num(0.0, 100.0, lo_open=True))
    """Stop when the newest revolution is older than this many revolution periods."""
    stop_distance_m: float = field(default=0.28, metadata=_num(0.0, 5.0))
    """The clearance kept at standstill, from the lidar centre: the body's radius plus a margin. The
    clearance a command needs grows from it with the speed (runtime/supervisor.py, `StoppingModel`)."""
    base_decel_m_s2: float = field(default=0.0, metadata=_num(0.0, 20.0))
    """The base's braking in the stopping distance (m/s^2); 0 = the base driver's own figure
    (`BaseDriver.max_decel_m_s2`; Kobuki 1.0). Set it lower if something between slows the base's stops."""
    robot_radius_m: float = field(default=0.177, metadata=_num(0.0, 5.0))
    """Half the corridor's width (TurtleBot 2 / Kobuki footprint) ..."""
    side_margin_m: float = field(default=0.02, metadata=_num(0.0, 5.0))
    """... plus this margin on each side."""
    max_v_m_s: float = field(default=0.5, metadata=_num(0.0, 10.0))
    max_omega_rad_s: float = field(default=2.0, metadata=_num(0.0, 20.0))
    max_accel_m_s2: float = field(default=2.0, metadata=_num(0.0, 100.0, lo_open=True))
    """Command-to-command change limit; twice the Kobuki's own ramp, so it bounds a runaway command
    without slowing the response the policy was trained with."""
    max_alpha_rad_s2: float = field(default=10.0, metadata=_num(0.0, 1000.0, lo_open=True))
    latency_budget_ms: float = field(default=50.0, metadata=_num(0.0, 10_000.0, lo_open=True))
    """Decision latency budget: sample that completed the revolution -> command bytes written."""
    overrun_limit: int = field(default=3, metadata=_num(1, 1_000_000, integer=True))
    """This many budget overruns in a row stop the robot (until a decision meets the budget again)."""
    shield: bool = True
    """When the network's choice would drive into the stop corridor, take its next-best action (by Q-value)
    whose corridor is clear instead of stopping; stop only when none is (a safety shield: the network still
    ranks the actions, the supervisor only vetoes). Counted in the report's `shield_overrides`."""
    goal_radius_m: float = field(default=0.0, metadata=_num(0.0, 100.0))
    """Distance (by odometry) at which a goal counts as reached; 0 = 0.75 x the model contract's goal_radius_m
    (a margin for odometry error: the goal is judged by the true pose)."""


@dataclass(frozen=True)
class RealtimeSettings:
    """Optional soft real time (runtime/realtime.py); every part degrades to a warning when not permitted."""

    enabled: bool = False
    """Ask for SCHED_FIFO at `priority` (needs CAP_SYS_NICE or an rtprio limit)."""
    priority: int = field(default=10, metadata=_num(1, 99, integer=True))
    cpus: tuple[int, ...] = ()
    """Pin the daemon to these CPUs (empty: no pinning)."""
    gc: str = "freeze"
    """'normal', 'freeze' (freeze start-up objects, collect only between decisions) or 'disable'."""


@dataclass(frozen=True)
class DaemonConfig:
    model: str = ""
    goals: tuple[tuple[float, float], ...] = ()
    exit_on_goal: bool = False
    report: str = ""
    record: str = ""
    on_record_error: str = "continue"
    """What a flight record that fails to write (disk full) does: 'continue' closes it, counts it in the
    report and drives on; 'stop' stops the robot and exits cleanly (RECORD_ERROR_ACTIONS)."""
    log_level: str = "info"
    startup_timeout_s: float = field(default=30.0, metadata=_num(0.0, MAX_STARTUP_S))
    max_decisions: int = field(default=0, metadata=_num(0, MAX_DECISIONS, integer=True))
    """Exit 0 after this many decisions (0: run until signalled); for benchmarks and tests."""
    live: str = ""
    """'[HOST:]PORT' of the live view (runtime/flight/live.py, docs/live.md); "": none. HOST defaults to
    127.0.0.1 (this machine only); another address is logged as a warning."""
    live_rate_hz: float = field(default=10.0, metadata=_num(0.1, 1000.0))
    """At most this many messages per channel per second in the live view."""
    lidar: LidarSettings = field(default_factory=LidarSettings)
    base: BaseSettings = field(default_factory=BaseSettings)
    supervisor: SupervisorSettings = field(default_factory=SupervisorSettings)
    realtime: RealtimeSettings = field(default_factory=RealtimeSettings)

    def require_runnable(self) -> None:
        """The values `lidarpilot run` cannot do without (a flag or the file must give them)."""
        if not self.model:
            raise ConfigError("model is not set (--model FILE.onnx or `model = ...` in the config)")
        if not self.lidar.device:
            raise ConfigError("lidar.device is not set (--lidar DEV or [lidar] device = ...)")
        if not self.base.device:
            raise ConfigError("base.device is not set (--base kobuki:DEV or [base] device = ...)")
        if not self.goals:
            raise ConfigError("goals is empty (--goal X,Y, repeatable, or goals = [[x, y], ...])")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_SECTIONS = {
    "lidar": LidarSettings,
    "base": BaseSettings,
    "supervisor": SupervisorSettings,
    "realtime": RealtimeSettings,
}


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> DaemonConfig:
    """Read a TOML file (or nothing), apply `overrides` (dotted keys, e.g. {"lidar.device": "/dev/x"}; None
    values are ignored), validate and return the config. Raises ConfigError naming the file and key."""
    data: dict[str, Any] = {}
    where = "config"
    if path is not None:
        where = f"config {path}"
        try:
            text = read_bounded(path, MAX_CONFIG_BYTES, "MAX_CONFIG_BYTES").decode("utf-8")
        except InputFileError as e:
            raise ConfigError(f"{where}: {e}") from None
        except UnicodeDecodeError as e:
            raise ConfigError(f"{where}: not UTF-8 text (byte {e.start})") from None
        try:
            data = parse_toml(text)
        except TomlError as e:
            raise ConfigError(f"{where}: not valid TOML: {e}") from None
    for key, value in (overrides or {}).items():
        if value is None:
            continue
        node = data
        *parents, leaf = key.split(".")
        for i, p in enumerate(parents):
            node = node.setdefault(p, {})
            if not isinstance(node, dict):  # e.g. `lidar = 5` in the file and --lidar on the command line
                section = ".".join(parents[: i + 1])
                raise ConfigError(f"{where}: [{section}] must be a table, got {type(node).__name__}")
        node[leaf] = value
    return config_from_dict(data, where=where)


def config_from_dict(data: dict[str, Any], *, where: str = "config") -> DaemonConfig:
    """Validate a parsed TOML document into a DaemonConfig (ConfigError names the bad key)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: the top level must be a table")
    top: dict[str, Any] = {}
    for key, value in data.items():
        if key in _SECTIONS:
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: [{key}] must be a table, got {type(value).__name__}")
            top[key] = _build(_SECTIONS[key], value, where, key + ".")
        else:
            top[key] = value
    cfg = _build(DaemonConfig, top, where, "")
    _check_cross(cfg, where)
    return cfg


def _build(cls: type, values: dict[str, Any], where: str, prefix: str):
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in values.items():
        name = prefix + key
        if key not in fields:
            known = ", ".join(prefix + k for k in fields)
            raise ConfigError(f"{where}: unknown key '{name}' (known: {known})")
        f = fields[key]
        if key in _SECTIONS and prefix == "":
            kwargs[key] = value  # already built
            continue
        kwargs[key] = _coerce(f, value, where, name)
    return cls(**kwargs)


_MAX_CONFIG_INT = 2**63
"""No number in the configuration comes near this; a larger TOML integer is refused before any arithmetic."""


def _coerce(f: dataclasses.Field, value: Any, where: str, name: str) -> Any:
    default = f.default if f.default is not dataclasses.MISSING else None
    meta = f.metadata
    bad = f"{where}: key '{name}'"
    if name == "goals":
        return _goals(value, where)
    if name == "realtime.cpus":
        return _cpus(value, where)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{bad} must be true or false, got {value!r}")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{bad} must be a string, got {value!r}")
        if name == "log_level" and value.lower() not in LOG_LEVELS:
            raise ConfigError(f"{bad} must be one of {', '.join(LOG_LEVELS)}, got {value!r}")
        if name == "realtime.gc" and value not in GC_MODES:
            raise ConfigError(f"{bad} must be one of {', '.join(GC_MODES)}, got {value!r}")
        if name == "live" and value:
            from runtime.flight.live import parse_address

            try:
                parse_address(value, what=bad)
            except ValueError as e:
                raise ConfigError(str(e)) from None
        if name == "on_record_error" and value.lower() not in RECORD_ERROR_ACTIONS:
            raise ConfigError(f"{bad} must be one of {', '.join(RECORD_ERROR_ACTIONS)}, got {value!r}")
        return value.lower() if name in ("log_level", "on_record_error") else value
    if meta.get("kind") in ("int", "float"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{bad} must be a number, got {value!r}")
        if isinstance(value, int) and abs(value) > _MAX_CONFIG_INT:
            # TOML integers are unbounded: one of 400 digits overflows float() and math.isfinite()
            raise ConfigError(f"{bad} is out of range: an integer of {len(str(abs(value)))} digits")
        if meta["kind"] == "int":
            if isinstance(value, float):
                if not value.is_integer():
                    raise ConfigError(f"{bad} must be an integer, got {value!r}")
                value = int(value)
        else:
            value = float(value)
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{bad} must be finite, got {value!r}")
        lo, hi = meta.get("lo"), meta.get("hi")
        if lo is not None and (value < lo or (meta.get("lo_open") and value == lo)):
            op = ">" if meta.get("lo_open") else ">="
            raise ConfigError(f"{bad} must be {op} {lo:g}, got {value!r}")
        if hi is not None and value > hi:
            raise ConfigError(f"{bad} must be <= {hi:g}, got {value:g}")
        return value
    raise ConfigError(f"{bad}: unsupported value {value!r}")  # pragma: no cover - every field is typed above


def _cpus(value: Any, where: str) -> tuple[int, ...]:
    """realtime.cpus: CPU numbers below MAX_CPU and below this machine's CPU count (sched_setaffinity
    raises OverflowError for a huge one and EINVAL for one the machine lacks)."""
    if not isinstance(value, (list, tuple)) or len(value) > MAX_CPU:
        raise ConfigError(f"{where}: key 'realtime.cpus' must be a list of CPU numbers, got {value!r}")
    n_cpus = min(os.cpu_count() or MAX_CPU, MAX_CPU)
    for i, c in enumerate(value):
        bad = f"{where}: key 'realtime.cpus[{i}]'"
        if isinstance(c, bool) or not isinstance(c, int) or not 0 <= c < MAX_CPU:
            raise ConfigError(f"{bad} must be a CPU number, 0 to {MAX_CPU - 1}, got {c!r}")
        if c >= n_cpus:
            raise ConfigError(f"{bad} is CPU {c}: this machine has {n_cpus} CPUs (0-{n_cpus - 1})")
    return tuple(value)


def _goals(value: Any, where: str) -> tuple[tuple[float, float], ...]:
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{where}: key 'goals' must be a list of [x, y] pairs, got {value!r}")
    out = []
    for i, g in enumerate(value):
        if (
            not isinstance(g, (list, tuple))
            or len(g) != 2
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in g)
        ):
            raise ConfigError(f"{where}: key 'goals[{i}]' must be a pair of finite numbers [x, y], got {g!r}")
        out.append((float(g[0]), float(g[1])))
    return tuple(out)


def _check_cross(cfg: DaemonConfig, where: str) -> None:
    lid = cfg.lidar
    if lid.min_range_m >= lid.max_range_m:
        raise ConfigError(
            f"{where}: key 'lidar.min_range_m' ({lid.min_range_m:g}) must be below lidar.max_range_m "
            f"({lid.max_range_m:g})"
        )
    for key, value, lo in (("sample_rate_hz", lid.sample_rate_hz, 100.0), ("scan_rate_hz", lid.scan_rate_hz, 1.0)):
        if value and value < lo:
            raise ConfigError(f"{where}: key 'lidar.{key}' must be 0 (the device's) or >= {lo:g}, got {value!r}")
    if lid.baudrate and lid.baudrate < MIN_BAUDRATE:
        raise ConfigError(f"{where}: key 'lidar.baudrate' must be 0 (found at start-up) or >= {MIN_BAUDRATE}, "
                          f"got {lid.baudrate}")
    lo_n, hi_n = lid.min_samples_per_revolution, lid.max_samples_per_revolution
    if lo_n and hi_n and lo_n >= hi_n:
        raise ConfigError(
            f"{where}: key 'lidar.min_samples_per_revolution' must be below lidar.max_samples_per_revolution"
        )
    if lid.backoff_initial_s > lid.backoff_max_s:
        raise ConfigError(f"{where}: key 'lidar.backoff_initial_s' must not exceed lidar.backoff_max_s")
    if hi_n and lid.min_valid_returns > hi_n:
        raise ConfigError(f"{where}: key 'lidar.min_valid_returns' ({lid.min_valid_returns}) must not exceed "
                          f"lidar.max_samples_per_revolution ({hi_n}): every revolution would be blind")
    if lid.mode and not (lid.mode.isascii() and lid.mode.isprintable() and len(lid.mode) < 63):
        raise ConfigError(f"{where}: key 'lidar.mode' must be a scan mode's name (short ASCII), got {lid.mode!r}")
    _check_base(cfg.base, where)


def _check_base(base: BaseSettings, where: str) -> None:
    if base.kind and base.kind not in BASE_KINDS:
        raise ConfigError(f"{where}: key 'base.kind' must be one of {', '.join(BASE_KINDS)}, got {base.kind!r}")
    prefix = _kind_prefix(base.device)
    if base.device and not base.kind and ":" not in base.device:
        raise ConfigError(
            f"{where}: key 'base.device' must be KIND:DEVICE (e.g. kobuki:/dev/ttyUSB1, arduino:/dev/ttyACM0) "
            f"or base.kind must be set, got {base.device!r}"
        )
    if base.kind and prefix and prefix != base.kind:
        raise ConfigError(f"{where}: key 'base.kind' is {base.kind!r} but base.device {base.device!r} names "
                          f"the {prefix!r} base")
    for key in ARDUINO_KEYS:
        if getattr(base, key) and base.protocol != "arduino":
            raise ConfigError(f"{where}: key 'base.{key}' is the arduino base's; this base is "
                              f"{base.protocol or 'not set'!r}")
    if base.baudrate and base.baudrate < MIN_BAUDRATE:
        raise ConfigError(f"{where}: key 'base.baudrate' must be 0 (the reference robot's) or >= {MIN_BAUDRATE}, "
                          f"got {base.baudrate}")


def check_output_paths(cfg: DaemonConfig, config_path: str | os.PathLike | None = None) -> None:
    """Refuse a `report` or `record` that would overwrite an input (the model, the config file) or the other
    output, or that exists and is not a regular file; ConfigError names both keys. Called before anything
    is opened: the daemon writes a report even when the model fails to load."""
    seen = [(key, os.fspath(p)) for key, p in (("model", cfg.model), ("config", config_path)) if p]
    for key, path in (("report", cfg.report), ("record", cfg.record)):
        if not path:
            continue
        try:
            mode = os.stat(path).st_mode
        except OSError:
            mode = None  # not there yet (or unreachable: the writability check in prepare_run says which)
        except ValueError:
            raise ConfigError(f"key '{key}' ({path!r}) is not a usable path") from None
        if mode is not None and not stat.S_ISREG(mode):
            raise ConfigError(f"key '{key}' ({path}) exists and is not a regular file ({file_kind(mode)})")
        for other_key, other in seen:
            if _same_file(path, other):
                raise ConfigError(
                    f"keys '{key}' and '{other_key}' name the same file ({path}): an output may not be an "
                    "input or the other output (it would be overwritten)"
                )
        seen.append((key, path))


def _same_file(a: str, b: str) -> bool:
    """The same path after symbolic links and '..', or, when both exist, the same inode (a hard link)."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        return False


def parse_goal(text: str) -> tuple[float, float]:
    """`X,Y` (metres, odometry frame at start-up) -> (x, y); ValueError with a clear message."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        x, y = float(parts[0]), float(parts[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError
    except ValueError:
        raise ValueError(f"--goal {text!r}: expected X,Y in metres, e.g. --goal 1.5,-0.5") from None
    return x, y
