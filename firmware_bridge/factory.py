"""`open_base("PROTOCOL:DEVICE")`: the daemon's `--base` flag, turned into a started `BaseDriver`."""

from __future__ import annotations

from typing import Any

from firmware_bridge.base import BaseDriver

PROTOCOLS = ("kobuki",)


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
    from firmware_bridge.kobuki.driver import KobukiDriver

    driver = KobukiDriver(device, **options)
    if start:
        driver.start()
    return driver
