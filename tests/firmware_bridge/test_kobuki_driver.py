"""KobukiDriver: odometry, the lock-step protocol over a raw pty, and the driver against the emulator.

The emulator tests run the Simulation + KobukiEmulator loop on a thread a few times faster than real time,
as sim/devices/emulate.py does; the driver talks to it over a real pty through pyserial.
"""

from __future__ import annotations

import contextlib
import math
import os
import pty
import select
import threading
import time
import tty

import numpy as np
import pytest

from firmware_bridge import BaseSpecError, open_base
from firmware_bridge.kobuki.codec import (
    COMMAND_TYPES,
    BaseControl,
    BasicSensorData,
    FirmwareVersion,
    FrameParser,
    Inertia,
    RequestExtra,
    encode_frame,
)
from firmware_bridge.kobuki.diff_drive import TICKS_PER_M, velocity_to_base_control
from firmware_bridge.kobuki.driver import KobukiDriver
from firmware_bridge.odometry import WheelOdometry, u16_delta, wrap_angle
from sim.body.simulation import Simulation
from sim.devices.faults import parse_fault
from sim.devices.kobuki_emulator import KobukiEmulator
from sim.world.world import World
from tests.waits import wait_until

EMPTY = World(10.0, 10.0, name="empty")


# -- odometry (no I/O) ---------------------------------------------------------------------------------


def test_u16_delta_is_the_int16_difference():
    assert u16_delta(5, 65530) == 11
    assert u16_delta(65530, 5) == -11
    assert u16_delta(100, 100) == 0
    assert u16_delta(32767, 0) == 32767
    assert u16_delta(32768, 0) == -32768


def test_odometry_crosses_the_u16_wrap_many_times():
    rng = np.random.default_rng(3)
    odo = WheelOdometry(wheelbase_m=0.23, ticks_per_m=TICKS_PER_M, heading_source="odometry")
    ticks = 65000.0
    odo.update(int(ticks) & 0xFFFF, int(ticks) & 0xFFFF)
    wraps = 0
    for _ in range(600):  # forward 100 m in uneven steps of up to 2.8 m (< 32768 ticks)
        step = rng.uniform(0.0, 2 * 100.0 / 600) * TICKS_PER_M
        before = int(ticks) & 0xFFFF
        ticks += step
        after = int(ticks) & 0xFFFF
        wraps += after < before
        odo.update(after, after)
    x, y, yaw = odo.pose
    true_x = (int(ticks) - 65000) / TICKS_PER_M
    assert wraps >= 15
    assert x == pytest.approx(true_x, abs=1e-9) and y == 0.0 and yaw == 0.0
    # and back again, crossing the wrap downwards
    for _ in range(300):
        ticks -= rng.uniform(0.0, 2 * true_x / 300) * TICKS_PER_M
        odo.update(int(ticks) & 0xFFFF, int(ticks) & 0xFFFF)
    assert odo.pose[0] == pytest.approx((int(ticks) - 65000) / TICKS_PER_M, abs=1e-9)


def test_odometry_arc_and_gyro_heading():
    b = 0.23
    for source in ("odometry", "gyro"):
        odo = WheelOdometry(wheelbase_m=b, ticks_per_m=TICKS_PER_M, heading_source=source)
        # a quarter circle of radius 1 m to the left, in 200 steps; gyro says the same heading
        r, n = 1.0, 200
        left = right = 0.0
        odo.update(0, 0, 0.3)
        for k in range(1, n + 1):
            th = (math.pi / 2) * k / n
            left, right = (r - b / 2) * th, (r + b / 2) * th
            odo.update(round(left * TICKS_PER_M) & 0xFFFF, round(right * TICKS_PER_M) & 0xFFFF,
                       wrap_angle(0.3 + th))
        x, y, yaw = odo.pose
        assert x == pytest.approx(1.0, abs=2e-3) and y == pytest.approx(1.0, abs=2e-3)
        assert yaw == pytest.approx(math.pi / 2, abs=2e-3)


