"""Calling a reader on a FIFO from a test without the test hanging when the reader blocks on the open."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from pathlib import Path

import pytest


def error_from_call_on_fifo(fn: Callable[[], object], fifo: Path, timeout_s: float = 30.0) -> BaseException | None:
    """Run fn() in a thread and return what it raised (None if nothing). If it is still blocked after timeout_s
    (opening a FIFO for reading waits for a writer), open the FIFO for writing so that it ends, and fail."""
    outcome: list[BaseException | None] = []

    def call() -> None:
        try:
            fn()
            outcome.append(None)
        except BaseException as e:  # noqa: BLE001 - handed to the test's thread
            outcome.append(e)

    t = threading.Thread(target=call, daemon=True)
    t.start()
    t.join(timeout=timeout_s)
    if t.is_alive():
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        t.join(timeout=timeout_s)
        pytest.fail(f"blocked for {timeout_s:g} s opening the FIFO {fifo}")
    return outcome[0]
