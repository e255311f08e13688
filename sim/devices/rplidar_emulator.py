"""An RPLidar on a pty: the device the real `rplidar` driver talks to in HIL tests and the demo.

`RPLidarEmulator` owns a pseudo-terminal and a stable symlink to it (the path a client opens, like
/dev/rplidar; sim/devices/pty_link.py). It is driven by one loop (sim/devices/emulate.py) that advances a
`Simulation` and hands each block of lidar samples to `service(t_s, samples)`; the emulator answers
requests, streams normal-mode samples while a scan runs, paces its bytes as the baud rate allows (10 bits
per byte) and injects the faults it was given. All times are emulated seconds; the loop maps them to
wall-clock time (x `--speed`).

Behaviour (docs/rplidar.md, "Wire protocol"):
- GET_INFO, GET_HEALTH, GET_SAMPLERATE answer with a descriptor and a body; SCAN and FORCE_SCAN answer with
  the scan descriptor, then samples flow while the motor runs; STOP answers nothing; RESET answers nothing,
  then prints the firmware's text banner; SET_MOTOR_PWM 0 stops the motor (no samples), > 0 starts it
  (samples again after a spin-up). Any request ends a running scan, except SET_MOTOR_PWM: on an A2 that
  command is served by the accessory (USB adapter) board that drives the motor, not by the scanning core,
  and the driver relies on it (iter_measures() sends it even while a scan runs). EXPRESS_SCAN is not
  emulated (no reply).
- The motor: a real A1 runs its motor while DTR is low, an A2 by PWM. A pty has no DTR (the driver's
  setDTR raises ENOTTY there), so the emulated motor runs from power-on until a PWM of 0 arrives.
- Health: status 0 unless a health fault is active. `lidar-health-error` is a protection stop: scanning
  stops, SCAN is rejected (no reply), and the error stays latched after the window until a RESET.
- `lidar-blind`: a covered lens. Frames stay valid, but every sample is a zero (distance 0, quality 0) at its
  encoder angle (the reported angle less the triangulation offset, docs/rplidar.md), as a device with no
  return sends it.
"""

from __future__ import annotations

import errno
import os
import struct
from collections.abc import Iterable

import numpy as np
import rplidar

from runtime.lidar.integrity import encoder_angle_deg
from runtime.lidar.profiles import EXPRESS, LidarProfile
from sim.devices import rplidar_protocol as p
from sim.devices.faults import LIDAR_FAULTS, Fault, FaultSchedule, corrupt_and_drop
from sim.devices.pty_link import PtyDevice, PtyLink
from sim.lidar.model import LidarSamples

__all__ = ["RPLidarEmulator", "PtyRPLidar", "HEALTH_WARNING_CODE", "HEALTH_ERROR_CODE"]

HEALTH_WARNING_CODE = 0x4001
"""Error code reported with status Warning (the driver shows it byte-swapped: 0x0140 = 320)."""
HEALTH_ERROR_CODE = 0x8001
"""Error code reported with status Error (the driver shows it byte-swapped: 0x0180 = 384)."""
DEFAULT_PWM = 660
MOTOR_SPINUP_S = 0.5
"""After the motor (re)starts, samples flow once the rotation is stable."""
RESET_BOOT_S = 0.005
"""After RESET the firmware reboots: requests are ignored, then the banner is printed."""
GARBAGE_KEEP_RATIO = 115200 / 256000
"""A device at 256000 baud read at 115200: about this many received bytes per byte sent, all garbled."""
MAX_QUEUE_S = 1.0
"""Bytes queued beyond this many seconds of line time are lost (a real UART cannot back up further)."""


