"""`lidarpilot emulate`: an RPLidar (and a base: a Kobuki or a ROSArduinoBridge board) on ptys, driven by one
simulated robot.

Registered in the entry-point group "lidarpilot.commands" as `emulate = sim.devices.cli:emulate_command`.
Also runnable as `python -m sim.devices.cli ARGS`. See docs/emulators.md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import sys
import tempfile
from pathlib import Path

from sim.devices.faults import BASE_FAULTS, LIDAR_FAULTS, Fault, FaultSpecError, parse_fault

__all__ = ["emulate_command", "build_parser", "BASE_MODELS"]

BASE_MODELS = ("kobuki", "arduino")


class _ArgError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one clear line on stderr, exit 2
        # "argument --fault: --fault 'x': ..." -> "--fault 'x': ..." (our converters name the option)
        m = re.match(r"argument (--[\w-]+): (\1\b.*)$", message)
        raise _ArgError(m.group(2) if m else message)


def _pose(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        vals = tuple(float(v) for v in parts)
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"--pose {text!r}: expected X,Y,YAW (metres, metres, radians)")
    return vals  # type: ignore[return-value]


def _positive(name: str):
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} {text!r} is not a number") from None
        if not (v > 0 and math.isfinite(v)):
            raise argparse.ArgumentTypeError(f"{name} must be a positive number, got {text!r}")
        return v

    return conv


def _fault(text: str) -> Fault:
    try:
        return parse_fault(text)
    except FaultSpecError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog="lidarpilot emulate",
        description="Serve an emulated RPLidar (and Kobuki base) on ptys, driven by one simulated robot. "
        'Prints one JSON line, {"lidar": PATH, "base": PATH}, then serves until SIGINT/SIGTERM.',
    )
    ap.add_argument("--world", required=True, help="'paper', 'random:SEED', a family NAME:SEED (rooms, corridor, "
                    "clutter, maze, crowd; docs/worlds.md) or a TOML world file")
    ap.add_argument("--pose", required=True, type=_pose, help="start pose X,Y,YAW (m, m, rad; world frame)")
    ap.add_argument("--lidar-model", default=None, metavar="NAME",
                    help="lidar model, a device profile: A1M8, A2M8, A2M12, A3M1, C1M1, S2M1 (default A1M8, or "
                    "--lidar-profile's base); served at its baud rate with all its scan modes")
    ap.add_argument("--lidar-profile", metavar="FILE.toml",
                    help="behave like a calibrated device: the lidar profile `lidarpilot calibrate` wrote "
                    "(scan rate, jitter, dropouts, quality mix, beam geometry; docs/calibrate.md)")
    ap.add_argument("--lidar-mount-yaw", type=float, default=0.0, metavar="DEG",
                    help="the lidar's forward mark in the robot frame, CCW degrees (default 0)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the simulation and of the faults' bytes")
    ap.add_argument("--speed", type=_positive("--speed"), default=1.0, metavar="K",
                    help="emulated time runs K times real time (default 1)")
    ap.add_argument("--fault", type=_fault, action="append", default=[], metavar="KIND[:PARAM]@START+DUR",
                    help="inject a fault (repeatable); seconds of emulated time")
    ap.add_argument("--no-base", action="store_true", help="emulate the lidar only")
    ap.add_argument("--base-model", choices=BASE_MODELS, default="kobuki", metavar="KIND",
                    help="the base: kobuki (TurtleBot 2) or arduino (ROSArduinoBridge firmware, 57600 baud, "
                    "the reference robot's geometry; the simulated body gets it too) (default kobuki)")
    ap.add_argument("--log", metavar="FILE", help="ground-truth JSON lines, one at least every 20 ms")
    ap.add_argument("--duration", type=_positive("--duration"), metavar="S",
                    help="stop after S seconds of emulated time (default: until SIGINT/SIGTERM)")
    ap.add_argument("--step-ms", type=_positive("--step-ms"), default=10.0, metavar="MS",
                    help="emulated milliseconds per loop step, at most 10 (default 10; smaller costs more CPU)")
    ap.add_argument("--lidar-link", metavar="PATH", help="stable symlink for the lidar (default: a temp dir)")
    ap.add_argument("--base-link", metavar="PATH", help="stable symlink for the base (default: a temp dir)")
    ap.add_argument("--wheel-slip", type=float, default=0.0, metavar="S",
                    help="base encoders over-count each frame's travel by a factor 1 + S*|N(0,1)| (default 0)")
    ap.add_argument("--gyro-drift", type=float, default=0.0, metavar="RAD_S",
                    help="base gyro heading drift, rad per second of emulated time (default 0)")
    ap.add_argument("--live", metavar="[HOST:]PORT",
                    help="serve the ground truth (the world as a foxglove.SceneUpdate, the true pose) over the "
                    "Foxglove WebSocket protocol (docs/live.md); HOST defaults to 127.0.0.1")
    ap.add_argument("--live-rate", type=_positive("--live-rate"), default=10.0, metavar="HZ",
                    help="at most HZ messages per channel per second in the live view (default 10)")
    return ap


def _fail(message: str) -> int:
    print(f"lidarpilot emulate: error: {message}", file=sys.stderr, flush=True)
    return 2


def emulate_command(argv: list[str]) -> int:
    """Parse `argv`, start the emulators, print the JSON line, serve; returns the exit code."""
    # "--pose -1.4,0,0" would read as an unknown option to argparse: bind the value to its flag.
    argv, rest = [], list(argv)
    while rest:
        a = rest.pop(0)
        argv.append(f"--pose={rest.pop(0)}" if a == "--pose" and rest else a)
    try:
        args = build_parser().parse_args(argv)
    except _ArgError as e:
        return _fail(str(e))
    except SystemExit as e:  # --help
        return int(e.code or 0)

    # Everything that can be wrong with the arguments is checked before any pty exists.
    from runtime.lidar.profiles import PROFILES
    from sim.world.world import WorldError, load_world

    lidar_profile = lidar_options = None
    if args.lidar_profile:
        from sim.lidar.calibrated import LidarProfileError, load_lidar_profile

        try:
            lidar_profile, lidar_options = load_lidar_profile(args.lidar_profile)
        except LidarProfileError as e:
            return _fail(f"--lidar-profile {e}")
        if args.lidar_model not in (None, lidar_profile.name):
            return _fail(f"--lidar-model {args.lidar_model}: --lidar-profile {args.lidar_profile} is a "
                         f"{lidar_profile.name} (drop one of them)")
        args.lidar_model = lidar_profile.name
    args.lidar_model = args.lidar_model or "A1M8"
    if args.lidar_model not in PROFILES:
        return _fail(f"--lidar-model {args.lidar_model!r}: unknown (known: {', '.join(PROFILES)})")
    try:
        world = load_world(args.world)
    except WorldError as e:
        return _fail(str(e))
    x, y, yaw = args.pose
    lidar_faults = [f for f in args.fault if f.kind in LIDAR_FAULTS]
    base_faults = [f for f in args.fault if f.kind in BASE_FAULTS]
    if args.no_base and base_faults:
        return _fail(f"--fault {base_faults[0]}: a base fault needs the base (drop --no-base)")
    if args.step_ms > 10.0:
        return _fail(f"--step-ms {args.step_ms:g}: at most 10 (the log and the base frames need it)")
    if not (math.isfinite(args.wheel_slip) and args.wheel_slip >= 0.0):
        return _fail(f"--wheel-slip {args.wheel_slip}: must be a number >= 0")
    if not math.isfinite(args.gyro_drift):
        return _fail(f"--gyro-drift {args.gyro_drift}: must be a finite number")
    if args.base_model == "arduino" and (args.wheel_slip or args.gyro_drift):
        return _fail("--wheel-slip and --gyro-drift are Kobuki options (drop them with --base-model arduino)")
    base_cls = None
    robot_params = None
    if not args.no_base:
        try:
            if args.base_model == "arduino":
                from sim.body.robot import RobotParams
                from sim.devices.arduino_emulator import ArduinoEmulator as base_cls

                robot_params = RobotParams.for_base("arduino")  # the encoders count this body's wheels
            else:
                from sim.devices.kobuki_emulator import KobukiEmulator as base_cls
        except ImportError as e:
            return _fail(f"the base emulator is not available ({e}); use --no-base")

    from sim.body.simulation import Simulation

    try:
        sim = Simulation(world, (x, y, yaw), lidar_model=args.lidar_model,
                         lidar_mount_yaw_deg=args.lidar_mount_yaw, seed=args.seed, robot_params=robot_params,
                         lidar_options=lidar_options)
    except ValueError as e:
        return _fail(f"--pose {x:g},{y:g},{yaw:g}: {e}")
    if lidar_profile is not None:
        sim.lidar.profile = lidar_profile  # the calibrated unit's beam geometry (the model reads it per sample)
    log = None
    if args.log:
        try:
            log = open(args.log, "w", encoding="utf-8")  # noqa: SIM115 (closed in finally)
        except OSError as e:
            return _fail(f"--log {args.log}: {e.strerror}")

    truth = None
    if args.live:  # listening before any pty exists: a port in use is bad input (exit 2)
        from runtime.flight.live import LiveServerError
        from sim.devices.live_truth import TruthView

        try:
            truth = TruthView(args.live, world, args.pose, args.live_rate).start()
        except (ValueError, LiveServerError) as e:
            if log is not None:
                log.close()
            return _fail(str(e))

    from sim.devices.emulate import Emulation
    from sim.devices.rplidar_emulator import RPLidarEmulator

    tmpdir = None
    if not args.lidar_link or (base_cls is not None and not args.base_link):
        tmpdir = tempfile.mkdtemp(prefix="lidarpilot-emulate-")
    lidar_link = args.lidar_link or os.path.join(tmpdir, "lidar")
    base_link = args.base_link or (os.path.join(tmpdir, "base") if tmpdir else None)
    for link in (args.lidar_link, args.base_link if base_cls else None):
        if link and not Path(link).absolute().parent.is_dir():
            return _fail(f"link {link}: directory {Path(link).absolute().parent} does not exist")

    lidar = base = emu = None
    stop_signals = (signal.SIGINT, signal.SIGTERM)
    old_handlers = {s: signal.getsignal(s) for s in stop_signals}
    try:
        lidar = RPLidarEmulator(sim, link_path=lidar_link, faults=lidar_faults, seed=args.seed)
        if base_cls is not None and args.base_model == "arduino":
            base = base_cls(sim, link_path=base_link, faults=base_faults, seed=args.seed)
        elif base_cls is not None:
            base = base_cls(sim, link_path=base_link, faults=base_faults, seed=args.seed,
                              wheel_slip=args.wheel_slip, gyro_drift_rad_s=args.gyro_drift)
        emu = Emulation(sim, lidar, base, speed=args.speed, chunk_s=args.step_ms / 1000.0, log=log,
                        on_step=None if truth is None else truth.step)
        for s in stop_signals:
            signal.signal(s, lambda *_: emu.stop())
        first = {"lidar": lidar.path} if base is None else {"lidar": lidar.path, "base": base.path}
        sys.stdout.write(json.dumps(first) + "\n")
        sys.stdout.flush()
        emu.run(args.duration)
    finally:
        for s, h in old_handlers.items():
            signal.signal(s, h)
        if emu is not None:
            emu.close()
        else:
            for dev in (lidar, base):
                if dev is not None:
                    dev.close()
        if log is not None:
            log.close()
        if truth is not None:
            truth.close()
        if tmpdir is not None:
            shutil.rmtree(tmpdir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(emulate_command(sys.argv[1:]))
