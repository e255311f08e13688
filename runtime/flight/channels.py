"""The flight record's channels: what each topic holds and how a DecisionFrame / Event becomes its messages.

One decision (runtime.telemetry.DecisionFrame) becomes six JSON messages (docs/record.md "Topics"):

  /lidar/points     foxglove.PointCloud     the revolution's raw samples, frame `lidar`, in arrival order
  /policy/bins      foxglove.LaserScan      the bins the network saw, in m, frame `base_link`, right to left
  /robot/pose       foxglove.PoseInFrame    odometry, frame `odom`
  /tf               foxglove.FrameTransform odom -> base_link (the pose), then base_link -> lidar (the mount)
  /policy/decision  lidarpilot.Decision     i, action, Q-values, commands, stop, latency, the exact float32 bins
and an Event one /events foxglove.Log.

Points: each is packed as POINT_DTYPE (26 bytes): x, y (float32 m in the `lidar` frame: x the forward mark,
y to its left; a sample at RPLidar angle a - clockwise degrees - lies at -a counter-clockwise), angle_deg and
distance_mm (float32: the wire's 1/64 degree and 1/4 mm are exact in float32), t_offset_s (float64: arrival
time minus the message's `t_ref_s`, chosen so that t_ref_s + t_offset_s gives the arrival time back exactly),
quality (uint8) and new_scan (uint8: the device's start flag). A sample without a return (distance 0) has x
and y NaN, so a viewer draws nothing for it. `points_to_samples` is the exact inverse.

Times: the messages' `timestamp` (and the MCAP log time: `log_time_ns`) are Unix time, the daemon's monotonic
`t_s` plus the sink's `unix_offset_s`; the decision message keeps the monotonic t_s itself.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from runtime.flight.schemas import LOG_LEVELS, NUMERIC_TYPES, SCHEMAS

__all__ = [
    "Channel", "CHANNELS", "TOPICS", "POINT_DTYPE", "POINT_FIELDS", "ChannelDecodeError",
    "encode_frame", "encode_event", "encode_lidar_setup", "points_to_samples", "decision_obs", "log_time_ns",
    "FRAME_ODOM", "FRAME_BASE", "FRAME_LIDAR",
]

FRAME_ODOM, FRAME_BASE, FRAME_LIDAR = "odom", "base_link", "lidar"

T_POINTS, T_BINS, T_POSE, T_TF, T_DECISION, T_EVENTS = (
    "/lidar/points", "/policy/bins", "/robot/pose", "/tf", "/policy/decision", "/events")


class Channel(NamedTuple):
    topic: str
    schema_name: str
    schema: dict[str, Any]


CHANNELS: tuple[Channel, ...] = tuple(Channel(t, s, SCHEMAS[s]) for t, s in (
    (T_POINTS, "foxglove.PointCloud"),
    (T_BINS, "foxglove.LaserScan"),
    (T_POSE, "foxglove.PoseInFrame"),
    (T_TF, "foxglove.FrameTransform"),
    (T_DECISION, "lidarpilot.Decision"),
    (T_EVENTS, "foxglove.Log"),
))
"""Every channel of the record (and of the live view): message encoding "json", schema encoding "jsonschema"."""
TOPICS = tuple(c.topic for c in CHANNELS)
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"

POINT_DTYPE = np.dtype({
    "names": ["x", "y", "angle_deg", "distance_mm", "t_offset_s", "quality", "new_scan"],
    "formats": ["<f4", "<f4", "<f4", "<f4", "<f8", "u1", "u1"],
    "offsets": [0, 4, 8, 12, 16, 24, 25],
    "itemsize": 26,
})
_TYPE_OF = {"<f4": "FLOAT32", "<f8": "FLOAT64", "|u1": "UINT8"}
POINT_FIELDS = [{"name": name, "offset": POINT_DTYPE.fields[name][1],
                 "type": NUMERIC_TYPES.index(_TYPE_OF[POINT_DTYPE.fields[name][0].str])}
                for name in POINT_DTYPE.names]
"""The PointCloud `fields` of POINT_DTYPE (foxglove.NumericType values)."""

_IDENTITY_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


class ChannelDecodeError(ValueError):
    """A message that does not hold what its channel says (the message names the field)."""


def log_time_ns(t_s: float, unix_offset_s: float) -> int:
    """Unix nanoseconds of a monotonic time (runtime.telemetry.unix_offset_s gives the offset)."""
    return max(0, round((t_s + unix_offset_s) * 1e9))


def _stamp(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _yaw_quaternion(yaw_rad: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw_rad / 2), "w": math.cos(yaw_rad / 2)}


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


def _points(frame: Any, stamp: dict[str, int]) -> bytes:
    """The /lidar/points message. Its `data` (base64: nothing to escape) is put in as bytes, not through
    json.dumps, whose scan of the ~35 kB string was a quarter of a decision's encoding time."""
    rev = frame.revolution
    n = len(rev)
    pts = np.empty(n, dtype=POINT_DTYPE)
    a = np.asarray(rev.angle_deg, dtype=np.float64)
    d = np.asarray(rev.distance_mm, dtype=np.float64)
    rad = np.radians(a)
    r_m = np.where(d > 0, d * 1e-3, np.nan)
    pts["x"] = r_m * np.cos(rad)
    pts["y"] = -r_m * np.sin(rad)  # clockwise device angle -> counter-clockwise frame
    pts["angle_deg"] = a
    pts["distance_mm"] = d
    t = np.asarray(rev.t_s, dtype=np.float64)
    t_ref = float(frame.t_s)
    offsets = t - t_ref
    if not np.array_equal(offsets + t_ref, t):  # not exact (times near 0): store the times themselves
        t_ref, offsets = 0.0, t
    pts["t_offset_s"] = offsets
    pts["quality"] = np.asarray(rev.quality)
    if frame.new_scan is None:
        pts["new_scan"] = 0
        if n:
            pts["new_scan"][0] = 1
    else:
        pts["new_scan"] = np.asarray(frame.new_scan, dtype=bool)
    head = _dumps({"timestamp": stamp, "frame_id": FRAME_LIDAR, "pose": _IDENTITY_POSE,
                   "point_stride": POINT_DTYPE.itemsize, "fields": POINT_FIELDS, "t_ref_s": t_ref})
    return b"".join((head[:-1], b',"data":"', base64.b64encode(pts.tobytes()), b'"}'))


