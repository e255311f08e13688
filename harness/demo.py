"""`make demo`: the main job end to end, over emulated devices, with the shipped model.

Starts `lidarpilot emulate` (RPLidar + Kobuki on ptys, or `--base-model arduino`: a ROSArduinoBridge board
driving the reference robot's body) in the paper world, starts the daemon `lidarpilot run` with a list of
goals, and prints what happened from the emulator's ground truth and the daemon's report, plus a PNG of the
true trajectory over the world.

`--scan-only` instead reads 10 revolutions through the real rplidar driver from the emulator and prints
samples per revolution and the 181 bins' summary (the foundation's demo), with a PNG of the scan.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from harness.base_model import BASE_MODELS, base_model_args
from harness.closed_loop import lidarpilot_cmd, plot_trajectory, run_closed_loop
from runtime.contract import ObservationSpec
from runtime.observation import bin_revolution
from sim.world.world import WorldError, load_world

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MODEL = ROOT / "models" / "paper-room.onnx"
DEFAULT_GOALS = ["1.3,1.3", "-1.3,1.3", "1.3,-1.3", "-1.3,-1.3"]


_COORDS = re.compile(r"^-[0-9.]+(,[-+]?[0-9.]+)+$")


def _xy(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres, got {text!r}") from None
    return x, y


def _pose(text: str) -> tuple[float, float, float]:
    try:
        x, y, yaw = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,YAW (m, m, rad), got {text!r}") from None
    return x, y, yaw


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="make demo ARGS=...", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", default="paper",
                    help="paper | random:SEED | rooms|corridor|clutter|maze|crowd:SEED | FILE.toml")
    ap.add_argument("--model", default=str(DEFAULT_MODEL))
    ap.add_argument("--pose", type=_pose, default=(-1.4, -1.4, math.pi / 4), help="start pose X,Y,YAW (world)")
    ap.add_argument("--goals", type=_xy, nargs="+", default=[_xy(g) for g in DEFAULT_GOALS],
                    help="world-frame goals X,Y visited in order")
    ap.add_argument("--fault", action="append", default=[], help="emulator fault KIND[:PARAM]@START+DURATION")
    ap.add_argument("--speed", type=float, default=1.0, help="emulated time per real second")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=100.0, help="wall-clock limit (s)")
    ap.add_argument("--out", default="out/demo", help="folder for the PNG, log and report")
    ap.add_argument("--base-model", choices=BASE_MODELS, default="kobuki",
                    help="the emulated base: kobuki, or arduino (ROSArduinoBridge, the reference robot)")
    ap.add_argument("--scan-only", action="store_true", help="read 10 revolutions through the driver only")
    # "-1.3,1.3" is a coordinate, not an option: argparse takes a token with a space for an argument
    argv = [f" {a}" if _COORDS.match(a) else a for a in (sys.argv[1:] if argv is None else argv)]
    args = ap.parse_args(argv)
    out = Path(args.out)
    try:
        world = load_world(args.world)
    except WorldError as e:
        print(f"demo: {e}", file=sys.stderr)
        return 2
    if args.scan_only:
        return scan_demo(args, world, out)
    if not Path(args.model).exists():
        print(f"demo: model {args.model} not found", file=sys.stderr)
        return 2
    if world.clearance_m(*args.pose[:2]) < 0.3:
        print(f"demo: start pose {args.pose[:2]} is not 0.3 m clear of obstacles in {world.name}: pass --pose X,Y,YAW",
              file=sys.stderr)
        return 2
    for g in args.goals:
        if world.clearance_m(*g) < 0.2:
            print(f"demo: goal {g} is not clear of obstacles in {world.name}", file=sys.stderr)
            return 2
    print(f"lidarpilot demo: world {world.name}, model {args.model}")
    print(f"  start {args.pose[0]:+.2f},{args.pose[1]:+.2f} yaw {args.pose[2]:+.2f}; goals "
          + " ".join(f"({x:+.2f},{y:+.2f})" for x, y in args.goals)
          + (f"; faults {' '.join(args.fault)}" if args.fault else ""))
    base_name = "Kobuki" if args.base_model == "kobuki" else "ROSArduinoBridge board"
    print(f"  starting `lidarpilot emulate` (RPLidar A1M8 + {base_name} on ptys) and `lidarpilot run` ...",
          flush=True)
    emulator_args, daemon_args = base_model_args(args.base_model, out)

    def progress(line: str) -> None:
        if " reached at " in line:  # "INFO lidarpilot.supervisor: goal 1/4 reached at (x, y)"
            print("  daemon: " + line.split(": ", 1)[-1], flush=True)

    res = run_closed_loop(
        args.model, args.goals, world=args.world, start_pose=args.pose, seed=args.seed, speed=args.speed,
        faults=args.fault, timeout_s=args.timeout, workdir=out, on_progress=progress,
        emulator_args=emulator_args, daemon_args=daemon_args,
    )
    rep = res.report
    lat = rep.get("latency_ms", {})
    png = plot_trajectory(res, world, out / "trajectory.png")
    print("summary")
    print(f"  goals reached      {res.goals_reached}/{len(args.goals)} (ground truth), "
          f"{rep.get('goals_reached', '?')} (daemon report)")
    print(f"  collisions         {res.truth.collisions}")
    t_end = res.truth.t[-1] if res.truth.t else 0.0
    print(f"  emulated time      {t_end:.1f} s, path {res.truth.path_length_m():.2f} m")
    print(f"  decisions          {rep.get('decisions', '?')}")
    if lat:
        nan = float("nan")
        print(f"  latency            p50 {lat.get('p50', nan):.2f} ms, p99 {lat.get('p99', nan):.2f} ms, "
              f"max {lat.get('max', nan):.2f} ms")
    print(f"  stops by reason    {json.dumps(rep.get('stops_by_reason', {}))}")
    if rep.get("faults_by_kind"):
        print(f"  faults by kind     {json.dumps(rep.get('faults_by_kind'))}")
    print(f"  daemon exit code   {res.daemon_rc}")
    print(f"  trajectory         {png}")
    print(f"  ground truth log   {res.workdir / 'truth.jsonl'}, report {res.workdir / 'report.json'}")
    ok = res.goals_reached == len(args.goals) and res.truth.collisions == 0
    if not ok and res.daemon_stderr:
        print("daemon stderr (tail):\n" + "".join(res.daemon_stderr.splitlines(True)[-15:]), file=sys.stderr)
    return 0 if ok else 1


def scan_demo(args, world, out: Path) -> int:
    """Emulator in the world, 10 revolutions through the real rplidar driver, bins summary and a PNG."""
    from sim.devices.rplidar_emulator import PtyRPLidar as RPLidar  # the stock driver, tolerating ENOTTY on a pty

    emu = subprocess.Popen(
        lidarpilot_cmd() + ["emulate", "--world", args.world, "--pose=" + ",".join(map(str, args.pose)),
                            "--seed", str(args.seed), "--no-base"],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        path = json.loads(emu.stdout.readline())["lidar"]
        lidar = RPLidar(path)
        lidar._serial.reset_input_buffer()
        info = lidar.get_info()
        print(f"lidar at {path}: {info}, health {lidar.get_health()}")
        revs, cur = [], None
        t0 = time.monotonic()
        for new_scan, q, a, d in lidar.iter_measures():
            if new_scan:
                if cur is not None:
                    revs.append(cur)
                cur = []
                if len(revs) == 10:
                    break
            if cur is not None:
                cur.append((q, a, d))
            if time.monotonic() - t0 > 20:
                break
        lidar.stop()
        lidar.disconnect()
    finally:
        emu.terminate()
        emu.wait(5)
    spec = ObservationSpec()
    print("rev  samples  valid  zero%  front-valid  bins: min    mean   (m)")
    for i, r in enumerate(revs):
        arr = np.array(r, float)
        bins = bin_revolution(arr[:, 1], arr[:, 2], arr[:, 0], spec)
        metres = spec.min_range_m + bins * (spec.max_range_m - spec.min_range_m)
        theta = (spec.mount_yaw_deg - arr[:, 1] + 180) % 360 - 180
        front = np.sum((np.abs(theta) <= 90.5) & (arr[:, 2] > 0))
        print(f"{i:3d}  {len(r):7d}  {np.sum(arr[:, 2] > 0):5d}  {100 * np.mean(arr[:, 2] == 0):5.1f}  "
              f"{front:11d}        {metres.min():.3f}  {metres.mean():.3f}")
    if revs:
        _plot_scan(world, args.pose, np.array(revs[-1], float), out / "scan.png")
        print(f"scan over the world: {out / 'scan.png'}")
    return 0 if len(revs) == 10 else 1


def _plot_scan(world, pose, rev: np.ndarray, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    from sim.world.draw import draw_world

    x, y, yaw = pose
    valid = rev[:, 2] > 0
    ang = yaw + np.radians(-rev[valid, 1])  # clockwise lidar angles, mount yaw 0
    px = x + rev[valid, 2] / 1000 * np.cos(ang)
    py = y + rev[valid, 2] / 1000 * np.sin(ang)
    fig, ax = plt.subplots(figsize=(6, 6))
    draw_world(ax, world)
    ax.plot(px, py, ".", ms=3, color="tab:red", label=f"{valid.sum()} valid of {len(rev)} samples")
    ax.add_patch(Circle((x, y), 0.177, fill=False, color="tab:blue"))
    ax.arrow(x, y, 0.3 * math.cos(yaw), 0.3 * math.sin(yaw), width=0.02, color="tab:blue")
    ax.set_aspect("equal")
    ax.legend(loc="upper right")
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100, bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