class RPLidarEmulator(PtyDevice):
    """One emulated RPLidar on a pty, serving one `Simulation`'s lidar.

    link_path: where the stable symlink to the current pty goes (default: a fresh temp dir). `path` is
    what a client should open: it survives a `lidar-hangup` (the symlink vanishes during the window and
    then points to a new pty). faults: `Fault`s of lidar kinds (others are ignored). seed: for the fault
    injection's random bytes (the samples' randomness is the Simulation's). profile: the device (default:
    the Simulation's lidar's). record: keep every sample queued for sending in `sent` (tests compare it
    with what the driver decodes).
    """

    def __init__(
        self,
        sim,
        *,
        link_path: str | os.PathLike | None = None,
        faults: Iterable[Fault] = (),
        seed: int = 0,
        profile: LidarProfile | None = None,
        record: bool = False,
    ):
        self.sim = sim
        self.profile: LidarProfile = profile or sim.lidar.profile
        self._faults = FaultSchedule(faults, LIDAR_FAULTS)
        self.faults = self._faults.faults
        self.rng = np.random.default_rng(seed)
        self._serial_number = bytes(np.random.default_rng([seed, 0x5EED]).integers(0, 256, 16, dtype=np.uint8))
        self.link = PtyLink(link_path, temp_prefix="lidarpilot-rplidar-", default_name="lidar")
        self._byte_s = 10.0 / self.profile.baudrate
        self._max_queue = int(MAX_QUEUE_S / self._byte_s)
        self.record = record
        self.sent: list[LidarSamples] = []
        # counters (for tests and the log)
        self.requests = 0
        self._overflow_bytes = 0
        self._t = 0.0
        self._power_on(0.0, spinning=True)
        self.link.open()

    # -- device state --------------------------------------------------------------------------------
    def _power_on(self, t_s: float, *, spinning: bool) -> None:
        self.scanning = False
        self._scan_start_t = t_s
        self.motor_pwm = DEFAULT_PWM
        self._motor_stable_t = t_s if spinning else t_s + MOTOR_SPINUP_S
        self.protection_stop = False
        self._out = bytearray()
        self._line_free_t = t_s
        self._parser = p.RequestParser()
        self._boot_until = t_s
        self._timed: list[tuple[float, bytes]] = []

    @property
    def motor_running(self) -> bool:
        return self.motor_pwm > 0

    @property
    def lost_bytes(self) -> int:
        """Bytes lost to a full pty or to queue overflow."""
        return self.link.lost_bytes + self._overflow_bytes

    def health(self) -> tuple[int, int]:
        """(status, error code) as the device would report them now."""
        if self.protection_stop or self._faults.active("lidar-health-error"):
            return p.HEALTH_ERROR, HEALTH_ERROR_CODE
        if self._faults.active("lidar-health-warning"):
            return p.HEALTH_WARNING, HEALTH_WARNING_CODE
        return p.HEALTH_GOOD, 0

    # -- the loop's entry point ----------------------------------------------------------------------
    def service(self, t_s: float, samples: LidarSamples | None = None) -> list[str]:
        """Run the device up to emulated time t_s: faults, requests, samples of (previous t, t_s], bytes.

        Returns the events of this step (strings for the --log). Also sets `sim.lidar_motor_on`, so the
        caller's next `sim.advance` produces samples only while the motor really spins.
        """
        events: list[str] = []
        self._update_faults(t_s, events)
        if not self.hung_up:
            self._read_requests(t_s, events)
            if self._timed:
                due = [b for (td, b) in self._timed if td <= t_s]
                if due:
                    self._timed = [(td, b) for (td, b) in self._timed if td > t_s]
                    for b in due:
                        self._queue(b, t_s)
            if samples is not None and len(samples) and self._streaming(t_s):
                self._queue_samples(samples)
            self._transmit(t_s)
        self.sim.lidar_motor_on = (
            not self.hung_up and self.motor_running and not self._faults.active("lidar-silence")
        )
        self._t = t_s
        return events

    def _streaming(self, t_s: float) -> bool:
        return (
            self.scanning
            and not self.protection_stop
            and self.motor_running
            and t_s >= self._motor_stable_t
        )

    # -- faults --------------------------------------------------------------------------------------
    def _update_faults(self, t_s: float, events: list[str]) -> None:
        for f, started in self._faults.update(t_s, events):
            if started:
                self._fault_started(f, t_s, events)
            else:
                self._fault_ended(f, t_s, events)

    def _fault_started(self, f: Fault, t_s: float, events: list[str]) -> None:
        if f.kind == "lidar-hangup":
            self.link.hang_up()
            self.scanning = False
            self._out.clear()
            events.append(f"lidar: hangup ({self.path} removed)")
        elif f.kind == "lidar-health-error":
            if not self.protection_stop:
                self.protection_stop = True
                if self.scanning:
                    self.scanning = False
                    self._out.clear()
                events.append("lidar: protection stop")
        elif f.kind == "lidar-stale-start" and not self.hung_up and not self.scanning:
            # Left scanning by an earlier session: samples flow with no descriptor.
            self.scanning = True
            self._scan_start_t = t_s
        elif f.kind == "lidar-silence" and self.motor_running:
            # A stalled motor must spin up again when the stall ends.
            self._motor_stable_t = max(self._motor_stable_t, f.end_s + MOTOR_SPINUP_S)

    def _fault_ended(self, f: Fault, t_s: float, events: list[str]) -> None:
        if f.kind == "lidar-hangup":
            self._power_on(t_s, spinning=False)
            self.link.open()
            events.append(f"lidar: reappeared at {self.path} -> {self.pts_path}")

    # -- requests ------------------------------------------------------------------------------------
    def _read_requests(self, t_s: float, events: list[str]) -> None:
        data = self.link.read()
        if not data:
            return
        if t_s < self._boot_until:
            return  # rebooting after RESET: deaf
        for req in self._parser.feed(data):
            self.requests += 1
            events.append(f"lidar: {req}")
            self._handle(req, t_s, events)
            if t_s < self._boot_until:
                break  # RESET: the rest of this input is lost

    def _handle(self, req: p.Request, t_s: float, events: list[str]) -> None:
        cmd = req.cmd
        if self.scanning and cmd != p.SET_MOTOR_PWM:  # any request to the core ends a running scan
            self.scanning = False
            self._out.clear()
        # The request arrived some time after the previous step: the reply may start from then.
        tq = min(self._t, t_s)
        if cmd == p.STOP:
            return
        if cmd == p.RESET:
            spinning = self.motor_running and t_s >= self._motor_stable_t
            self._power_on(t_s, spinning=spinning)
            self.protection_stop = bool(self._faults.active("lidar-health-error"))
            self._boot_until = t_s + RESET_BOOT_S
            pr = self.profile
            self._timed.append((self._boot_until, p.banner(pr.firmware, pr.hardware, pr.model_id)))
        elif cmd in (p.SCAN, p.FORCE_SCAN):
            if self.protection_stop:
                events.append("lidar: scan rejected (protection stop)")
                return
            self._queue(p.SCAN_DESCRIPTOR, tq)
            self.scanning = True
            self._scan_start_t = t_s
        elif cmd == p.GET_INFO:
            pr = self.profile
            self._queue(p.INFO_DESCRIPTOR + p.info_body(pr.model_id, pr.firmware, pr.hardware,
                                                        self._serial_number), tq)
        elif cmd == p.GET_HEALTH:
            self._queue(p.HEALTH_DESCRIPTOR + p.health_body(*self.health()), tq)
        elif cmd == p.GET_SAMPLERATE:
            sr = self.profile.sample_rate_hz
            express = self.profile.scan_mode(EXPRESS)
            ex = express.sample_rate_hz if express is not None else 2 * sr
            self._queue(p.SAMPLERATE_DESCRIPTOR + p.samplerate_body(round(1e6 / sr), round(1e6 / ex)), tq)
        elif cmd == p.SET_MOTOR_PWM:
            if len(req.payload) != 2:
                return
            pwm = min(struct.unpack("<H", req.payload)[0], p.MAX_PWM)
            if pwm > 0 and not self.motor_running:
                self._motor_stable_t = t_s + MOTOR_SPINUP_S
            self.motor_pwm = pwm
        elif cmd == p.EXPRESS_SCAN:
            events.append("lidar: EXPRESS_SCAN is not emulated (no reply)")
        # anything else: ignored, as the firmware does

    # -- output --------------------------------------------------------------------------------------
    def _queue(self, data: bytes, t_first_s: float) -> None:
        if not self._out:
            self._line_free_t = max(self._line_free_t, t_first_s)
        self._out += data
        over = len(self._out) - self._max_queue
        if over > 0:
            del self._out[:over]
            self._overflow_bytes += over

    def _queue_samples(self, s: LidarSamples) -> None:
        keep = s.t_s > self._scan_start_t
        if not keep.all():
            s = LidarSamples(s.t_s[keep], s.new_scan[keep], s.quality[keep], s.angle_deg[keep],
                             s.distance_mm[keep])
            if not len(s):
                return
        if self._faults.active("lidar-blind"):
            s = self._blinded(s)
        if self.record:
            self.sent.append(s)
        self._queue(p.encode_samples(s.new_scan, s.quality, s.angle_deg, s.distance_mm), float(s.t_s[0]))

    def _blinded(self, s: LidarSamples) -> LidarSamples:
        """No returns: each sample at its encoder angle (on the 1/64 deg grid), distance and quality 0."""
        pr = self.profile
        enc = encoder_angle_deg(s.angle_deg, s.distance_mm, beam_angle_deg=pr.beam_angle_deg,
                                beam_offset_mm=pr.beam_offset_m * 1000.0)
        angle = np.mod(np.rint(np.mod(enc, 360.0) * 64.0), 360 * 64) / 64.0
        zero = np.zeros(len(s))
        return LidarSamples(s.t_s, s.new_scan, zero.astype(np.int16), angle, zero)

    def _transmit(self, t_s: float) -> None:
        if not self._out:
            self._line_free_t = max(self._line_free_t, t_s)
            return
        n = int((t_s - self._line_free_t) / self._byte_s + 1e-9)
        if n <= 0:
            return
        n = min(n, len(self._out))
        data = bytes(self._out[:n])
        del self._out[:n]
        self._line_free_t += n * self._byte_s
        data = self._apply_byte_faults(data)
        if not data:
            return
        self.link.write(data)

    def _apply_byte_faults(self, data: bytes) -> bytes:
        if not self._faults.any_active:
            return data
        if self._faults.active("lidar-silence"):
            return b""
        if self._faults.active("lidar-garbage"):
            n = int(self.rng.binomial(len(data), GARBAGE_KEEP_RATIO))
            return bytes(self.rng.integers(0, 256, n, dtype=np.uint8))
        return corrupt_and_drop(data, self.rng, self._faults.active("lidar-corrupt"), self._faults.active("lidar-drop"))


class PtyRPLidar(rplidar.RPLidar):
    """The stock rplidar 0.9.5 driver, except that setting DTR on a pty (ENOTTY/EINVAL, docs/rplidar.md,
    hazard 12) is tolerated, as the runtime must. Every byte on the wire is still the driver's own. For tests,
    benchmarks and demos against this emulator; the robot's reader is runtime/lidar/reader.py."""

    def start_motor(self) -> None:
        try:
            super().start_motor()
        except OSError as e:
            if e.errno not in (errno.ENOTTY, errno.EINVAL):
                raise
            self._set_pwm(self._motor_speed)  # what the driver would have sent after DTR
            self.motor_running = True

    def stop_motor(self) -> None:
        try:
            super().stop_motor()  # PWM 0 goes out before the DTR change fails
        except OSError as e:
            if e.errno not in (errno.ENOTTY, errno.EINVAL):
                raise
            self.motor_running = False
