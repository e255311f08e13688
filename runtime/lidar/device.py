"""The device conversation: STOP, GET_INFO, GET_HEALTH, RESET, SET_MOTOR_PWM and SCAN, over a guarded port.

The requests and replies are written and parsed here, from the wire facts in runtime/lidar/protocol.py
(docs/rplidar.md, "Wire protocol"), every exchange bounded by a deadline. The `rplidar` 0.9.5 driver is not
used for it: what it does wrong is listed in docs/rplidar.md, "Driver hazards", and this module is what is
done instead (hazards 1, 2, 3, 5, 10 and 11; see runtime/lidar/__init__.py for the whole list). The
conversation reports what it finds (faults, device info, health, a protection stop) through `DeviceEvents`;
it owns no reader state.
"""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

import rplidar

from runtime.config import LidarSettings
from runtime.lidar import protocol as p
from runtime.lidar.port import GuardedSerial, open_port

__all__ = [
    "Device", "DeviceError", "DeviceEvents", "StartFailed", "decode_health_code", "HEALTH_STATUSES",
    "POLL_S", "QUIET_LISTEN_S", "RESET_GRACE_S", "RESET_POLL_S", "RESET_POLL_TIMEOUT_S", "DEFAULT_MOTOR_PWM",
]

log = logging.getLogger("lidarpilot.lidar")

POLL_S = 0.05
"""Longest blocking read while streaming: how soon a close request or a silence is noticed."""
QUIET_LISTEN_S = 0.02
"""At start-up, listen this long before STOP: bytes arriving unasked mean a stale stream."""
STOP_SETTLE_S = 0.1
"""After STOP, wait this long before flushing (the stock driver's stop() does the same)."""
RESET_GRACE_S = 2.0  # longest wait for the core to answer after RESET (the stock reset() sleeps this long)
RESET_POLL_S = 0.05
RESET_POLL_TIMEOUT_S = 0.2
DEFAULT_MOTOR_PWM = 660
"""The motor duty the stock driver starts an A2/A3 with (an A1 runs on DTR and ignores it)."""
INFO_LEN = 20
HEALTH_LEN = 3
DESCRIPTOR_LEN = 7
HEALTH_STATUSES = {p.HEALTH_GOOD: "Good", p.HEALTH_WARNING: "Warning", p.HEALTH_ERROR: "Error"}


class DeviceError(rplidar.RPLidarException):
    """A reply that is missing, malformed or not the one asked for."""


class StartFailed(Exception):
    """The device did not come up (a value to retry on, never passed to the reader's caller).

    answering: the device is there and talking (a protection stop that a RESET has not cleared yet): retry
    at the initial back-off, without escalating to a reconnect, so that it is back as soon as it clears."""

    def __init__(self, detail: str, *, answering: bool = False):
        super().__init__(detail)
        self.answering = answering


def decode_health_code(driver_code: int) -> int:
    """The real error code from what the stock `RPLidar.get_health()` returns (it decodes the u16
    byte-swapped, hazard 3). `Device.get_health` decodes it right and needs no such step."""
    c = int(driver_code) & 0xFFFF
    return ((c & 0xFF) << 8) | (c >> 8)


def _ignore(*_args) -> None:
    return None


@dataclass(frozen=True)
class DeviceEvents:
    """What the conversation tells its owner while it runs (called from the reader thread)."""

    fault: Callable[[str, str], None] = _ignore
    """(kind, detail): lidar_stale_stream, lidar_health_warning, lidar_health_error."""
    info: Callable[[dict], None] = _ignore
    """The GET_INFO reply: model, firmware (major, minor), hardware, serialnumber."""
    health: Callable[[str, int], None] = _ignore
    """Every GET_HEALTH reply: (status, real error code)."""
    protection_stop: Callable[[str], None] = _ignore
    """Health is Error: a RESET follows (the detail names the code)."""


def _request(cmd: int, payload: bytes | None = None) -> bytes:
    if payload is None:
        return bytes((p.SYNC, cmd))
    req = bytes((p.SYNC, cmd, len(payload))) + payload
    checksum = 0
    for b in req:
        checksum ^= b
    return req + bytes((checksum,))


