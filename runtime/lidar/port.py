"""The lidar's serial port, guarded: bounded waits (hazard 1), DTR on a pty (hazard 12), DTR kept on close
(hazard 11). The hazards are numbered as in docs/rplidar.md, "Driver hazards"."""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import termios
import time

import rplidar
import serial

__all__ = ["GuardedSerial", "LidarTimeout", "open_port"]

log = logging.getLogger("lidarpilot.lidar")


class LidarTimeout(rplidar.RPLidarException):
    """A device exchange did not complete within its deadline."""


def open_port(device: str, baudrate: int, timeout_s: float) -> GuardedSerial:
    """Open `device` 8N1 (as the driver does) and guard it. Raises OSError / SerialException / ValueError."""
    return GuardedSerial(serial.Serial(device, baudrate, parity=serial.PARITY_NONE,
                                       stopbits=serial.STOPBITS_ONE, timeout=timeout_s))


class GuardedSerial:
    """A serial port, bounded: `inWaiting()` raises LidarTimeout after a deadline (hazard 1), and DTR
    changes that a pty refuses with ENOTTY/EINVAL are ignored (hazard 12). Everything else is the port.

    It has the pyserial 2 names the stock driver calls (`inWaiting`, `setDTR`), so it can also stand in for
    `rplidar.RPLidar`'s port (the tests do that, to compare with the stock driver)."""

    def __init__(self, port: serial.Serial):
        self._port = port
        self._deadline = math.inf
        self._what = ""
        self.dtr_unsupported = False

    def __getattr__(self, name: str):
        return getattr(self._port, name)

    @property
    def port(self) -> serial.Serial:
        """The unguarded port (the sample stream is read from it with pyserial's own timeout)."""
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

    def read_exactly(self, n: int) -> bytes:
        """n bytes, each read bounded by the port's timeout, the whole by the deadline (LidarTimeout after
        it; outside a `deadline()` block, after one short read)."""
        data = self._port.read(n)
        while len(data) < n:
            if not math.isfinite(self._deadline):
                raise LidarTimeout(f"{len(data)} of {n} bytes within the port's timeout")
            self.inWaiting()  # raises once the deadline has passed
            data += self._port.read(n - len(data))
        return data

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

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._port.close()
