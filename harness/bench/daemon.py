"""`lidarpilot bench daemon`: the daemon's numbers against the emulators at A1M8 rate (issue 5, section 5).

For each backend, `lidarpilot emulate` (RPLidar + Kobuki on ptys, paper world) and the daemon run as
separate processes, as on the robot; the daemon exits by itself after N decisions (`--max-decisions`).
Printed per backend:

- decision latency p50 / p99 / max (sample that completed the revolution -> command bytes written), from
  the daemon's own report, over every decision;
- CPU share of one core in the steady state (from the first command to exit; all of the daemon's
  threads: lidar reader, base I/O, control loop), and the whole process's CPU time from os.wait4;
- peak RSS (VmHWM of the daemon's process image, from its report);
- start-up time to the first command (from process creation, the daemon's report; and from spawn).

Backends: "onnx" is the real `lidarpilot run` with onnxruntime; "torch" is the same daemon loop
(runtime.cli.execute_run) with the same weights run by torch (one thread, inference mode), started as a
child of this module: what the export buys. The network is the paper's 183-124-124-5 MLP with seeded
weights and a bias that always picks action 0, so the robot drives 0.2 m circles in free space and every
decision is a real motion command.

`--speed K` runs the emulators K times faster than real time to shorten the wall time: latencies stay
per-decision measurements, but the daemon then does K times the work per second, so its CPU share is
reported for K x A1 rate (divide by K for an estimate at real rate). The defaults (2,000 decisions at
speed 1, about 4.5 minutes per backend) are what `make bench` runs.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from harness.closed_loop import lidarpilot_cmd, read_first_line, terminate
from runtime.contract import PolicyContract
from runtime.policy import NonFiniteOutput

__all__ = ["main", "TorchPolicy"]

START_POSE = "-1.2,0,0"
TARGETS = {"p99_ms": 2.0, "cpu_share": 0.15, "rss_mb": 120.0}


class TorchPolicy:
    """The runtime's policy interface over a torch QNetwork (for the comparison only: the robot runs ONNX)."""

    def __init__(self, net, contract: PolicyContract, path: str = ""):
        import torch

        self._torch = torch
        self.net = net.eval()
        self.contract = contract
        self.path = path

    def act(self, obs: np.ndarray) -> tuple[int, np.ndarray]:
        torch = self._torch
        with torch.inference_mode():
            q = self.net(torch.from_numpy(np.asarray(obs, dtype=np.float32)).unsqueeze(0))[0].numpy()
        if not np.isfinite(q).all():
            raise NonFiniteOutput(f"non-finite Q-values {q.tolist()}")
        return int(np.argmax(q)), q.astype(np.float32)

    def describe(self) -> dict:
        return {"backend": "torch", "path": self.path, "threads": self._torch.get_num_threads()}


def _make_models(work: Path, seed: int) -> tuple[Path, Path]:
    """The same seeded network as ONNX (via training.export) and as a torch checkpoint."""
    import torch

    from training.dqn import QNetwork
    from training.export import export_network

    torch.manual_seed(seed)
    contract = PolicyContract()
    net = QNetwork(contract.observation.obs_size, contract.actions.n, (124, 124))
    with torch.no_grad():
        net.net[-1].bias[0] = 1000.0  # always action 0 (v 0.3, omega +1.5): circles of 0.2 m radius
    onnx_path = work / "bench.onnx"
    export_network(net, contract, onnx_path, extra={"bench": {"seed": seed}}, n_compare=50)
    pt_path = work / "bench.pt"
    torch.save({"state_dict": net.state_dict(), "contract": contract.to_json(), "hidden": [124, 124]}, pt_path)
    return onnx_path, pt_path


def _torch_child(argv: list[str]) -> int:
    """`python -m harness.bench.daemon --torch-child CKPT RUN-ARGS...`: the daemon loop with torch."""
    import torch

    from runtime.cli import execute_run, prepare_run, setup_logging
    from runtime.policy import check_contract
    from training.dqn import QNetwork

    torch.set_num_threads(1)
    ckpt, run_argv = argv[0], argv[1:]
    cfg = prepare_run(run_argv)
    setup_logging(cfg.log_level)
    blob = torch.load(ckpt, map_location="cpu", weights_only=True)
    contract = PolicyContract.from_json(blob["contract"])
    check_contract(contract, cfg.lidar, cfg.supervisor)
    net = QNetwork(contract.observation.obs_size, contract.actions.n, tuple(blob["hidden"]))
    net.load_state_dict(blob["state_dict"])
    return execute_run(cfg, TorchPolicy(net, contract, ckpt))