class Device:
    """One open port to one RPLidar and the conversation over it. A reconnect makes a new one (hazard 5).

    interrupted(seconds): sleep up to `seconds`, True if the owner is closing (ends a RESET wait early)."""

    def __init__(self, port: GuardedSerial, settings: LidarSettings, *, events: DeviceEvents | None = None,
                 interrupted: Callable[[float], bool] | None = None):
        self.serial = port
        self.settings = settings
        self.events = events or DeviceEvents()
        self._interrupted = interrupted or (lambda s: time.sleep(s) or False)
        self.scan_type: int | None = None
        """The data type of the running scan's descriptor (selects the frame decoder); None when idle."""

    @classmethod
    def open(cls, settings: LidarSettings, **kw) -> Device:
        """Open settings.device. Raises OSError / serial.SerialException / ValueError if it is not there."""
        return cls(open_port(settings.device, settings.baudrate, settings.command_timeout_s), settings, **kw)

    # -- exchanges ---------------------------------------------------------------------------------
    def _send(self, cmd: int, payload: bytes | None = None) -> None:
        self.serial.write(_request(cmd, payload))

    def _exchange(self, cmd: int, *, length: int, dtype: int, single: bool, timeout_s: float) -> bytes:
        """Send `cmd`, check the reply's descriptor, return its body (single) or nothing (a stream follows)."""
        what = p.COMMAND_NAMES[cmd]
        with self.serial.deadline(timeout_s, what):
            if self.serial.inWaiting():  # hazard 2: an answer now would be the end of an earlier one
                raise DeviceError(f"{what}: bytes in the input buffer before the request")
            self._send(cmd)
            d = self.serial.read_exactly(DESCRIPTOR_LEN)
            if d[0] != p.SYNC or d[1] != p.SYNC2:
                raise DeviceError(f"{what}: incorrect descriptor starting bytes {d[:2].hex()}")
            size = int.from_bytes(d[2:6], "little")
            got_len, mode, got_type = size & 0x3FFFFFFF, size >> 30, d[6]
            want_mode = p.MODE_SINGLE if single else p.MODE_MULTIPLE
            if got_len != length or mode != want_mode or got_type != dtype:
                raise DeviceError(f"{what}: descriptor {d.hex()} (wanted length {length}, mode {want_mode}, "
                                  f"type 0x{dtype:02X})")
            return self.serial.read_exactly(length) if single else b""

    def get_info(self) -> dict:
        raw = self._exchange(p.GET_INFO, length=INFO_LEN, dtype=p.TYPE_INFO, single=True,
                             timeout_s=self.settings.command_timeout_s)
        return {"model": raw[0], "firmware": (raw[2], raw[1]), "hardware": raw[3],
                "serialnumber": raw[4:].hex().upper()}

    def get_health(self, timeout_s: float | None = None) -> tuple[str, int]:
        """(status, error code), the code decoded as the u16 little-endian it is (hazard 3)."""
        raw = self._exchange(p.GET_HEALTH, length=HEALTH_LEN, dtype=p.TYPE_HEALTH, single=True,
                             timeout_s=self.settings.command_timeout_s if timeout_s is None else timeout_s)
        status = HEALTH_STATUSES.get(raw[0])
        if status is None:
            raise DeviceError(f"GET_HEALTH: unknown status {raw[0]}")
        return status, int.from_bytes(raw[1:3], "little")

    def set_motor_pwm(self, pwm: int) -> None:
        self._send(p.SET_MOTOR_PWM, struct.pack("<H", pwm))

    def start_motor(self) -> None:
        self.serial.setDTR(False)  # A1: DTR low runs the motor
        self.set_motor_pwm(DEFAULT_MOTOR_PWM)  # A2/A3

    def stop_motor(self) -> None:
        self.set_motor_pwm(0)
        time.sleep(0.001)
        self.serial.setDTR(True)

    def stop(self) -> None:
        """STOP, let the line settle, flush what arrived."""
        self._send(p.STOP)
        time.sleep(STOP_SETTLE_S)
        self.scan_type = None
        self.serial.port.reset_input_buffer()

    def start_scan(self) -> None:
        """SCAN (normal mode, hazard 10) and its descriptor; the samples follow."""
        self._exchange(p.SCAN, length=p.SAMPLE_LEN, dtype=p.TYPE_SCAN, single=False,
                       timeout_s=self.settings.command_timeout_s)
        self.scan_type = p.TYPE_SCAN

    # -- the start sequence ------------------------------------------------------------------------
    def start(self, *, listen_first: bool) -> None:
        """STOP, flush, info, health (RESET on error), motor, SCAN. Raises StartFailed; I/O errors pass.

        listen_first: on a freshly opened port, first listen briefly: bytes that arrive unasked are a
        stream left running by an earlier process (hazard 2), reported as a fault."""
        s = self.settings
        raw = self.serial.port
        raw.timeout = s.command_timeout_s
        try:
            if listen_first:
                time.sleep(QUIET_LISTEN_S)
                waiting = raw.in_waiting
                if waiting:
                    self.events.fault("lidar_stale_stream", f"{waiting} bytes arrived unasked at start-up")
                    log.warning("lidar: stale stream at start-up (%d bytes unasked): STOP and flush", waiting)
            self.stop()
            for _ in range(10):  # bytes still in flight after the flush
                time.sleep(0.01)
                if not raw.in_waiting:
                    break
                raw.reset_input_buffer()
            else:
                raise StartFailed("the line does not go quiet after STOP")
            self.events.info(self.get_info())
            self._check_health()
            self.start_motor()
            self.start_scan()
        except rplidar.RPLidarException as e:  # DeviceError, LidarTimeout
            raise StartFailed(f"{type(e).__name__}: {e}") from None
        raw.timeout = POLL_S

    def _check_health(self) -> None:
        status, code = self.get_health()
        self.events.health(status, code)
        if status == "Warning":
            self.events.fault("lidar_health_warning", f"code 0x{code:04X}")
            log.warning("lidar health: Warning, error code 0x%04X (%d): going on", code, code)
        elif status == "Error":
            self.events.fault("lidar_health_error", f"code 0x{code:04X}")
            self.events.protection_stop(f"health Error, code 0x{code:04X}")
            log.error("lidar health: Error (protection stop), error code 0x%04X (%d): RESET", code, code)
            status, code = self.reset()
            self.events.health(status, code)
            if status == "Error":
                raise StartFailed(f"health still Error after RESET, code 0x{code:04X}", answering=True)
            log.info("lidar health after RESET: %s (0x%04X)", status, code)

    def reset(self) -> tuple[str, int]:
        """RESET, then poll GET_HEALTH until the rebooted core answers; returns the health reply.

        The stock driver's reset() sleeps a fixed 2 s; the protocol asks for >= 2 ms, and the core answers
        once it has booted and printed its banner. Polling every RESET_POLL_S (flushing the banner each
        time) gets the device back as soon as it is, which keeps recovery from a protection stop within 3 s."""
        raw = self.serial.port
        self._send(p.RESET)
        deadline = time.monotonic() + RESET_GRACE_S
        last: Exception | None = None
        raw.timeout = RESET_POLL_TIMEOUT_S  # a booting core is silent: short reads, then ask again
        try:
            while True:
                if self._interrupted(RESET_POLL_S):
                    raise StartFailed("closing during RESET")
                raw.reset_input_buffer()  # the boot banner, or what is left of it
                try:
                    return self.get_health(RESET_POLL_TIMEOUT_S)
                except rplidar.RPLidarException as e:
                    last = e  # still booting (no answer) or the banner cut into the descriptor
                if time.monotonic() > deadline:
                    raise StartFailed(f"no answer within {RESET_GRACE_S:g} s of RESET ({last})")
        finally:
            raw.timeout = self.settings.command_timeout_s

    # -- streaming and teardown --------------------------------------------------------------------
    def read_available(self) -> bytes:
        """Everything waiting, or what arrives within POLL_S (b"" on a silence). I/O errors pass."""
        port = self.serial.port
        n = port.in_waiting
        data = port.read(n) if n else port.read(1)
        if data and not n:
            more = port.in_waiting
            if more:
                data += port.read(more)
        return data

    def shutdown(self) -> bool:
        """On exit: STOP, motor off (PWM 0, DTR high), keep DTR on close (hazard 11), close. True if the motor
        was stopped."""
        stopped = False
        try:
            self.serial.port.timeout = self.settings.command_timeout_s
            with self.serial.deadline(self.settings.command_timeout_s, "STOP"):
                self._send(p.STOP)
                time.sleep(0.002)
                self.scan_type = None
                self.stop_motor()
            self.serial.keep_lines_on_close()
            stopped = True
            log.info("lidar: scan and motor stopped")
        except (OSError, rplidar.RPLidarException) as e:  # serial.SerialException is an OSError
            log.warning("lidar: could not stop the motor on exit: %s", e)
        self.close()
        return stopped

    def close(self) -> None:
        self.serial.close()
