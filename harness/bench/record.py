"""`lidarpilot bench record`: what recording costs per decision, MCAP (v2) vs JSON lines (v1) vs none.

1. The sinks alone. Frames are A1M8 Sensitivity revolutions (8 kHz at ~8 revolutions/s: ~1000 samples
each, angles on the wire's 1/64 degree grid, distances on its 1/4 mm grid, about a fifth without a return),
built once before timing, so what is timed is the sink's work only: encoding the decision's messages and
writing them to a file in a temporary directory. Printed: CPU time per decision (process time, so a loaded
machine's waits are not counted; the MCAP recorder's writer thread included), as % of one core at 8
decisions/s (the issue's limit: 1%), and the file size per hour of driving.

2. With `--daemon-decisions N`: the real daemon (`lidarpilot run` against `lidarpilot emulate`, A1M8 at its
Sensitivity mode, the paper's 183-124-124-5 network) recording nothing, JSON lines and MCAP, in turns,
`--rounds` times: its control loop's CPU share and decision latency p50/p99 from its report, side by side.
On a loaded machine the CPU share's noise can exceed the difference measured in 1.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from runtime.contract import PolicyContract
from runtime.lidar.revolution import Revolution
from runtime.observation import build_observation
from runtime.telemetry import DecisionFrame

__all__ = ["synthetic_frames", "main"]

DECISION_RATE_HZ = 8.0
SAMPLES_PER_REVOLUTION = 1000


def synthetic_frames(n: int, *, seed: int = 0, samples: int = SAMPLES_PER_REVOLUTION,
                     contract: PolicyContract | None = None, t0_s: float = 1000.0) -> list[DecisionFrame]:
    """`n` decision frames of a robot driving ahead, each with one revolution of `samples` raw samples."""
    contract = contract or PolicyContract()
    spec = contract.observation
    rng = np.random.default_rng(seed)
    frames = []
    t = t0_s
    for i in range(n):
        step = 360.0 / samples
        angle = np.round((np.arange(samples) * step + rng.uniform(0, step)) % 360.0 * 64) / 64
        dist = np.round(rng.uniform(150.0, 6000.0, samples) * 4) / 4
        dist[rng.random(samples) < 0.2] = 0.0
        quality = np.where(dist > 0, rng.integers(10, 60, samples), 0).astype(np.int16)
        t_samples = t + np.arange(samples) / 8000.0
        t_done = float(t_samples[-1] + 1 / 8000.0)
        rev = Revolution(angle, dist, quality, t_samples, t_done)
        pose = (0.05 * i, 0.001 * i, 0.0005 * i)
        goal = (3.0, 0.0)
        obs = build_observation(angle, dist, quality, pose, goal, spec)
        q = rng.normal(size=contract.actions.n).astype(np.float32)
        action = int(np.argmax(q))
        cmd = contract.actions.command(action)
        frames.append(DecisionFrame(
            i=i, t_s=t_done + 0.001, seq=i, generation=1, revolution=rev, new_scan=None, obs=obs,
            n_bins=spec.n_bins, pose=pose, goal_xy=goal, action=action, q=q, proposed=cmd, command=cmd, stop=None,
            latency_ms=1.5, stages_ms={"observation": 0.3, "policy": 0.8, "supervisor": 0.1, "write": 0.3},
            t_written_s=t_done + 0.0025))
        t = t_done
    return frames


def _time_sink(make: Callable[[], object] | None, frames: list[DecisionFrame], repeats: int) -> tuple[float, int]:
    """(CPU seconds per decision, bytes per decision) of a sink over `frames`, best of `repeats`."""
    best = float("inf")
    size = 0
    for _ in range(repeats):
        sink = make() if make else None
        t0 = time.process_time()
        if sink is not None:
            for f in frames:
                sink.decision(f)
            sink.close()
        dt = time.process_time() - t0
        best = min(best, dt)
        if sink is not None:
            size = os.path.getsize(sink.path)
    return best / len(frames), size // max(1, len(frames))


def _daemon_runs(decisions: int, rounds: int, seed: int) -> None:
    import statistics

    from harness.bench.daemon import START_POSE, _make_models
    from harness.closed_loop import run_closed_loop

    print(f"daemon: {decisions} decisions per run, {rounds} rounds, modes in turn (median over rounds)")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        model, _ = _make_models(work, seed)
        rows: dict[str, list[dict]] = {"none": [], "jsonl (v1)": [], "mcap (v2)": []}
        record = {"none": [], "jsonl (v1)": ["--record", str(work / "r.jsonl")],
                  "mcap (v2)": ["--record", str(work / "r.mcap")]}
        for _ in range(rounds):
            for mode in rows:
                res = run_closed_loop(model, [(3.0, 0.0)], start_pose=tuple(map(float, START_POSE.split(","))),
                                      seed=seed, timeout_s=decisions / 8 + 90, workdir=work / "loop",
                                      exit_on_goal=False,
                                      daemon_args=["--max-decisions", str(decisions), *record[mode]])
                if res.daemon_rc != 0:
                    raise RuntimeError(f"daemon ({mode}) exited {res.daemon_rc}: {res.daemon_stderr[-2000:]}")
                rows[mode].append(res.report)
        for mode, reps in rows.items():
            cpu = statistics.median(r["loop"]["cpu_share"] for r in reps)
            p50 = statistics.median(r["latency_ms"]["p50"] for r in reps)
            p99 = statistics.median(r["latency_ms"]["p99"] for r in reps)
            rec = reps[-1].get("record") or {}
            print(f"  {mode:11s} loop CPU {cpu * 100:6.2f} % of a core  latency p50 {p50:6.2f} ms  p99 {p99:6.2f} ms"
                  + (f"  record {rec.get('decisions_written')} decisions written, {rec.get('decisions_dropped')} "
                     "dropped" if rec else ""))


def main(argv: list[str] | None = None) -> int:
    from runtime.flight.mcap_writer import ZSTD_AVAILABLE
    from runtime.flight.recorder import McapRecorder
    from runtime.record import FlightRecorder

    ap = argparse.ArgumentParser(prog="lidarpilot bench record", description=__doc__.splitlines()[0])
    ap.add_argument("--decisions", type=int, default=400, help="decisions per run (default 400: 50 s at 8 Hz)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per sink, best taken (default 3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--daemon-decisions", type=int, default=0,
                    help="also run the real daemon this many decisions per mode (default 0: not)")
    ap.add_argument("--rounds", type=int, default=2, help="daemon runs per mode, in turns (default 2)")
    args = ap.parse_args(argv)
    contract = PolicyContract()
    frames = synthetic_frames(args.decisions, seed=args.seed, contract=contract)
    header = {"model": {"name": "bench"}, "contract": contract.to_metadata(), "config": {}}
    print(f"bench record: {args.decisions} decisions of {SAMPLES_PER_REVOLUTION} samples (A1M8 Sensitivity), "
          f"best of {args.repeats}, CPU time per decision")
    with tempfile.TemporaryDirectory() as tmp:
        sinks = {
            "none": None,
            "jsonl (v1)": lambda: FlightRecorder(Path(tmp) / "run.jsonl", header),
            "mcap (v2)": lambda: McapRecorder(Path(tmp) / "run.mcap", header, compression=""),
        }
        if ZSTD_AVAILABLE:  # what the daemon writes where zstandard is installed
            sinks["mcap zstd"] = lambda: McapRecorder(Path(tmp) / "run-zstd.mcap", header, compression="zstd")
        for name, make in sinks.items():
            per_s, size = _time_sink(make, frames, args.repeats)
            share = per_s * DECISION_RATE_HZ * 100
            mb_h = size * DECISION_RATE_HZ * 3600 / 1e6
            print(f"  {name:11s} {per_s * 1e3:7.3f} ms/decision  {share:6.3f} % of a core at "
                  f"{DECISION_RATE_HZ:g} decisions/s  {size / 1e3:7.2f} kB/decision  {mb_h:8.1f} MB/hour")
    if args.daemon_decisions > 0:
        _daemon_runs(args.daemon_decisions, args.rounds, args.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