def run_backend(backend: str, model: Path, work: Path, *, decisions: int, speed: float, seed: int,
                timeout_s: float) -> dict:
    lp = lidarpilot_cmd()
    emu = subprocess.Popen(
        lp + ["emulate", "--world", "paper", f"--pose={START_POSE}", "--seed", str(seed), "--speed", f"{speed:g}"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )
    report = work / f"report-{backend}.json"
    err_path = work / f"daemon-{backend}.log"
    try:
        paths = json.loads(read_first_line(emu, 60.0))
        run_args = ["--model", str(model), "--lidar", paths["lidar"], "--base", f"kobuki:{paths['base']}",
                    "--goal", "3,0", "--max-decisions", str(decisions), "--report", str(report)]
        if backend == "onnx":
            cmd = lp + ["run", *run_args]
        else:
            cmd = [sys.executable, "-m", "harness.bench.daemon", "--torch-child", str(model), *run_args]
        with open(err_path, "w") as err:
            t_spawn = time.monotonic()
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
            killer = threading.Timer(timeout_s, lambda: proc.send_signal(signal.SIGTERM))
            killer.start()
            _, status, ru = os.wait4(proc.pid, 0)
            killer.cancel()
            proc.returncode = os.waitstatus_to_exitcode(status)
    finally:
        terminate(emu)
    if not report.exists():
        raise RuntimeError(f"{backend}: the daemon wrote no report (exit {proc.returncode}); see {err_path}")
    rep = json.loads(report.read_text())
    first = rep.get("first_command_monotonic_s")
    return {
        "backend": backend,
        "exit_code": proc.returncode,
        "decisions": rep["decisions"],
        "latency_ms": rep["latency_ms"],
        "latency_breakdown_ms": rep.get("latency_breakdown_ms"),
        "budget_overruns": rep["budget_overruns"],
        "loop_cpu_share": rep["loop"]["cpu_share"],
        "loop_decision_rate_hz": rep["loop"]["decision_rate_hz"],
        "process_cpu_s": round(ru.ru_utime + ru.ru_stime, 3),
        "peak_rss_mb": rep["peak_rss_mb"],  # VmHWM of the daemon's own image (wait4's maxrss counts the fork)
        "startup_s": rep["startup_s"],
        "spawn_to_first_command_s": None if first is None else round(first - t_spawn, 3),
        "stops_by_reason": rep["stops_by_reason"],
        "faults_by_kind": rep["faults_by_kind"],
    }


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "--torch-child":
        return _torch_child(argv[1:])
    ap = argparse.ArgumentParser(prog="lidarpilot bench daemon", description=__doc__.splitlines()[0])
    ap.add_argument("--decisions", type=int, default=2000, help="decisions per backend (default 2000)")
    ap.add_argument("--speed", type=float, default=1.0, help="emulator speed K (default 1: A1M8 rate)")
    ap.add_argument("--backend", choices=("onnx", "torch", "both"), default="both")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--keep", metavar="DIR", help="keep models, reports and logs in DIR")
    args = ap.parse_args(argv)
    if args.decisions < 1 or not args.speed > 0:
        ap.error("--decisions must be >= 1 and --speed > 0")
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="lidarpilot-bench-daemon-"))
    work.mkdir(parents=True, exist_ok=True)
    onnx_path, pt_path = _make_models(work, args.seed)
    backends = ["onnx", "torch"] if args.backend == "both" else [args.backend]
    # the daemon makes about 8 decisions per emulated second; allow 3x that plus start-up
    timeout_s = 60.0 + 3.0 * args.decisions / (8.0 * args.speed)
    rows = []
    for b in backends:
        if not args.json:
            print(f"running {b}: {args.decisions} decisions at {args.speed:g}x A1M8 rate ...", flush=True)
        rows.append(run_backend(b, onnx_path if b == "onnx" else pt_path, work, decisions=args.decisions,
                                speed=args.speed, seed=args.seed, timeout_s=timeout_s))
    ok = all(r["exit_code"] == 0 and r["decisions"] >= args.decisions for r in rows)
    if args.json:
        print(json.dumps({"speed": args.speed, "rows": rows, "targets": TARGETS, "ok": ok}, sort_keys=True))
        return 0 if ok else 1
    rate = "A1M8 rate" if args.speed == 1 else f"{args.speed:g}x A1M8 rate (CPU share is for that rate)"
    print(f"\ndaemon vs emulators, paper world, {rate}; decision latency = completing sample -> command written")
    print(f"{'backend':8} {'decisions':>9} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} {'CPU/core':>9} {'RSS MB':>7}"
          f" {'start s':>8} {'overruns':>8}")
    for r in rows:
        lat = r["latency_ms"]
        print(f"{r['backend']:8} {r['decisions']:>9} {lat['p50']:>7.3f} {lat['p99']:>7.3f} {lat['max']:>7.2f}"
              f" {r['loop_cpu_share']:>8.1%} {r['peak_rss_mb']:>7.1f} {r['startup_s']:>8.2f} {r['budget_overruns']:>8}")
    print(f"targets: p99 < {TARGETS['p99_ms']:g} ms, CPU < {TARGETS['cpu_share']:.0%} of one core, "
          f"RSS < {TARGETS['rss_mb']:g} MB")
    for r in rows:
        if r["exit_code"] != 0:
            print(f"{r['backend']}: daemon exited {r['exit_code']} (logs in {work})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
