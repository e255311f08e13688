"""`lidarpilot bench soak --minutes N`: the closed loop for N minutes under recurring faults of every kind.

The real `lidarpilot run` daemon drives against the real RPLidar and Kobuki emulators (`lidarpilot emulate`,
one simulated robot in one world, real time) through a long cycling list of goals, so that it keeps driving
for the whole run, while the emulators inject one fault episode every `--fault-every-s` seconds, cycling
through every kind in sim/devices/faults.py's LIDAR_FAULTS and BASE_FAULTS (a kind added there is picked up
by itself; `lidar-stale-start` is a start condition, so it is applied once, at start-up). Rate faults
alternate between their drill rate (harness/drills.py) and LOW_RATE_FACTOR of it (`lidar-corrupt:0.001`, the
low rate at which legacy frames slip through). After SIGTERM the daemon writes its report (--report).

Every `--sample-s` seconds the daemon's process is read from /proc: VmRSS and Threads (/proc/PID/status),
utime + stime (/proc/PID/stat), open fds (/proc/PID/fd). One line a minute; at the end a summary:

- RSS slope, MB/h: least-squares line through the samples after the warm-up (default: until the first
  episode of every fault kind is over, at most half the run; `--warmup-s`). Start-up (onnxruntime, the first
  revolutions) and the first episode of each kind (its error and reconnect paths) allocate once: in a 3-minute
  run RSS rose by 3 MB after the first lidar silence and stayed flat through every later fault; what a long
  run cares about is the slope after that.
- fds and threads min/median/max after the warm-up. "Flat": the max exceeds the median by at most
  FLAT_TOLERANCE. A sample taken inside a hang-up window finds the device's fds closed (16 -> 11 for a lidar
  hang-up), so dips below the median are no leak; one fd or thread kept per fault episode would push the max
  up by one per episode.
- CPU share of one core (CPU time over wall time between the first and last sample after the warm-up).
- collisions and goals reached from the emulator's log (ground truth); decisions, latency, stops by reason,
  faults by kind from the daemon's report (any key it gains is printed too); each fault window judged by
  harness/drills.py's check_drill (zero, no stale motion, resume), counted per kind (DRIVE_ON kinds aside).

Exit 1 if anything collided or the daemon died (non-zero exit, no report, or a run that ended before the
SIGTERM); 0 otherwise. The issue's targets (RSS slope < 1 MB/h, fds and threads flat, 0 collisions) are
printed, not enforced: a slope from a few minutes is noise; the figure that counts is a 60-minute run's.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import os
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np

from harness.bench.hil import DEFAULT_MODEL, START_POSE, TOUR
from harness.closed_loop import ClosedLoopResult, GroundTruth, run_closed_loop
from harness.drills import DRILLS, check_drill
from sim.devices.faults import BASE_FAULTS, KINDS, LIDAR_FAULTS, FaultSpecError, parse_fault
from sim.world.world import WorldError, load_world

__all__ = ["main", "fault_schedule", "tour", "read_proc", "rss_slope_mb_h", "summarize"]

START_ONLY = ("lidar-stale-start",)
"""Kinds that describe the device at connection time, not a window: applied once, from t = 0."""
DRIVE_ON = ("lidar-health-warning",)
"""Kinds during which the robot may keep driving (scanning works): not judged as a stop drill."""
DEFAULT_RATE = 0.02
"""Rate of a rate fault that has no drill in harness/drills.py."""
LOW_RATE_FACTOR = 0.05
MAX_V_M_S = 0.5
"""The daemon's default speed limit: the goal list is long enough even at this speed."""
FLAT_TOLERANCE = 2
TARGET_RSS_SLOPE_MB_H = 1.0
CLK_TCK = os.sysconf("SC_CLK_TCK")


def fault_schedule(run_s: float, every_s: float, duration_s: float) -> list[str]:
    """`--fault` specs: start-only kinds at 0, then one episode every every_s s cycling through every kind."""
    kinds = [k for k in (*LIDAR_FAULTS, *BASE_FAULTS) if k not in START_ONLY]
    specs = [k for k in START_ONLY if k in KINDS]
    seen: Counter[str] = Counter()
    t, i = every_s, 0
    while t + duration_s <= run_s and kinds:
        kind = kinds[i % len(kinds)]
        i += 1
        spec = _episode(kind, seen[kind], t, duration_s)
        seen[kind] += 1
        if spec is not None:
            specs.append(spec)
        t += every_s
    return specs


