"""`lidarpilot bench hil`: the closed loop at A1M8 rate, without and with a fault drill (issue 6, section 4).

Each run is what `make demo` runs, longer: `lidarpilot emulate` (RPLidar A1M8 + Kobuki on ptys, paper world)
and the daemon (`lidarpilot run`, onnxruntime, the shipped model) as separate processes, touring the room's
four corners until the daemon has made N decisions (`--max-decisions`). Printed for each run, side by side:
decision latency p50/p99/max (sample that completed the revolution -> command bytes written, every decision,
from the daemon's report), the daemon's CPU share of one core from its first command to exit, its peak RSS,
goals reached by the true pose, collisions, stops by reason, and for the drill what the ground truth says
about the fault (time to zero, time to drive again).

At the default speed 1 (real time, as on the robot) 2,000 decisions take about 4.5 minutes per run.

Issue 17: `--design new|old|reader-only|both|all` (the daemon as shipped, deciding in the lidar reader's
thread with the reads scheduled around the decision points, or the one before: harness/bench/daemon.py
DESIGNS), `--window revolution|fov|both` (the model's contract decision_window; fov: a copy of the model
whose contract says so), each combination run in turn in the same invocation, and `--load` (two busy
processes for the whole invocation). Each run also prints the age of the field of view's oldest sample at
decision (the report's lidar.data_age_ms and data_age_revolutions) and the windows counted.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import tempfile
import time
from pathlib import Path

from harness import closed_loop
from harness.bench.daemon import DESIGNS, busy_load, design_cmd, with_decision_window
from harness.closed_loop import run_closed_loop, terminate
from harness.drills import check_drill, drill_spec

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_MODEL = ROOT / "models" / "paper-room.onnx"
START_POSE = (-1.4, -1.4, math.pi / 4)
TOUR = [(1.3, 1.3), (-1.3, 1.3), (1.3, -1.3), (-1.3, -1.3)]
"""The demo's goals, visited again and again (world frame)."""


@contextlib.contextmanager
def _design(design: str):
    """The closed loop's `lidarpilot` commands as the daemon of `design` ("new": the console script)."""
    if design == "new":
        yield
        return
    saved = closed_loop.lidarpilot_cmd
    closed_loop.lidarpilot_cmd = lambda: design_cmd(design)
    try:
        yield
    finally:
        closed_loop.lidarpilot_cmd = saved


def _one(model: Path, decisions: int, speed: float, fault: str | None, work: Path, design: str = "new") -> dict:
    rate_hz = 8.0  # A1M8 default scan rate, for the wall-time limit only
    limit_s = decisions / rate_hz / speed * 1.5 + 60
    goals = TOUR * max(1, decisions // 40)
    t0 = time.monotonic()
    with _design(design):
        res = run_closed_loop(model, goals, start_pose=START_POSE, seed=3, speed=speed,
                              faults=[fault] if fault else [], timeout_s=limit_s, workdir=work,
                              daemon_args=["--max-decisions", str(decisions)], exit_on_goal=False)
    rep = res.report
    lidar = rep.get("lidar") or {}
    out = {
        "design": design,
        "decision_window": lidar.get("decision_window"),
        "data_age_ms": lidar.get("data_age_ms"),
        "data_age_revolutions": lidar.get("data_age_revolutions"),
        "windows": lidar.get("windows"),
        "gc_collections": rep.get("gc_collections"),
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
    age, rev = r.get("data_age_ms") or {}, r.get("data_age_revolutions") or {}
    if age.get("n"):
        lines.append(f"  data age         p50 {age['p50']:.1f} ms ({rev.get('p50', nan):.3f} rev)  "
                     f"p99 {age['p99']:.1f} ms ({rev.get('p99', nan):.3f} rev); "
                     f"windows {json.dumps(r.get('windows') or {})}")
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
    ap.add_argument("--design", choices=(*DESIGNS, "both", "all"), default="new",
                    help="new: as shipped; old: before issue 17 (harness/bench/daemon.py DESIGNS); both: new and "
                         "old, one after the other; all: the three")
    ap.add_argument("--window", choices=("revolution", "fov", "both"), default="revolution",
                    help="the model contract's decision_window (fov: a copy of the model that says so)")
    ap.add_argument("--load", action="store_true", help="two busy processes spin the cores for the whole run")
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
          f"{args.decisions} decisions per run{', 2 busy processes' if args.load else ''}", flush=True)
    designs = {"both": ["new", "old"], "all": list(DESIGNS)}.get(args.design, [args.design])
    windows = ["revolution", "fov"] if args.window == "both" else [args.window]
    models = {w: model if w == "revolution" else with_decision_window(model, w, work / f"{model.stem}-{w}.onnx")
              for w in windows}
    plain = designs == ["new"] and windows == ["revolution"]  # today's output: "clean" and "fault"
    runs = {}
    load = busy_load() if args.load else []
    try:
        for d in designs:
            for w in windows:
                tag = "" if plain else f"{d}-{w}-"
                runs[tag + "clean"] = r = _one(models[w], args.decisions, args.speed, None, work / f"{tag}clean", d)
                print(f"clean run{'' if plain else f' ({d} design, {w} window)'}")
                print("\n".join(_fmt(r)), flush=True)
                if not args.no_fault_run:
                    runs[tag + "fault"] = r = _one(models[w], args.decisions, args.speed, fault, work / f"{tag}fault",
                                                   d)
                    print(f"with fault drill {fault}{'' if plain else f' ({d} design, {w} window)'}")
                    print("\n".join(_fmt(r)), flush=True)
    finally:
        for proc in load:
            terminate(proc)
    print(f"logs and reports in {work}")
    if args.json:
        Path(args.json).write_text(json.dumps(runs, indent=2) + "\n")
    return 0 if all(r["daemon_rc"] == 0 for r in runs.values()) else 1
