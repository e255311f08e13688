"""HIL: the real daemon and the real drivers against the emulated RPLidar and Kobuki on ptys.

Every test here starts `lidarpilot emulate` and `lidarpilot run` as subprocesses and judges the run from the
emulator's ground-truth log. Runs are independent processes, so a module runs its scenarios side by side
(LIDARPILOT_HIL_JOBS at once, default 5): at real time each closed loop needs ~15% of one core.

- LIDARPILOT_HIL_SPEED (default 1): emulated seconds per real second for the goal runs. The fault drills
  always run at real time: their bounds (2 revolution periods, 3 s) are met by host timeouts that are real
  time on a robot too (the Kobuki's 0.1 s contact timeout, the reader's read bounds), so speeding the
  devices up would only test the emulator's clock.
- LIDARPILOT_HIL_MODEL (default models/paper-room.onnx): the policy under test, the shipped one.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from .hil_config import MODEL


def pytest_collection_modifyitems(items):
    for item in items:
        if "tests/hil/" in str(item.fspath).replace(os.sep, "/"):
            item.add_marker(pytest.mark.hil)


@pytest.fixture(scope="session")
def model() -> Path:
    assert MODEL.is_file(), f"the shipped model {MODEL} is missing (see models/README.md)"
    return MODEL
