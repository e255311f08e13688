"""Bounded polling for the firmware_bridge tests."""

from __future__ import annotations

import time


def wait_until(pred, timeout_s: float = 10.0) -> bool:
    """Poll pred (a guard against hangs, not a timing assertion)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.003)
    return bool(pred())