def test_odometry_gyro_overrides_encoder_heading_and_rebaseline_prevents_jumps():
    odo = WheelOdometry(wheelbase_m=0.23, ticks_per_m=TICKS_PER_M, heading_source="gyro")
    odo.update(100, 100, 1.0)
    odo.update(100 + 1000, 100 + 3000, 1.0)  # encoders say "turning", the gyro says "straight"
    assert odo.pose[2] == 0.0
    before = odo.pose
    odo.rebaseline()  # e.g. the base was power-cycled while unplugged: counters and gyro restart
    odo.update(0, 0, -2.0)
    assert odo.pose == before
    odo.update(1172, 1172, -2.0)
    assert odo.pose[0] == pytest.approx(before[0] + 1172 / TICKS_PER_M)
    with pytest.raises(ValueError, match="heading_source"):
        WheelOdometry(wheelbase_m=0.23, ticks_per_m=TICKS_PER_M, heading_source="compass")


def test_odometry_refuses_an_implausible_step():
    odo = WheelOdometry(wheelbase_m=0.23, ticks_per_m=TICKS_PER_M)
    odo.update(0, 0, 0.0)
    odo.update(117, 117, 0.0, max_step_m=0.02, max_step_rad=0.1)  # 1 cm: fine
    odo.update(20117, 117, 0.0, max_step_m=0.02, max_step_rad=0.1)  # 1.7 m in one frame: refused
    odo.update(20234, 234, 0.0, max_step_m=0.02, max_step_rad=0.1)  # re-baselines here
    odo.update(20351, 351, 2.0, max_step_m=0.02, max_step_rad=0.1)  # the gyro leaps 2 rad: refused
    assert odo.rejected_steps == 2
    assert odo.pose == pytest.approx((117 / TICKS_PER_M, 0.0, 0.0))


# -- the lock-step protocol against a hand-driven pty --------------------------------------------------


class RawBase:
    """The test is the base: feedback frames written by hand on a pty's master side."""

    def __init__(self):
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.parser = FrameParser(COMMAND_TYPES)
        self.ticks = 0
        self.t_ms = 0

    def feedback(self, *extra, dticks: int = 0) -> None:
        self.t_ms += 20
        self.ticks = (self.ticks + dticks) & 0xFFFF
        frame = encode_frame(BasicSensorData(timestamp_ms=self.t_ms & 0xFFFF, left_encoder_ticks=self.ticks,
                                             right_encoder_ticks=self.ticks, battery_dv=152), Inertia(0, 0),
                             *extra)
        os.write(self.master, frame)

    def read_frames(self, n: int, timeout_s: float = 5.0) -> list[tuple]:
        """Read until n host frames arrived (or the guard timeout)."""
        got: list[tuple] = []
        end = time.monotonic() + timeout_s
        while len(got) < n and time.monotonic() < end:
            r, _, _ = select.select([self.master], [], [], 0.02)
            if r:
                got += [f.sub_payloads for f in self.parser.feed(os.read(self.master, 4096))]
        return got

    def quiet_for(self, s: float) -> bytes:
        """Whatever the host writes within s seconds."""
        out = b""
        end = time.monotonic() + s
        while time.monotonic() < end:
            r, _, _ = select.select([self.master], [], [], 0.01)
            if r:
                out += os.read(self.master, 4096)
        return out

    def close(self):
        os.close(self.master)
        os.close(self.slave)


@pytest.fixture
def raw():
    base = RawBase()
    yield base
    base.close()


