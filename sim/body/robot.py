"""A differential-drive robot body in a pymunk space: the Kobuki's (TurtleBot 2) by default, or any base's.

`RobotParams.for_base("arduino")` (or `for_body`, a runtime/body.py `BaseBody`) gives the body of another
base: its footprint radius, wheel track and limits, so a policy can be trained for the robot it will drive
(the training preset's `base` field).

The body is kinematic: it goes where its (v, omega) takes it, integrated exactly along the arc, with
acceleration limits like the base's firmware. Before each move is accepted, pymunk checks the robot's
circle against the world's shapes; an overlapping move is refused and reported as a collision (the robot
stops against the obstacle instead of being silently pushed out of it).

Movers (the world's moving circles, sim/world/movers.py) are checked geometrically each physics step, not
as pymunk bodies: a mover's position is a pure function of time that nothing may change, and the robot is
kinematic, so neither pushes the other (a kinematic-kinematic pair in pymunk has no contact response
either); a mover never pushes the robot through a wall. A move of the robot that brings it deeper into a
mover is refused like a move into a wall; a mover walking into a standing robot overlaps it. Either way
the contact is counted as a mover collision (`collisions_mover`), apart from the static ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pymunk

from runtime.body import KOBUKI, BaseBody, body_for
from sim.world.world import World

__all__ = ["RobotParams", "RobotBody"]


@dataclass(frozen=True)
class RobotParams:
    radius_m: float = KOBUKI.radius_m
    """Footprint radius (default: TurtleBot 2 / Kobuki, runtime/body.py)."""
    wheelbase_m: float = KOBUKI.wheel_track_m
    """Wheel separation (default: the Kobuki's, kobuki_core diff_drive.cpp)."""
    max_accel_m_s2: float = KOBUKI.accel_m_s2
    max_alpha_rad_s2: float = KOBUKI.alpha_rad_s2
    max_v_m_s: float = KOBUKI.max_v_m_s
    max_omega_rad_s: float = KOBUKI.max_omega_rad_s
    contact_margin_m: float = 0.005
    """The bumper reads pressed while an obstacle is within this distance of the body."""

    @classmethod
    def for_body(cls, body: BaseBody) -> RobotParams:
        """The simulated body of a base (runtime/body.py `BaseBody`)."""
        return cls(radius_m=body.radius_m, wheelbase_m=body.wheel_track_m, max_accel_m_s2=body.accel_m_s2,
                   max_alpha_rad_s2=body.alpha_rad_s2, max_v_m_s=body.max_v_m_s,
                   max_omega_rad_s=body.max_omega_rad_s)

    @classmethod
    def for_base(cls, kind: str) -> RobotParams:
        """The simulated body of a base kind ("kobuki", "arduino"); an unknown kind is a ValueError."""
        return cls.for_body(body_for(kind))


def _ramp(current: float, target: float, accel: float, dt: float) -> tuple[float, float]:
    """(velocity at the end of dt, mean velocity over dt) under an acceleration limit."""
    dv = target - current
    if abs(dv) <= accel * dt:
        t_r = abs(dv) / accel if accel > 0 else 0.0
        mean = (current * t_r + 0.5 * dv * t_r + target * (dt - t_r)) / dt if dt > 0 else target
        return target, mean
    end = current + math.copysign(accel * dt, dv)
    return end, (current + end) / 2


class RobotBody:
    """The robot in one world. Pose (x_m, y_m, yaw_rad) in the world frame."""

    def __init__(self, world: World, pose: tuple[float, float, float], params: RobotParams | None = None):
        self.params = params or RobotParams()
        self.space = pymunk.Space()
        static = self.space.static_body
        shapes: list[pymunk.Shape] = []
        for x0, y0, x1, y1 in world.segments[:4]:
            shapes.append(pymunk.Segment(static, (x0, y0), (x1, y1), 0.0))
        for c in world.cylinders:
            shapes.append(pymunk.Circle(static, c.radius, (c.x, c.y)))
        for b in world.solid_boxes:
            shapes.append(pymunk.Poly(static, [tuple(p) for p in b.corners()]))
        self.space.add(*shapes)
        self.body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.shape = pymunk.Circle(self.body, self.params.radius_m)
        self.bumper = pymunk.Circle(self.body, self.params.radius_m + self.params.contact_margin_m)
        self.bumper.sensor = True
        self.space.add(self.body, self.shape, self.bumper)
        self.x, self.y, self.yaw = (float(v) for v in pose)
        self.v = 0.0
        self.omega = 0.0
        self.v_cmd = 0.0
        self.omega_cmd = 0.0
        self.world = world
        self.t_s = 0.0
        """The body's clock (advanced by `step`): where the movers are."""
        self._movers_t = math.nan
        self._movers_at: list[tuple[float, float, float]] = []
        self.in_contact_static = False
        self.in_contact_mover = False
        self.collisions_static = 0
        self.collisions_mover = 0
        self.left_travel_m = 0.0
        self.right_travel_m = 0.0
        self._place(self.x, self.y, self.yaw)
        if self._overlaps():
            raise ValueError(f"start pose ({self.x:.3f}, {self.y:.3f}) overlaps an obstacle in {world.name!r}")

    def set_command(self, v_m_s: float, omega_rad_s: float) -> None:
        p = self.params
        v = float(v_m_s) if math.isfinite(v_m_s) else 0.0
        w = float(omega_rad_s) if math.isfinite(omega_rad_s) else 0.0
        self.v_cmd = max(-p.max_v_m_s, min(p.max_v_m_s, v))
        self.omega_cmd = max(-p.max_omega_rad_s, min(p.max_omega_rad_s, w))

    def _place(self, x: float, y: float, yaw: float) -> None:
        self.body.position = (x, y)
        self.body.angle = yaw
        self.space.reindex_shapes_for_body(self.body)

    def _overlaps(self, shape: pymunk.Shape | None = None) -> bool:
        return any(
            q.shape is not None and q.shape.body is not self.body
            and q.contact_point_set.points and q.contact_point_set.points[0].distance < 0
            for q in self.space.shape_query(shape or self.shape)
        )

    @property
    def in_collision(self) -> bool:
        """The bumper: a static obstacle or a mover within contact_margin_m."""
        return self.in_contact_static or self.in_contact_mover

    @property
    def collisions(self) -> int:
        """Contacts counted, static and mover together."""
        return self.collisions_static + self.collisions_mover

    def _set_contact(self, touching: bool) -> None:
        if touching and not self.in_contact_static:
            self.collisions_static += 1
        self.in_contact_static = touching

    def _mover_clearance_m(self, x: float, y: float, t_s: float) -> float:
        """Distance from the body's edge to the nearest mover's at time t_s (inf without movers)."""
        if self._movers_t != t_s:
            self._movers_t = t_s
            self._movers_at = [(*m.position_at(t_s), m.radius) for m in self.world.movers]
        return min((math.hypot(mx - x, my - y) - mr for mx, my, mr in self._movers_at),
                   default=math.inf) - self.params.radius_m

    def _set_mover_contact(self, clearance_m: float) -> None:
        touching = clearance_m < self.params.contact_margin_m
        if touching and not self.in_contact_mover:
            self.collisions_mover += 1
        self.in_contact_mover = touching

    def step(self, dt_s: float) -> bool:
        """Advance dt; returns True when this step collided (the move was refused).

        `in_collision` (the bumper) stays True while an obstacle is within contact_margin_m; `collisions`
        counts contacts, not steps.
        """
        p = self.params
        self.v, v = _ramp(self.v, self.v_cmd, p.max_accel_m_s2, dt_s)
        self.omega, w = _ramp(self.omega, self.omega_cmd, p.max_alpha_rad_s2, dt_s)
        if abs(w) < 1e-9:
            nx = self.x + v * dt_s * math.cos(self.yaw)
            ny = self.y + v * dt_s * math.sin(self.yaw)
        else:
            r = v / w
            nx = self.x + r * (math.sin(self.yaw + w * dt_s) - math.sin(self.yaw))
            ny = self.y - r * (math.cos(self.yaw + w * dt_s) - math.cos(self.yaw))
        nyaw = math.atan2(math.sin(self.yaw + w * dt_s), math.cos(self.yaw + w * dt_s))
        self.t_s += dt_s
        self._place(nx, ny, nyaw)
        static_hit = self._overlaps()
        mover_hit = False
        if self.world.movers:
            old_clear = self._mover_clearance_m(self.x, self.y, self.t_s)
            new_clear = self._mover_clearance_m(nx, ny, self.t_s)
            mover_hit = new_clear < 0 and new_clear < old_clear
        if static_hit or mover_hit:
            self._place(self.x, self.y, self.yaw)
            self._set_contact(static_hit or self._overlaps(self.bumper))
            self._set_mover_contact(-1.0 if mover_hit else old_clear if self.world.movers else math.inf)
            self.v = 0.0
            self.omega = 0.0
            return True
        self._set_contact(self._overlaps(self.bumper))
        self._set_mover_contact(self._mover_clearance_m(nx, ny, self.t_s))
        half = p.wheelbase_m / 2
        self.left_travel_m += (v - w * half) * dt_s
        self.right_travel_m += (v + w * half) * dt_s
        self.x, self.y, self.yaw = nx, ny, nyaw
        return False
