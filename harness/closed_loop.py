"""The whole robot closed over emulated serial devices, run as a user would run it.

`lidarpilot emulate` (RPLidar + Kobuki on ptys, one simulated robot in one world) and `lidarpilot run` (the
daemon) are started as separate processes; the simulated robot moves only because the daemon's bytes told
the emulated base to. The emulator's `--log` is the ground truth. Used by `make demo`, the HIL tests
(tests/hil/) and `lidarpilot bench hil`.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["ClosedLoopResult", "GroundTruth", "run_closed_loop", "world_to_odom", "lidarpilot_cmd", "read_first_line",
           "terminate"]


def lidarpilot_cmd() -> list[str]:
    """The console script of this environment (falls back to running the module)."""
    exe = Path(sys.executable).with_name("lidarpilot")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("lidarpilot")
    return [found] if found else [sys.executable, "-c", "import sys; from runtime.cli import main; sys.exit(main())"]


def world_to_odom(start_pose: Sequence[float], xy: Sequence[float]) -> tuple[float, float]:
    """A world-frame point in the odometry frame fixed at start-up (x forward, y left of the start pose)."""
    x0, y0, yaw0 = start_pose
    dx, dy = xy[0] - x0, xy[1] - y0
    c, s = math.cos(-yaw0), math.sin(-yaw0)
    return c * dx - s * dy, s * dx + c * dy


@dataclass
class GroundTruth:
    """What the emulator's log says happened."""

    t: list[float] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    v_cmd: list[float] = field(default_factory=list)
    omega_cmd: list[float] = field(default_factory=list)
    collision: list[bool] = field(default_factory=list)
    events: list[tuple[float, str]] = field(default_factory=list)

    @classmethod
    def from_log(cls, path: Path) -> GroundTruth:
        gt = cls()
        if not path.exists():
            return gt
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by SIGTERM
            gt.t.append(rec["t"])
            gt.x.append(rec["x"])
            gt.y.append(rec["y"])
            gt.yaw.append(rec["yaw"])
            gt.v_cmd.append(rec.get("v_cmd", 0.0))
            gt.omega_cmd.append(rec.get("omega_cmd", 0.0))
            gt.collision.append(bool(rec.get("collision", False)))
            gt.events += [(rec["t"], e) for e in rec.get("events", [])]
        return gt

    @property
    def collisions(self) -> int:
        return sum(1 for a, b in zip([False] + self.collision, self.collision) if b and not a)

    def goals_reached(self, goals_world: Sequence[Sequence[float]], radius_m: float) -> list[float]:
        """Times at which each goal, in order, was reached by the true pose."""
        times, k = [], 0
        for t, x, y in zip(self.t, self.x, self.y):
            if k < len(goals_world) and math.hypot(x - goals_world[k][0], y - goals_world[k][1]) <= radius_m:
                times.append(t)
                k += 1
        return times

    def path_length_m(self) -> float:
        return sum(math.hypot(x1 - x0, y1 - y0) for x0, y0, x1, y1 in
                   zip(self.x, self.y, self.x[1:], self.y[1:]))


@dataclass
class ClosedLoopResult:
    goals_world: list[tuple[float, float]]
    goal_times_s: list[float]
    truth: GroundTruth
    report: dict
    daemon_rc: int | None
    daemon_stderr: str
    emulator_stderr: str
    wall_s: float
    workdir: Path
    lidar_path: str = ""
    base_path: str = ""
    stop_sent_s: float | None = None
    """Seconds after the daemon's start at which this harness sent it SIGTERM (stop_after_s or timeout_s);
    None if the daemon ended the run by itself (an emulator that exits first counts as a stop sent then)."""

    @property
    def goals_reached(self) -> int:
        return len(self.goal_times_s)


