"""Reading an input file the user named, without trusting what the name points at.

`--model /dev/zero` once read until the OOM killer stopped it, and opening a FIFO blocks until something
writes to it. Every file the daemon and its tools read as input (model, config, world, flight record) goes
through here: the path is `stat`ed first and refused unless it is a regular file (a device, a FIFO, a
socket or a directory is never opened: opening a serial device can already toggle its control lines), then
opened with O_NONBLOCK (so a FIFO swapped in after the check cannot block the open) and checked again on
the open descriptor; `read_bounded` reads at most `max_bytes + 1` bytes, so a file that grows while it is
read is still bounded. Errors are `InputFileError` with a short reason; callers add the file's role and
path ("model m.onnx: not a regular file (a character device)").
"""

from __future__ import annotations

import os
import stat
from typing import Any, BinaryIO

import tomllib

__all__ = ["InputFileError", "InputFileMissing", "TomlError", "open_regular", "read_bounded", "parse_toml",
           "describe_size", "file_kind"]


class InputFileError(ValueError):
    """An input path that is missing, unreadable, not a regular file or too large (the reason, no path)."""


class InputFileMissing(InputFileError):
    """The path names nothing (a caller may suggest what it expected instead)."""


class TomlError(ValueError):
    """Text tomllib refuses, in any of its ways (the reason; callers add "not valid TOML" and the file)."""


def parse_toml(text: str) -> dict[str, Any]:
    """tomllib.loads, every refusal a TomlError: a syntax error, and the plain ValueError of an integer too
    long to convert or the RecursionError of arrays nested too deep, which tomllib does not turn into one."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise TomlError(str(e)) from None
    except (ValueError, RecursionError) as e:
        raise TomlError(f"{type(e).__name__}: {str(e)[:200]}") from None


_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISSOCK, "a socket"),
)


def file_kind(mode: int) -> str:
    """What a stat mode is, for messages: 'a directory', 'a FIFO', ..."""
    return next((name for test, name in _KINDS if test(mode)), "not a plain file")


def _refuse_irregular(mode: int) -> None:
    if not stat.S_ISREG(mode):
        raise InputFileError(f"not a regular file ({file_kind(mode)})")


def _call(fn, *args):
    try:
        return fn(*args)
    except FileNotFoundError:
        raise InputFileMissing("file not found") from None
    except OSError as e:
        raise InputFileError(f"cannot read: {e.strerror or e}") from None
    except ValueError as e:  # an embedded NUL byte (a TOML string can hold one)
        raise InputFileError(f"cannot read: {e}") from None


def open_regular(path: str | os.PathLike) -> BinaryIO:
    """Open `path` for binary reading if, and only if, it is a regular file (symbolic links followed)."""
    _refuse_irregular(_call(os.stat, path).st_mode)
    fd = _call(os.open, path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        _refuse_irregular(os.fstat(fd).st_mode)  # the path may have been swapped since the stat
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def describe_size(n_bytes: int) -> str:
    """1048576 -> '1 MiB', 1500 -> '1500 bytes' (for limits in messages)."""
    for unit, size in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n_bytes >= size and n_bytes % size == 0:
            return f"{n_bytes // size} {unit}"
    return f"{n_bytes} bytes"


def read_bounded(path: str | os.PathLike, max_bytes: int, limit_name: str) -> bytes:
    """The whole content of a regular file of at most `max_bytes` bytes; `limit_name` names the limit."""
    with open_regular(path) as f:
        try:
            data = f.read(max_bytes + 1)
        except OSError as e:
            raise InputFileError(f"cannot read: {e.strerror or e}") from None
    if len(data) > max_bytes:
        raise InputFileError(f"larger than {describe_size(max_bytes)} ({limit_name}): refused")
    return data