@pytest.mark.timeout(30)
def test_lockstep_answers_each_frame_and_nothing_before_the_first(raw):
    d = KobukiDriver(raw.path, command_timeout_s=None)
    d.start()
    try:
        assert wait_until(lambda: d.connected)
        assert d.send_velocity(0.3, 0.0) is None  # stored, but no feedback yet: nothing written
        assert raw.quiet_for(0.15) == b""
        raw.feedback()
        assert raw.read_frames(2) == [(BaseControl(300, 0),), (RequestExtra(0x0B),)]
        assert wait_until(lambda: d.state().alive)
        s = d.state()
        assert s.battery_v == pytest.approx(15.2) and s.firmware is None
        # one BaseControl per feedback frame; RequestExtra retried every 10th frame until answered
        for _ in range(11):
            raw.feedback()
            time.sleep(0.002)
        got = raw.read_frames(12)
        assert [f for f in got if f != (BaseControl(300, 0),)] == [(RequestExtra(0x0B),)]
        assert len(got) == 12
        raw.feedback(FirmwareVersion(0, 2, 1))
        assert raw.read_frames(1) == [(BaseControl(300, 0),)]
        assert wait_until(lambda: d.state().firmware == "1.2.0")
        for _ in range(10):
            raw.feedback()
            time.sleep(0.002)
        assert raw.read_frames(10) == [(BaseControl(300, 0),)] * 10
        # send_velocity and stop write at once, between frames
        t0 = time.monotonic()
        t = d.send_velocity(0.1, 0.0)
        assert t is not None and t >= t0
        assert raw.read_frames(1) == [(BaseControl(100, 0),)]
        assert d.stop() is not None
        assert raw.read_frames(1) == [(BaseControl(0, 0),)]
        # no frames: contact is lost and the driver does not write on its own
        assert wait_until(lambda: not d.state().alive)
        assert raw.quiet_for(0.1) == b""
    finally:
        d.close()


@pytest.mark.timeout(30)
def test_incompatible_firmware_commands_zero_only(raw):
    d = KobukiDriver(raw.path, command_timeout_s=None)
    d.start()
    try:
        assert wait_until(lambda: d.connected)
        raw.feedback(FirmwareVersion(0, 0, 2))
        raw.read_frames(1)
        d.send_velocity(0.3, 0.0)
        raw.feedback()
        got = raw.read_frames(2)
        assert (BaseControl(300, 0),) not in got and (BaseControl(0, 0),) in got
        assert "incompatible firmware 2.0.0" in d.state().detail["error"]
    finally:
        d.close()


@pytest.mark.timeout(30)
def test_frame_that_fools_the_checksum_does_not_teleport_the_pose(raw):
    d = KobukiDriver(raw.path, command_timeout_s=None)
    d.start()
    try:
        assert wait_until(lambda: d.connected)
        for dticks in (0, 100, 100, 25000, 100, 100):  # 25000 ticks (2.1 m) within 20 ms: corrupt
            raw.feedback(dticks=dticks)
            raw.read_frames(1)
        assert wait_until(lambda: d.state().detail["frames"] == 6)
        assert d.state().detail["rejected_odometry_steps"] == 1
        # 100 + 100 before, the bogus step dropped, the next one re-baselines, then 100
        assert d.pose()[0] == pytest.approx(300 / TICKS_PER_M)
    finally:
        d.close()


@pytest.mark.timeout(30)
def test_concurrent_callers_never_interleave_bytes(raw):
    d = KobukiDriver(raw.path, command_timeout_s=None)
    d.start()
    try:
        assert wait_until(lambda: d.connected)
        raw.feedback(FirmwareVersion(0, 2, 1))
        raw.read_frames(2)
        errors = []

        def hammer(k: int) -> None:
            try:
                for i in range(150):
                    d.send_velocity(0.001 * i * k, 0.01 * k)
                    d.pose()
                    d.state()
            except Exception as e:  # noqa: BLE001 - reported below
                errors.append(e)

        threads = [threading.Thread(target=hammer, args=(k,)) for k in (1, 2, 3)]
        for th in threads:
            th.start()
        while any(th.is_alive() for th in threads):
            raw.feedback()
            time.sleep(0.002)
        for th in threads:
            th.join()
        raw.quiet_for(0.05)
        got = raw.read_frames(1, timeout_s=0.2)
        assert not errors
        assert raw.parser.stats.bad_checksums == 0 and raw.parser.stats.bytes_dropped == 0
        assert raw.parser.stats.frames >= 450 and not got or all(len(f) == 1 for f in got)
    finally:
        d.close()