def _episode(kind: str, n: int, start_s: float, duration_s: float) -> str | None:
    """The n-th episode of kind as a `--fault` spec, or None for a kind whose parameter has no known default."""
    if kind in DRILLS:
        param = parse_fault(DRILLS[kind]).param
    elif KINDS[kind] is None:
        param = None
    elif KINDS[kind] == "rate":
        param = DEFAULT_RATE
    else:
        return None
    if param is not None and KINDS[kind] == "rate" and n % 2 == 1:
        param *= LOW_RATE_FACTOR
    p = "" if param is None else f":{param:g}"
    spec = f"{kind}{p}@{start_s:g}+{duration_s:g}"
    try:
        parse_fault(spec)
    except FaultSpecError:
        return None
    return spec


def tour(world: str, seed: int, run_s: float) -> tuple[tuple[float, float, float], list[tuple[float, float]]]:
    """Start pose and goals (world frame) the robot cannot finish in run_s even at MAX_V_M_S.

    The paper room: the demo's tour of its four corners (harness/bench/hil.py). Any other world: seeded free
    points 0.35 m clear of every surface, each at least 1 m from the previous.
    """
    if world == "paper":
        start, pick = START_POSE, None
    else:
        w = load_world(world)
        rng = np.random.default_rng(seed)
        start = w.sample_free_pose(rng, 0.5)

        def pick(prev):
            for _ in range(1000):  # a room too small for 1 m legs gets shorter ones
                g = w.sample_free_point(rng, 0.35)
                if math.hypot(g[0] - prev[0], g[1] - prev[1]) >= 1.0:
                    break
            return g

    goals: list[tuple[float, float]] = []
    length_m, prev = 0.0, start[:2]
    while length_m < MAX_V_M_S * (1.2 * run_s + 30.0):
        g = TOUR[len(goals) % len(TOUR)] if pick is None else pick(prev)
        length_m += math.hypot(g[0] - prev[0], g[1] - prev[1])
        goals.append(tuple(round(v, 4) for v in g))
        prev = g
    return tuple(start), goals


def read_proc(pid: int) -> dict | None:
    """RSS (MB), CPU time (s), open fds and threads of a live process; None once it is gone (or a zombie)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        stat = Path(f"/proc/{pid}/stat").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    if "VmRSS" not in fields:
        return None
    rest = stat[stat.rindex(")") + 2:].split()  # fields 3.. (comm may hold spaces)
    return {
        "rss_mb": int(fields["VmRSS"].split()[0]) / 1024.0,
        "rss_anon_mb": int(fields.get("RssAnon", "0 kB").split()[0]) / 1024.0,  # heap: where a leak shows
        "cpu_s": (int(rest[11]) + int(rest[12])) / CLK_TCK,  # utime, stime: fields 14, 15
        "fds": fds,
        "threads": int(fields["Threads"]),
    }


def rss_slope_mb_h(samples: list[dict], warmup_s: float, key: str = "rss_mb") -> float | None:
    """Least-squares slope of RSS (or another key) after warmup_s, MB per hour (None with under 3 samples)."""
    pts = [(s["t_s"] / 3600.0, s[key]) for s in samples if s["t_s"] >= warmup_s]
    if len(pts) < 3:
        return None
    t, r = np.array(pts).T
    return float(np.polyfit(t, r, 1)[0])


class TruthTail:
    """Collisions so far, from the emulator's log while it is being written (complete lines only)."""

    def __init__(self, path: Path):
        self.path, self._f, self._buf = path, None, ""
        self.collisions, self._in_contact, self.t_s = 0, False, 0.0

    def poll(self) -> None:
        if self._f is None:
            if not self.path.exists():
                return
            self._f = open(self.path, encoding="utf-8")  # noqa: SIM115 - held for the whole run
        self._buf += self._f.read()
        *lines, self._buf = self._buf.split("\n")
        for line in lines:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            hit = bool(rec.get("collision", False))
            self.collisions += hit and not self._in_contact
            self._in_contact, self.t_s = hit, rec.get("t", self.t_s)

    def close(self) -> None:
        if self._f is not None:
            self._f.close()


