"""`open_base("PROTOCOL:DEVICE")`: the daemon's `--base` flag, turned into a started `BaseDriver`."""

from __future__ import annotations

import importlib
from typing import Any

from firmware_bridge.base import BaseDriver

BASES = {
    "kobuki": "firmware_bridge.kobuki.driver:KobukiDriver",
}
"""Protocol name -> "module:Class" of its `BaseDriver`, imported only when that protocol is opened (a driver
pulls in pyserial). A new base is one line here; its module lives under firmware_bridge/."""
PROTOCOLS = tuple(BASES)


class BaseSpecError(ValueError):
    """A --base value that names no known protocol or no device."""


def open_base(spec: str, *, start: bool = True, **options: Any) -> BaseDriver:
    """Make the driver for `spec` ("kobuki:/dev/kobuki", "kobuki:socket://host:port", ...).

    Only the first colon separates the protocol, so DEVICE may itself be a URL. Keyword options go to
    the driver's constructor. The driver is started (its I/O thread runs; a device that is not there
    yet is retried, not an error) unless start=False; `start()` is idempotent either way.
    """
    if not isinstance(spec, str) or ":" not in spec:
        raise BaseSpecError(f"--base {spec!r}: expected PROTOCOL:DEVICE, e.g. kobuki:/dev/kobuki "
                            f"(protocols: {', '.join(PROTOCOLS)})")
    protocol, device = spec.split(":", 1)
    protocol = protocol.strip().lower()
    if protocol not in PROTOCOLS:
        raise BaseSpecError(f"--base {spec!r}: unknown base protocol {protocol!r} "
                            f"(known: {', '.join(PROTOCOLS)})")
    if not device.strip():
        raise BaseSpecError(f"--base {spec!r}: no device after '{protocol}:'")
    driver = driver_class(protocol)(device, **options)
    if start:
        driver.start()
    return driver


def driver_class(protocol: str) -> type[BaseDriver]:
    """The `BaseDriver` class registered for `protocol` in BASES (imported now)."""
    module, _, name = BASES[protocol].partition(":")
    if module.split(".")[0] != "firmware_bridge":  # the robot's code loads only its own package
        raise ImportError(f"base {protocol!r}: {module!r} is outside firmware_bridge")
    return getattr(importlib.import_module(module), name)
