"""Kobuki kinematics: (v, omega) <-> BaseControl (speed mm/s, radius mm), and the wheel constants.

The forward mapping follows kobuki_core's ``DiffDrive::velocityCommands`` case for case, including its
truncation toward zero when the doubles are bounded into int16 (``static_cast<short>``):

- |omega| < 1e-4 rad/s: straight, radius 0, speed = 1000 v.
- R = 1000 v / omega mm. |v| < 1e-4 m/s or |R| <= 1 mm: spin in place, radius 1,
  speed = 1000 b omega / 2 (the wheels' speed, CCW positive).
- otherwise radius R, speed = (R + 500 b) omega for R > 0, (R - 500 b) omega for R < 0: the outer
  wheel's speed, which has the sign of v.
"""

from __future__ import annotations

import math

from firmware_bridge.kobuki.codec import INT16_MAX, INT16_MIN, BaseControl

WHEELBASE_M = 0.230
"""Wheel-to-wheel distance (kobuki_core's `bias`)."""
WHEEL_RADIUS_M = 0.035
TICK_TO_RAD = 0.002436916871363930187454
"""Wheel rotation per encoder tick (2578.33 ticks per revolution)."""
TICKS_PER_M = 1.0 / (TICK_TO_RAD * WHEEL_RADIUS_M)
"""About 11724 encoder ticks per metre of wheel travel."""

EPSILON = 1e-4


def _bound_int16(value: float) -> int:
    """kobuki_core's DiffDrive::bound: saturate to int16, else truncate toward zero."""
    if value > INT16_MAX:
        return INT16_MAX
    if value < INT16_MIN:
        return INT16_MIN
    return int(value)


def _check_finite(v_m_s: float, omega_rad_s: float) -> None:
    if not math.isfinite(v_m_s):
        raise ValueError(f"v_m_s must be a finite number, got {v_m_s!r}")
    if not math.isfinite(omega_rad_s):
        raise ValueError(f"omega_rad_s must be a finite number, got {omega_rad_s!r}")


def clamp_velocity(
    v_m_s: float, omega_rad_s: float, max_v_m_s: float, max_omega_rad_s: float
) -> tuple[float, float]:
    """Clamp each component to its symmetric limit (NaN and infinities are rejected, not clamped)."""
    _check_finite(v_m_s, omega_rad_s)
    return (
        max(-max_v_m_s, min(max_v_m_s, v_m_s)),
        max(-max_omega_rad_s, min(max_omega_rad_s, omega_rad_s)),
    )


def velocity_to_base_control(v_m_s: float, omega_rad_s: float, wheelbase_m: float = WHEELBASE_M) -> BaseControl:
    """The BaseControl kobuki_core sends for this body velocity (no velocity limits applied here)."""
    _check_finite(v_m_s, omega_rad_s)
    if abs(omega_rad_s) < EPSILON:
        return BaseControl(_bound_int16(1000.0 * v_m_s), 0)
    radius_mm = v_m_s * 1000.0 / omega_rad_s
    if abs(v_m_s) < EPSILON or abs(radius_mm) <= 1.0:
        return BaseControl(_bound_int16(1000.0 * wheelbase_m * omega_rad_s / 2.0), 1)
    if radius_mm > 0.0:
        speed_mm_s = (radius_mm + 1000.0 * wheelbase_m / 2.0) * omega_rad_s
    else:
        speed_mm_s = (radius_mm - 1000.0 * wheelbase_m / 2.0) * omega_rad_s
    return BaseControl(_bound_int16(speed_mm_s), _bound_int16(radius_mm))


def base_control_to_velocity(
    speed_mm_s: int, radius_mm: int, wheelbase_m: float = WHEELBASE_M
) -> tuple[float, float]:
    """What a Kobuki does with a BaseControl: (v_m_s, omega_rad_s). The emulator's inverse."""
    if radius_mm == 0:
        return speed_mm_s / 1000.0, 0.0
    if radius_mm == 1:
        return 0.0, 2.0 * speed_mm_s / (1000.0 * wheelbase_m)
    half_b_mm = 500.0 * wheelbase_m
    denom = radius_mm + half_b_mm if radius_mm > 0 else radius_mm - half_b_mm
    omega = speed_mm_s / denom
    return omega * radius_mm / 1000.0, omega


def wheel_speeds(v_m_s: float, omega_rad_s: float, wheelbase_m: float = WHEELBASE_M) -> tuple[float, float]:
    """(left, right) wheel ground speeds in m/s for a body velocity."""
    half = wheelbase_m / 2.0
    return v_m_s - half * omega_rad_s, v_m_s + half * omega_rad_s
