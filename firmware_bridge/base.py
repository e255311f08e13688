"""`BaseDriver`: the small interface the runtime needs from a mobile base, whatever its protocol.

Frames: odometry pose is (x_m, y_m, yaw_rad) in the odometry frame fixed at connection time
(x forward at start, y left, yaw counter-clockwise). Velocities: v_m_s forward, omega_rad_s
counter-clockwise positive.

Capabilities: `max_decel_m_s2`, how hard the base is sure to brake when commanded zero; the runtime's
stopping distance rests on it (runtime/supervisor.py, docs/runtime.md "Stopping distance").
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

UNDECLARED_DECEL_M_S2 = 0.5
"""`BaseDriver.max_decel_m_s2` of a driver that does not state its base's: a cautious figure (half the
Kobuki's), so that a base nobody measured gets a longer stopping distance, not a shorter one."""


@dataclass(frozen=True)
class BaseState:
    """A snapshot of what the base last reported."""

    alive: bool = False
    """A valid feedback frame arrived within the contact timeout (Kobuki: 0.1 s)."""
    link_degraded: bool = False
    """The link is up but delivering damaged frames (Kobuki: 2 or more within 0.5 s): what does pass its
    checks may be wrong too, so the runtime must not drive on it."""
    bumper: bool = False
    cliff: bool = False
    wheel_drop: bool = False
    battery_v: float | None = None
    firmware: str | None = None
    t_last_frame_s: float | None = None
    """time.monotonic() of the last valid feedback frame."""
    detail: dict = field(default_factory=dict)
    """Protocol-specific raw fields (bumper bits, ...), for logs."""


class BaseDriver(ABC):
    """A mobile base. Implementations own their I/O thread; every method here returns promptly."""

    @abstractmethod
    def start(self) -> None:
        """Open the device and start the I/O thread (reconnecting by itself after an unplug)."""

    @abstractmethod
    def close(self) -> None:
        """Stop the base, then close the device and join the I/O thread."""

    @abstractmethod
    def send_velocity(self, v_m_s: float, omega_rad_s: float) -> float | None:
        """Set the commanded velocity; returns time.monotonic() when the bytes were written (None if the
        link is down and nothing could be written)."""

    @abstractmethod
    def stop(self) -> float | None:
        """Command zero velocity at once; same return as send_velocity."""

    @abstractmethod
    def pose(self) -> tuple[float, float, float]:
        """Latest odometry pose (x_m, y_m, yaw_rad)."""

    @abstractmethod
    def state(self) -> BaseState:
        """Latest base state (alive flag, hazards, battery, firmware)."""

    def hold_io(self, held: bool) -> None:
        """A decision starts (True) or its command was written (False): a driver whose I/O thread decodes
        feedback may let it wait meanwhile (SerialBase: the link's `hold_io`). Default: nothing."""
        return None

    @property
    def max_decel_m_s2(self) -> float:
        """The deceleration (m/s^2, > 0) the base reaches at least when commanded zero at any speed, from
        when the command is written: the supervisor's braking distance v^2 / (2 a) uses it, so it must not
        be more than the base really does (a driver states its base's figure, with its source;
        `supervisor.base_decel_m_s2` overrides it). A driver that does not: UNDECLARED_DECEL_M_S2."""
        return UNDECLARED_DECEL_M_S2

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SerialBase(BaseDriver):
    """A `BaseDriver` on a `SerialLink` (firmware_bridge/link.py) held in `self._link`: the link's counters
    as the driver's own attributes, and its I/O thread."""

    connects = property(lambda self: self._link.connects)
    link_losses = property(lambda self: self._link.link_losses)
    contact_losses = property(lambda self: self._link.contact_losses)
    damaged_frames = property(lambda self: self._link.damaged_frames)
    writes = property(lambda self: self._link.writes)

    def hold_io(self, held: bool) -> None:
        self._link.hold_io(held)

    @property
    def _thread(self) -> threading.Thread | None:
        """The I/O thread (the link's), e.g. for a CPU-time benchmark."""
        return self._link.thread

    def _open_link(self, device: str, *, name: str, baudrate: int, **timeouts: float):
        """The `SerialLink` wired to this driver's protocol: its `_on_bytes`, `_on_link_open`, `_on_link_lost`
        and `_on_contact_lost` (each base defines them), and its `log`. `timeouts` are the link's
        (contact_timeout_s, reconnect_s, read_timeout_s, write_timeout_s), which it checks."""
        from firmware_bridge.link import SerialLink  # pyserial only when a driver is made

        return SerialLink(device, on_bytes=self._on_bytes, on_open=self._on_link_open, on_lost=self._on_link_lost,
                          on_contact_lost=self._on_contact_lost, name=name, baudrate=baudrate, logger=self.log,
                          **timeouts)
