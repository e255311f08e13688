"""Write a JSON file atomically: a temp file beside it, then a rename; never a temp file left behind.

The daemon's report is read by systemd units, benchmarks and tests while a new run may be starting, so a
reader sees the old file or the new one, never half of one. If anything fails (disk full, a file size limit,
a directory that turned read-only, a value json cannot encode) the temp file is removed and the error is
raised to the caller, who logs it.
"""

from __future__ import annotations

import contextlib
import json
import os
from typing import Any

__all__ = ["write_json_atomic", "temp_path"]


def temp_path(path: str | os.PathLike) -> str:
    """The temp file `write_json_atomic` uses for `path` (in the same directory, so the rename is atomic)."""
    return f"{os.fspath(path)}.tmp.{os.getpid()}"


def write_json_atomic(path: str | os.PathLike, obj: Any, **dump_kw: Any) -> None:
    """json.dump(obj) into `path` via a temp file + os.replace; on any failure the temp file is removed and
    the exception re-raised (OSError for I/O, TypeError/ValueError for what json cannot encode)."""
    tmp = temp_path(path)
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(obj, f, **dump_kw)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