class Sampler:
    """on_tick for run_closed_loop: a /proc sample every sample_s, a progress line every minute."""

    def __init__(self, sample_s: float, tail: TruthTail):
        self.sample_s, self.tail = sample_s, tail
        self.samples: list[dict] = []
        self.goals = self.stops = 0
        self._next_s, self._next_line_s, self._line_from = 0.0, 60.0, None

    def on_line(self, line: str) -> None:
        """The daemon's stderr (live counts only; the summary's figures come from its report)."""
        self.goals += " reached at " in line and "goal " in line
        self.stops += "stop: " in line

    def __call__(self, daemon, t_s: float) -> None:
        if t_s < self._next_s:
            return
        self._next_s = t_s + self.sample_s
        s = read_proc(daemon.pid)
        if s is None:
            return
        s["t_s"] = round(t_s, 3)
        self.samples.append(s)
        self._line_from = self._line_from or s
        if t_s >= self._next_line_s:
            self.tail.poll()
            a = self._line_from
            share = (s["cpu_s"] - a["cpu_s"]) / max(s["t_s"] - a["t_s"], 1e-9)
            print(f"  {t_s / 60:5.1f} min  RSS {s['rss_mb']:6.1f} MB  CPU {share * 100:5.1f}%  fds {s['fds']:3d}  "
                  f"threads {s['threads']:3d}  goals {self.goals:4d}  stops {self.stops:4d}  "
                  f"collisions {self.tail.collisions}", flush=True)
            self._line_from, self._next_line_s = s, self._next_line_s + 60.0


def _window(truth: GroundTruth, t0: float, t1: float) -> GroundTruth:
    """The part of the ground truth with t in [t0, t1] (check_drill scans every row it is given)."""
    i, j = bisect.bisect_left(truth.t, t0), bisect.bisect_right(truth.t, t1)
    part = GroundTruth(*(getattr(truth, k)[i:j] for k in ("t", "x", "y", "yaw", "v_cmd", "omega_cmd", "collision")))
    part.events = [(t, e) for t, e in truth.events if t0 <= t <= t1]
    return part


def _drills(truth: GroundTruth, period_s: float) -> dict[str, dict]:
    """Every fault window (DRIVE_ON kinds aside) that ended with time to resume before the log ends, judged by
    harness/drills.py's check_drill."""
    out: dict[str, dict] = {}
    t_end = truth.t[-1] if truth.t else 0.0
    for _, e in truth.events:
        if not e.startswith("fault start: "):
            continue
        f = parse_fault(e.removeprefix("fault start: "))
        if f.kind in DRIVE_ON or math.isinf(f.end_s) or f.end_s + 4.0 > t_end:
            continue
        c = check_drill(_window(truth, f.start_s - 0.5, f.end_s + 4.0), f, period_s)
        d = out.setdefault(f.kind, {"episodes": 0, "failed": 0, "max_zero_s": None, "max_resume_s": None,
                                    "problems": []})
        d["episodes"] += 1
        if c.problems():
            d["failed"] += 1
            d["problems"] += [f"{f}: {p}" for p in c.problems()][: max(0, 3 - len(d["problems"]))]
        for key, v in (("max_zero_s", c.zero_delay_s), ("max_resume_s", c.resume_delay_s)):
            if v is not None:
                d[key] = round(max(v, d[key] if d[key] is not None else -math.inf), 3)
    return out


_PRINTED = {"exit_code", "exit_reason", "decisions", "latency_ms", "stops_by_reason", "faults_by_kind",
            "goals_reached", "goals_total", "cpu_share", "peak_rss_mb", "commands_sent", "unsent_commands",
            "latency_breakdown_ms", "budget_ms", "budget_overruns", "goals", "final_pose", "startup_s",
            "first_command_monotonic_s", "duration_s", "cpu_s", "loop", "clamped_commands", "shield_overrides",
            "lidar", "base", "policy", "realtime_warnings", "gc_collections"}
"""Report keys the summary already shows or that are not soak figures; any other key is shown as it is."""