def test_device_strings_and_factory(tmp_path):
    with pytest.raises(ValueError, match="device"):
        KobukiDriver("")
    with pytest.raises(ValueError, match="heading_source"):
        KobukiDriver("/dev/null", heading_source="magnetometer")
    with pytest.raises(ValueError, match="max_v_m_s"):
        KobukiDriver("/dev/null", max_v_m_s=-1)
    with pytest.raises(ValueError, match="bogus"):
        KobukiDriver("bogus://x")
    with pytest.raises(ValueError, match="bogus"):
        open_base("kobuki:bogus://x", start=False)  # the daemon's config check
    with pytest.raises(BaseSpecError, match="unknown base protocol 'roomba'"):
        open_base("roomba:/dev/ttyUSB0")
    with pytest.raises(BaseSpecError, match="PROTOCOL:DEVICE"):
        open_base("/dev/kobuki")
    with pytest.raises(BaseSpecError, match="no device"):
        open_base("kobuki:")
    # a base that is not plugged in yet is not an error: the driver keeps trying
    d = open_base(f"kobuki:{tmp_path / 'absent'}", reconnect_s=0.05)
    try:
        assert isinstance(d, KobukiDriver)
        time.sleep(0.1)
        s = d.state()
        assert not s.alive and "cannot open" in s.detail["error"]
        assert d.send_velocity(0.2, 0.0) is None and d.stop() is None
    finally:
        d.close()


# -- the driver against the emulator -------------------------------------------------------------------


class Rig:
    """Simulation + KobukiEmulator on a loop thread (speed x real time), and a KobukiDriver on its pty."""

    def __init__(self, tmp_path, *, start=(0.0, 0.0, 0.0), speed=4.0, faults=(), emu_kw=None, **driver_kw):
        self.sim = Simulation(EMPTY, start, seed=0)
        self.sim.lidar_motor_on = False
        self.link = str(tmp_path / "kobuki")
        self.emu = KobukiEmulator(self.sim, link_path=self.link, faults=faults, seed=1, **(emu_kw or {}))
        self.lock = threading.Lock()
        self.speed = speed
        self.events: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        driver_kw.setdefault("reconnect_s", 0.1)
        self.driver = KobukiDriver(self.link, **driver_kw)
        self.driver.start()

    def _loop(self) -> None:
        dt = 0.004
        t0 = time.monotonic()
        while not self._stop.is_set():
            with self.lock:
                self.sim.advance(dt)
                self.events += self.emu.service(self.sim.t_s)
                t = self.sim.t_s
            lag = t0 + t / self.speed - time.monotonic()
            if lag > 0:
                time.sleep(lag)

    def swap_emulator(self, **emu_kw) -> None:
        """A different base (or the same one power-cycled) appears at the same path."""
        with self.lock:
            self.emu.close()
            self.emu = KobukiEmulator(self.sim, link_path=self.link, seed=2, **emu_kw)

    def true_pose(self):
        with self.lock:
            return self.sim.pose

    def t_s(self) -> float:
        with self.lock:
            return self.sim.t_s

    def close(self) -> None:
        self.driver.close()
        self._stop.set()
        self._thread.join(timeout=5)
        self.emu.close()


@contextlib.contextmanager
def rig(tmp_path, **kw):
    r = Rig(tmp_path, **kw)
    try:
        assert wait_until(lambda: r.driver.state().alive), "driver never saw a frame"
        yield r
    finally:
        r.close()


def odom_to_world(start, pose):
    x0, y0, th0 = start
    x, y, th = pose
    c, s = math.cos(th0), math.sin(th0)
    return x0 + c * x - s * y, y0 + s * x + c * y, wrap_angle(th0 + th)


