"""`Simulation`: one world, one robot body and one lidar on a shared clock.

The training env, the device emulators and the demo all drive the robot through this class, so the lidar
sees exactly the motion the base was commanded to make. Every lidar sample is taken at its own time, at
the robot pose interpolated between physics steps.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from runtime.lidar.profiles import get_profile
from runtime.lidar.revolution import Revolution
from runtime.lidar.window import REARM_DEG, FovWindow, WindowCloser
from sim.body.robot import RobotBody, RobotParams
from sim.lidar.model import LidarModel, LidarOptions, LidarSamples
from sim.world.world import World

__all__ = ["Simulation"]


class Simulation:
    """World + robot + lidar, advanced together. Time in seconds from 0 (emulated time).

    lidar_mode: the lidar's scan mode (a mode name of the `lidar_model` profile; None: Standard).
    """

    def __init__(
        self,
        world: World,
        start_pose: Sequence[float] = (0.0, 0.0, 0.0),
        *,
        lidar_model: str = "A1M8",
        lidar_mode: str | None = None,
        lidar_mount_yaw_deg: float = 0.0,
        seed: int = 0,
        lidar_options: LidarOptions | dict | None = None,
        robot_params: RobotParams | None = None,
        physics_dt_s: float = 0.01,
    ):
        self.world = world
        self.physics_dt_s = float(physics_dt_s)
        self.robot = RobotBody(world, tuple(start_pose), robot_params)
        if isinstance(lidar_options, dict):
            lidar_options = LidarOptions(**lidar_options)
        self.lidar = LidarModel(
            world,
            get_profile(lidar_model),
            mount_yaw_deg=lidar_mount_yaw_deg,
            options=lidar_options or LidarOptions(),
            seed=seed,
            mode=lidar_mode,
        )
        self.t_s = 0.0
        self.lidar_motor_on = True
        # pose history of the current advance() call, for per-sample interpolation
        self._hist_t = [0.0]
        self._hist_pose = [self.pose]
        self._rev_buf: list[LidarSamples] = []
        self._rev_started = False
        self._closer: WindowCloser | None = None
        """The decision window's state once `next_window` is used (None: revolutions, `next_revolution`)."""
        self.window_overshoots = 0
        """Windows whose close fell inside an advance that went past it (the pose then later than the
        decision's); `next_window` steps to it sample by sample, so this stays 0."""
        self._enc_tail = np.empty(0)

    # -- state --------------------------------------------------------------------------------------
    @property
    def pose(self) -> tuple[float, float, float]:
        r = self.robot
        return r.x, r.y, r.yaw

    @property
    def velocity(self) -> tuple[float, float]:
        return self.robot.v, self.robot.omega

    @property
    def command(self) -> tuple[float, float]:
        return self.robot.v_cmd, self.robot.omega_cmd

    @property
    def wheel_travel_m(self) -> tuple[float, float]:
        return self.robot.left_travel_m, self.robot.right_travel_m

    @property
    def in_collision(self) -> bool:
        return self.robot.in_collision

    @property
    def collisions(self) -> int:
        """Contacts counted: `collisions_static` + `collisions_mover`."""
        return self.robot.collisions

    @property
    def collisions_static(self) -> int:
        """Contacts with the room, cylinders, boxes and walls."""
        return self.robot.collisions_static

    @property
    def collisions_mover(self) -> int:
        """Contacts with a mover, whichever of the two moved into the other."""
        return self.robot.collisions_mover

    @property
    def in_collision_mover(self) -> bool:
        return self.robot.in_contact_mover

    def set_command(self, v_m_s: float, omega_rad_s: float) -> None:
        self.robot.set_command(v_m_s, omega_rad_s)

    # -- time ---------------------------------------------------------------------------------------
    def advance(self, dt_s: float) -> LidarSamples:
        """Step physics by dt; return the lidar samples emitted in (t, t + dt] (none while the motor is off)."""
        t_end = self.t_s + dt_s
        hist_t = [self.t_s]
        hist = [self.pose]
        while self.t_s < t_end - 1e-12:
            h = min(self.physics_dt_s, t_end - self.t_s)
            self.robot.step(h)
            self.t_s += h
            hist_t.append(self.t_s)
            hist.append(self.pose)
        self.t_s = t_end
        if not self.lidar_motor_on:
            self.lidar.skip_until(t_end)
            return LidarSamples.empty()
        ht = np.asarray(hist_t)
        hp = np.asarray(hist)
        yaw_unwrapped = hp[:, 2] if np.ptp(hp[:, 2]) < math.pi else np.unwrap(hp[:, 2])

        def pose_fn(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            if ht.shape[0] == 1:
                return (np.full_like(t, hp[0, 0]), np.full_like(t, hp[0, 1]), np.full_like(t, hp[0, 2]))
            return np.interp(t, ht, hp[:, 0]), np.interp(t, ht, hp[:, 1]), np.interp(t, ht, yaw_unwrapped)

        return self.lidar.generate(t_end, pose_fn)

    def next_revolution(self) -> Revolution:
        """Advance until the current revolution is complete (the next start flag arrives) and return it.

        The first, partial revolution after construction is dropped, as the robot's reader does. The
        command in force keeps driving the robot while the revolution is measured.
        """
        while True:
            t_flag = self.lidar.time_of_next_scan_start_s()
            block = self.advance(max(t_flag - self.t_s, 0.0))
            flags = np.flatnonzero(block.new_scan)
            if flags.size == 0:
                self._rev_buf.append(block)
                continue
            k = int(flags[0])
            head = LidarSamples(*(getattr(block, f)[:k] for f in _FIELDS))
            tail = LidarSamples(*(getattr(block, f)[k:] for f in _FIELDS))
            self._rev_buf.append(head)
            rev = LidarSamples.concat(self._rev_buf)
            self._rev_buf = [tail]
            complete = self._rev_started
            self._rev_started = True
            if complete:
                return Revolution(
                    angle_deg=rev.angle_deg,
                    distance_mm=rev.distance_mm,
                    quality=rev.quality,
                    t_s=rev.t_s,
                    t_complete_s=float(block.t_s[k]),
                )

    def next_window(self, window: FovWindow) -> Revolution:
        """Advance until the decision window closes (runtime/lidar/window.py, the robot reader's rule) and
        return its samples: the last 360 degrees of encoder travel ending at the close, the field of view's
        part from the previous revolution included; t_complete_s is the closing sample's arrival (the
        decision's time, and the pose then is `pose`). A full window is `next_revolution`.

        The first, partial window is dropped, as for revolutions. The command in force keeps driving the
        robot meanwhile; the simulator stops exactly at the closing sample: it advances in blocks that end
        short of the close threshold, then one sample at a time. One Simulation takes revolutions or one
        window's closes, not both."""
        if window.full:
            return self.next_revolution()
        if self._closer is None:
            if self._rev_started:
                raise RuntimeError("next_window on a Simulation already measuring revolutions")
            self._closer = WindowCloser(window)
        elif self._closer.window != window:
            raise RuntimeError(f"next_window: this Simulation measures {self._closer.window}, not {window}")
        if not self.lidar_motor_on:
            raise RuntimeError("next_window: the lidar motor is off, no window can close")
        closer = self._closer
        while True:
            block = self._advance_noting(self._time_to_window_s(window))
            while len(block):
                k = closer.first_close(block.angle_deg, block.distance_mm, block.new_scan)
                if k < 0:
                    self._rev_buf.append(block)
                    break
                index = np.arange(len(block))
                head, tail = block.select(index < k), block.select(index >= k)
                self._rev_buf.append(head)
                rev = LidarSamples.concat(self._rev_buf)
                self._rev_buf = [tail]  # the closing sample begins the next window
                complete, self._rev_started = self._rev_started, True
                block = tail.select(np.arange(len(tail)) >= 1)
                if complete:
                    if len(block):  # past the close (never, stepping sample by sample): fed on, kept
                        self.window_overshoots += 1
                        if closer.first_close(block.angle_deg, block.distance_mm, block.new_scan) >= 0:
                            raise RuntimeError("next_window: an advance spanned a whole window")
                    return Revolution(angle_deg=rev.angle_deg, distance_mm=rev.distance_mm, quality=rev.quality,
                                      t_s=rev.t_s, t_complete_s=float(tail.t_s[0]))
                self._rev_buf = [tail.select(np.arange(len(tail)) < 1)]  # the first, partial window: dropped

    def advance_held(self, dt_s: float) -> None:
        """Advance by dt_s, its samples kept for the revolution or window being measured (the env's action
        latency: the decision's command takes effect dt_s after the decision). RuntimeError when that
        measurement would complete within dt_s (a latency of a revolution or more)."""
        block = self._advance_noting(dt_s) if self._closer is not None else self.advance(dt_s)
        if len(block):
            if self._closer is None and bool(block.new_scan.any()):
                raise RuntimeError("action latency must be shorter than one lidar revolution")
            if self._closer is not None and \
                    self._closer.first_close(block.angle_deg, block.distance_mm, block.new_scan) >= 0:
                raise RuntimeError("action latency must be shorter than one decision window (a revolution)")
        self._rev_buf.append(block)

    def _advance_noting(self, dt_s: float) -> LidarSamples:
        """`advance`, keeping the last two encoder angles (the step `_time_to_window_s` extrapolates)."""
        block = self.advance(dt_s)
        if block.encoder_deg is not None and len(block):
            self._enc_tail = np.concatenate([self._enc_tail, block.encoder_deg])[-2:]
        return block

    def _time_to_window_s(self, window: FovWindow) -> float:
        """How far to advance next: through the sample whose encoder angle first reaches the close threshold
        (it closes the window unless it is a near return whose swept angle lags), or, where the start flag
        comes first, through the flag and one sample more (the flag's revolution has its own scan rate, which
        the step between those two shows); at least one sample.

        In the simulator a swept angle leads its encoder angle by the 1/64-degree quantisation at most, so no
        earlier sample can close the window, and within a revolution the step is constant: a window takes two
        advances, plus one sample now and then."""
        period = self.lidar.sample_period_s
        t_next = self.lidar.next_sample_time_s
        one = max(t_next - self.t_s, 0.0)
        enc = self._enc_tail
        if enc.shape[0] < 2:
            return one
        step = float(np.mod(enc[-1] - enc[-2], 360.0))
        if not 0.0 < step < 30.0:
            return one
        to_go = float(np.mod(window.close_at_deg - enc[-1], 360.0))
        if self._closer is not None and self._closer.armed and to_go > 360.0 - REARM_DEG:
            return one  # the encoder just past the threshold, the window not closed yet (a lagging sample)
        t_close = t_next + max(math.ceil((to_go - 0.05) / step) - 1, 0) * period
        t_flag = self.lidar.time_of_next_scan_start_s()
        if t_flag < t_close - 1e-12:
            if t_close - t_flag >= 2.5 * period:
                return t_flag + period - self.t_s
            return max(t_flag - period - self.t_s, one)  # the close just past the flag: sample by sample
        return max(t_close - self.t_s, one)

    def distance_to(self, xy: Sequence[float]) -> float:
        x, y, _ = self.pose
        return math.hypot(xy[0] - x, xy[1] - y)


_FIELDS = ("t_s", "new_scan", "quality", "angle_deg", "distance_mm", "encoder_deg")