def encode_frame(frame: Any, contract: Any, unix_offset_s: float) -> list[tuple[str, bytes]]:
    """The messages of one runtime.telemetry.DecisionFrame, (topic, JSON bytes) in CHANNELS order (/tf twice).
    `contract`: the runtime.contract.PolicyContract the observation was built with."""
    spec = contract.observation
    stamp = _stamp(log_time_ns(frame.t_s, unix_offset_s))
    nb = frame.n_bins
    bins = np.asarray(frame.obs[:nb], dtype=np.float32)
    cloud = _points(frame, stamp)
    half_fov = math.radians(spec.fov_deg) / 2
    ranges = np.round(spec.min_range_m + bins.astype(np.float64) * (spec.max_range_m - spec.min_range_m), 4)
    scan = {"timestamp": stamp, "frame_id": FRAME_BASE, "pose": _IDENTITY_POSE, "start_angle": -half_fov,
            "end_angle": half_fov, "ranges": ranges.tolist(), "intensities": []}
    x, y, theta = (float(v) for v in frame.pose)
    position = {"x": x, "y": y, "z": 0.0}
    rotation = _yaw_quaternion(theta)
    pose = {"timestamp": stamp, "frame_id": FRAME_ODOM, "pose": {"position": position, "orientation": rotation}}
    tf_base = {"timestamp": stamp, "parent_frame_id": FRAME_ODOM, "child_frame_id": FRAME_BASE,
               "translation": position, "rotation": rotation}
    tf_lidar = {"timestamp": stamp, "parent_frame_id": FRAME_BASE, "child_frame_id": FRAME_LIDAR,
                "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
                "rotation": _yaw_quaternion(math.radians(spec.mount_yaw_deg))}
    rev = frame.revolution
    decision = {
        "i": frame.i, "t_s": frame.t_s, "seq": frame.seq, "generation": frame.generation,
        "n_samples": len(rev), "n_valid": rev.n_valid, "n_bins": nb,
        "bins": base64.b64encode(np.ascontiguousarray(bins, dtype="<f4").tobytes()).decode("ascii"),
        "goal_features": np.asarray(frame.obs[nb:], dtype=np.float32).tolist(),
        "goal_xy": [float(frame.goal_xy[0]), float(frame.goal_xy[1])],
        "pose": [x, y, theta],
        "action": frame.action,
        "q": None if frame.q is None else np.asarray(frame.q, dtype=np.float32).tolist(),
        "proposed": None if frame.proposed is None else [float(frame.proposed[0]), float(frame.proposed[1])],
        "command": [float(frame.command[0]), float(frame.command[1])],
        "stop": frame.stop,
        "latency_ms": None if frame.latency_ms is None else float(frame.latency_ms),
        "stages_ms": {k: float(v) for k, v in frame.stages_ms.items()},
        "t_written_s": frame.t_written_s,
    }
    return [(T_POINTS, cloud), (T_BINS, _dumps(scan)), (T_POSE, _dumps(pose)), (T_TF, _dumps(tf_base)),
            (T_TF, _dumps(tf_lidar)), (T_DECISION, _dumps(decision))]


