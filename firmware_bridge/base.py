"""`BaseDriver`: the small interface the runtime needs from a mobile base, whatever its protocol.

Frames: odometry pose is (x_m, y_m, yaw_rad) in the odometry frame fixed at connection time
(x forward at start, y left, yaw counter-clockwise). Velocities: v_m_s forward, omega_rad_s
counter-clockwise positive.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field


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
