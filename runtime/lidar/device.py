"""The device conversation: STOP, GET_INFO, GET_HEALTH, GET_LIDAR_CONF, RESET, the motor, SCAN and
EXPRESS_SCAN, over a guarded port.

The requests and replies are written and parsed here, from the wire facts in runtime/lidar/protocol.py
(docs/rplidar.md, "Wire protocol" and "Scan modes"), every exchange bounded by a deadline. The `rplidar`
0.9.5 driver is not used for it: what it does wrong is listed in docs/rplidar.md, "Driver hazards", and this
module is what is done instead (hazards 1, 2, 3, 5, 10 and 11; see runtime/lidar/__init__.py for the whole
list).

A start (`Device.start`) finds out what it talks to once per connection (runtime/lidar/setup.py: the profile
from the model byte, the device's own modes from GET_LIDAR_CONF where it answers them, the mode to run) and
keeps it: a stream restart on the same port does not ask again, a reconnect (a fresh `Device`) does. A mode
the device refuses to start, or a list of modes that is nonsense, falls back to legacy SCAN. `probe` asks
GET_INFO alone, with a short deadline, to find the baud rate. The conversation reports what it finds
(faults, device info, health, a protection stop, the setup, a fallback, a warning) through `DeviceEvents`;
it owns no reader state.
"""

from __future__ import annotations

import dataclasses
import logging
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

import rplidar

from runtime.config import LidarSettings
from runtime.lidar import protocol as p
from runtime.lidar.port import GuardedSerial, LidarTimeout, open_port
from runtime.lidar.profiles import (
    GENERIC,
    MOTOR_DTR,
    MOTOR_NONE,
    MOTOR_PWM,
    MOTOR_RPM,
    STANDARD,
    LidarProfile,
    profile_for_model_id,
)
from runtime.lidar.setup import (
    ConfNonsense,
    LidarSetup,
    answers_conf,
    choose_mode,
    identify,
    legacy_choice,
    modes_without_conf,
    parse_mode_count,
    parse_scan_mode,
    parse_typical,
)

