"""`lidarpilot bench hil`: the closed loop at A1M8 rate, without and with a fault drill (issue 6, section 4).

Each run is what `make demo` runs, longer: `lidarpilot emulate` (RPLidar A1M8 + Kobuki on ptys, paper world)
and the daemon (`lidarpilot run`, onnxruntime, the shipped model) as separate processes, touring the room's
four corners until the daemon has made N decisions (`--max-decisions`). Printed for each run, side by side:
decision latency p50/p99/max (sample that completed the revolution -> command bytes written, every decision,
from the daemon's report), the daemon's CPU share of one core from its first command to exit, its peak RSS,
goals reached by the true pose, collisions, stops by reason, and for the drill what the ground truth says
about the fault (time to zero, time to drive again).

At the default speed 1 (real time, as on the robot) 2,000 decisions take about 4.5 minutes per run.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

from harness.closed_loop import run_closed_loop
from harness.drills import check_drill, drill_spec

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_MODEL = ROOT / "models" / "paper-room.onnx"
START_POSE = (-1.4, -1.4, math.pi / 4)
TOUR = [(1.3, 1.3), (-1.3, 1.3), (1.3, -1.3), (-1.3, -1.3)]
"""The demo's goals, visited again and again (world frame)."""


def _one(model: Path, decisions: int, speed: float, fault: str | None, work: Path) -> dict:
    rate_hz = 8.0  # A1M8 default scan rate, for the wall-time limit only
    limit_s = decisions / rate_hz / speed * 1.5 + 60
    goals = TOUR * max(1, decisions // 40)
    t0 = time.monotonic()
    res = run_closed_loop(model, goals, start_pose=START_POSE, seed=3, speed=speed,
                          faults=[fault] if fault else [], timeout_s=limit_s, workdir=work,
                          daemon_args=["--max-decisions", str(decisions)], exit_on_goal=False)
    rep = res.report
    out = {
        "fault": fault,
        "wall_s": round(time.monotonic() - t0, 1),
        "daemon_rc": res.daemon_rc,
        "decisions": rep.get("decisions"),
        "latency_ms": rep.get("latency_ms"),
        "budget_overruns": rep.get("budget_overruns"),
        "cpu_share": (rep.get("loop") or {}).get("cpu_share"),
        "cpu_share_whole_run": rep.get("cpu_share"),
        "peak_rss_mb": rep.get("peak_rss_mb"),
        "startup_s": rep.get("startup_s"),
        "goals_reached_truth": res.goals_reached,
        "goals_reached_report": rep.get("goals_reached"),
        "collisions": res.truth.collisions,
        "stops_by_reason": rep.get("stops_by_reason"),
        "faults_by_kind": rep.get("faults_by_kind"),
        "emulated_s": res.truth.t[-1] if res.truth.t else None,
    }
    if fault:
        period = (rep.get("lidar") or {}).get("revolution_period_s") or 0.125
        chk = check_drill(res.truth, fault, period * speed)
        out["drill"] = {"zero_after_s": chk.zero_delay_s, "zero_bound_s": chk.zero_bound_s,
                        "moving_during_fault": len(chk.moving_during_s), "resumed_after_s": chk.resume_delay_s,
                        "problems": chk.problems()}
    return out


def _fmt(r: dict) -> list[str]:
    lat = r.get("latency_ms") or {}
    nan = float("nan")
    cpu = r.get("cpu_share")
    lines = [
        f"  decisions        {r['decisions']}  (daemon exit {r['daemon_rc']}, {r['wall_s']} s wall, "
        f"{r['emulated_s']} s emulated)",
        f"  latency          p50 {lat.get('p50', nan):.2f} ms  p99 {lat.get('p99', nan):.2f} ms  "
        f"max {lat.get('max', nan):.2f} ms  ({r['budget_overruns']} over budget)",
        f"  daemon CPU       {cpu * 100:.1f}% of one core" if cpu is not None else "  daemon CPU       n/a",
        f"  daemon peak RSS  {r['peak_rss_mb']} MB; start-up to first command {r['startup_s']} s",
        f"  goals reached    {r['goals_reached_truth']} (truth), {r['goals_reached_report']} (report); "
        f"collisions {r['collisions']}",
        f"  stops by reason  {json.dumps(r['stops_by_reason'])}",
    ]
    if r.get("faults_by_kind"):
        lines.append(f"  faults by kind   {json.dumps(r['faults_by_kind'])}")
    if "drill" in r:
        d = r["drill"]
        z = "never" if d["zero_after_s"] is None else f"{d['zero_after_s']:.3f} s"
        rs = "never" if d["resumed_after_s"] is None else f"{d['resumed_after_s']:.2f} s"
        lines.append(f"  drill            zero after {z} (bound {d['zero_bound_s']:.3f} s), motion during fault "
                     f"{d['moving_during_fault']} log lines, drove again {rs} after it ended; "
                     f"{'ok' if not d['problems'] else '; '.join(d['problems'])}")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="lidarpilot bench hil", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=str(DEFAULT_MODEL))
    ap.add_argument("--decisions", type=int, default=2000, help="decisions per run (default 2000)")
    ap.add_argument("--speed", type=float, default=1.0, help="emulated s per real s (default 1: A1M8 rate)")
    ap.add_argument("--fault", default=None,
                    help="the drill's fault (default: lidar-hangup for 2 s, a third of the way in)")
    ap.add_argument("--no-fault-run", action="store_true", help="only the clean run")
    ap.add_argument("--json", help="write both runs' numbers here")
    args = ap.parse_args(argv)
    if args.decisions < 10:
        ap.error("--decisions must be >= 10")
    model = Path(args.model)
    if not model.is_file():
        print(f"bench hil: model {model} not found", flush=True)
        return 2
    fault = args.fault or drill_spec("lidar-hangup", round(args.decisions / 8.0 / 3.0, 1), 2.0)
    work = Path(tempfile.mkdtemp(prefix="lidarpilot-bench-hil-"))
    print(f"closed loop at A1M8 rate x{args.speed:g}: emulator + daemon processes, paper world, {model.name}, "
          f"{args.decisions} decisions per run", flush=True)
    runs = {"clean": _one(model, args.decisions, args.speed, None, work / "clean")}
    print("clean run")
    print("\n".join(_fmt(runs["clean"])), flush=True)
    if not args.no_fault_run:
        runs["fault"] = _one(model, args.decisions, args.speed, fault, work / "fault")
        print(f"with fault drill {fault}")
        print("\n".join(_fmt(runs["fault"])), flush=True)
    print(f"logs and reports in {work}")
    if args.json:
        Path(args.json).write_text(json.dumps(runs, indent=2) + "\n")
    return 0 if all(r["daemon_rc"] == 0 for r in runs.values()) else 1