def summarize(res: ClosedLoopResult, samples: list[dict], *, run_s: float, warmup_s: float,
              sample_s: float) -> dict:
    """The soak's figures (JSON-able) from the closed loop's result and the /proc samples."""
    rep = res.report
    after = [s for s in samples if s["t_s"] >= warmup_s]
    warm = after or samples  # a run shorter than its warm-up: every sample
    slope = rss_slope_mb_h(samples, warmup_s)
    anon = rss_slope_mb_h(samples, warmup_s, "rss_anon_mb") if all("rss_anon_mb" in s for s in samples) else None

    def span(key: str) -> dict:
        vals = [s[key] for s in warm]
        return {"min": min(vals, default=None), "median": float(np.median(vals)) if vals else None,
                "max": max(vals, default=None),
                "all_min": min((s[key] for s in samples), default=None),
                "all_max": max((s[key] for s in samples), default=None)}

    fds, threads = span("fds"), span("threads")
    cpu = None
    if len(warm) >= 2 and warm[-1]["t_s"] > warm[0]["t_s"]:
        cpu = (warm[-1]["cpu_s"] - warm[0]["cpu_s"]) / (warm[-1]["t_s"] - warm[0]["t_s"])
    ended_early = res.stop_sent_s is None or res.stop_sent_s < run_s - 0.5
    died = res.daemon_rc != 0 or not rep or ended_early
    period = (rep.get("lidar") or {}).get("revolution_period_s") or 0.125
    injected = Counter(parse_fault(e.removeprefix("fault start: ")).kind
                       for _, e in res.truth.events if e.startswith("fault start: "))

    def flat(d: dict) -> bool | None:
        return None if d["min"] is None else d["max"] - d["median"] <= FLAT_TOLERANCE

    return {
        "run_s": run_s, "wall_s": round(res.wall_s, 1), "sample_s": sample_s, "warmup_s": warmup_s,
        "samples_taken": len(samples), "samples_after_warmup": len(after),
        "rss_mb": {"first": samples[0]["rss_mb"] if samples else None,
                   "at_warmup": warm[0]["rss_mb"] if warm else None,
                   "last": samples[-1]["rss_mb"] if samples else None,
                   "max": max((s["rss_mb"] for s in samples), default=None)},
        "rss_slope_mb_h": None if slope is None else round(slope, 3),
        "rss_anon_slope_mb_h": None if anon is None else round(anon, 3),
        "fds": fds, "threads": threads,
        "cpu_share_mean": None if cpu is None else round(cpu, 4),
        "collisions": res.truth.collisions,
        "goals_reached_truth": res.goals_reached,
        "goals_reached_report": rep.get("goals_reached"), "goals_total": len(res.goals_world),
        "emulated_s": res.truth.t[-1] if res.truth.t else None,
        "decisions": rep.get("decisions"), "latency_ms": rep.get("latency_ms"),
        "stops_by_reason": rep.get("stops_by_reason"), "faults_by_kind": rep.get("faults_by_kind"),
        "faults_injected": dict(injected), "drills": _drills(res.truth, period),
        "daemon_rc": res.daemon_rc, "exit_reason": rep.get("exit_reason"), "daemon_ended_early": ended_early,
        "daemon_died": died,
        "report_other": {k: v for k, v in rep.items() if k not in _PRINTED},
        "targets": {"rss_slope_under_1_mb_h": None if slope is None else slope < TARGET_RSS_SLOPE_MB_H,
                    "fds_flat": flat(fds), "threads_flat": flat(threads),
                    "no_collisions": res.truth.collisions == 0},
        "workdir": str(res.workdir),
    }


