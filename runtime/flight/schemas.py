"""The JSON schemas of the flight record's channels: five of Foxglove's message schemas and our decision's.

Foxglove's schemas (foxglove.PointCloud, LaserScan, PoseInFrame, FrameTransform, Log) are written out here
with the field names and types Foxglove publishes for its JSON encoding (docs/record.md "Schemas" names the
source); a viewer that knows the schema name draws the message. In JSON encoding a `bytes` field is a base64
string and a time is {"sec", "nsec"} (Unix time). Only the fields we write are described beyond the names
Foxglove requires; the descriptions are ours.

`lidarpilot.Decision` is our own: everything `lidarpilot replay` needs to re-run a decision bit-exactly
(runtime/flight/channels.py writes it).
"""

from __future__ import annotations

from typing import Any

__all__ = ["SCHEMAS", "DECISION_SCHEMA", "LOG_LEVELS"]

LOG_LEVELS = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}
"""foxglove.LogLevel's values by runtime.telemetry.EVENT_LEVELS name."""


def _obj(title: str | None, properties: dict[str, Any], required: list[str] | None = None,
         description: str = "") -> dict[str, Any]:
    d: dict[str, Any] = {"type": "object", "properties": properties,
                         "required": list(properties) if required is None else required}
    if title:
        d["title"] = title
    if description:
        d["description"] = description
    return d


def _num(description: str = "") -> dict[str, Any]:
    return {"type": "number", **({"description": description} if description else {})}


def _int(description: str = "", minimum: int | None = 0) -> dict[str, Any]:
    d: dict[str, Any] = {"type": "integer"}
    if minimum is not None:
        d["minimum"] = minimum
    if description:
        d["description"] = description
    return d


def _str(description: str = "") -> dict[str, Any]:
    return {"type": "string", **({"description": description} if description else {})}


