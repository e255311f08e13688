"""The daemon phones nobody: run for real under a fresh, empty HOME with every variable that would turn
onnxruntime's telemetry off removed from its environment, it opens no socket and writes nothing under HOME.

What onnxruntime 1.32 does without ORT_DISABLE_TELEMETRY (measured here): at once it writes a device id and
an event database under ~/.cache/Microsoft/DeveloperTools/.onnxruntime/; from ~9 s on it opens sockets (DNS,
then the collector), again every few seconds. The HOME check fails at once on a daemon that does not set the
variable itself; the socket check samples /proc/PID/fd throughout the run.
"""

from __future__ import annotations

import ast
import contextlib
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.policy_models import make_goal_seeking_model
from tests.runtime.live_loop import LiveLoop

pytestmark = [pytest.mark.timeout(120), pytest.mark.hil]

ROOT = Path(__file__).resolve().parents[2]
TELEMETRY_OFF_VARS = ("ORT_DISABLE_TELEMETRY", "ORT_RUNNING_UNIT_TESTS", "CI", "GITHUB_ACTIONS", "GITLAB_CI",
                      "TF_BUILD", "SYSTEM_TEAMFOUNDATIONCOLLECTIONURI", "JENKINS_URL", "TRAVIS", "CIRCLECI",
                      "BUILDKITE")
"""Each of these, when set, keeps onnxruntime's telemetry quiet (the names are in its library): all removed,
so that only what the daemon does itself is tested."""


def bare_env(home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in TELEMETRY_OFF_VARS and not k.startswith("XDG_")}
    env["HOME"] = str(home)
    return env


def fd_targets(pid: int) -> list[str] | None:
    """Where each open descriptor of `pid` points (None once the process is gone)."""
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return None
    out = []
    for fd in fds:
        with contextlib.suppress(OSError):  # closed between the listing and the readlink
            out.append(os.readlink(f"/proc/{pid}/fd/{fd}"))
    return out


def files_under(root: Path) -> list[str]:
    return sorted(str(Path(d, f).relative_to(root)) for d, dirs, files in os.walk(root) for f in files + dirs)


def test_the_daemon_opens_no_socket_and_writes_nothing_under_home(tmp_path):
    model = make_goal_seeking_model(tmp_path / "g.onnx")
    home = tmp_path / "home"
    home.mkdir()
    with LiveLoop(tmp_path / "loop") as loop:
        d = loop.start(model, env=bare_env(home), args=["--max-decisions", "10"])
        samples, sockets = 0, set()
        while d.proc.poll() is None:
            targets = fd_targets(d.pid)
            if targets is not None:
                samples += 1
                sockets |= {t for t in targets if t.startswith("socket:")}
            time.sleep(0.01)
        rc = d.wait()
    assert rc == 0, d.stderr
    assert d.report()["decisions"] == 10, "it ran: policy loaded, devices open, decisions made"
    assert samples >= 20, f"only {samples} samples of /proc/{d.pid}/fd"
    assert sockets == set(), f"sockets opened: {sorted(sockets)}"
    assert files_under(home) == [], "written under HOME"


@pytest.mark.parametrize("module", ["runtime", "runtime.cli", "runtime.policy"])
def test_importing_the_runtime_turns_telemetry_off_before_onnxruntime_loads(module, tmp_path):
    code = (f"import {module}, os, sys; "
            "print(os.environ.get('ORT_DISABLE_TELEMETRY'), 'onnxruntime' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], env=bare_env(tmp_path), cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    value, ort_loaded = r.stdout.split()
    assert value == "1", f"import {module}: ORT_DISABLE_TELEMETRY={value}"
    if module == "runtime.policy":
        assert ort_loaded == "True"


def test_a_value_the_user_set_is_kept(tmp_path):
    env = dict(bare_env(tmp_path), ORT_DISABLE_TELEMETRY="0")
    r = subprocess.run([sys.executable, "-c", "import runtime, os; print(os.environ['ORT_DISABLE_TELEMETRY'])"],
                       env=env, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "0"


def test_every_module_that_imports_onnxruntime_comes_through_runtime_first():
    """Outside runtime/ (whose package __init__ runs first anyway), a module that imports onnxruntime must
    import something from runtime at its top level, so that the variable is set before onnxruntime loads."""
    offenders = []
    for pkg in ("training", "harness", "sim", "firmware_bridge"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            tree = ast.parse(path.read_text(), str(path))
            names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
            names |= {(n.module or "").split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
            if "onnxruntime" not in names:
                continue
            runtime_at = _first(tree, "runtime")
            if runtime_at == NONE or _first(tree, "onnxruntime") < runtime_at:
                offenders.append(str(path.relative_to(ROOT)))
    assert offenders == []


NONE = 1 << 30


def _first(tree: ast.Module, root: str) -> int:
    """Line of the first top-level import of package `root` (NONE if there is none)."""
    for n in tree.body:
        mods = ([a.name for a in n.names] if isinstance(n, ast.Import)
                else [n.module or ""] if isinstance(n, ast.ImportFrom) else [])
        if any(m.split(".")[0] == root for m in mods):
            return n.lineno
    return NONE
