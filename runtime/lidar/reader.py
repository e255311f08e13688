"""The RPLidar reader: one thread that keeps a stream of validated revolutions coming, whatever the device does.

`LidarReader` is a state machine in two layers:

- its public `state` (`LidarState`: "starting", "ok", "stale", "resyncing", "reconnecting", "health_error",
  "corrupt", "closed"), which the supervisor turns into a stop when it is not "ok"; it changes only in
  `_transition`, along the edges of `TRANSITIONS`;
- the life of the thread, a loop over `_Step`s (open the port, start the scan, stream, reconnect, shut
  down), each step a method that returns the next one. What a step finds (a fault) is entered as a fault
  count plus a state, in one call (`_enter`); a close request is applied once, in the loop (`_ON_CLOSING`).

The parts it drives, one owner of state each: the port (runtime/lidar/port.py), the device conversation
(runtime/lidar/device.py: what the device is and which mode it runs, `setup`, runtime/lidar/setup.py), the
scan stream (runtime/lidar/stream.py: the frame decoder of the mode's format, the revolution assembler with
the plausibility and integrity checks, the check-bit hold-off) and the revolution period
(runtime/lidar/period.py, bounded by the mode's sample rate). What is done about each of the driver hazards
of docs/rplidar.md is listed in runtime/lidar/__init__.py.

Finding the device: with lidar.baudrate 0 the port is opened at each of the profiles' baud rates in turn
(`setup.baud_candidates`) until GET_INFO answers (`Device.probe`); the rate found is tried first at every
reconnect. `setup` is the device and mode of the running stream (None until the first start): a fallback
to legacy SCAN is said once (a warning, `setup.fallback`, a `lidar_mode_fallback` fault). A `lidar.mode` the
device does not list ends the reader (`fatal_error`, the motor stopped): it is a configuration error.

Decision windows (`set_decision_window`, a model whose contract's decision_window is "fov"): the reader then
publishes a window of the last 360 degrees each time the encoder passes the field of view's close angle
(runtime/lidar/window.py), instead of each revolution at its start flag; the start-flag revolution stays the
unit of the checks, the counters, the state and the period (runtime/lidar/assembly.py: a window that began
in a refused revolution is never published). Windows not decided on are counted by why (`stats()["windows"]`),
never waited for.

Faults are values: the reader counts `faults` and publishes `state`. `generation` increases with every
(re)start of the stream, and each published `LidarUpdate` carries the generation it was recorded in, so data
from before a fault can be recognised and refused.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum, StrEnum

import serial

from runtime.config import LidarSettings
from runtime.lidar.assembly import Completed, validate_revolution
from runtime.lidar.device import (
    RESET_GRACE_S,
    Device,
    DeviceEvents,
    NoAnswer,
    StartFailed,
    decode_health_code,
    open_answering,
)
from runtime.lidar.frames import DecodedFrames, LegacyScanDecoder, decode_frames
from runtime.lidar.period import RevolutionPeriod
from runtime.lidar.port import GuardedSerial, LidarTimeout
from runtime.lidar.revolution import Revolution
from runtime.lidar.setup import LidarSetup, ModeNotListed, baud_candidates, make_decoder, stream_settings
from runtime.lidar.stream import ScanStream
from runtime.lidar.window import FovWindow

__all__ = [
    "LidarReader",
    "LidarState",
    "LidarUpdate",
    "TRANSITIONS",
    "STATES",
    # re-exported from the reader's parts
    "GuardedSerial",
    "LidarTimeout",
    "DecodedFrames",
    "decode_frames",
    "decode_health_code",
    "validate_revolution",
]

log = logging.getLogger("lidarpilot.lidar")

SPINUP_TIMEOUT_S = 3.0
"""After SCAN, the first sample may take this long (the motor spins up, the rotation stabilises)."""
COARSE_READ_S = 0.02
"""Longest pause between two reads of the port while the next event is far (see `_next_read_s`)."""
FINE_READ_LEAD_DEG = 25.0
"""How far ahead of the next event (the start flag or the window's close, reported angle) the reader goes
back to reading every `read_interval_ms`: more than a triangulating device's lead of its swept angle over the
reported one (A1M8: ~8 deg, runtime/lidar/window.py), a block of samples and the period's error."""
REJECTS_BEFORE_RESTART = 3
"""Revolutions in a row refused on their own samples (implausible or corrupt) that are treated as a misaligned
stream (restart)."""


class LidarState(StrEnum):
    """The reader's public state; its values are the strings the supervisor's stop reasons are built from."""

    STARTING = "starting"
    """No revolution yet since the reader was started."""
    OK = "ok"
    """Revolutions are being published."""
    STALE = "stale"
    """The stream went silent: it is being restarted."""
    RESYNCING = "resyncing"
    """The stream was corrupted or misaligned: it is being restarted."""
    RECONNECTING = "reconnecting"
    """The device is missing, unplugged or will not start: the port is reopened, with back-off."""
    HEALTH_ERROR = "health_error"
    """The device reported a protection stop: it is being RESET."""
    CORRUPT = "corrupt"
    """The newest complete revolution was refused (implausible, corrupted samples, or too soon after a frame
    that failed its check bits); the next accepted one makes the state "ok" again."""
    CLOSED = "closed"
    """close() was called. Final."""


STATES = tuple(s.value for s in LidarState)

_ANY = frozenset(LidarState)
TRANSITIONS: dict[LidarState, frozenset[LidarState]] = {
    state: frozenset() if state is LidarState.CLOSED else _ANY - {state, LidarState.STARTING}
    for state in LidarState
}
"""Allowed state changes: every state may follow every other, except that nothing goes back to "starting"
(it is only the initial state) and nothing leaves "closed". Entering the current state is no change."""


class _Step(Enum):
    """The steps of the reader thread's life."""

    OPEN = "open"  # open the port; missing: back off and open again
    START = "start"  # STOP, flush, info, health (RESET), motor, SCAN; failing: back off, escalate to RECONNECT
    STREAM = "stream"  # read, decode, assemble, publish; a silence or a bad stream: START again
    RECONNECT = "reconnect"  # close the port, back off, OPEN a fresh one
    SHUTDOWN = "shutdown"  # closing: STOP, motor off, close
    DONE = "done"


_ON_CLOSING = {
    _Step.OPEN: _Step.DONE,  # no port open
    _Step.START: _Step.SHUTDOWN,
    _Step.STREAM: _Step.SHUTDOWN,
    _Step.RECONNECT: _Step.SHUTDOWN,
    _Step.SHUTDOWN: _Step.SHUTDOWN,
    _Step.DONE: _Step.DONE,
}
"""Where the life goes once close() has been asked for: a port that is open is shut down first."""

_IO_STEPS = (_Step.START, _Step.STREAM)
"""Steps whose I/O errors (OSError, serial.SerialException: an unplug, hazard 6) mean "reconnect"."""

_BROKEN_STREAM_STATE = {"lidar_silence": LidarState.STALE, "lidar_bad_frame": LidarState.RESYNCING}
"""The state a broken stream's fault kind puts the reader in while the stream is restarted."""


class _StreamBroken(Exception):
    def __init__(self, kind: str, detail: str):
        super().__init__(detail)
        self.kind = kind


@dataclass
class _Life:
    """The life loop's own counters: the current back-off, failed starts in a row, a fresh port."""

    backoff_s: float
    failures: int = 0
    fresh: bool = True
    probed: bool = False
    """The port was just opened by a probe (listened to, STOPped, GET_INFO answered)."""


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
        self._on_publish: Callable[[LidarUpdate], None] | None = None
        self._window: FovWindow | None = None
        self._window_asked: tuple[FovWindow | None] | None = None
        """A window asked for by `set_decision_window`, applied by the reader's thread at its next block."""
        self.windows: Counter[str] = Counter()
        """Decision windows: "published", and those not decided on, by fault kind."""
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._device: Device | None = None
        """The device in use, so that a crash of the thread can still close it."""
        self._events = DeviceEvents(fault=self._fault, info=self._on_info, health=self._on_health,
                                    protection_stop=self._on_protection_stop, setup=self._on_setup,
                                    fallback=self._on_fallback, warning=self._say_once)
        self._state = LidarState.STARTING
        self._generation = 0
        self._latest: LidarUpdate | None = None
        self._seq = 0
        self._period = RevolutionPeriod(settings)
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
        self.setup: LidarSetup | None = None
        """The device found and the mode its stream runs (None until the first start)."""
        self.fatal_error = ""
        """Why the reader gave up for good (a lidar.mode the device does not list); "" while it goes on."""
        self._baudrate: int | None = None
        """The baud rate the device last answered at (tried first at a reconnect)."""
        self._said: set[str] = set()
        self._silent = False
        # the stream
        self._scan = ScanStream(settings)
        self._rejects_in_row = 0
        self._missing = False
        self._steps: dict[_Step, Callable[[_Life], _Step]] = {
            _Step.OPEN: self._step_open,
            _Step.START: self._step_start,
            _Step.STREAM: self._step_stream,
            _Step.RECONNECT: self._step_reconnect,
            _Step.SHUTDOWN: self._step_shutdown,
        }

    # -- public ------------------------------------------------------------------------------------
    @property
    def state(self) -> LidarState:
        return self._state

    @property
    def generation(self) -> int:
        return self._generation

    @property
    def latest(self) -> LidarUpdate | None:
        return self._latest

    @property
    def revolution_period_s(self) -> float:
        """Measured seconds per revolution (a bounded moving average, runtime/lidar/period.py), or at first
        1 / scan_rate_hz, within the same bounds."""
        return self._period.period_s

    def start(self) -> LidarReader:
        if self._thread is not None:
            raise RuntimeError("LidarReader already started")
        self._thread = threading.Thread(target=self._run, name="lidar-reader", daemon=True)
        self._thread.start()
        return self

    def set_on_publish(self, on_publish: Callable[[LidarUpdate], None] | None) -> None:
        """Have `on_publish(update)` called in the reader's thread with each revolution as it is published,
        instead of `on_change` (state changes still call on_change): the daemon decides there, with no other
        thread to wake (docs/runtime.md "Latency"). It must not block for long: the next read waits for it."""
        self._on_publish = on_publish

    def set_decision_window(self, window: FovWindow | None) -> None:
        """Publish decision windows of `window` (a "fov" contract) instead of revolutions, from the reader
        thread's next block on (None or a full window: revolutions). Revolutions are still published until
        the first window is (one or two revolutions later), so the switch leaves no gap in the data."""
        self._window_asked = (None if window is None or window.full else window,)

    @property
    def decision_window(self) -> FovWindow | None:
        """The window the reader publishes (None: revolutions)."""
        return self._window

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
        self._transition(LidarState.CLOSED)

    def stats(self) -> dict:
        """Counters and device facts for the daemon's report."""
        return {
            "device": self.settings.device,
            "state": self._state.value,
            "info": self.info,
            "health": None if self.health is None else {"status": self.health[0], "code": self.health[1]},
            "revolutions": self.revolutions,
            "rejected_revolutions": self.rejected,
            "skipped_revolutions": self.skipped,
            "restarts": self.restarts,
            "reconnects": self.reconnects,
            "generation": self._generation,
            "bytes_read": self.bytes_read,
            "revolution_period_s": round(self._period.period_s, 6),
            "faults": dict(self.faults),
            "last_error": self.last_error,
            "motor_stopped_on_exit": self.motor_stopped_on_exit,
            "bad_checksums": self._scan.bad_frames,
            "decision_window": "revolution" if self._window is None else "fov",
            "windows": dict(self.windows),
            **_setup_stats(self.setup),
        }

    # -- state -------------------------------------------------------------------------------------
    def _transition(self, state: LidarState, why: str = "") -> None:
        """The one place `state` changes."""
        old = self._state
        if state is old:
            return
        if state not in TRANSITIONS[old]:
            if old is LidarState.CLOSED:
                return  # a thread that outlived close(): "closed" stays
            raise RuntimeError(f"lidar reader: no transition {old} -> {state}")
        self._state = state
        if why:
            self.last_error = why
        if state is LidarState.OK:
            log.info("lidar: %s -> ok", old)
        elif state is not LidarState.CLOSED:
            log.warning("lidar: %s -> %s%s", old, state, f" ({why})" if why else "")
        self._on_change()

    def _enter(self, state: LidarState, kind: str, detail: str, why: str | None = None) -> None:
        """A fault found by the life loop: count it, then change state (why: the state's reason, if not detail)."""
        self._fault(kind, detail)
        self._transition(state, detail if why is None else why)

    def _fault(self, kind: str, detail: str) -> None:
        self.faults[kind] += 1
        self.fault_log.append((time.monotonic(), kind, detail))
        self.last_error = f"{kind}: {detail}"

    def _on_info(self, info: dict) -> None:
        if self.info != info:
            fw = info.get("firmware", (0, 0))
            log.info("lidar %s: model %s, firmware %d.%02d, hardware %s, serial %s", self.settings.device,
                     info.get("model"), fw[0], fw[1], info.get("hardware"), info.get("serialnumber"))
        self.info = info

    def _on_health(self, status: str, code: int) -> None:
        self.health = (status, code)

    def _on_protection_stop(self, why: str) -> None:
        self._transition(LidarState.HEALTH_ERROR, why)

    def _say_once(self, message: str) -> None:
        """A warning about the device, logged the first time it is said."""
        if message not in self._said:
            self._said.add(message)
            log.warning("lidar %s: %s", self.settings.device, message)

    def _on_fallback(self, why: str) -> None:
        self._fault("lidar_mode_fallback", why)
        self._say_once(f"falling back to legacy SCAN: {why}")

    def _on_setup(self, setup: LidarSetup) -> None:
        if setup != self.setup:
            log.info("lidar %s: %s in %s mode (%s, %g samples/s) at %d baud%s", self.settings.device, setup.model,
                     setup.mode.name, setup.mode.format_name, setup.sample_rate_hz, setup.baudrate,
                     f"; fallback: {setup.fallback}" if setup.fallback else "")
        self.setup = setup

    def _sleep(self, seconds: float) -> bool:
        """Interruptible sleep; True if closing."""
        return self._closing.wait(seconds)

    # -- the thread's life -------------------------------------------------------------------------
    def _run(self) -> None:
        while self._serve():
            pass

    def _serve(self) -> bool:
        """The reader's life, step by step, until closed. Returns True to be started over (after a crash)."""
        s = self.settings
        life = _Life(backoff_s=s.backoff_initial_s)
        step = _Step.OPEN
        try:
            while True:
                if self._closing.is_set():
                    step = _ON_CLOSING[step]
                if step is _Step.DONE:
                    return False
                try:
                    step = self._steps[step](life)
                except (OSError, serial.SerialException) as e:  # an unplug (hazard 6)
                    if step not in _IO_STEPS:
                        raise
                    self._enter(LidarState.RECONNECTING, "lidar_disconnect", str(e), why=f"I/O error: {e}")
                    step = _Step.RECONNECT
        except Exception as e:  # a bug: keep the daemon alive, say so, and start the reader over
            log.exception("lidar reader crashed: %s: starting over", e)
            self._enter(LidarState.RECONNECTING, "lidar_reader_crash", repr(e))
            if self._device is not None:
                with contextlib.suppress(Exception):
                    self._device.close()
                self._device = None
            return not self._sleep(s.backoff_max_s)

    def _back_off(self, life: _Life) -> None:
        self._sleep(life.backoff_s)  # a close request cuts it short; the loop then sees it
        life.backoff_s = min(life.backoff_s * 2, self.settings.backoff_max_s)

    def _step_open(self, life: _Life) -> _Step:
        s = self.settings
        try:
            self._device, probed = self._open_device()
        except (OSError, serial.SerialException, ValueError) as e:
            if not self._missing:
                self._missing = True
                self._fault("lidar_missing", str(e))
                log.warning("lidar %s: cannot open (%s): retrying with back-off", s.device, e)
            self._transition(LidarState.RECONNECTING, f"device missing: {e}")
            self.last_error = f"device missing: {e}"
            self._back_off(life)
            return _Step.OPEN
        except NoAnswer as e:
            if not self._silent:
                self._silent = True
                self._fault("lidar_no_answer", str(e))
                log.warning("lidar %s: %s: retrying with back-off", s.device, e)
            self._transition(LidarState.RECONNECTING, str(e))
            self._back_off(life)
            return _Step.OPEN
        if self._missing:
            log.info("lidar %s: device is back", s.device)
        self._missing = self._silent = False
        life.failures, life.fresh, life.probed = 0, not probed, probed
        return _Step.START

    def _open_device(self) -> tuple[Device, bool]:
        """A Device on the port: at lidar.baudrate, or (0) at the first baud rate where the device answers
        GET_INFO, the one it last answered at first. Returns (device, probed: its line was listened to and
        STOPped already). Raises OSError / SerialException / ValueError (no port) and _NoAnswer."""
        s = self.settings
        if s.baudrate:
            return Device.open(s, events=self._events, interrupted=self._sleep), False
        dev, info, unasked = open_answering(s, baud_candidates(s, self._baudrate), closing=self._closing.is_set,
                                            events=self._events, interrupted=self._sleep)
        if unasked:
            self._fault("lidar_stale_stream", f"{unasked} bytes arrived unasked at start-up")
            log.warning("lidar: stale stream at start-up (%d bytes unasked): STOP and flush", unasked)
        if dev.baudrate != self._baudrate:
            log.info("lidar %s: answers at %d baud (model byte 0x%02X)", s.device, dev.baudrate, info["model"])
        self._baudrate = dev.baudrate
        return dev, True

    def _step_start(self, life: _Life) -> _Step:
        s = self.settings
        try:
            probed, life.probed = life.probed, False
            self._device.start(listen_first=life.fresh, stopped=probed)
        except ModeNotListed as e:
            self.fatal_error = f"lidar {s.device}: {e}"
            self._fault("lidar_mode_not_listed", str(e))
            log.error("%s: stopping the lidar (a configuration error)", self.fatal_error)
            self.last_error = self.fatal_error
            self._on_change()
            return _Step.SHUTDOWN
        except StartFailed as e:
            self.last_error = str(e)
            if e.answering:  # a protection stop that has not cleared yet: soon again, no escalation
                log.warning("lidar: %s: retrying", e)
                self._sleep(s.backoff_initial_s)
                return _Step.START
            life.failures += 1
            log.warning("lidar: start failed (%d/%d): %s", life.failures, s.restarts_before_reconnect, e)
            if life.failures >= s.restarts_before_reconnect:
                self._enter(LidarState.RECONNECTING, "lidar_start_failed", str(e))
                return _Step.RECONNECT
            self._back_off(life)
            return _Step.START
        life.failures, life.fresh, life.backoff_s = 0, False, s.backoff_initial_s
        self._begin_stream(self._device)
        return _Step.STREAM

    def _step_stream(self, life: _Life) -> _Step:
        try:
            self._stream(self._device)
        except _StreamBroken as e:
            self._enter(_BROKEN_STREAM_STATE[e.kind], e.kind, str(e))
            self.restarts += 1
            return _Step.START
        return _Step.SHUTDOWN  # the stream ends only when closing

    def _step_reconnect(self, life: _Life) -> _Step:
        self._device.close()  # and a fresh Device for the next port (hazard 5)
        self._device = None
        self.reconnects += 1
        self._back_off(life)
        return _Step.OPEN

    def _step_shutdown(self, life: _Life) -> _Step:
        if self._device.shutdown():
            self.motor_stopped_on_exit = True
        self._device = None
        return _Step.DONE

    # -- the stream --------------------------------------------------------------------------------
    def _begin_stream(self, device: Device) -> None:
        """A scan has started: a new generation, a fresh decoder for its format, no revolution in progress; the
        stream's bounds and checks, and the period's bounds, those of the device's setup."""
        with self._lock:
            self._generation += 1
        setup = getattr(device, "setup", None)
        if setup is None:  # a device double without a setup: legacy SCAN as configured
            self._scan.restart(LegacyScanDecoder())
        else:
            if setup != self._scan.setup:
                self._period = RevolutionPeriod(stream_settings(self.settings, setup))
            self._scan.configure(setup, make_decoder(setup.mode))
        self._rejects_in_row = 0
        self._period.restart()

    def _stream(self, device: Device) -> None:
        """Read and decode until closing (returns) or a fault (raises _StreamBroken / I/O errors)."""
        s = self.settings
        interval = s.read_interval_ms / 1000.0
        t_start = time.monotonic()
        last_data_t: float | None = None
        next_read = 0.0
        while not self._closing.is_set():
            if interval > 0:
                wait = next_read - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            data = device.read_available()
            t = time.monotonic()
            next_read = t + self._next_read_s(interval)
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

    def _next_read_s(self, interval: float) -> float:
        """Seconds to the next read: `read_interval_ms` near the start flag and the window's close (where a
        revolution completes, and a decision is due), so the sample that completes either is taken from the OS
        within that interval; up to COARSE_READ_S while the encoder is far from both (the bytes wait in the
        OS buffer, a few hundred at most). A read costs about the same fixed overhead whatever it holds, so
        most of the reader's CPU time was in the reads taken far from any event."""
        deg = self._scan.degrees_to_next_event()
        if interval <= 0 or deg is None:
            return interval
        ahead_s = (deg - FINE_READ_LEAD_DEG) / 360.0 * self._period.period_s
        return min(max(interval, ahead_s), COARSE_READ_S)

    def _feed(self, data: bytes, t: float) -> None:
        """Decode a block received at t, assemble it, publish the newest valid revolution it completes."""
        if self._window_asked is not None:
            (self._window,), self._window_asked = self._window_asked, None
            self._scan.set_window(self._window)
        fed = self._scan.feed(data, t)
        if fed.completed:
            self._take(fed.completed, t)
        if fed.windows:
            self._take_windows(fed.windows)
        if fed.bad is not None:
            raise _StreamBroken("lidar_bad_frame", fed.bad)

    def _take(self, done: list[Completed], t: float) -> None:
        """Count the revolutions a block completed, in order, and publish the newest valid one (hazard 9). A
        refused one that is the block's last puts the reader in "corrupt" at once (a stop, not a wait for the
        newest published revolution to turn stale)."""
        newest: Revolution | None = None
        self._period.completed(t, len(done), all(c.revolution is not None for c in done))
        for c in done:
            if c.revolution is None:
                if newest is not None:  # older than a refused one: never published
                    self.skipped += 1
                    newest = None
                self.rejected += 1
                self._fault(c.kind, c.why)
                log.debug("lidar: revolution refused: %s", c.why)  # the state change says it at warning
                if c.held_off:
                    continue
                self._rejects_in_row += 1
                if self._rejects_in_row >= REJECTS_BEFORE_RESTART:
                    self._rejects_in_row = 0
                    self._scan.drop()
                    raise _StreamBroken("lidar_bad_frame",
                                        f"{REJECTS_BEFORE_RESTART} refused revolutions in a row")
                continue
            self._rejects_in_row = 0
            if newest is not None:
                self.skipped += 1
            newest = c.revolution
        if newest is not None:
            if self._window is None or not self.windows["published"]:  # until the first window: no gap
                self._publish(newest)
        elif done[-1].revolution is None:
            self._transition(LidarState.CORRUPT, done[-1].why)

    def _take_windows(self, windows: tuple[Completed, ...]) -> None:
        """Count the windows a block closed and publish the newest that may be decided on."""
        newest: Revolution | None = None
        for w in windows:
            if w.revolution is None:
                self.windows[w.kind] += 1
                log.debug("lidar: window not decided on: %s", w.why)
            else:
                if newest is not None:
                    self.windows["skipped"] += 1
                newest = w.revolution
        if newest is not None:
            self.windows["published"] += 1
            self._publish(newest)

    def _publish(self, rev: Revolution) -> None:
        with self._lock:
            self._seq += 1
            self.revolutions += 1
            self._latest = upd = LidarUpdate(rev, self._seq, self._generation, time.monotonic())
        self._transition(LidarState.OK)
        if not self._ready.is_set():
            self._ready.set()
        on_publish = self._on_publish
        if on_publish is None:
            self._on_change()
        else:
            on_publish(upd)


def _setup_stats(setup: LidarSetup | None) -> dict:
    """The report's device and mode facts (None while no stream has started)."""
    if setup is None:
        keys = ("model", "firmware", "hardware", "mode", "format", "answer_type", "sample_rate_hz", "baudrate")
        return dict.fromkeys(keys) | {"fallback": ""}
    return setup.describe()
