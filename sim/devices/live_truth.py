"""`lidarpilot emulate --live`: the simulator's ground truth over the Foxglove WebSocket protocol.

Served by the runtime's own live view (runtime/flight/live.py LiveServer), on three channels:

  /sim/scene   foxglove.SceneUpdate     the world in frame `world`: each wall and box a cube, each cylinder a
                                        cylinder (latched: a client that subscribes later gets it at once);
                                        in a world with movers, a second entity with each mover a cylinder
                                        where it is, republished (with the world) at the pose's rate
  /sim/pose    foxglove.PoseInFrame     the robot's true pose in `world`
  /tf          foxglove.FrameTransform  world -> sim_base_link (the true pose)
  /tf_static   foxglove.FrameTransform  world -> odom: the start pose, where a daemon started against this
                                        emulator before the robot moved fixes its odometry frame (latched)

World frame as sim/world/world.py: origin at the room's centre, x east, y north, yaw counter-clockwise. The
pose and the transform go out at most `rate_hz` times a second each, stamped with this machine's Unix time,
like the daemon's messages, so both can be watched on one timeline, and the daemon's odometry (frame odom)
drawn in the world beside the truth (docs/live.md).
"""

from __future__ import annotations

import json
import math
import time
from typing import Any

from runtime.flight.channels import Channel
from runtime.flight.live import LiveServer, parse_address
from runtime.flight.schemas import SCHEMAS

__all__ = ["TruthView", "TRUTH_CHANNELS", "scene_update", "FRAME_WORLD", "FRAME_SIM_BASE"]

FRAME_WORLD, FRAME_SIM_BASE, FRAME_ODOM = "world", "sim_base_link", "odom"
T_SCENE, T_POSE, T_TF, T_TF_STATIC = "/sim/scene", "/sim/pose", "/tf", "/tf_static"
WALL_THICKNESS_M = 0.05
OBSTACLE_HEIGHT_M = 0.5
"""Drawn height of walls, boxes and cylinders (the simulator is 2-D)."""
WALL_RGBA = {"r": 0.55, "g": 0.55, "b": 0.6, "a": 1.0}
OBSTACLE_RGBA = {"r": 0.85, "g": 0.45, "b": 0.2, "a": 1.0}
MOVER_RGBA = {"r": 0.55, "g": 0.3, "b": 0.75, "a": 0.9}

_POSE = SCHEMAS["foxglove.PoseInFrame"]["properties"]["pose"]
_TIME = SCHEMAS["foxglove.PoseInFrame"]["properties"]["timestamp"]
_VECTOR3 = SCHEMAS["foxglove.FrameTransform"]["properties"]["translation"]
_COLOR = {"type": "object", "title": "foxglove.Color",
          "properties": {k: {"type": "number", "minimum": 0, "maximum": 1} for k in "rgba"}}
_ARRAY = {"type": "array", "items": {"type": "object"}, "description": "unused: empty"}


def _primitive(title: str, extra: dict[str, Any]) -> dict[str, Any]:
    props = {"pose": _POSE, "size": {**_VECTOR3, "description": "extent along x, y, z, m"}, **extra,
             "color": _COLOR}
    return {"type": "object", "title": title, "properties": props, "required": list(props)}


