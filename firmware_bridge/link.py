"""`SerialLink`: the serial link every base needs, with its protocol on top (docs/kobuki.md, "Driver").

The link owns the port and one I/O thread. It knows nothing of frames; a base's protocol module (e.g.
firmware_bridge/kobuki/driver.py) turns bytes into frames and answers them. What the link does:

- Opens the device (a path, a pty, or any pyserial URL) on the I/O thread; a device that is not there (yet)
  is retried with back-off doubling from 50 ms up to `reconnect_s`. Link loss (EIO, a vanished device, any
  SerialException while reading) closes the port and counts in `link_losses`; the thread reopens it.
- Reads whatever arrived (blocking up to `read_timeout_s`) and hands it to `on_bytes(port, data, now)`,
  which returns how many damaged frames (bad checksum, malformed) the bytes held.
- Contact: the protocol calls `heard(now)` (lock held) for each valid frame. The link is `alive(now)` while
  the last one is within `contact_timeout_s`; when that runs out, `check_contact` counts a contact loss and
  calls `on_contact_lost(now, t_loss)`.
- Degraded: LINK_DAMAGE_LIMIT damaged frames within LINK_DAMAGE_WINDOW_S (`degraded(now)`).
- `write(port, data)`: serialised with the port's close, bounded by `write_timeout_s`, returns the
  time.monotonic() right after the bytes went out (None when the port is gone or the write failed).

- `hold_io(True)` while a decision is being made (the daemon's, until its command is written): bytes that
  arrive meanwhile wait, keeping their arrival time, until `hold_io(False)` or HOLD_MAX_S, before the I/O
  thread decodes and answers them, so the feedback's decoding never takes the interpreter (or the protocol's
  lock) from a decision in progress (docs/runtime.md "Where the decision runs").

`lock` guards the link's state and is the protocol's lock too: the callbacks `on_open`, `on_lost` and
`on_contact_lost` run with it held, so a protocol's reaction (zero the command, note a feedback gap) is atomic
with the transition; `on_bytes` runs without it. Methods marked "lock held" expect the caller to hold it.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable

import serial

__all__ = ["LINK_DAMAGE_LIMIT", "LINK_DAMAGE_WINDOW_S", "SerialLink", "positive"]

LINK_DAMAGE_WINDOW_S = 0.5
LINK_DAMAGE_LIMIT = 2
"""A link that delivered this many damaged frames (bad checksum, malformed) within the window is degraded:
the frames that do pass its 8-bit XOR may be damaged too (1 in 256 passes by chance), so odometry and
bumpers from it are not to be trusted. One isolated glitch is not enough; the state clears once the window
holds fewer damaged frames again."""
HOLD_MAX_S = 0.005
"""Longest wait of arrived feedback bytes for a decision in progress (a decision takes about 1 ms; a hold
that is never released costs each feedback frame this much, no more)."""
BACKOFF_MIN_S = 0.05
"""The first retry after a failed open or a link loss; it doubles up to `reconnect_s`."""


def positive(name: str, value: float) -> float:
    """value as a float, or ValueError naming `name` unless it is a finite number > 0."""
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return float(value)


def _nothing(*_args) -> None:
    pass


class SerialLink:
    """The port, the I/O thread, reconnects, contact and link health for one base on `device`.

    `name` prefixes the log lines and the thread's name ("kobuki" -> "kobuki: connected to ...")."""

    def __init__(
        self,
        device: str,
        *,
        on_bytes: Callable[[serial.SerialBase, bytes, float], int],
        on_open: Callable[[float], None] = _nothing,
        on_lost: Callable[[float], None] = _nothing,
        on_contact_lost: Callable[[float, float], None] = _nothing,
        name: str = "base",
        baudrate: int = 115200,
        contact_timeout_s: float = 0.1,
        reconnect_s: float = 1.0,
        read_timeout_s: float = 0.02,
        write_timeout_s: float = 0.05,
        logger: logging.Logger | None = None,
    ):
        if not isinstance(device, str) or not device.strip():
            raise ValueError(f"device must be a non-empty path or pyserial URL, got {device!r}")
        try:
            serial.serial_for_url(device, do_not_open=True)  # an unknown URL scheme fails here, opens nothing
        except ValueError as e:
            raise ValueError(f"{name} device {device!r}: {e}") from None
        if not isinstance(baudrate, int) or baudrate <= 0:
            raise ValueError(f"baudrate must be a positive int, got {baudrate!r}")
        self.device = device
        self.name = name
        self.baudrate = baudrate
        self.contact_timeout_s = positive("contact_timeout_s", contact_timeout_s)
        self.reconnect_s = positive("reconnect_s", reconnect_s)
        self.read_timeout_s = positive("read_timeout_s", read_timeout_s)
        self.write_timeout_s = positive("write_timeout_s", write_timeout_s)
        self.log = logger or logging.getLogger(f"firmware_bridge.{name}")
        self._on_bytes = on_bytes
        self._on_open = on_open
        self._on_lost = on_lost
        self._on_contact_lost = on_contact_lost

        self.lock = threading.Lock()  # the state below (and the protocol's)
        self._write_lock = threading.Lock()  # port writes and port close
        self._closing = threading.Event()
        self._free = threading.Event()
        """Set while no decision holds the I/O thread's decoding (`hold_io`)."""
        self._free.set()
        self.holds_waited = 0
        """Blocks of feedback that waited for a decision in progress."""
        self.thread: threading.Thread | None = None
        self._port: serial.SerialBase | None = None
        self.connected = False
        self.frames_since_open = 0
        """Valid frames since the port was (re)opened; 0 again once it closes."""
        self.t_last_frame: float | None = None
        self.last_error: str | None = None
        self._contact = False  # the I/O thread's view of `alive`, for loss transitions
        self._damage_times: deque[float] = deque()
        # counters
        self.connects = 0
        self.link_losses = 0
        self.reopens = 0
        """Deliberate close-and-open of the port (`reopen`)."""
        self._reopen_why: str | None = None
        self.contact_losses = 0
        self.damaged_frames = 0
        self.writes = 0

    # -- the thread -----------------------------------------------------------------------------------
    def start(self) -> None:
        """Start the I/O thread (idempotent). Opening happens on the thread."""
        if self.thread is not None:
            return
        self._closing.clear()
        self.thread = threading.Thread(target=self._run, name=f"{self.name}:{self.device}", daemon=True)
        self.thread.start()

    def close(self) -> None:
        """Stop the I/O thread (joined, bounded) and close the port."""
        self._closing.set()
        if self.thread is not None:
            self.thread.join(timeout=2.0)
            self.thread = None
        self._close_port()

    @property
    def port(self) -> serial.SerialBase | None:
        """The open port (None while down): pass it to `write`, so that bytes meant for one connection never
        reach the next."""
        return self._port

    def write(self, port: serial.SerialBase, data: bytes) -> float | None:
        with self._write_lock:
            if port is not self._port:  # closed (link lost) since the caller looked
                return None
            try:
                port.write(data)
            except (serial.SerialException, OSError) as e:
                # the reader notices a dead link by itself; a write timeout leaves it as it is
                self.log.debug("%s: write failed: %s", self.name, e)
                return None
            t = time.monotonic()
            self.writes += 1
        return t

    def hold_io(self, held: bool) -> None:
        """A decision starts (True) or its command is written (False): bytes arriving meanwhile are decoded
        after it (at most HOLD_MAX_S later), with their arrival time."""
        if held:
            self._free.clear()
        else:
            self._free.set()

    # -- contact and health ---------------------------------------------------------------------------
    def heard(self, now: float) -> None:
        """Lock held. A valid frame arrived at `now`: contact (back)."""
        self.t_last_frame = now
        self.frames_since_open += 1
        self._contact = True

    def alive(self, now: float) -> bool:
        """Lock held. Open, and a valid frame within contact_timeout_s."""
        t = self.t_last_frame
        return self.connected and t is not None and now - t <= self.contact_timeout_s

    def degraded(self, now: float) -> bool:
        """Lock held. At least LINK_DAMAGE_LIMIT damaged frames within the last LINK_DAMAGE_WINDOW_S."""
        d = self._damage_times
        while d and now - d[0] > LINK_DAMAGE_WINDOW_S:
            d.popleft()
        return len(d) >= LINK_DAMAGE_LIMIT

    def note_damage(self, now: float, frames: int) -> None:
        with self.lock:
            self._damage_times.extend([now] * min(frames, LINK_DAMAGE_LIMIT))
            self.damaged_frames += frames

    def reopen(self, why: str) -> None:
        """Ask the I/O thread to close the port and open it again at once. Closing drops DTR (HUPCL) and opening
        raises it: on a board whose reset pin hangs on DTR (most USB Arduinos) that is a reset, the one way to
        stop the motors of a board that no longer hears its commands. Counted in `reopens`."""
        self._reopen_why = why

    def check_contact(self, now: float) -> None:
        """The contact-lost transition: counted once, `on_contact_lost(now, t_loss)` called with the lock held
        (t_loss: when the last frame's contact ran out)."""
        with self.lock:
            lost = self._contact and not self.alive(now)
            if lost:
                self._contact = False
                self.contact_losses += 1
                self._on_contact_lost(now, (self.t_last_frame or now) + self.contact_timeout_s)
        if lost:
            self.log.warning("%s: no feedback for %.2f s: contact lost", self.name, self.contact_timeout_s)

    # -- internals ------------------------------------------------------------------------------------
    def _open_port(self) -> bool:
        try:
            port = serial.serial_for_url(
                self.device,
                do_not_open=True,
                baudrate=self.baudrate,
                timeout=self.read_timeout_s,
                write_timeout=self.write_timeout_s,
            )
            port.open()  # pyserial tolerates ENOTTY/EINVAL on a pty's modem lines; flushes stale input
        except (serial.SerialException, OSError, ValueError) as e:
            msg = f"cannot open {self.device}: {e}"
            if msg != self.last_error:
                self.log.info("%s: %s (retrying)", self.name, msg)
            self.last_error = msg
            return False
        with self._write_lock:
            self._port = port
        with self.lock:
            self.connected = True
            self.frames_since_open = 0
            self._on_open(time.monotonic())
            self.connects += 1
            self.last_error = None
        self.log.info("%s: connected to %s", self.name, self.device)
        return True

    def _close_port(self) -> None:
        with self._write_lock:
            port, self._port = self._port, None
            if port is not None:
                with contextlib.suppress(serial.SerialException, OSError):
                    port.close()
        with self.lock:
            self.connected = False
            self.frames_since_open = 0

    def _link_lost(self, why: str) -> None:
        self._close_port()
        with self.lock:
            self.link_losses += 1
            self._contact = False
            self._on_lost(time.monotonic())
            self.last_error = f"link lost: {why}"
        self.log.warning("%s: link to %s lost (%s); reconnecting", self.name, self.device, why)

    def _run(self) -> None:
        backoff_min = min(BACKOFF_MIN_S, self.reconnect_s)
        backoff = backoff_min
        while not self._closing.is_set():
            port = self._port
            why, self._reopen_why = self._reopen_why, None
            if why is not None and port is not None:
                self._close_port()
                self.reopens += 1
                self.log.warning("%s: reopening %s (%s)", self.name, self.device, why)
                continue
            if port is None:
                if not self._open_port():
                    self._closing.wait(backoff)
                    backoff = min(2.0 * backoff, self.reconnect_s)
                    continue
                backoff = backoff_min
                port = self._port
                assert port is not None
            try:
                data = port.read(1)  # blocks up to read_timeout_s
                if data:
                    waiting = port.in_waiting
                    if waiting > 0:
                        data += port.read(waiting)
            except (serial.SerialException, OSError) as e:
                self._link_lost(str(e))
                continue
            now = time.monotonic()
            if data:
                if not self._free.is_set():  # a decision in progress: after it, the arrival time kept
                    self.holds_waited += 1
                    self._free.wait(HOLD_MAX_S)
                damaged = self._on_bytes(port, data, now)
                if damaged:
                    self.note_damage(now, damaged)
            self.check_contact(now)
