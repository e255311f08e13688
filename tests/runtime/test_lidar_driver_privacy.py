"""No module of runtime/lidar touches the `rplidar` driver's private attributes (issue 10).

The names are read from the installed driver itself: every `_name` it defines (module functions and
constants, methods, instance attributes) plus the internal state it keeps in public-looking attributes
(`scanning`, `express_trame`, `express_data`). An attribute access `x.<name>` with x other than `self`, an
import of such a name from `rplidar`, or a getattr/setattr/hasattr by that name fails the test. The tests may
still call `rplidar._process_scan`, as the oracle the decoder is compared with.
"""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import rplidar

ROOT = Path(__file__).resolve().parents[2]
LIDAR = ROOT / "runtime" / "lidar"
DRIVER_STATE = {"scanning", "express_trame", "express_data"}
"""Instance attributes the driver keeps as its own state, though their names carry no underscore."""


def _driver_private_names() -> set[str]:
    tree = ast.parse(inspect.getsource(rplidar))
    names = set(DRIVER_STATE)
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "self":
            names.add(node.attr)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            names.add(node.id)
    return {n for n in names if n in DRIVER_STATE or (n.startswith("_") and not n.startswith("__"))}


PRIVATE = _driver_private_names()


def violations(source: str, filename: str = "<src>") -> list[str]:
    out = []
    for node in ast.walk(ast.parse(source, filename=filename)):
        if isinstance(node, ast.Attribute) and node.attr in PRIVATE:
            if not (isinstance(node.value, ast.Name) and node.value.id == "self"):
                out.append(f"{filename}:{node.lineno}: .{node.attr}")
        elif isinstance(node, ast.ImportFrom) and node.module == "rplidar":
            out += [f"{filename}:{node.lineno}: from rplidar import {a.name}" for a in node.names
                    if a.name in PRIVATE or a.name == "*"]
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) \
                and node.func.id in ("getattr", "setattr", "hasattr", "delattr") and len(node.args) >= 2 \
                and isinstance(node.args[1], ast.Constant) and node.args[1].value in PRIVATE:
            out.append(f"{filename}:{node.lineno}: {node.func.id}(..., {node.args[1].value!r})")
    return out


def test_the_names_are_the_drivers():
    assert {"_serial", "_send_cmd", "_read_response", "_read_descriptor", "_process_scan", "scanning"} <= PRIVATE


def test_the_scan_catches_what_the_old_reader_did():
    old = "drv._serial = GuardedSerial(drv._serial)\ndrv._send_cmd(rplidar.RESET_BYTE)\ndrv.scanning[0] = False\n"
    assert len(violations(old)) == 4
    assert violations("from rplidar import _process_scan\ngetattr(drv, '_serial')\n")
    assert not violations("self._serial = None\nrplidar.RPLidarException\n")


def test_no_module_of_runtime_lidar_touches_driver_internals():
    files = sorted(LIDAR.rglob("*.py"))
    assert len(files) >= 6, "runtime/lidar not found: the scan would prove nothing"
    found = [v for f in files for v in violations(f.read_text(encoding="utf-8"), str(f.relative_to(ROOT)))]
    assert not found, "runtime/lidar touches private attributes of the rplidar driver:\n" + "\n".join(found)
