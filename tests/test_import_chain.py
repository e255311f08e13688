"""The import chain: harness -> training -> sim -> runtime -> firmware_bridge. A package may import those to
its right, never to its left - not at the top, not lazily inside a function, not by a string. The robot's
packages (runtime, firmware_bridge) also never import the simulator's or the training stack's dependencies.

Two checks: an AST scan of every file of every package (so a lazy import on a path no test reaches is still
caught), and a fresh interpreter that runs `lidarpilot run --help` and `lidarpilot --help` and imports every
module of the robot's packages, then looks at sys.modules.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHAIN = ("harness", "training", "sim", "runtime", "firmware_bridge")
"""Left to right: each package may import only the packages after it."""
LEAN_PACKAGES = ("runtime", "firmware_bridge")
HEAVY = {"torch", "pymunk", "gymnasium", "onnx", "onnxscript", "matplotlib", "tqdm", "ray"}
"""What only the [sim]/[train] extras install: never imported by the robot's packages."""
FORBIDDEN = HEAVY | {"harness", "training", "sim"}
"""For the robot's packages: our own packages to their left, and the heavy dependencies."""


def forbidden_for(pkg: str) -> set[str]:
    """The modules `pkg` must not import: the packages to its left, plus HEAVY for the robot's packages."""
    left = set(CHAIN[: CHAIN.index(pkg)])
    return left | HEAVY if pkg in LEAN_PACKAGES else left
IMPORT_FUNCS = {"import_module", "__import__", "find_spec"}


def _package_files() -> list[Path]:
    files = []
    for pkg in CHAIN:
        found = sorted((ROOT / pkg).rglob("*.py"))
        assert found, f"no files found in {pkg}/: the scan would prove nothing"
        files += found
    return files


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) for every import statement and every import_module/__import__("...") call."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
        elif isinstance(node, ast.Call):
            fn = node.func
            name = fn.attr if isinstance(fn, ast.Attribute) else fn.id if isinstance(fn, ast.Name) else ""
            if name in IMPORT_FUNCS and node.args and isinstance(node.args[0], ast.Constant) \
                    and isinstance(node.args[0].value, str):
                out.append((node.lineno, node.args[0].value))
    return out


def test_scanner_sees_lazy_and_string_imports(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    import torch.nn\n    from sim import world\n"
                     "    importlib.import_module('pymunk')\n")
    assert {m.split(".")[0] for _, m in _imports(probe)} == {"torch", "sim", "pymunk"}


def test_chain_rule():
    assert forbidden_for("harness") == set()
    assert forbidden_for("training") == {"harness"}
    assert forbidden_for("sim") == {"harness", "training"}
    assert forbidden_for("runtime") == {"harness", "training", "sim"} | HEAVY
    assert forbidden_for("firmware_bridge") == {"harness", "training", "sim", "runtime"} | HEAVY


def test_scanner_catches_a_left_import(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("from harness.closed_loop import run_closed_loop\n")
    bad = [m for _, m in _imports(probe) if m.split(".")[0] in forbidden_for("sim")]
    assert bad == ["harness.closed_loop"]


@pytest.mark.parametrize("path", _package_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_import_to_the_left_in_source(path):
    pkg = path.relative_to(ROOT).parts[0]
    forbidden = forbidden_for(pkg)
    bad = [(line, mod) for line, mod in _imports(path) if mod.split(".")[0] in forbidden]
    assert not bad, f"{path.relative_to(ROOT)} imports {', '.join(f'{m} (line {n})' for n, m in bad)}"


PROBE = r"""
import contextlib, importlib, io, json, pkgutil, sys
from runtime.cli import main
with contextlib.redirect_stdout(io.StringIO()) as out:
    codes = [main(["run", "--help"]), main(["--help"])]
listed = out.getvalue()
mods = []
for pkg in ("runtime", "firmware_bridge"):
    p = importlib.import_module(pkg)
    for info in pkgutil.walk_packages(p.__path__, pkg + "."):
        importlib.import_module(info.name)
        mods.append(info.name)
forbidden = set(sys.argv[1].split(","))
loaded = sorted(m for m in sys.modules if m.split(".")[0] in forbidden)
print(json.dumps({"codes": codes, "loaded": loaded, "modules": mods, "help": listed}))
"""


@pytest.mark.timeout(120)
def test_cli_help_and_every_module_load_nothing_heavy():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run([sys.executable, "-c", PROBE, ",".join(sorted(FORBIDDEN))], capture_output=True,
                         text=True, cwd=ROOT, env=env, timeout=100)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["codes"] == [0, 0]
    assert out["loaded"] == [], f"loaded: {out['loaded']}"
    assert "runtime.daemon" in out["modules"] and "runtime.lidar.reader" in out["modules"]
    # --help lists the sub-commands registered by the other packages (names only, nothing loaded)
    for name in ("run", "replay", "bench", "emulate"):
        assert name in out["help"]


@pytest.mark.timeout(60)
def test_console_script_help():
    exe = Path(sys.executable).with_name("lidarpilot")
    if not exe.exists():
        pytest.skip("console script not installed in this environment (pip install -e .)")
    res = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=50)
    assert res.returncode == 0 and "emulate" in res.stdout and "bench" in res.stdout
