"""The RPLidar reader: one thread over `rplidar` 0.9.5 (normal scan mode) that survives the driver's hazards.

The driver does the device conversation (STOP, GET_INFO, GET_HEALTH, RESET, SET_MOTOR_PWM, SCAN and its
descriptor); this module bounds it and does the sample stream itself. Every hazard in
../shared/reference/rplidar.md, and what is done about it here:

 1. No read timeout (`_read_response` spins on `inWaiting()` forever): the driver's port is wrapped in
    `GuardedSerial`, whose `inWaiting()` raises `LidarTimeout` once a per-exchange deadline passes; the
    sample stream is read with pyserial's own timeout, never through the driver's loop.
 2. Stale stream at start-up: STOP, flush, listen until the line is quiet, then GET_INFO and GET_HEALTH;
    a string where a result belongs (the driver's "Data in buffer" answer) is a failed start, retried.
 3. Health code byte-swapped by the driver: `decode_health_code` swaps it back (0x8001, not 384).
 4. No resync after a lost byte: every frame is checked (S xor !S, check bit, angle < 360 deg); the first
    bad frame ends the stream (STOP, restart). Misaligned frames that pass both check bits are caught at
    the revolution: sample count, angle steps and total angular travel must be plausible.
 5. Reconnect: after an I/O error the port is closed and a *fresh* `RPLidar` object is made (back-off).
 6. Unplug surfaces as OSError / SerialException: both mean "reconnect", never a crash.
 7. Revolutions with <= 5 valid samples: assembled here from every sample, so empty ones are delivered.
 8. The first revolution after every (re)start is partial: everything before the first start flag is dropped;
    a revolution is complete when the next start flag arrives.
 9. `max_buf_meas`: not used (no `iter_measures`); a backlog is read in one block and only its newest
    complete revolution is published.
10. Express mode: not used (normal mode only).
11. Closing the port drops DTR (an A1's motor starts again): on exit the motor is stopped (PWM 0, DTR
    high) and HUPCL is cleared first, so closing leaves DTR as it is.
12. DTR on a pty raises ENOTTY: `GuardedSerial.setDTR` tolerates ENOTTY/EINVAL.

Performance: the stock `iter_measures` wakes every 1 ms while fewer than 5 bytes wait and formats a hex dump
of each sample for a debug call. Here the port is read at most every `read_interval_ms`, everything waiting
is taken at once, and the 5-byte frames are decoded with numpy; `decode_frames` gives exactly the values
`rplidar._process_scan` gives for the same bytes (tests/runtime/test_lidar_reader.py compares them).

Faults are values: the reader publishes `state` ("starting", "ok", "stale", "resyncing", "reconnecting",
"health_error", "closed") and counts `faults`; the supervisor turns a state other than "ok" into a stop.
`generation` increases with every (re)start of the stream, and each published `LidarUpdate` carries the
generation it was recorded in, so data from before a fault can be recognised and refused.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import termios
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import rplidar
import serial

from runtime.config import LidarSettings
from runtime.lidar.protocol import ANGLE_Q6_FULL_TURN, SAMPLE_LEN
from runtime.lidar.revolution import Revolution

__all__ = [
    "LidarReader",
    "LidarUpdate",
    "GuardedSerial",
    "LidarTimeout",
    "DecodedFrames",
    "decode_frames",
    "decode_health_code",
    "validate_revolution",
    "STATES",
]

log = logging.getLogger("lidarpilot.lidar")
_driver_log = logging.getLogger("lidarpilot.rplidar")
if _driver_log.level == logging.NOTSET:  # its INFO lines ("Asking for health") repeat on every restart
    _driver_log.setLevel(logging.ERROR)  # its warnings quote the byte-swapped health code; ours do not

STATES = ("starting", "ok", "stale", "resyncing", "reconnecting", "health_error", "closed")
FRAME_LEN = SAMPLE_LEN
POLL_S = 0.05
"""Longest blocking read while streaming: how soon a close request or a silence is noticed."""
SPINUP_TIMEOUT_S = 3.0
"""After SCAN, the first sample may take this long (the motor spins up, the rotation stabilises)."""
QUIET_LISTEN_S = 0.02
"""At start-up, listen this long before STOP: bytes arriving unasked mean a stale stream."""
REJECTS_BEFORE_RESTART = 3
"""Implausible revolutions in a row that are treated as a misaligned stream (restart)."""
RESET_GRACE_S = 2.0  # longest wait for the core to answer after RESET (the stock reset() sleeps this long)
RESET_POLL_S = 0.05
RESET_POLL_TIMEOUT_S = 0.2
_DRIVER_ERRORS = (rplidar.RPLidarException, ValueError, TypeError, KeyError, IndexError)
"""What rplidar 0.9.5 raises on a bad or missing reply (its own exception, or a reply it mis-parses)."""


class LidarTimeout(rplidar.RPLidarException):
    """A device exchange did not complete within its deadline."""


class _StartFailed(Exception):
    """The device did not come up (a value to retry on, never passed to the caller).

    answering: the device is there and talking (a protection stop that a RESET has not cleared yet): retry
    at the initial back-off, without escalating to a reconnect, so that it is back as soon as it clears."""

    def __init__(self, detail: str, *, answering: bool = False):
        super().__init__(detail)
        self.answering = answering


class _StreamBroken(Exception):
    def __init__(self, kind: str, detail: str):
        super().__init__(detail)
        self.kind = kind


def decode_health_code(driver_code: int) -> int:
    """The real error code from what `RPLidar.get_health()` returns (it decodes the u16 byte-swapped)."""
    c = int(driver_code) & 0xFFFF
    return ((c & 0xFF) << 8) | (c >> 8)


@dataclass(frozen=True)
class DecodedFrames:
    """Fields of n 5-byte frames, decoded exactly as `rplidar._process_scan` decodes each one.

    `first_bad` is the index of the first frame the driver would raise on ('New scan flags mismatch',
    'Check bit not equal to 1') or whose angle is >= 360 deg (a value no device sends: only a corrupted
    or misaligned frame carries it); n when every frame is good. `bad_reason` names why.
    """

    new_scan: np.ndarray  # bool
    quality: np.ndarray  # int16
    angle_deg: np.ndarray  # float64
    distance_mm: np.ndarray  # float64
    first_bad: int
    bad_reason: str

    def __len__(self) -> int:
        return int(self.new_scan.shape[0])


def decode_frames(data: bytes | bytearray | memoryview) -> DecodedFrames:
    """Decode the whole 5-byte frames at the start of `data` (a trailing partial frame is ignored)."""
    n = len(data) // FRAME_LEN
    a = np.frombuffer(data, dtype=np.uint8, count=n * FRAME_LEN).reshape(n, FRAME_LEN)
    b0 = a[:, 0]
    s = b0 & 1
    inv = (b0 >> 1) & 1
    flag_bad = s == inv
    check_bad = (a[:, 1] & 1) != 1
    q6 = (a[:, 1] >> 1).astype(np.int32) + (a[:, 2].astype(np.int32) << 7)
    angle_bad = q6 >= ANGLE_Q6_FULL_TURN
    bad = flag_bad | check_bad | angle_bad
    first_bad, reason = n, ""
    if n and bad.any():
        first_bad = int(np.argmax(bad))
        if flag_bad[first_bad]:
            reason = "new scan flags mismatch"
        elif check_bad[first_bad]:
            reason = "check bit not equal to 1"
        else:
            reason = f"angle {q6[first_bad] / 64.0:.2f} deg out of range"
    return DecodedFrames(
        new_scan=s.astype(bool),
        quality=(b0 >> 2).astype(np.int16),
        angle_deg=q6 / 64.0,
        distance_mm=(a[:, 3].astype(np.int32) + (a[:, 4].astype(np.int32) << 8)) / 4.0,
        first_bad=first_bad,
        bad_reason=reason,
    )


def validate_revolution(angle_deg: np.ndarray, settings: LidarSettings) -> str | None:
    """Why a complete revolution is implausible, or None. Zeros count: they carry their grid angle.

    - its sample count is outside [min, max]_samples_per_revolution (a lost or spurious start flag);
    - two consecutive angles jump by more than max_angle_step_deg (a corrupted angle);
    - its total angular travel (sum of the wrapped steps) is not about one turn: one step short of 360 deg
      give or take the triangulation swing; two merged revolutions travel ~720 deg, a split one ~180.
    """
    n = angle_deg.shape[0]
    if n < settings.min_samples_per_revolution or n > settings.max_samples_per_revolution:
        return (
            f"{n} samples (plausible: {settings.min_samples_per_revolution}-"
            f"{settings.max_samples_per_revolution})"
        )
    steps = np.diff(angle_deg)
    steps = np.mod(steps + 180.0, 360.0) - 180.0
    big = float(np.max(np.abs(steps))) if steps.size else 0.0
    if big > settings.max_angle_step_deg:
        return f"angle jump of {big:.1f} deg (plausible: <= {settings.max_angle_step_deg:g})"
    travel = float(steps.sum())
    lo, hi = 360.0 - 2 * settings.max_angle_step_deg, 360.0 + settings.max_angle_step_deg
    if not lo <= travel <= hi:
        return f"angular travel {travel:.0f} deg (plausible: {lo:.0f}-{hi:.0f})"
    return None


class GuardedSerial:
    """The driver's port, bounded: `inWaiting()` raises LidarTimeout after a deadline (hazard 1), and DTR
    changes that a pty refuses with ENOTTY/EINVAL are ignored (hazard 12). Everything else is the port."""

    def __init__(self, port: serial.Serial):
        self._port = port
        self._deadline = math.inf
        self._what = ""
        self.dtr_unsupported = False

    def __getattr__(self, name: str):
        return getattr(self._port, name)

    @property
    def port(self) -> serial.Serial:
        return self._port

    @contextlib.contextmanager
    def deadline(self, seconds: float, what: str):
        """Bound every `inWaiting()` poll inside the block to `seconds` from now."""
        self._deadline, self._what = time.monotonic() + seconds, what
        try:
            yield
        finally:
            self._deadline, self._what = math.inf, ""

    def inWaiting(self) -> int:  # noqa: N802 - the driver's name for it
        if time.monotonic() > self._deadline:
            raise LidarTimeout(f"no complete reply to {self._what} within the deadline")
        return self._port.in_waiting

    @property
    def in_waiting(self) -> int:
        return self.inWaiting()

    def setDTR(self, value: bool = True) -> None:  # noqa: N802 - the driver's name for it
        try:
            self._port.dtr = value
        except OSError as e:
            if e.errno not in (errno.ENOTTY, errno.EINVAL):
                raise
            if not self.dtr_unsupported:
                log.debug("lidar port has no DTR line (%s): motor control by PWM only", e.strerror)
            self.dtr_unsupported = True

    def keep_lines_on_close(self) -> None:
        """Clear HUPCL so that closing the port does not drop DTR (which restarts an A1's motor)."""
        try:
            fd = self._port.fileno()
            attrs = termios.tcgetattr(fd)
            attrs[2] &= ~termios.HUPCL
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except (OSError, termios.error, ValueError, serial.SerialException) as e:
            log.debug("could not clear HUPCL on the lidar port: %s", e)


class _Assembly:
    """The revolution being assembled: preallocated sample arrays plus the running statistics that
    `validate_revolution` checks (sample count, largest angle step, total angular travel)."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.angle = np.empty(capacity)
        self.distance = np.empty(capacity)
        self.quality = np.empty(capacity, dtype=np.int16)
        self.t = np.empty(capacity)
        self.reset(started=False)

    def reset(self, *, started: bool) -> None:
        self.started = started
        """A start flag has been seen: the samples are a revolution from its beginning (hazard 8)."""
        self.n = 0  # stored (at most capacity)
        self.count = 0  # received
        self.max_step = 0.0
        self.travel = 0.0

    def add(self, dec: DecodedFrames, lo: int, hi: int, t: float, w: np.ndarray, absw: np.ndarray) -> None:
        """Frames [lo, hi) of a block; w/absw are the block's wrapped angle steps (w[i] = a[i] - a[i-1])."""
        c = min(hi - lo, self.capacity - self.n)
        if c > 0:
            n = self.n
            self.angle[n:n + c] = dec.angle_deg[lo:lo + c]
            self.distance[n:n + c] = dec.distance_mm[lo:lo + c]
            self.quality[n:n + c] = dec.quality[lo:lo + c]
            self.t[n:n + c] = t
            self.n = n + c
        # the step into frame lo belongs to this revolution only if it continues one from an earlier block
        s0 = lo if self.count else lo + 1
        self.count += hi - lo
        if hi > s0:
            self.max_step = max(self.max_step, float(absw[s0:hi].max()))
            self.travel += float(w[s0:hi].sum())

    def verdict(self, settings: LidarSettings) -> str | None:
        """The same rules as `validate_revolution`, from the running statistics."""
        n = self.count
        if n < settings.min_samples_per_revolution or n > settings.max_samples_per_revolution:
            return (
                f"{n} samples (plausible: {settings.min_samples_per_revolution}-"
                f"{settings.max_samples_per_revolution})"
            )
        if self.max_step > settings.max_angle_step_deg:
            return f"angle jump of {self.max_step:.1f} deg (plausible: <= {settings.max_angle_step_deg:g})"
        lo, hi = 360.0 - 2 * settings.max_angle_step_deg, 360.0 + settings.max_angle_step_deg
        if not lo <= self.travel <= hi:
            return f"angular travel {self.travel:.0f} deg (plausible: {lo:.0f}-{hi:.0f})"
        return None

    def revolution(self, t_complete: float) -> Revolution:
        n = self.n
        return Revolution(
            angle_deg=self.angle[:n].copy(),
            distance_mm=self.distance[:n].copy(),
            quality=self.quality[:n].copy(),
            t_s=self.t[:n].copy(),
            t_complete_s=t_complete,
        )


@dataclass(frozen=True)
class LidarUpdate:
    """One published revolution: `seq` counts publications, `generation` is the stream it came from."""

    revolution: Revolution
    seq: int
    generation: int
    t_published_s: float = 0.0
    """time.monotonic() when the reader published it (after decoding and validation)."""


class LidarReader:
    """Reads one RPLidar in a thread and publishes complete, validated revolutions.

    settings: the [lidar] config. on_change: called (from the reader thread) after every publication and
    state change, so a control loop can wait on its own event instead of polling. The reader keeps going
    until `close()`: a missing device, an unplug, a corrupted stream, a silence or a health error only
    change `state` and the counters.
    """

    def __init__(self, settings: LidarSettings, *, on_change: Callable[[], None] | None = None):
        if not settings.device:
            raise ValueError("LidarReader: settings.device is empty")
        self.settings = settings
        self._on_change = on_change or (lambda: None)
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._drv: rplidar.RPLidar | None = None
        """The driver object in use, so that a crash of the thread can still close it."""
        self._state = "starting"
        self._generation = 0
        self._latest: LidarUpdate | None = None
        self._seq = 0
        self._period_s = 1.0 / settings.scan_rate_hz
        self._last_complete_t: float | None = None
        self._ready = threading.Event()
        self.last_error = ""
        self.info: dict | None = None
        self.health: tuple[str, int] | None = None
        """(status, real error code) from the last GET_HEALTH."""
        self.faults: Counter[str] = Counter()
        self.fault_log: deque[tuple[float, str, str]] = deque(maxlen=50)
        """The latest faults as (time.monotonic(), kind, detail)."""
        self.revolutions = 0
        self.rejected = 0
        self.skipped = 0
        self.restarts = 0
        self.reconnects = 0
        self.bytes_read = 0
        self.motor_stopped_on_exit = False
        # stream assembly
        self._pending = b""
        self._asm = _Assembly(settings.max_samples_per_revolution + 1)
        self._last_angle: float | None = None
        self._rejects_in_row = 0
        self._missing = False

    # -- public ------------------------------------------------------------------------------------
    @property
    def state(self) -> str:
        return self._state

    @property
    def generation(self) -> int:
        return self._generation

    @property
    def latest(self) -> LidarUpdate | None:
        return self._latest

    @property
    def revolution_period_s(self) -> float:
        """Measured seconds per revolution (EMA over consecutive revolutions), or 1 / scan_rate_hz."""
        return self._period_s

    def start(self) -> LidarReader:
        if self._thread is not None:
            raise RuntimeError("LidarReader already started")
        self._thread = threading.Thread(target=self._run, name="lidar-reader", daemon=True)
        self._thread.start()
        return self

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait until the first revolution is published."""
        return self._ready.wait(timeout_s)

    def close(self, timeout_s: float | None = None) -> None:
        """Stop the scan and the motor, close the port, join the thread."""
        self._closing.set()
        if self._thread is not None:
            limit = timeout_s if timeout_s is not None else 3 * self.settings.command_timeout_s + RESET_GRACE_S + 1
            self._thread.join(limit)
            if self._thread.is_alive():
                log.warning("lidar reader thread did not finish within %.1f s", limit)
        self._set_state("closed")

    def stats(self) -> dict:
        """Counters and device facts for the daemon's report."""
        return {
            "device": self.settings.device,
            "state": self._state,
            "info": self.info,
            "health": None if self.health is None else {"status": self.health[0], "code": self.health[1]},
            "revolutions": self.revolutions,
            "rejected_revolutions": self.rejected,
            "skipped_revolutions": self.skipped,
            "restarts": self.restarts,
            "reconnects": self.reconnects,
            "generation": self._generation,
            "bytes_read": self.bytes_read,
            "revolution_period_s": round(self._period_s, 6),
            "faults": dict(self.faults),
            "last_error": self.last_error,
            "motor_stopped_on_exit": self.motor_stopped_on_exit,
        }

    # -- state -------------------------------------------------------------------------------------
    def _set_state(self, state: str, why: str = "") -> None:
        if state == self._state:
            return
        old, self._state = self._state, state
        if why:
            self.last_error = why
        if state == "ok":
            log.info("lidar: %s -> ok", old)
        elif state != "closed":
            log.warning("lidar: %s -> %s%s", old, state, f" ({why})" if why else "")
        self._on_change()

    def _fault(self, kind: str, detail: str) -> None:
        self.faults[kind] += 1
        self.fault_log.append((time.monotonic(), kind, detail))
        self.last_error = f"{kind}: {detail}"

    def _sleep(self, seconds: float) -> bool:
        """Interruptible sleep; True if closing."""
        return self._closing.wait(seconds)

    # -- thread ------------------------------------------------------------------------------------
    def _run(self) -> None:
        while self._serve():
            pass

    def _serve(self) -> bool:
        """The reader's life: open, start, stream, recover. Returns True to be started over (after a crash)."""
        s = self.settings
        backoff = s.backoff_initial_s
        try:
            while not self._closing.is_set():
                drv = self._drv = self._open()
                if drv is None:
                    if self._sleep(backoff):
                        break
                    backoff = min(backoff * 2, s.backoff_max_s)
                    continue
                failures = 0
                fresh = True
                try:
                    while not self._closing.is_set():
                        try:
                            self._start_stream(drv, listen_first=fresh)
                            fresh = False
                        except _StartFailed as e:
                            self.last_error = str(e)
                            if e.answering:
                                log.warning("lidar: %s: retrying", e)
                                if self._sleep(s.backoff_initial_s):
                                    break
                                continue
                            failures += 1
                            log.warning("lidar: start failed (%d/%d): %s", failures,
                                        s.restarts_before_reconnect, e)
                            if failures >= s.restarts_before_reconnect:
                                raise _StreamBroken("lidar_start_failed", str(e)) from None
                            if self._sleep(backoff):
                                break
                            backoff = min(backoff * 2, s.backoff_max_s)
                            continue
                        failures = 0
                        backoff = s.backoff_initial_s
                        try:
                            self._stream(drv)
                        except _StreamBroken as e:
                            if e.kind == "lidar_silence":
                                self._set_state("stale", str(e))
                            else:
                                self._set_state("resyncing", str(e))
                            self._fault(e.kind, str(e))
                            self.restarts += 1
                            continue
                except _StreamBroken as e:
                    self._fault(e.kind, str(e))
                    self._set_state("reconnecting", str(e))
                except (OSError, serial.SerialException) as e:
                    self._fault("lidar_disconnect", str(e))
                    self._set_state("reconnecting", f"I/O error: {e}")
                if self._closing.is_set():
                    self._shutdown(drv)
                    break
                self._drop(drv)
                self.reconnects += 1
                if self._sleep(backoff):
                    break
                backoff = min(backoff * 2, s.backoff_max_s)
        except Exception as e:  # a bug: keep the daemon alive, say so, and start the reader over
            log.exception("lidar reader crashed: %s: starting over", e)
            self._fault("lidar_reader_crash", repr(e))
            self._set_state("reconnecting", repr(e))
            if self._drv is not None:
                with contextlib.suppress(Exception):
                    self._drop(self._drv)
                self._drv = None
            return not self._sleep(s.backoff_max_s)
        return False

    def _open(self) -> rplidar.RPLidar | None:
        s = self.settings
        try:
            drv = rplidar.RPLidar(s.device, baudrate=s.baudrate, timeout=s.command_timeout_s,
                                  logger=logging.getLogger("lidarpilot.rplidar"))
        except (rplidar.RPLidarException, OSError, serial.SerialException, ValueError) as e:
            if not self._missing:
                self._missing = True
                self._fault("lidar_missing", str(e))
                log.warning("lidar %s: cannot open (%s): retrying with back-off", s.device, e)
            self._set_state("reconnecting", f"device missing: {e}")
            self.last_error = f"device missing: {e}"
            return None
        if self._missing:
            log.info("lidar %s: device is back", s.device)
        self._missing = False
        drv._serial = GuardedSerial(drv._serial)
        return drv

    def _start_stream(self, drv: rplidar.RPLidar, *, listen_first: bool) -> None:
        """STOP, flush, info, health (RESET on error), motor, SCAN. Raises _StartFailed; I/O errors pass.

        listen_first: on a freshly opened port, first listen briefly: bytes that arrive unasked are a
        stream left running by an earlier process (hazard 2), logged and counted."""
        s = self.settings
        ser: GuardedSerial = drv._serial
        ser.port.timeout = s.command_timeout_s
        try:
            if listen_first:
                time.sleep(QUIET_LISTEN_S)
                waiting = ser.port.in_waiting
                if waiting:
                    self._fault("lidar_stale_stream", f"{waiting} bytes arrived unasked at start-up")
                    log.warning("lidar: stale stream at start-up (%d bytes unasked): STOP and flush", waiting)
            with ser.deadline(s.command_timeout_s, "STOP"):
                drv.stop()  # STOP, 0.1 s, flush
            for _ in range(10):  # bytes still in flight after the flush
                time.sleep(0.01)
                if not ser.port.in_waiting:
                    break
                ser.port.reset_input_buffer()
            else:
                raise _StartFailed("the line does not go quiet after STOP")
            with ser.deadline(s.command_timeout_s, "GET_INFO"):
                info = drv.get_info()
            if not isinstance(info, dict):
                raise _StartFailed(f"GET_INFO: {info}")
            if self.info != info:
                fw = info.get("firmware", (0, 0))
                log.info("lidar %s: model %s, firmware %d.%02d, hardware %s, serial %s", s.device,
                         info.get("model"), fw[0], fw[1], info.get("hardware"), info.get("serialnumber"))
            self.info = info
            self._check_health(drv, ser)
            with ser.deadline(s.command_timeout_s, "SET_MOTOR_PWM"):
                drv.start_motor()
            with ser.deadline(s.command_timeout_s, "SCAN"):
                drv.start("normal")  # checks health once more, sends SCAN, reads the descriptor
        except _DRIVER_ERRORS as e:
            # LidarTimeout, 'Incorrect descriptor starting bytes', 'Descriptor length mismatch', a string
            # where a tuple belongs ('too many values to unpack'), an unknown health status byte, ...
            raise _StartFailed(f"{type(e).__name__}: {e}") from None
        ser.port.timeout = POLL_S
        with self._lock:
            self._generation += 1
        self._pending = b""
        self._asm.reset(started=False)
        self._last_angle = None
        self._rejects_in_row = 0
        self._last_complete_t = None

    def _check_health(self, drv: rplidar.RPLidar, ser: GuardedSerial) -> None:
        s = self.settings
        with ser.deadline(s.command_timeout_s, "GET_HEALTH"):
            health = drv.get_health()
        if not (isinstance(health, tuple) and len(health) == 2):
            raise _StartFailed(f"GET_HEALTH: {health}")
        status, code = health[0], decode_health_code(health[1])
        self.health = (status, code)
        if status == "Warning":
            self._fault("lidar_health_warning", f"code 0x{code:04X}")
            log.warning("lidar health: Warning, error code 0x%04X (%d): going on", code, code)
        elif status == "Error":
            self._fault("lidar_health_error", f"code 0x{code:04X}")
            self._set_state("health_error", f"health Error, code 0x{code:04X}")
            log.error("lidar health: Error (protection stop), error code 0x%04X (%d): RESET", code, code)
            health = self._reset(drv, ser)
            if not (isinstance(health, tuple) and len(health) == 2):
                raise _StartFailed(f"GET_HEALTH after RESET: {health}")
            status, code = health[0], decode_health_code(health[1])
            self.health = (status, code)
            if status == "Error":
                raise _StartFailed(f"health still Error after RESET, code 0x{code:04X}", answering=True)
            log.info("lidar health after RESET: %s (0x%04X)", status, code)

    def _reset(self, drv: rplidar.RPLidar, ser: GuardedSerial) -> object:
        """RESET, then poll GET_HEALTH until the rebooted core answers; returns the health reply.

        The driver's own reset() sleeps a fixed 2 s; the protocol asks for >= 2 ms, and the core answers once
        it has booted and printed its banner. Polling every RESET_POLL_S (flushing the banner each time) gets
        the device back as soon as it is, which is what keeps recovery from a protection stop within 3 s."""
        with ser.deadline(self.settings.command_timeout_s, "RESET"):
            drv._send_cmd(rplidar.RESET_BYTE)
        deadline = time.monotonic() + RESET_GRACE_S
        last: Exception | None = None
        ser.port.timeout = RESET_POLL_TIMEOUT_S  # a booting core is silent: short reads, then ask again
        try:
            while True:
                if self._sleep(RESET_POLL_S):
                    raise _StartFailed("closing during RESET")
                ser.port.reset_input_buffer()  # the boot banner, or what is left of it
                try:
                    with ser.deadline(RESET_POLL_TIMEOUT_S, "GET_HEALTH after RESET"):
                        return drv.get_health()
                except _DRIVER_ERRORS as e:
                    last = e  # still booting (no answer) or the banner cut into the descriptor
                if time.monotonic() > deadline:
                    raise _StartFailed(f"no answer within {RESET_GRACE_S:g} s of RESET ({last})")
        finally:
            ser.port.timeout = self.settings.command_timeout_s

    def _stream(self, drv: rplidar.RPLidar) -> None:
        """Read and decode until closing (returns) or a fault (raises _StreamBroken / I/O errors)."""
        s = self.settings
        port = drv._serial.port
        interval = s.read_interval_ms / 1000.0
        t_start = time.monotonic()
        last_data_t: float | None = None
        next_read = 0.0
        while not self._closing.is_set():
            if interval > 0:
                wait = next_read - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            n = port.in_waiting
            data = port.read(n) if n else port.read(1)
            if data and not n:
                more = port.in_waiting
                if more:
                    data += port.read(more)
            t = time.monotonic()
            next_read = t + interval
            if not data:
                if last_data_t is None:
                    if t - t_start > SPINUP_TIMEOUT_S:
                        raise _StreamBroken("lidar_silence", f"no sample within {SPINUP_TIMEOUT_S:g} s of SCAN")
                elif t - last_data_t > s.silence_timeout_s:
                    raise _StreamBroken("lidar_silence", f"no byte for {t - last_data_t:.2f} s")
                continue
            last_data_t = t
            self.bytes_read += len(data)
            self._feed(data, t)

    # -- assembly ----------------------------------------------------------------------------------
    def _feed(self, data: bytes, t: float) -> None:
        buf = self._pending + data if self._pending else data
        n = len(buf) // FRAME_LEN
        self._pending = buf[n * FRAME_LEN:]
        if n == 0:
            return
        dec = decode_frames(buf)
        k = dec.first_bad
        newest = self._assemble(dec, k, t) if k else None
        if newest is not None:
            self._publish(newest)
        if k < n:
            self._asm.reset(started=False)
            self._last_angle = None
            raise _StreamBroken("lidar_bad_frame", f"frame {k} of a {n}-frame block: {dec.bad_reason}")

    def _assemble(self, dec: DecodedFrames, k: int, t: float) -> Revolution | None:
        """Append frames [0, k) to the revolution being assembled; return the newest valid one completed.

        The angle steps are computed once per block (the first against the previous block's last angle)
        and folded into running statistics, so completing a revolution costs a few comparisons and one
        copy, not a pass over the whole revolution."""
        angles = dec.angle_deg[:k]
        prev = angles[0] if self._last_angle is None else self._last_angle
        w = np.mod(np.diff(angles, prepend=prev) + 180.0, 360.0) - 180.0
        absw = np.abs(w)
        self._last_angle = float(angles[-1])
        asm = self._asm
        newest: Revolution | None = None
        lo = 0
        for j in np.flatnonzero(dec.new_scan[:k]).tolist():
            if asm.started:
                if j > lo:
                    asm.add(dec, lo, j, t, w, absw)
                rev = self._complete(t)
                if rev is not None:
                    if newest is not None:
                        self.skipped += 1
                    newest = rev
            asm.reset(started=True)
            lo = j
        if asm.started and k > lo:
            asm.add(dec, lo, k, t, w, absw)
        return newest

    def _complete(self, t: float) -> Revolution | None:
        asm = self._asm
        if asm.count == 0:
            return None
        why = asm.verdict(self.settings)
        if why is not None:
            self.rejected += 1
            self._rejects_in_row += 1
            self._fault("lidar_bad_revolution", why)
            log.warning("lidar: revolution rejected: %s", why)
            if self._rejects_in_row >= REJECTS_BEFORE_RESTART:
                self._rejects_in_row = 0
                asm.reset(started=False)
                raise _StreamBroken("lidar_bad_frame", f"{REJECTS_BEFORE_RESTART} implausible revolutions in a row")
            return None
        self._rejects_in_row = 0
        if self._last_complete_t is not None:
            dt = t - self._last_complete_t
            if 0 < dt < 10 * self._period_s + 1.0:
                self._period_s += 0.2 * (dt - self._period_s)
        self._last_complete_t = t
        return asm.revolution(t)

    def _publish(self, rev: Revolution) -> None:
        with self._lock:
            self._seq += 1
            self.revolutions += 1
            self._latest = LidarUpdate(rev, self._seq, self._generation, time.monotonic())
        if self._state != "ok":
            self._set_state("ok")
        self._ready.set()
        self._on_change()

    # -- teardown ----------------------------------------------------------------------------------
    def _shutdown(self, drv: rplidar.RPLidar) -> None:
        """On exit: STOP, motor off (PWM 0, DTR high), keep DTR on close, close."""
        ser: GuardedSerial = drv._serial
        try:
            ser.port.timeout = self.settings.command_timeout_s
            with ser.deadline(self.settings.command_timeout_s, "STOP"):
                drv._send_cmd(rplidar.STOP_BYTE)
                time.sleep(0.002)
                drv.scanning[0] = False
                drv.stop_motor()
            ser.keep_lines_on_close()
            self.motor_stopped_on_exit = True
            log.info("lidar: scan and motor stopped")
        except (OSError, serial.SerialException, rplidar.RPLidarException) as e:
            log.warning("lidar: could not stop the motor on exit: %s", e)
        self._drop(drv)

    @staticmethod
    def _drop(drv: rplidar.RPLidar) -> None:
        with contextlib.suppress(Exception):
            drv._serial.port.close()