def drive_square(d: KobukiDriver, side_m: float = 1.0, v: float = 0.5, w: float = 1.5) -> None:
    """Four sides and four left turns, closed-loop on the driver's own odometry (as a runtime would)."""
    for k in range(4):
        x0, y0, _ = d.pose()
        heading = wrap_angle(k * math.pi / 2)
        while True:
            x, y, yaw = d.pose()
            rem = side_m - math.hypot(x - x0, y - y0)
            if rem <= 0.002:
                break
            d.send_velocity(min(v, max(0.03, 1.5 * rem)), 2.0 * wrap_angle(heading - yaw))
            time.sleep(0.004)
        target = wrap_angle(heading + math.pi / 2)
        while True:
            err = wrap_angle(target - d.pose()[2])
            if abs(err) < 0.003:
                break
            d.send_velocity(0.0, math.copysign(min(w, max(0.08, 3.0 * abs(err))), err))
            time.sleep(0.004)
    d.stop()


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("heading_source", "emu_kw"),
    [("gyro", {"wheel_slip": 0.005, "gyro_drift_rad_s": 0.001}), ("odometry", {})],
)
def test_square_path_tracked_within_2_percent(tmp_path, heading_source, emu_kw):
    start = (-0.5, -0.5, 0.4)
    with rig(tmp_path, start=start, speed=5.0, heading_source=heading_source, emu_kw=emu_kw) as r:
        d = r.driver
        travel0 = sum(r.sim.wheel_travel_m) / 2
        drive_square(d)
        time.sleep(0.15)  # let the robot settle and the last frames arrive
        odom = d.pose()
        truth = r.true_pose()
        path_m = d.state().detail["odometry_distance_m"]
        true_travel = sum(r.sim.wheel_travel_m) / 2 - travel0
        est = odom_to_world(start, odom)
        err_m = math.hypot(est[0] - truth[0], est[1] - truth[1])
        assert 3.95 <= true_travel <= 4.2, "the square was not driven"
        assert err_m <= 0.02 * path_m, f"odometry off by {err_m:.3f} m over {path_m:.2f} m"
        assert abs(wrap_angle(est[2] - truth[2])) <= 0.05
        # the odometry closed the square, so the real robot is back near its start too
        assert math.hypot(truth[0] - start[0], truth[1] - start[1]) <= 0.08
        assert d.state().detail["link_losses"] == 0


@pytest.mark.timeout(60)
def test_encoder_wraparound_crossed_back_and_forth(tmp_path):
    # both counters start next to the wrap; spinning in place drives one wheel down through 0 and the
    # other up through 65535, eight times in all; the heading comes from the encoders alone
    kw = {"encoder_start_ticks": (3, 65533)}
    with rig(tmp_path, speed=4.0, heading_source="odometry", emu_kw=kw) as r:
        d = r.driver
        yaw_start = r.true_pose()[2]
        seen = set()
        for sign in (1, -1, 1, -1, 1):
            target = wrap_angle(d.pose()[2] + sign * 1.2)
            while abs(err := wrap_angle(target - d.pose()[2])) > 0.01:
                d.send_velocity(0.0, math.copysign(min(2.5, max(0.1, 3 * abs(err))), err))
                seen.add(r.emu.encoders[0] < 0x8000)
                time.sleep(0.004)
        d.stop()
        time.sleep(0.1)
        assert seen == {True, False}  # the left counter was on both sides of the wrap
        true_yaw = wrap_angle(r.true_pose()[2] - yaw_start)
        x, y, yaw = d.pose()
        assert abs(wrap_angle(yaw - true_yaw)) <= 0.01
        assert math.hypot(x, y) <= 0.005  # spinning in place: no translation invented by the wrap
        assert abs(wrap_angle(yaw - 1.2)) <= 0.03


@pytest.mark.timeout(60)
def test_unplug_and_replug_recovered_without_stale_command_or_jump(tmp_path):
    faults = [parse_fault("base-hangup@1.0+1.0")]
    with rig(tmp_path, speed=3.0, faults=faults, command_timeout_s=None) as r:
        d = r.driver
        while d.connected:  # driving when the cable goes
            d.send_velocity(0.3, 0.0)
            time.sleep(0.005)
        pose_at_loss, true_at_loss = d.pose(), r.true_pose()
        assert wait_until(lambda: d.state().alive)  # replugged at the same path, reconnected by itself
        s = d.state()
        assert s.detail["connects"] == 2 and s.detail["link_losses"] == 1
        assert any("reappeared" in e for e in r.events)
        n = d.state().detail["frames"]
        assert wait_until(lambda: d.state().detail["frames"] >= n + 5)
        # the 0.3 m/s from before the unplug is not resumed: the base is sent zero
        assert r.emu.last_command == (0.0, 0.0) and d.command == BaseControl(0, 0)
        pose_after, true_after = d.pose(), r.true_pose()
        # the base coasted on (its watchdog stops it 0.3 s after the last command) while the host was away:
        # the odometry bridges the gap from the counters, so it moved with the truth, not stayed put.
        # Compared at rest (the start is the odometry's origin), not as deltas from the moment of loss: there
        # the last frame and the truth are up to a frame period apart while the base is moving.
        coasted_m = math.hypot(true_after[0] - true_at_loss[0], true_after[1] - true_at_loss[1])
        assert coasted_m > 0.05
        assert math.hypot(pose_after[0] - pose_at_loss[0], pose_after[1] - pose_at_loss[1]) > 0.05
        off_m = math.hypot(pose_after[0] - true_after[0], pose_after[1] - true_after[1])
        assert off_m <= 0.01 and d.state().detail["gaps_bridged"] >= 1
        # and it drives again, with the odometry following the truth from where it was
        x0 = r.true_pose()[0]
        while r.true_pose()[0] - x0 < 0.2:
            d.send_velocity(0.3, 0.0)
            time.sleep(0.005)
        d.stop()
        time.sleep(0.1)
        assert abs((d.pose()[0] - pose_after[0]) - (r.true_pose()[0] - x0)) <= 0.01