_ENTITY_PROPS = {
    "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
    "lifetime": {"type": "object", "title": "duration", "description": "0: until replaced",
                 "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
    "frame_locked": {"type": "boolean"},
    "metadata": {"type": "array", "items": {"type": "object", "properties": {"key": {"type": "string"},
                                                                              "value": {"type": "string"}}}},
    "arrows": _ARRAY,
    "cubes": {"type": "array", "items": _primitive("foxglove.CubePrimitive", {})},
    "spheres": _ARRAY,
    "cylinders": {"type": "array", "items": _primitive("foxglove.CylinderPrimitive", {
        "bottom_scale": {"type": "number"}, "top_scale": {"type": "number"}})},
    "lines": _ARRAY, "triangles": _ARRAY, "texts": _ARRAY, "models": _ARRAY,
}
SCENE_UPDATE = {"type": "object", "title": "foxglove.SceneUpdate",
                "description": "the simulated world: walls and boxes as cubes, cylinders and movers as cylinders",
                "properties": {"deletions": _ARRAY, "entities": {"type": "array", "items": {
                    "type": "object", "title": "foxglove.SceneEntity", "properties": _ENTITY_PROPS,
                    "required": list(_ENTITY_PROPS)}}},
                "required": ["deletions", "entities"]}

TRUTH_CHANNELS = (
    Channel(T_SCENE, "foxglove.SceneUpdate", SCENE_UPDATE),
    Channel(T_POSE, "foxglove.PoseInFrame", SCHEMAS["foxglove.PoseInFrame"]),
    Channel(T_TF, "foxglove.FrameTransform", SCHEMAS["foxglove.FrameTransform"]),
    Channel(T_TF_STATIC, "foxglove.FrameTransform", SCHEMAS["foxglove.FrameTransform"]),
)


def _stamp(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _pose(x: float, y: float, z: float, yaw: float) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


def scene_update(world, t_ns: int, t_s: float = 0.0) -> dict[str, Any]:
    """One SceneUpdate of `world` (sim/world/world.py World): one entity holding every wall, box and cylinder,
    and where the world has movers a second one, `movers:NAME`, with each mover where it is at simulation
    time t_s."""
    h = OBSTACLE_HEIGHT_M
    hw, hh, t = world.width_m / 2, world.height_m / 2, WALL_THICKNESS_M
    walls = [((0.0, -hh - t / 2), (world.width_m + 2 * t, t)), ((0.0, hh + t / 2), (world.width_m + 2 * t, t)),
             ((-hw - t / 2, 0.0), (t, world.height_m)), ((hw + t / 2, 0.0), (t, world.height_m))]
    cubes = [{"pose": _pose(cx, cy, h / 2, 0.0), "size": {"x": sx, "y": sy, "z": h}, "color": WALL_RGBA}
             for (cx, cy), (sx, sy) in walls]
    cubes += [{"pose": _pose(b.x, b.y, h / 2, b.yaw), "size": {"x": b.width, "y": b.height, "z": h},
               "color": OBSTACLE_RGBA} for b in world.boxes]
    cubes += [{"pose": _pose(b.x, b.y, h / 2, b.yaw), "size": {"x": b.width, "y": b.height, "z": h},
               "color": WALL_RGBA} for b in (w.as_box() for w in world.walls)]
    cylinders = [{"pose": _pose(c.x, c.y, h / 2, 0.0), "size": {"x": 2 * c.radius, "y": 2 * c.radius, "z": h},
                  "bottom_scale": 1.0, "top_scale": 1.0, "color": OBSTACLE_RGBA} for c in world.cylinders]
    entities = [_entity(f"world:{world.name}", world.name, t_ns, cubes, cylinders)]
    if world.movers:
        movers = [{"pose": _pose(x, y, h / 2, 0.0), "size": {"x": 2 * m.radius, "y": 2 * m.radius, "z": h},
                   "bottom_scale": 1.0, "top_scale": 1.0, "color": MOVER_RGBA}
                  for m in world.movers for x, y in (m.position_at(t_s),)]
        entities.append(_entity(f"movers:{world.name}", world.name, t_ns, [], movers))
    return {"deletions": [], "entities": entities}


def _entity(eid: str, world_name: str, t_ns: int, cubes: list, cylinders: list) -> dict[str, Any]:
    return {"timestamp": _stamp(t_ns), "frame_id": FRAME_WORLD, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False, "metadata": [{"key": "world", "value": world_name}], "arrows": [],
            "cubes": cubes, "spheres": [], "cylinders": cylinders, "lines": [], "triangles": [], "texts": [],
            "models": []}


class TruthView:
    """The emulator's live view: `start()` listens (runtime.flight.live.LiveServerError when it cannot) and
    publishes the scene; `step(sim)` after each emulation step publishes the true pose within the rate."""

    def __init__(self, address: str, world, start_pose: tuple[float, float, float], rate_hz: float = 10.0,
                 **options: Any):
        host, port = parse_address(address, what="--live")
        self.world, self.start_pose = world, tuple(float(v) for v in start_pose)
        self.server = LiveServer(TRUTH_CHANNELS, host=host, port=port, rate_hz=rate_hz,
                                 latched=(T_SCENE, T_TF_STATIC), name="lidarpilot emulate", **options)

    def start(self) -> TruthView:
        self.server.start()
        now_ns = time.time_ns()
        self.server.publish(T_SCENE, lambda: _dumps(scene_update(self.world, now_ns)))
        x, y, yaw = self.start_pose
        odom = _pose(x, y, 0.0, yaw)
        self.server.publish(T_TF_STATIC, lambda: _dumps({
            "timestamp": _stamp(now_ns), "parent_frame_id": FRAME_WORLD, "child_frame_id": FRAME_ODOM,
            "translation": odom["position"], "rotation": odom["orientation"]}))
        return self

    def step(self, sim) -> None:
        x, y, yaw = sim.pose
        now_ns = time.time_ns()
        pose = _pose(float(x), float(y), 0.0, float(yaw))
        self.server.publish(T_POSE, lambda: _dumps({"timestamp": _stamp(now_ns), "frame_id": FRAME_WORLD,
                                                   "pose": pose}))
        self.server.publish(T_TF, lambda: _dumps({
            "timestamp": _stamp(now_ns), "parent_frame_id": FRAME_WORLD, "child_frame_id": FRAME_SIM_BASE,
            "translation": pose["position"], "rotation": pose["orientation"]}))
        if self.world.movers:  # the whole scene, so the latched message stays complete for a late client
            t_s = float(sim.t_s)
            self.server.publish(T_SCENE, lambda: _dumps(scene_update(self.world, now_ns, t_s)))

    def close(self) -> None:
        self.server.close()
