"""Mobile-base protocols behind one small interface (`BaseDriver`); Kobuki is the first."""

from firmware_bridge.base import BaseDriver, BaseState
from firmware_bridge.factory import BaseSpecError, open_base

__all__ = ["BaseDriver", "BaseSpecError", "BaseState", "open_base"]