def encode_event(event: Any, unix_offset_s: float) -> tuple[str, bytes]:
    """A runtime.telemetry.Event as a /events foxglove.Log (plus our `kind` and monotonic `t_s`)."""
    return T_EVENTS, _dumps({
        "timestamp": _stamp(log_time_ns(event.t_s, unix_offset_s)), "level": LOG_LEVELS.get(event.level, 0),
        "message": event.message, "name": event.name, "file": "", "line": 0, "kind": event.kind, "t_s": event.t_s})


def encode_lidar_setup(setup: Mapping[str, Any]) -> dict[str, str]:
    """The device found (runtime/daemon.py's setup dict) as MCAP metadata: each value as JSON text."""
    return {str(k): json.dumps(v, sort_keys=True, default=str) for k, v in setup.items()}


def _field(msg: Mapping[str, Any], key: str, kind: type | tuple[type, ...]) -> Any:
    v = msg.get(key) if isinstance(msg, Mapping) else None
    if not isinstance(v, kind) or isinstance(v, bool):
        raise ChannelDecodeError(f"'{key}' missing or not {getattr(kind, '__name__', kind)}")
    return v


def _b64(text: str, key: str) -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as e:
        raise ChannelDecodeError(f"'{key}' is not base64: {e}") from None


def points_to_samples(msg: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The raw samples of a /lidar/points message (its parsed JSON), exactly as the daemon had them:
    (angle_deg float64, distance_mm float64, quality int16, new_scan bool, t_s float64), in arrival order.
    ChannelDecodeError when the message is not one of ours (other fields, a cut `data`)."""
    if _field(msg, "point_stride", int) != POINT_DTYPE.itemsize or msg.get("fields") != POINT_FIELDS:
        raise ChannelDecodeError("'fields'/'point_stride' are not lidarpilot's raw sample layout")
    raw = _b64(_field(msg, "data", str), "data")
    if len(raw) % POINT_DTYPE.itemsize:
        raise ChannelDecodeError(f"'data' holds {len(raw)} bytes, not a whole number of {POINT_DTYPE.itemsize}-byte "
                                 "points")
    t_ref = _field(msg, "t_ref_s", (int, float))
    pts = np.frombuffer(raw, dtype=POINT_DTYPE)
    return (pts["angle_deg"].astype(np.float64), pts["distance_mm"].astype(np.float64),
            pts["quality"].astype(np.int16), pts["new_scan"].astype(bool), pts["t_offset_s"] + float(t_ref))


def decision_obs(msg: Mapping[str, Any]) -> np.ndarray:
    """The exact float32 observation (bins then goal features) of a /policy/decision message."""
    n_bins = _field(msg, "n_bins", int)
    raw = _b64(_field(msg, "bins", str), "bins")
    if len(raw) != 4 * n_bins:
        raise ChannelDecodeError(f"'bins' holds {len(raw)} bytes, {n_bins} bins are {4 * n_bins} (float32 each)")
    goal = _field(msg, "goal_features", list)
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in goal):
        raise ChannelDecodeError("'goal_features' must be numbers")
    return np.concatenate([np.frombuffer(raw, dtype="<f4"), np.asarray(goal, dtype=np.float32)]).astype(np.float32)
