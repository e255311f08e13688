"""Settings of the HIL suite (see conftest.py), importable by its test modules."""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MODEL = Path(os.environ.get("LIDARPILOT_HIL_MODEL", ROOT / "models" / "paper-room.onnx"))
SPEED = float(os.environ.get("LIDARPILOT_HIL_SPEED", "1"))
JOBS = max(1, int(os.environ.get("LIDARPILOT_HIL_JOBS", "5")))
GOAL_RADIUS_M = 0.2
"""The paper preset's goal radius (docs/paper.md): a goal counts when the true pose is within it."""


def tail(text: str, n: int = 25) -> str:
    return "".join(text.splitlines(True)[-n:])
