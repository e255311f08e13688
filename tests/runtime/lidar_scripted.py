"""A scripted RPLidar on a real pty: the device end speaks the real protocol bytes (sim/devices/rplidar_protocol.py,
the answers of sim/devices/rplidar_conf.py), with any GET_LIDAR_CONF answer or EXPRESS_SCAN reply replaced by
what a test needs: the nonsense and refusals the emulator does not produce. SCAN streams the simulated A1M8's
legacy samples of the paper room, paced at the profile's sample rate.
"""

from __future__ import annotations

import contextlib
import os
import pty
import struct
import threading
import time
import tty
from collections.abc import Callable

from runtime.lidar import protocol as p
from runtime.lidar.profiles import LidarProfile, get_profile
from sim.body.simulation import Simulation
from sim.devices import rplidar_protocol as rp
from sim.devices.rplidar_conf import conf_payload
from sim.world.world import load_world

__all__ = ["ScriptedLidar", "NO_ANSWER", "Raw"]

NO_ANSWER = object()
"""An override that leaves the request unanswered."""


class Raw(bytes):
    """An override written to the line as it is (no descriptor added): what a garbled line delivers."""


class ScriptedLidar:
    """One device on a pty, served by a thread until `close()`.

    conf: overrides of GET_LIDAR_CONF answers, {(conf type, mode id or None): the whole answer body (the
    echoed type included) | Raw(bytes) | NO_ANSWER | None (the profile's) | a callable (type, mode id) -> one
    of those}; the rest is the profile's.
    express: {working_mode: the 7 reply bytes | NO_ANSWER | None (the mode's own) | a list of those, answered in
    turn (the last one from then on)}; default: the mode's descriptor, and no frames.
    """

    def __init__(self, profile: LidarProfile | str = "A1M8", *, conf: dict | None = None,
                 express: dict | None = None, model_id: int | None = None, seed: int = 3):
        self.profile = get_profile(profile) if isinstance(profile, str) else profile
        self.model_id = self.profile.model_id if model_id is None else model_id
        self.conf = dict(conf or {})
        self.express = dict(express or {})
        self.requests: list[str] = []
        self._sim = Simulation(load_world("paper"), (0.3, -0.2, 0.4), seed=seed)
        self._master, self._slave = pty.openpty()
        tty.setraw(self._slave)
        self.path = os.ttyname(self._slave)
        self._scanning = False
        self._closing = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._serve, name="scripted-lidar", daemon=True)
        self._thread.start()

    def count(self, prefix: str) -> int:
        return sum(1 for r in self.requests if r.startswith(prefix))

    def close(self) -> None:
        self._closing.set()
        self._thread.join(5)
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> ScriptedLidar:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the device ----------------------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        with self._lock:
            os.write(self._master, data)

    def _serve(self) -> None:
        parser = rp.RequestParser()
        period = 0.01
        per_tick = self.profile.sample_rate_hz * period
        carry = 0.0
        os.set_blocking(self._master, False)
        while not self._closing.is_set():
            try:
                data = os.read(self._master, 4096)
            except BlockingIOError:
                data = b""
            except OSError:
                return
            for req in parser.feed(data):
                self._handle(req)
            if self._scanning:
                carry += per_tick
                n, carry = int(carry), carry - int(carry)
                s = self._sim.advance(n / self.profile.sample_rate_hz)
                if len(s):
                    self._write(rp.encode_samples(s.new_scan, s.quality, s.angle_deg, s.distance_mm))
            time.sleep(period)

    def _handle(self, req) -> None:
        cmd = req.cmd
        self.requests.append(str(req))
        if cmd not in (p.SET_MOTOR_PWM, p.HQ_MOTOR_SPEED_CTRL):
            self._scanning = False
        pr = self.profile
        if cmd == p.GET_INFO:
            self._write(rp.INFO_DESCRIPTOR + rp.info_body(self.model_id, pr.firmware, pr.hardware, bytes(range(16))))
        elif cmd == p.GET_HEALTH:
            self._write(rp.HEALTH_DESCRIPTOR + rp.health_body(p.HEALTH_GOOD, 0))
        elif cmd == p.GET_LIDAR_CONF:
            self._answer_conf(req.conf_type, None if len(req.payload) < 6 else req.mode_id)
        elif cmd in (p.SCAN, p.FORCE_SCAN):
            self._write(rp.SCAN_DESCRIPTOR)
            self._scanning = True
        elif cmd == p.EXPRESS_SCAN:
            mode = req.payload[0]
            reply = self.express.get(mode)
            if isinstance(reply, list):  # successive answers, the last one kept
                reply = reply.pop(0) if len(reply) > 1 else reply[0]
            if reply is NO_ANSWER:
                return
            if reply is None:
                reply = rp.scan_descriptor(pr.scan_modes[mode].answer_type)
            self._write(reply)

    def _answer_conf(self, conf_type: int, mode_id: int | None) -> None:
        over = self.conf.get((conf_type, mode_id))
        if isinstance(over, Callable):
            over = over(conf_type, mode_id)
        if over is NO_ANSWER:
            return
        if isinstance(over, Raw):
            self._write(bytes(over))
            return
        body = over if over is not None else struct.pack("<I", conf_type) + conf_payload(self.profile, conf_type,
                                                                                          mode_id)
        self._write(rp.descriptor(len(body), rp.MODE_SINGLE, p.TYPE_GET_LIDAR_CONF) + body)