__all__ = [
    "Device", "DeviceError", "DeviceEvents", "StartFailed", "ModeRejected", "NoAnswer", "NoReply", "UnexpectedReply",
    "open_answering",
    "decode_health_code", "HEALTH_STATUSES",
    "POLL_S", "QUIET_LISTEN_S", "RESET_GRACE_S", "RESET_POLL_S", "RESET_POLL_TIMEOUT_S", "DEFAULT_MOTOR_PWM",
    "PROBE_TIMEOUT_S", "MAX_CONF_ANSWER_LEN",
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
"""The motor duty the stock driver starts an A2/A3 with (an A1 runs on DTR and ignores it); the profiles'
`desired_pwm` is the same figure."""
PROBE_TIMEOUT_S = 0.3
"""GET_INFO's deadline while the baud rate is being found: at a wrong rate nothing sensible comes back."""
MAX_CONF_ANSWER_LEN = 4 + 64
"""A GET_LIDAR_CONF body longer than this (the echoed type plus a mode name) is nonsense."""
INFO_LEN = 20
HEALTH_LEN = 3
DESCRIPTOR_LEN = 7
HEALTH_STATUSES = {p.HEALTH_GOOD: "Good", p.HEALTH_WARNING: "Warning", p.HEALTH_ERROR: "Error"}


class DeviceError(rplidar.RPLidarException):
    """A reply that is missing, malformed or not the one asked for."""


class UnexpectedReply(DeviceError):
    """A well-framed descriptor (A5 5A) that is not the one asked for: its length, send mode or type differ."""


class NoReply(LidarTimeout):
    """Not one byte of a reply within the deadline (a partial reply is a plain LidarTimeout: the line)."""


class ModeRejected(DeviceError):
    """EXPRESS_SCAN was not answered with the mode's descriptor (none came, or another one): the device will
    not run that mode, and the start falls back to legacy SCAN."""


class NoAnswer(Exception):
    """The port opened, but the device answered GET_INFO at none of the baud rates tried."""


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
    setup: Callable[[LidarSetup], None] = _ignore
    """A scan started, in this setup (after any fallback)."""
    fallback: Callable[[str], None] = _ignore
    """Why the start falls back to legacy SCAN (a mode refused, a mode list that is nonsense, no decoder)."""
    warning: Callable[[str], None] = _ignore
    """Something the owner should say (once): an unknown model byte, a device that is not lidar.model."""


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

    interrupted(seconds): sleep up to `seconds`, True if the owner is closing (ends a RESET wait early).
    baudrate: the rate the port was opened at (default: settings.baudrate)."""

    def __init__(self, port: GuardedSerial, settings: LidarSettings, *, events: DeviceEvents | None = None,
                 interrupted: Callable[[float], bool] | None = None, baudrate: int | None = None):
        self.serial = port
        self.settings = settings
        self.events = events or DeviceEvents()
        self._interrupted = interrupted or (lambda s: time.sleep(s) or False)
        self.baudrate = baudrate or settings.baudrate
        self.scan_type: int | None = None
        """The data type of the running scan's descriptor (selects the frame decoder); None when idle."""
        self.setup: LidarSetup | None = None
        """What this connection found and runs (kept for the stream's restarts); None before the first start."""
        self.profile: LidarProfile | None = None
        """The model GET_INFO named (a probe or a start), for stopping its motor; None: not known."""

    @classmethod
    def open(cls, settings: LidarSettings, *, baudrate: int | None = None, **kw) -> Device:
        """Open settings.device at `baudrate` (default settings.baudrate). Raises OSError /
        serial.SerialException / ValueError if it is not there."""
        rate = baudrate or settings.baudrate
        if not rate:
            raise ValueError("Device.open: no baud rate (lidar.baudrate is 0: find it with probe())")
        return cls(open_port(settings.device, rate, settings.command_timeout_s), settings, baudrate=rate, **kw)

    # -- exchanges ---------------------------------------------------------------------------------
    def _send(self, cmd: int, payload: bytes | None = None) -> None:
        self.serial.write(_request(cmd, payload))

    def _exchange(self, cmd: int, *, length: int | tuple[int, int], dtype: int, single: bool, timeout_s: float,
                  payload: bytes | None = None) -> bytes:
        """Send `cmd`, check the reply's descriptor, return its body (single) or nothing (a stream follows).
        length: the body's length, or (fewest, most) bytes for a reply of variable length."""
        what = p.COMMAND_NAMES[cmd]
        lo, hi = (length, length) if isinstance(length, int) else length
        with self.serial.deadline(timeout_s, what):
            if self.serial.inWaiting():  # hazard 2: an answer now would be the end of an earlier one
                raise DeviceError(f"{what}: bytes in the input buffer before the request")
            self._send(cmd, payload)
            d = self._read_upto(DESCRIPTOR_LEN)
            if not d:
                raise NoReply(f"no reply to {what} within the deadline")
            if len(d) < DESCRIPTOR_LEN:
                raise LidarTimeout(f"{len(d)} of the {DESCRIPTOR_LEN} bytes of {what}'s descriptor within the deadline")
            if d[0] != p.SYNC or d[1] != p.SYNC2:
                raise DeviceError(f"{what}: incorrect descriptor starting bytes {d[:2].hex()}")
            size = int.from_bytes(d[2:6], "little")
            got_len, mode, got_type = size & 0x3FFFFFFF, size >> 30, d[6]
            want_mode = p.MODE_SINGLE if single else p.MODE_MULTIPLE
            if not lo <= got_len <= hi or mode != want_mode or got_type != dtype:
                wanted = f"{lo}" if lo == hi else f"{lo}-{hi}"
                raise UnexpectedReply(f"{what}: descriptor {d.hex()} (wanted length {wanted}, mode {want_mode}, "
                                      f"type 0x{dtype:02X})")
            return self.serial.read_exactly(got_len) if single else b""

    def get_info(self, timeout_s: float | None = None) -> dict:
        raw = self._exchange(p.GET_INFO, length=INFO_LEN, dtype=p.TYPE_INFO, single=True,
                             timeout_s=self.settings.command_timeout_s if timeout_s is None else timeout_s)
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

    def get_lidar_conf(self, conf_type: int, mode_id: int | None = None) -> bytes:
        """One GET_LIDAR_CONF entry: the answer's body after the echoed u32 type (checked). Raises DeviceError
        (a malformed or foreign answer) and LidarTimeout."""
        payload = struct.pack("<I", conf_type) + (b"" if mode_id is None else struct.pack("<H", mode_id))
        body = self._exchange(p.GET_LIDAR_CONF, length=(4, MAX_CONF_ANSWER_LEN), dtype=p.TYPE_GET_LIDAR_CONF,
                              single=True, timeout_s=self.settings.command_timeout_s, payload=payload)
        echoed = int.from_bytes(body[:4], "little")
        if echoed != conf_type:
            name = p.CONF_NAMES.get(conf_type, f"0x{conf_type:X}")
            raise UnexpectedReply(f"GET_LIDAR_CONF {name}: the answer is for entry 0x{echoed:X}")
        return body[4:]

    def read_modes(self) -> tuple[tuple, int]:
        """The device's scan modes in its order, and the id of its typical one, as Slamtec's SDK asks them:
        SCAN_MODE_COUNT, then per mode US_PER_SAMPLE, MAX_DISTANCE, ANS_TYPE and NAME, then TYPICAL. Raises
        ConfNonsense for what the device means and makes no sense: no reply at all, a well-framed reply that is
        not the one asked for (length, type, the entry echoed) or values no device has. What the line garbles
        (a reply cut short, bad descriptor start bytes) passes as DeviceError / LidarTimeout: the start is
        retried, not given up on. I/O errors pass."""
        conf = self.get_lidar_conf
        try:
            n = parse_mode_count(conf(p.CONF_SCAN_MODE_COUNT))
            modes = tuple(
                parse_scan_mode(i, conf(p.CONF_SCAN_MODE_US_PER_SAMPLE, i), conf(p.CONF_SCAN_MODE_MAX_DISTANCE, i),
                                conf(p.CONF_SCAN_MODE_ANS_TYPE, i), conf(p.CONF_SCAN_MODE_NAME, i))
                for i in range(n))
            if len({m.name for m in modes}) != n:
                raise ConfNonsense(f"mode names repeat: {', '.join(m.name for m in modes)}")
            return modes, parse_typical(conf(p.CONF_SCAN_MODE_TYPICAL), n)
        except (NoReply, UnexpectedReply) as e:
            raise ConfNonsense(str(e)) from None

    def set_motor_pwm(self, pwm: int) -> None:
        self._send(p.SET_MOTOR_PWM, struct.pack("<H", pwm))

    def set_motor_rpm(self, rpm: int) -> None:
        self._send(p.HQ_MOTOR_SPEED_CTRL, struct.pack("<H", rpm))

    def start_motor(self, profile: LidarProfile | None = None) -> None:
        """Run the motor as the profile's model is run (default: an A1/A2, by DTR and PWM both)."""
        motor = MOTOR_DTR if profile is None else profile.motor
        if motor == MOTOR_RPM:
            self.set_motor_rpm(profile.desired_rpm)
        elif motor in (MOTOR_DTR, MOTOR_PWM):
            self.serial.setDTR(False)  # A1: DTR low runs the motor
            self.set_motor_pwm(DEFAULT_MOTOR_PWM if profile is None else profile.desired_pwm)  # A2/A3
        # MOTOR_NONE: the device runs its motor itself

    def stop_motor(self, profile: LidarProfile | None = None) -> None:
        """Stop the motor as the profile's model is stopped (None, a device not identified: PWM 0 and DTR high,
        as for an A1/A2)."""
        motor = None if profile is None else profile.motor
        if motor == MOTOR_RPM:
            self.set_motor_rpm(0)
            return
        if motor != MOTOR_NONE:
            self.set_motor_pwm(0)
            time.sleep(0.001)
        self.serial.setDTR(True)

    def stop(self) -> None:
        """STOP, let the line settle, flush what arrived."""
        self._send(p.STOP)
        time.sleep(STOP_SETTLE_S)
        self.scan_type = None
        self.serial.port.reset_input_buffer()

    def _quiet(self) -> None:
        """STOP, then flush until the line is quiet (StartFailed if it does not go quiet)."""
        raw = self.serial.port
        self.stop()
        for _ in range(10):  # bytes still in flight after the flush
            time.sleep(0.01)
            if not raw.in_waiting:
                return
            raw.reset_input_buffer()
        raise StartFailed("the line does not go quiet after STOP")

    def start_scan(self, setup: LidarSetup | None = None) -> None:
        """The scan of `setup`'s mode (None: legacy SCAN) and its descriptor; the samples follow. SCAN for a
        mode of legacy samples, EXPRESS_SCAN with the mode's working_mode otherwise (as Slamtec's SDK);
        ModeRejected where the device does not answer that with the mode's descriptor."""
        if setup is None or setup.legacy:
            self._exchange(p.SCAN, length=p.SAMPLE_LEN, dtype=p.TYPE_SCAN, single=False,
                           timeout_s=self.settings.command_timeout_s)
            self.scan_type = p.TYPE_SCAN
            return
        dtype = setup.answer_type
        payload = struct.pack("<BHH", setup.working_mode, 0, 0)
        with self.serial.deadline(self.settings.command_timeout_s, "EXPRESS_SCAN"):
            if self.serial.inWaiting():
                raise DeviceError("EXPRESS_SCAN: bytes in the input buffer before the request")
            self._send(p.EXPRESS_SCAN, payload)
            d = self._read_upto(DESCRIPTOR_LEN)
        if not d:
            raise ModeRejected(f"no answer to EXPRESS_SCAN working_mode {setup.working_mode}")
        if len(d) < DESCRIPTOR_LEN or d[:2] != bytes((p.SYNC, p.SYNC2)):
            raise DeviceError(f"EXPRESS_SCAN: {d.hex()} is no descriptor")
        size = int.from_bytes(d[2:6], "little")
        want = p.FRAME_BYTES[dtype]
        if d[6] != dtype or size >> 30 != p.MODE_MULTIPLE or size & 0x3FFFFFFF != want:
            raise ModeRejected(f"EXPRESS_SCAN answered descriptor {d.hex()} (wanted length {want}, multiple, "
                               f"type 0x{dtype:02X})")
        self.scan_type = dtype

    def _read_upto(self, n: int) -> bytes:
        """Up to n bytes within the current deadline (fewer when it passes)."""
        data = self.serial.port.read(n)
        while len(data) < n:
            try:
                self.serial.inWaiting()
            except LidarTimeout:
                break
            data += self.serial.port.read(n - len(data))
        return data

    # -- the start sequence ------------------------------------------------------------------------
    def probe(self, timeout_s: float = PROBE_TIMEOUT_S) -> tuple[dict, int]:
        """Is the device there at this port's baud rate? Listen, STOP, flush, GET_INFO with a short deadline.
        Returns (the GET_INFO reply, bytes that arrived unasked first); raises StartFailed / DeviceError /
        LidarTimeout where nothing sensible answers (I/O errors pass)."""
        raw = self.serial.port
        raw.timeout = min(timeout_s, self.settings.command_timeout_s)
        time.sleep(QUIET_LISTEN_S)
        unasked = raw.in_waiting
        self._quiet()
        info = self.get_info(timeout_s)
        self.profile = profile_for_model_id(info["model"])
        return info, unasked

    def start(self, *, listen_first: bool, stopped: bool = False) -> LidarSetup:
        """STOP, flush, info, health (RESET on error), the setup (asked once per connection), motor, scan.
        Returns the setup running. Raises StartFailed, and setup.ModeNotListed (lidar.mode is not one of the
        device's modes); I/O errors pass.

        listen_first: on a freshly opened port, first listen briefly: bytes that arrive unasked are a
        stream left running by an earlier process (hazard 2), reported as a fault. stopped: `probe` has just
        done the listening, STOP and flush (and GET_INFO answered): they are not repeated."""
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
            if not stopped:
                self._quiet()
            info = self.get_info()
            self.profile = profile_for_model_id(info["model"])
            self.events.info(info)
            self._check_health()
            setup = self._setup_for(info)
            self.start_motor(setup.profile)
            setup = self._start_scan(setup)
        except rplidar.RPLidarException as e:  # DeviceError, LidarTimeout
            raise StartFailed(f"{type(e).__name__}: {e}") from None
        raw.timeout = POLL_S
        self.setup = setup
        self.profile = setup.profile
        self.events.setup(setup)
        return setup

    def _setup_for(self, info: dict) -> LidarSetup:
        """The setup of the device that sent `info`: this connection's, if it is the same unit; else found
        out now (runtime/lidar/setup.py)."""
        known = self.setup
        if known is not None and known.serial == info["serialnumber"] and known.model_id == info["model"]:
            return known
        s = self.settings
        profile, identified, warning = identify(info, s)
        if warning:
            self.events.warning(warning)
        reported: tuple = ()
        if not identified:
            choice = choose_mode(GENERIC, s.mode, GENERIC.scan_modes, STANDARD, conf=False)
        elif answers_conf(info["model"], info["firmware"]):
            try:
                reported, typical = self.read_modes()
            except ConfNonsense as e:
                self.stop()  # what is left of a garbled answer
                why = str(e) if str(e).startswith("GET_LIDAR_CONF") else f"GET_LIDAR_CONF: {e}"
                choice = legacy_choice(profile, (), why)
                if s.mode == choice.mode.name:
                    choice = dataclasses.replace(choice, fallback="")
            else:
                choice = choose_mode(profile, s.mode, reported, reported[typical].name, conf=True)
        else:
            modes, typical_name = modes_without_conf(profile)
            choice = choose_mode(profile, s.mode, modes, typical_name, conf=False)
        setup = LidarSetup(profile=profile, mode=choice.mode, baudrate=self.baudrate, model_id=info["model"],
                           firmware=tuple(info["firmware"]), hardware=info["hardware"],
                           serial=info["serialnumber"], identified=identified, modes_reported=reported,
                           fallback=choice.fallback, mode_id=choice.mode_id, working_mode=choice.working_mode)
        if setup.fallback:
            self.events.fallback(setup.fallback)
        return setup

    def _start_scan(self, setup: LidarSetup) -> LidarSetup:
        """Start the setup's scan; a mode the device refuses twice falls back to legacy SCAN (the setup
        returned). Twice: one garbled answer descriptor (a flipped bit on the line) is not a refusal, and a
        fallback lasts as long as the connection."""
        try:
            self.start_scan(setup)
            return setup
        except ModeRejected as e:
            log.warning("lidar: the %s mode's start was answered %s: asking once more", setup.mode.name, e)
            self.stop()
        try:
            self.start_scan(setup)
            return setup
        except ModeRejected as e:
            choice = legacy_choice(setup.profile, setup.modes_reported, f"the {setup.mode.name} mode was refused: {e}")
            setup = dataclasses.replace(setup, mode=choice.mode, mode_id=choice.mode_id, working_mode=0,
                                        fallback=choice.fallback)
            self.events.fallback(setup.fallback)
            self.stop()
            self.start_scan(setup)
            return setup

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
        """On exit: STOP, motor off as the model's motor is stopped (a device not identified: PWM 0, DTR
        high), keep DTR on close (hazard 11), close. True if the motor was stopped."""
        stopped = False
        try:
            self.serial.port.timeout = self.settings.command_timeout_s
            with self.serial.deadline(self.settings.command_timeout_s, "STOP"):
                self._send(p.STOP)
                time.sleep(0.002)
                self.scan_type = None
                self.stop_motor(self.profile if self.setup is None else self.setup.profile)
            self.serial.keep_lines_on_close()
            stopped = True
            log.info("lidar: scan and motor stopped")
        except (OSError, rplidar.RPLidarException) as e:  # serial.SerialException is an OSError
            log.warning("lidar: could not stop the motor on exit: %s", e)
        self.close()
        return stopped

    def close(self) -> None:
        self.serial.close()


def open_answering(settings: LidarSettings, rates: list[int], *, closing: Callable[[], bool] = lambda: False,
                   probe_timeout_s: float = PROBE_TIMEOUT_S, **kw) -> tuple[Device, dict, int]:
    """Open the port at each rate in turn until the device answers GET_INFO (`Device.probe`); returns (that
    Device, its GET_INFO reply, bytes that arrived unasked before STOP). The ports that got no answer are
    closed keeping DTR as it is (hazard 11). Raises OSError / SerialException / ValueError (no port) and
    NoAnswer (kw: Device's)."""
    tried = []
    for rate in rates:
        if closing():
            break
        dev = Device.open(settings, baudrate=rate, **kw)
        try:
            info, unasked = dev.probe(probe_timeout_s)
        except (StartFailed, rplidar.RPLidarException) as e:
            tried.append(f"{rate}: {e}")
            dev.serial.keep_lines_on_close()
            dev.close()
            continue
        return dev, info, unasked
    raise NoAnswer(f"no answer to GET_INFO at any baud rate tried ({'; '.join(tried) or 'closing'})")
