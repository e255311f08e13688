"""The RPLidar serial protocol's wire facts, shared by the host (runtime/lidar) and the emulated device (sim).

All multi-byte fields are little-endian. A request is `A5 cmd` or, with a payload, `A5 cmd size payload
checksum` (checksum = XOR of every byte before it). A response starts with a 7-byte descriptor
`A5 5A | u32: length (bits 0-29) + send mode (bits 30-31) | data type`. A legacy SCAN sample is 5 bytes:
quality and the start flag S with its inverse, the angle in 1/64 deg with a check bit, the distance in 1/4 mm.
The full tables, with their public sources, are in docs/rplidar.md.
"""

from __future__ import annotations

__all__ = [
    "SYNC", "SYNC2", "STOP", "RESET", "SCAN", "FORCE_SCAN", "EXPRESS_SCAN", "GET_INFO", "GET_HEALTH",
    "GET_SAMPLERATE", "SET_MOTOR_PWM", "COMMAND_NAMES", "TYPE_SCAN", "TYPE_EXPRESS", "TYPE_INFO", "TYPE_HEALTH",
    "TYPE_SAMPLERATE", "MODE_SINGLE", "MODE_MULTIPLE", "HEALTH_GOOD", "HEALTH_WARNING", "HEALTH_ERROR",
    "SAMPLE_LEN", "MAX_PWM", "ANGLE_Q6_MAX", "ANGLE_Q6_FULL_TURN", "DISTANCE_Q2_MAX",
]

SYNC = 0xA5
SYNC2 = 0x5A

# Request command bytes.
STOP = 0x25
RESET = 0x40
SCAN = 0x20
FORCE_SCAN = 0x21
EXPRESS_SCAN = 0x82
GET_INFO = 0x50
GET_HEALTH = 0x52
GET_SAMPLERATE = 0x59
SET_MOTOR_PWM = 0xF0

COMMAND_NAMES = {
    STOP: "STOP",
    RESET: "RESET",
    SCAN: "SCAN",
    FORCE_SCAN: "FORCE_SCAN",
    EXPRESS_SCAN: "EXPRESS_SCAN",
    GET_INFO: "GET_INFO",
    GET_HEALTH: "GET_HEALTH",
    GET_SAMPLERATE: "GET_SAMPLERATE",
    SET_MOTOR_PWM: "SET_MOTOR_PWM",
}

# Response descriptor types and modes.
TYPE_SCAN = 0x81
TYPE_EXPRESS = 0x82
TYPE_INFO = 0x04
TYPE_HEALTH = 0x06
TYPE_SAMPLERATE = 0x15
MODE_SINGLE = 0
MODE_MULTIPLE = 1

HEALTH_GOOD = 0
HEALTH_WARNING = 1
HEALTH_ERROR = 2

SAMPLE_LEN = 5
MAX_PWM = 1023
ANGLE_Q6_MAX = (1 << 15) - 1  # b1 carries 7 bits, b2 8 bits
DISTANCE_Q2_MAX = (1 << 16) - 1
ANGLE_Q6_FULL_TURN = 360 * 64
"""An angle field at or above this is no angle a device sends (a corrupted or misaligned frame)."""