def run_closed_loop(
    model: str | Path,
    goals_world: Sequence[Sequence[float]],
    *,
    world: str = "paper",
    start_pose: Sequence[float] = (-1.4, -1.4, 0.785),
    seed: int = 0,
    speed: float = 1.0,
    faults: Sequence[str] = (),
    timeout_s: float = 120.0,
    goal_radius_m: float = 0.2,
    workdir: str | Path | None = None,
    daemon_args: Sequence[str] = (),
    emulator_args: Sequence[str] = (),
    exit_on_goal: bool = True,
    stop_after_s: float | None = None,
    on_progress=None,
    on_tick: Callable[[subprocess.Popen, float], None] | None = None,
) -> ClosedLoopResult:
    """Start the emulators and the daemon, wait for the daemon to finish (or time out), return the truth.

    goals_world are world-frame points; the daemon gets them in its odometry frame. stop_after_s sends the
    daemon SIGTERM after that much wall time (for fault drills that do not end on the goal). on_progress gets
    each line the daemon writes on stderr (from a reader thread); on_tick(daemon, seconds since its start) is
    called about every 50 ms while the daemon runs, from this thread, until this harness sends SIGTERM (the
    soak benchmark samples /proc there, and not the shutdown).
    """
    work = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="lidarpilot-loop-"))
    work.mkdir(parents=True, exist_ok=True)
    log = work / "truth.jsonl"
    report = work / "report.json"
    lp = lidarpilot_cmd()
    emu_cmd = lp + [
        "emulate", "--world", world, "--pose=" + ",".join(f"{v:.6f}" for v in start_pose),
        "--seed", str(seed), "--speed", f"{speed:g}", "--log", str(log),
    ]
    for f in faults:
        emu_cmd += ["--fault", f]
    emu_cmd += list(emulator_args)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    t0 = time.monotonic()
    emu = subprocess.Popen(emu_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    emu_err: list[str] = []
    threading.Thread(target=lambda: emu_err.extend(emu.stderr), daemon=True).start()
    daemon = None
    daemon_err: list[str] = []
    stop_sent_s = None
    try:
        first = read_first_line(emu, 30.0)
        paths = json.loads(first)
        goals_odom = [world_to_odom(start_pose, g) for g in goals_world]
        run_cmd = lp + [
            "run", "--model", str(model), "--lidar", paths["lidar"], "--base", f"kobuki:{paths['base']}",
            "--report", str(report),
        ]
        for gx, gy in goals_odom:
            run_cmd.append(f"--goal={gx:.4f},{gy:.4f}")  # '=': a goal like -0.5,1 is not an option
        if exit_on_goal:
            run_cmd.append("--exit-on-goal")
        run_cmd += list(daemon_args)
        daemon = subprocess.Popen(run_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)

        def pump():
            for line in daemon.stderr:
                daemon_err.append(line)
                if on_progress:
                    on_progress(line.rstrip())

        threading.Thread(target=pump, daemon=True).start()
        t_daemon = time.monotonic()
        deadline = t_daemon + timeout_s
        stop_at = t_daemon + stop_after_s if stop_after_s else None
        while daemon.poll() is None and time.monotonic() < deadline:
            if stop_at and time.monotonic() >= stop_at:
                daemon.send_signal(signal.SIGTERM)
                stop_sent_s = time.monotonic() - t_daemon
                stop_at = None
            if emu.poll() is not None:
                break
            if on_tick is not None and stop_sent_s is None:
                on_tick(daemon, time.monotonic() - t_daemon)
            time.sleep(0.05)
        if daemon.poll() is None:
            if stop_sent_s is None:
                stop_sent_s = time.monotonic() - t_daemon
            terminate(daemon)
    finally:
        if daemon is not None and daemon.poll() is None:
            daemon.kill()
            daemon.wait()
        if emu.poll() is None:
            terminate(emu)
    time.sleep(0.05)
    truth = GroundTruth.from_log(log)
    rep = json.loads(report.read_text()) if report.exists() else {}
    return ClosedLoopResult(
        goals_world=[tuple(g) for g in goals_world],
        goal_times_s=truth.goals_reached(goals_world, goal_radius_m),
        truth=truth,
        report=rep,
        daemon_rc=daemon.returncode if daemon is not None else None,
        daemon_stderr="".join(daemon_err),
        emulator_stderr="".join(emu_err),
        wall_s=time.monotonic() - t0,
        workdir=work,
        lidar_path=paths.get("lidar", "") if "paths" in locals() else "",
        base_path=paths.get("base", "") if "paths" in locals() else "",
        stop_sent_s=stop_sent_s,
    )


def terminate(proc: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """SIGTERM (the daemon's and the emulator's clean exit: zero command, report, ptys closed), then SIGKILL
    if it has not exited within timeout_s; returns once it has exited."""
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def read_first_line(proc: subprocess.Popen, timeout_s: float) -> str:
    """The first line a child prints on stdout (the emulator's device paths), or RuntimeError after timeout_s."""
    box: list[str] = []
    th = threading.Thread(target=lambda: box.append(proc.stdout.readline()), daemon=True)
    th.start()
    th.join(timeout_s)
    if not box or not box[0].strip():
        raise RuntimeError(f"emulator printed no device paths within {timeout_s:.0f} s (rc={proc.poll()})")
    return box[0]


def plot_trajectory(result: ClosedLoopResult, world, out_png: Path, title: str = "") -> Path:
    """The true trajectory over the world, goals and collisions marked (needs matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    from sim.world.draw import draw_world

    fig, ax = plt.subplots(figsize=(6, 6 * world.height_m / world.width_m))
    draw_world(ax, world)
    gt = result.truth
    ax.plot(gt.x, gt.y, "-", color="tab:blue", lw=1.5, label="true trajectory")
    if gt.x:
        ax.plot(gt.x[0], gt.y[0], "o", color="tab:blue", label="start")
    for i, g in enumerate(result.goals_world):
        reached = i < result.goals_reached
        ax.add_patch(Circle(g, 0.2, fill=False, color="tab:green" if reached else "tab:red", lw=1.5))
        ax.annotate(str(i + 1), g, ha="center", va="center")
    hits = [(x, y) for x, y, c in zip(gt.x, gt.y, gt.collision) if c]
    if hits:
        ax.plot(*zip(*hits), "x", color="tab:red", label="collision")
    ax.set_aspect("equal")
    ax.set_xlim(-world.width_m / 2 - 0.1, world.width_m / 2 + 0.1)
    ax.set_ylim(-world.height_m / 2 - 0.1, world.height_m / 2 + 0.1)
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_title(title or f"closed loop: {result.goals_reached}/{len(result.goals_world)} goals")
    ax.legend(loc="upper right", fontsize=8)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out_png