def _time(description: str) -> dict[str, Any]:
    return {"type": "object", "title": "time", "description": description,
            "properties": {"sec": _int(), "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}


def _vector3(description: str) -> dict[str, Any]:
    return _obj("foxglove.Vector3", {"x": _num(), "y": _num(), "z": _num()}, description=description)


def _quaternion(description: str) -> dict[str, Any]:
    return _obj("foxglove.Quaternion", {"x": _num(), "y": _num(), "z": _num(), "w": _num()},
                description=description)


def _pose(description: str) -> dict[str, Any]:
    return _obj("foxglove.Pose", {"position": _vector3("position, m"), "orientation": _quaternion("orientation")},
                description=description)


def _enum(title: str, names: list[str], description: str) -> dict[str, Any]:
    return {"title": title, "description": description,
            "oneOf": [{"title": name, "const": k} for k, name in enumerate(names)]}


NUMERIC_TYPES = ["UNKNOWN", "UINT8", "INT8", "UINT16", "INT16", "UINT32", "INT32", "FLOAT32", "FLOAT64"]
"""foxglove.NumericType, in the order of its values (UINT8 = 1, FLOAT32 = 7, FLOAT64 = 8)."""

POINT_CLOUD = _obj("foxglove.PointCloud", {
    "timestamp": _time("when the revolution was complete"),
    "frame_id": _str("frame of the points: `lidar`"),
    "pose": _pose("origin of the cloud in its frame"),
    "point_stride": _int("bytes from one point to the next in `data`"),
    "fields": {"type": "array", "description": "the fields of each point in `data`",
               "items": _obj("foxglove.PackedElementField", {
                   "name": _str(), "offset": _int("byte offset in a point"),
                   "type": _enum("foxglove.NumericType", NUMERIC_TYPES, "the field's type, little-endian")})},
    "data": {"type": "string", "contentEncoding": "base64", "description": "the points, packed"},
}, description="one revolution's raw samples, in arrival order")

LASER_SCAN = _obj("foxglove.LaserScan", {
    "timestamp": _time("when the revolution was complete"),
    "frame_id": _str("frame of the scan: `base_link`"),
    "pose": _pose("origin of the scan in its frame"),
    "start_angle": _num("bearing of the first range, rad, counter-clockwise from x"),
    "end_angle": _num("bearing of the last range, rad"),
    "ranges": {"type": "array", "items": _num(), "description": "m, at equal steps from start to end angle"},
    "intensities": {"type": "array", "items": _num(), "description": "unused: empty"},
}, description="the range bins the network saw, right to left")

POSE_IN_FRAME = _obj("foxglove.PoseInFrame", {
    "timestamp": _time("time of the pose"),
    "frame_id": _str("frame of the pose: `odom`"),
    "pose": _pose("the robot's odometry pose"),
}, description="the robot's pose from odometry")

FRAME_TRANSFORM = _obj("foxglove.FrameTransform", {
    "timestamp": _time("time of the transform"),
    "parent_frame_id": _str(),
    "child_frame_id": _str(),
    "translation": _vector3("the child frame's origin in the parent frame, m"),
    "rotation": _quaternion("the child frame's orientation in the parent frame"),
}, description="odom -> base_link (the pose) and base_link -> lidar (the mount)")

LOG = _obj("foxglove.Log", {
    "timestamp": _time("time of the event"),
    "level": _enum("foxglove.LogLevel", [n.upper() for n in LOG_LEVELS], "log level"),
    "message": _str(),
    "name": _str("the stop's reason, the fault's kind, or the logger"),
    "file": _str("unused: empty"),
    "line": _int("unused: 0"),
}, description="stops, faults, goals and logged warnings")

_NUMS = {"type": "array", "items": {"type": ["number", "null"]}}
_NULLABLE_NUMS = {"type": ["array", "null"], "items": {"type": ["number", "null"]}}
DECISION_SCHEMA = _obj("lidarpilot.Decision", {
    "i": _int("decision number, from 0"),
    "t_s": _num("the daemon's monotonic clock when the decision was made, s"),
    "seq": _int("the revolution's sequence number from the lidar reader"),
    "generation": _int("the lidar reader's generation (a reconnect starts a new one)"),
    "n_samples": _int("samples in the revolution (/lidar/points holds them)"),
    "n_valid": _int("samples with a return"),
    "n_bins": _int("range bins in the observation"),
    "bins": {"type": "string", "contentEncoding": "base64",
             "description": "the observation's bins: float32 little-endian, exactly as the network saw them"},
    "goal_features": {**_NUMS, "description": "the observation's goal features (float32 values, exact)"},
    "goal_xy": {**_NUMS, "description": "the goal in the odom frame, m"},
    "pose": {**_NUMS, "description": "odometry x_m, y_m, theta_rad"},
    "action": {"type": ["integer", "null"], "description": "the network's choice; null: its output was not finite"},
    "q": {**_NULLABLE_NUMS, "description": "Q-values (float32, exact); null as action"},
    "proposed": {**_NULLABLE_NUMS, "description": "the action's command (v_m_s, omega_rad_s); null as action"},
    "command": {**_NUMS, "description": "what was sent after the supervisor (v_m_s, omega_rad_s)"},
    "stop": {"type": ["string", "null"], "description": "the stop's reason, null when driving"},
    "latency_ms": {"type": ["number", "null"], "description": "revolution complete -> command written"},
    "stages_ms": {"type": "object", "additionalProperties": {"type": "number"},
                  "description": "the latency's parts (docs/runtime.md)"},
    "t_written_s": {"type": ["number", "null"], "description": "monotonic time the command was written"},
}, description="one decision of the daemon: what the network saw, chose and what was sent")

SCHEMAS: dict[str, dict[str, Any]] = {s["title"]: s for s in (
    POINT_CLOUD, LASER_SCAN, POSE_IN_FRAME, FRAME_TRANSFORM, LOG, DECISION_SCHEMA)}
"""Each schema by its name (the MCAP schema record's name)."""