@pytest.mark.timeout(60)
def test_replug_of_a_power_cycled_base_does_not_jump_the_pose(tmp_path):
    with rig(tmp_path, speed=3.0) as r:
        d = r.driver
        x0 = r.true_pose()[0]
        while r.true_pose()[0] - x0 < 0.3:
            d.send_velocity(0.3, 0.0)
            time.sleep(0.005)
        d.stop()
        time.sleep(0.2)
        before = d.pose()
        # the counters and the gyro restart from other values: without a re-baseline the pose would jump
        r.swap_emulator(encoder_start_ticks=(40000, 7))
        assert wait_until(lambda: d.state().detail["connects"] == 2 and d.state().alive)
        n = d.state().detail["frames"]
        assert wait_until(lambda: d.state().detail["frames"] >= n + 5)
        after = d.pose()
        assert math.hypot(after[0] - before[0], after[1] - before[1]) <= 0.005
        assert abs(wrap_angle(after[2] - before[2])) <= 0.005


@pytest.mark.timeout(60)
def test_silence_loses_contact_then_comes_back_commanding_zero(tmp_path):
    faults = [parse_fault("base-silence@1.0+1.5")]
    with rig(tmp_path, speed=3.0, faults=faults, command_timeout_s=None) as r:
        d = r.driver
        d.send_velocity(0.2, 0.0)
        assert wait_until(lambda: not d.state().alive)
        t_lost = r.t_s()
        assert 1.0 <= t_lost <= 2.5
        assert d.command == BaseControl(0, 0)  # reset at the loss, not resumed afterwards
        assert wait_until(lambda: d.state().alive)
        assert r.t_s() >= 2.5 and d.state().detail["contact_losses"] == 1
        n = d.state().detail["frames"]
        assert wait_until(lambda: d.state().detail["frames"] >= n + 3)
        assert r.emu.last_command == (0.0, 0.0)
        assert any("watchdog stop" in e for e in r.events)  # the base stopped itself in the silence
        d.send_velocity(0.2, 0.0)
        assert wait_until(lambda: r.emu.last_command == pytest.approx((0.2, 0.0)))
        assert d.command == velocity_to_base_control(0.2, 0.0)


@pytest.mark.timeout(60)
def test_corrupt_and_dropped_bytes_are_survived(tmp_path):
    faults = [parse_fault("base-corrupt:0.002"), parse_fault("base-drop:0.002")]
    with rig(tmp_path, speed=4.0, faults=faults) as r:
        d = r.driver
        x0 = r.true_pose()[0]
        while r.true_pose()[0] - x0 < 0.5:
            d.send_velocity(0.4, 0.0)
            time.sleep(0.005)
        d.stop()
        time.sleep(0.1)
        stats = d.state().detail["parser"]
        assert stats["bad_checksums"] + stats["malformed_frames"] > 0 and stats["bytes_dropped"] > 0
        assert stats["frames"] > 50
        # frames lost to faults cost nothing: deltas just span two frames
        assert abs(d.pose()[0] - (r.true_pose()[0] - x0)) <= 0.02
