"""A running `lidarpilot emulate` that several real `lidarpilot run` processes can be started against, one after
another, each with its own environment and limits (signals, file size limits, a fresh HOME).

harness/closed_loop.py runs one emulator and one daemon to the end; these tests need to act on the daemon
while it runs (send a signal at a chosen moment, read /proc/PID), and to reuse one emulator for several
daemons (the emulator's start-up is most of a run's cost). Ground truth is the emulator's --log, as there.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

from harness.closed_loop import GroundTruth, lidarpilot_cmd, read_first_line, terminate, world_to_odom
from tests.waits import wait_until

START = (-1.4, 0.0, 0.0)
"""West of the paper world's centre, facing east: the strip y = 0 between the four cylinders is free."""
GOAL_WORLD = (1.4, 0.0)


class Daemon:
    """One `lidarpilot run` process; its stderr is collected by a thread."""

    def __init__(self, proc: subprocess.Popen, report: Path, record: Path | None):
        self.proc, self.report_path, self.record_path = proc, report, record
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()

    def _pump(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line)

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def stderr(self) -> str:
        return "".join(self.lines)

    def logged(self, text: str) -> bool:
        return any(text in ln for ln in self.lines)

    def wait(self, timeout_s: float = 60.0) -> int:
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"daemon did not exit within {timeout_s:g} s:\n{self.stderr}") from None
        self._t.join(5)
        return rc

    def report(self) -> dict:
        return json.loads(self.report_path.read_text())


class LiveLoop:
    """`lidarpilot emulate` on ptys (the paper world, START), with a ground-truth log; a context manager."""

    def __init__(self, workdir: Path, *, faults: Sequence[str] = (), speed: float = 1.0):
        self.work = Path(workdir)
        self.work.mkdir(parents=True, exist_ok=True)
        self.log = self.work / "truth.jsonl"
        cmd = lidarpilot_cmd() + ["emulate", "--world", "paper", "--pose=" + ",".join(map(str, START)),
                                  "--speed", f"{speed:g}", "--log", str(self.log)]
        for f in faults:
            cmd += ["--fault", f]
        self.emu = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                    env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self._emu_err: list[str] = []
        threading.Thread(target=lambda: self._emu_err.extend(self.emu.stderr), daemon=True).start()
        try:
            self.paths = json.loads(read_first_line(self.emu, 30.0))
        except BaseException:
            self.close()
            raise
        self.daemons: list[Daemon] = []

    def __enter__(self) -> LiveLoop:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _kill_running(self) -> None:
        for d in getattr(self, "daemons", []):
            if d.proc.poll() is None:
                d.proc.kill()
                d.proc.wait()

    def close(self) -> None:
        self._kill_running()
        if self.emu.poll() is None:
            terminate(self.emu)

    def start(self, model: Path, *, name: str = "d", args: Sequence[str] = (), env: dict | None = None,
              preexec_fn: Callable[[], None] | None = None, record: bool = False) -> Daemon:
        """Start a daemon against the emulator (goal: GOAL_WORLD in its odometry frame at START); one left
        running by a test that failed is killed first (they would share the devices)."""
        self._kill_running()
        report = self.work / f"{name}.report.json"
        rec = self.work / f"{name}.record.jsonl" if record else None
        gx, gy = world_to_odom(START, GOAL_WORLD)
        cmd = lidarpilot_cmd() + ["run", "--model", str(model), "--lidar", self.paths["lidar"],
                                  "--base", f"kobuki:{self.paths['base']}", f"--goal={gx:.4f},{gy:.4f}",
                                  "--report", str(report), *args]
        if rec is not None:
            cmd += ["--record", str(rec)]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                env=dict(os.environ if env is None else env, PYTHONUNBUFFERED="1"),
                                preexec_fn=preexec_fn)
        d = Daemon(proc, report, rec)
        self.daemons.append(d)
        return d

    def truth(self) -> GroundTruth:
        return GroundTruth.from_log(self.log)

    def events(self, prefix: str = "") -> list[str]:
        return [e for _, e in self.truth().events if e.startswith(prefix)]

    def wait_for_event(self, prefix: str, count: int, timeout_s: float = 20.0) -> None:
        """Until the log holds `count` events starting with `prefix` (the log is flushed every 50 ms)."""
        wait_until(lambda: len(self.events(prefix)) >= count, timeout_s, f"{count} x {prefix!r} in the log",
                   poll_s=0.02)

    def moving_since(self, n_lines: int) -> bool:
        """A motion command in the log after its first n_lines lines."""
        t = self.truth()
        return any(abs(v) > 1e-9 or abs(w) > 1e-9 for v, w in zip(t.v_cmd[n_lines:], t.omega_cmd[n_lines:]))

    def lines(self) -> int:
        return len(self.truth().t)


def handlers_installed(pid: int, signals: Sequence[signal.Signals]) -> bool:
    """Whether process `pid` catches every one of `signals` (SigCgt in /proc/PID/status)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    caught = int(next(ln.split()[1] for ln in status.splitlines() if ln.startswith("SigCgt:")), 16)
    return all(caught >> (int(s) - 1) & 1 for s in signals)


def tmp_files(directory: Path) -> list[str]:
    return sorted(p.name for p in Path(directory).iterdir() if ".tmp." in p.name)
