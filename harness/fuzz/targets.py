"""The fuzz targets: for each input the robot reads, what it may raise, how to draw a case, and what must hold.

A `Target`'s `check(case)` feeds one case to the code under test and asserts the target's properties (no NaN
reaching the network, no motion on invalid data, an accepted document means what it says, ...). It may raise
one of the target's `documented` errors (the loader's refusal); anything else it raises, AssertionError
included, is a finding. `draw(rng)` makes a case from a seeded numpy Generator (the benchmark's loop); the
property tests draw theirs with hypothesis and call the same `check`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Target", "all_targets", "mutation_count", "outcome"]


@dataclass(frozen=True)
class Target:
    name: str
    about: str
    documented: tuple[type[BaseException], ...]
    """The errors the code under test documents for bad input (empty: it must never raise)."""
    draw: Callable[[np.random.Generator], Any]
    check: Callable[[Any], None]


def mutation_count(rng: np.random.Generator) -> int:
    """How many mutations a case gets: mostly 1-4 (near a valid input), sometimes up to 24 (far from it)."""
    return int(rng.integers(1, 5)) if rng.random() < 0.8 else int(rng.integers(5, 25))


def outcome(target: Target, case: Any) -> str | BaseException:
    """'ok', the name of the documented error the case raised, or the undocumented exception itself."""
    try:
        target.check(case)
    except target.documented as e:
        return type(e).__name__
    except Exception as e:  # noqa: BLE001 - every other exception is what fuzzing looks for
        return e
    return "ok"


MODULES = ("lidar", "supervisor", "kobuki", "loaders", "record")
"""The modules of harness/fuzz that hold targets (each a TARGETS tuple), in the order they are run."""


def _targets() -> dict[str, Target]:
    found = [t for m in MODULES for t in importlib.import_module(f"harness.fuzz.{m}").TARGETS]
    return {t.name: t for t in found}


_REGISTRY: dict[str, Target] = {}


def all_targets() -> dict[str, Target]:
    """Every target by name, in a fixed order (built on first use: it imports the simulator and onnxruntime)."""
    if not _REGISTRY:
        _REGISTRY.update(_targets())
    return dict(_REGISTRY)