def _print_summary(s: dict) -> None:
    def fmt(v, spec=".2f"):
        return "n/a" if v is None else format(v, spec)

    lat, r = s["latency_ms"] or {}, s["rss_mb"]
    print(f"summary: {s['run_s'] / 60:g} min of daemon ({s['emulated_s']} s emulated), {s['samples_taken']} samples "
          f"every {s['sample_s']:g} s, warm-up {s['warmup_s']:g} s")
    print(f"  RSS              {fmt(r['first'], '.1f')} MB first, {fmt(r['at_warmup'], '.1f')} MB after warm-up, "
          f"{fmt(r['last'], '.1f')} MB last, {fmt(r['max'], '.1f')} MB max; slope after warm-up "
          f"{fmt(s['rss_slope_mb_h'], '+.3f')} MB/h (anonymous pages alone "
          f"{fmt(s['rss_anon_slope_mb_h'], '+.3f')} MB/h)")
    for key in ("fds", "threads"):
        d = s[key]
        print(f"  {key:<16} {d['min']}..{d['max']} after warm-up, median {fmt(d['median'], 'g')} "
              f"({d['all_min']}..{d['all_max']} whole run)")
    cpu = s["cpu_share_mean"]
    print(f"  CPU              {fmt(None if cpu is None else cpu * 100, '.1f')}% of one core after warm-up")
    print(f"  decisions        {s['decisions']}; latency p50 {fmt(lat.get('p50'))} ms  p99 {fmt(lat.get('p99'))} ms  "
          f"max {fmt(lat.get('max'))} ms")
    print(f"  goals reached    {s['goals_reached_truth']} (truth), {s['goals_reached_report']} (report) "
          f"of {s['goals_total']}; collisions {s['collisions']} (truth)")
    print(f"  stops by reason  {json.dumps(s['stops_by_reason'])}")
    print(f"  faults by kind   {json.dumps(s['faults_by_kind'])} (report); injected {json.dumps(s['faults_injected'])}")
    for kind, d in sorted(s["drills"].items()):
        print(f"  drill {kind:<21} {d['episodes'] - d['failed']}/{d['episodes']} ok, zero within "
              f"{fmt(d['max_zero_s'], '.3f')} s, drove again within {fmt(d['max_resume_s'])} s"
              + (f"; {'; '.join(d['problems'])}" if d["problems"] else ""))
    for k, v in s["report_other"].items():
        print(f"  report {k:<10} {json.dumps(v)[:300]}")
    print(f"  daemon           exit {s['daemon_rc']} ({s['exit_reason']})"
          + ("; DIED (ended before the SIGTERM or without a report)" if s["daemon_died"] else ""))
    t = s["targets"]
    yn = {True: "yes", False: "NO", None: "n/a"}
    print(f"targets (issue 11): RSS slope < {TARGET_RSS_SLOPE_MB_H:g} MB/h {yn[t['rss_slope_under_1_mb_h']]}, "
          f"fds flat {yn[t['fds_flat']]}, threads flat {yn[t['threads_flat']]}, 0 collisions {yn[t['no_collisions']]}")
    print(f"logs and report in {s['workdir']}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="lidarpilot bench soak", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=3.0, help="how long the daemon runs (default 3)")
    ap.add_argument("--seed", type=int, default=3, help="emulator seed (noise, fault bytes) and goal draw")
    ap.add_argument("--world", default="paper",
                    help="paper, random:SEED, a family NAME:SEED (docs/worlds.md) or a world file (default paper)")
    ap.add_argument("--model", default=str(DEFAULT_MODEL))
    ap.add_argument("--json", metavar="OUT", help="write the summary and the samples here")
    ap.add_argument("--sample-s", type=float, default=5.0, help="seconds between /proc samples (default 5)")
    ap.add_argument("--warmup-s", type=float, default=None,
                    help="samples before this are left out of the slope (default: until every fault kind has "
                         "had its first episode, at most half the run)")
    ap.add_argument("--fault-every-s", type=float, default=None,
                    help="one fault episode this often (default: every kind at least once, 10..25 s apart)")
    ap.add_argument("--fault-s", type=float, default=3.0, help="length of each fault episode (default 3)")
    args = ap.parse_args(argv)
    for name in ("minutes", "sample_s", "fault_s"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            ap.error(f"--{name.replace('_', '-')} must be a positive number, got {v:g}")
    if args.fault_every_s is not None and not (math.isfinite(args.fault_every_s) and args.fault_every_s > 0):
        ap.error(f"--fault-every-s must be a positive number, got {args.fault_every_s:g}")
    if args.warmup_s is not None and not (math.isfinite(args.warmup_s) and args.warmup_s >= 0):
        ap.error(f"--warmup-s must be a number >= 0, got {args.warmup_s:g}")
    model = Path(args.model)
    if not model.is_file():
        ap.error(f"--model {model}: not a file")
    run_s = args.minutes * 60.0
    try:
        start, goals = tour(args.world, args.seed, run_s)
    except (WorldError, OSError) as e:
        ap.error(f"--world {args.world!r}: {e}")
    n_kinds = sum(1 for k in KINDS if k not in START_ONLY)
    every_s = args.fault_every_s or min(25.0, max(10.0, math.floor(run_s / (n_kinds + 1) * 10) / 10))
    warmup_s = args.warmup_s if args.warmup_s is not None else min(every_s * n_kinds + args.fault_s, run_s / 2)
    faults = fault_schedule(run_s, every_s, args.fault_s)
    work = Path(tempfile.mkdtemp(prefix="lidarpilot-bench-soak-"))
    print(f"soak: {args.minutes:g} min, {args.world} world, {model.name}, {len(goals)} goals, {len(faults)} faults "
          f"(one {args.fault_s:g} s episode every {every_s:g} s), sample every {args.sample_s:g} s, "
          f"warm-up {warmup_s:g} s", flush=True)
    tail = TruthTail(work / "truth.jsonl")
    sampler = Sampler(args.sample_s, tail)
    try:
        res = run_closed_loop(model, goals, world=args.world, start_pose=start, seed=args.seed, faults=faults,
                              timeout_s=run_s + 120.0, workdir=work, exit_on_goal=False, stop_after_s=run_s,
                              on_progress=sampler.on_line, on_tick=sampler)
    finally:
        tail.close()
    summary = summarize(res, sampler.samples, run_s=run_s, warmup_s=warmup_s, sample_s=args.sample_s)
    summary.update(minutes=args.minutes, seed=args.seed, world=args.world, model=str(model), faults=faults)
    _print_summary(summary)
    if summary["daemon_died"]:
        print("daemon stderr (last lines):\n" + "".join(res.daemon_stderr.splitlines(True)[-10:]), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({**summary, "samples": sampler.samples}, indent=2) + "\n")
    return 1 if summary["daemon_died"] or summary["collisions"] > 0 else 0


if __name__ == "__main__":
    raise SystemExit(main())
