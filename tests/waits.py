"""Bounded polling for tests: a guard against hangs, never a timing assertion."""

from __future__ import annotations

import time
from collections.abc import Callable


def wait_until(cond: Callable[[], object], timeout_s: float = 10.0, what: str = "condition",
               poll_s: float = 0.003) -> bool:
    """Poll cond() until it is true (then True), or raise AssertionError naming `what` after timeout_s."""
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            if cond():  # one last look: the deadline may have passed while cond was becoming true
                return True
            raise AssertionError(f"{what} not reached within {timeout_s:g} s")
        time.sleep(poll_s)
    return True
