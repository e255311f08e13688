"""Soft real time, made explicit and small (after openpilot's common/realtime.py).

- `config_realtime_process(priority, cpus)`: SCHED_FIFO and CPU affinity where permitted; where not, it
  returns warnings instead of failing (an unprivileged daemon, a container, a laptop).
- `GcControl`: the collector out of the hot path. 'freeze' moves everything alive after start-up into the
  permanent generation and collects only between decisions, 'disable' never collects, 'normal' leaves it.
"""

from __future__ import annotations

import gc
import logging
import os

__all__ = ["config_realtime_process", "GcControl"]

log = logging.getLogger("lidarpilot.realtime")


def config_realtime_process(priority: int | None = None, cpus: tuple[int, ...] | list[int] = ()) -> list[str]:
    """Pin to `cpus` and ask for SCHED_FIFO at `priority`; returns a warning per step not permitted."""
    warnings: list[str] = []
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
        except (OSError, ValueError, AttributeError) as e:
            warnings.append(f"CPU affinity {sorted(cpus)} not applied: {getattr(e, 'strerror', None) or e}")
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        except (OSError, ValueError, AttributeError) as e:
            warnings.append(
                f"SCHED_FIFO priority {priority} not applied: {getattr(e, 'strerror', None) or e} "
                "(needs CAP_SYS_NICE or an rtprio limit, e.g. LimitRTPRIO= in the systemd unit)"
            )
    for w in warnings:
        log.warning("%s; running without it", w)
    return warnings


class GcControl:
    """Keep garbage collection out of the decision path.

    mode 'freeze': after start-up call `start()` (gc.freeze + automatic collection off), then `idle()`
    between decisions runs a young-generation collection when enough objects were allocated. 'disable':
    automatic collection off, never collected. 'normal': untouched.
    """

    def __init__(self, mode: str = "freeze", *, idle_threshold: int = 700):
        if mode not in ("normal", "freeze", "disable"):
            raise ValueError(f"gc mode must be 'normal', 'freeze' or 'disable', got {mode!r}")
        self.mode = mode
        self.idle_threshold = idle_threshold
        self.collections = 0
        self._was_enabled = gc.isenabled()

    def start(self) -> None:
        if self.mode == "normal":
            return
        gc.collect()
        if self.mode == "freeze":
            gc.freeze()
        gc.disable()

    def idle(self) -> None:
        """Call when the loop has time (just after a command was written)."""
        if self.mode != "freeze":
            return
        if gc.get_count()[0] >= self.idle_threshold:
            self.collections += 1
            # young objects every time; older generations now and then (cycles promoted out of
            # generation 0 would otherwise never be freed with automatic collection off)
            gen = 2 if self.collections % 100 == 0 else 1 if self.collections % 10 == 0 else 0
            gc.collect(gen)

    def stop(self) -> None:
        if self.mode == "freeze":
            gc.unfreeze()
        if self._was_enabled:
            gc.enable()
