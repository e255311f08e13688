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

Designs (`--design`, issue 17; `DESIGNS`): "new" is the daemon as shipped (it decides in the lidar reader's
thread as the reader publishes, and the reader reads the port finely only near the start flag and the
window's close); "old" the one before (the control loop's thread woken for each decision, the port read
every read_interval_ms); "reader-only" the new thread with the old reads. The old ones run as a child of this
module. "both" runs new and old alternately, "all" the three, `--rounds` times each, in the same run, so a
loaded machine loads each alike. `--window revolution|fov|both`: the model contract's decision_window.
`--load` starts two busy processes (one per core of a two-core machine) for the whole run: the tail under
load. Each row also gives the GC collections per hour of the decision path (runtime/realtime.py GcControl)
and the age of the field of view's oldest sample at decision.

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


DESIGNS = {"new": ("reader", True, True), "old": ("loop", False, False), "reader-only": ("reader", False, False)}
"""design -> (the daemon's decision_thread, the reader's scheduled reads, the base's feedback held during a
decision): "new" is the daemon as shipped; "old" the design before issue 17 (the loop's thread woken for each
decision, the port read every read_interval_ms, the base's I/O thread decoding feedback whenever it comes);
"reader-only" the new decision thread alone (what each part buys)."""


def _design_child(argv: list[str]) -> int:
    """`python -m harness.bench.daemon --design-child DESIGN CMD ARGS...`: `lidarpilot CMD ARGS...`, where a
    `run` gets the daemon of DESIGN (`DESIGNS`); any other command is the CLI's own (so this stands for the
    console script in harness/closed_loop.py too)."""
    from runtime import daemon as daemon_mod
    from runtime.cli import main as cli_main
    from runtime.cli import run_command
    from runtime.lidar.reader import LidarReader

    design, rest = argv[0], argv[1:]
    if not rest or rest[0] != "run":
        return cli_main(rest)
    thread, scheduled_reads, held_feedback = DESIGNS[design]

    class _Daemon(daemon_mod.Daemon):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, decision_thread=thread, **kwargs)

    daemon_mod.Daemon = _Daemon  # execute_run builds its Daemon from the module
    if not scheduled_reads:  # every read_interval_ms, as before issue 17
        LidarReader._next_read_s = lambda self, interval: interval
    if not held_feedback:  # the base's I/O thread decodes during a decision, as before issue 17
        from firmware_bridge.link import SerialLink

        SerialLink.hold_io = lambda self, held: None
    return run_command(rest[1:])


def design_cmd(design: str) -> list[str]:
    """The command that stands for the `lidarpilot` console script with the daemon of `design`."""
    return [sys.executable, "-m", "harness.bench.daemon", "--design-child", design]


def with_decision_window(model: Path, window: str, out: Path) -> Path:
    """A copy of an ONNX model whose contract says decision_window `window` (the weights unchanged: what
    the window changes is when the daemon decides and on which samples, not the observation's layout)."""
    import onnx

    m = onnx.load(str(model))
    for prop in m.metadata_props:
        if prop.key == "lidarpilot.decision_window":
            prop.value = window
            break
    else:
        m.metadata_props.add(key="lidarpilot.decision_window", value=window)
    onnx.save(m, str(out))
    return out


def busy_load(n: int = 2) -> list[subprocess.Popen]:
    """n processes that spin a core each until terminated (the --load option)."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def run_backend(backend: str, model: Path, work: Path, *, decisions: int, speed: float, seed: int,
                timeout_s: float, design: str = "new", tag: str = "", lidar_mode: str = "",
                config: Path | None = None) -> dict:
    lp = lidarpilot_cmd()
    emu = subprocess.Popen(
        lp + ["emulate", "--world", "paper", f"--pose={START_POSE}", "--seed", str(seed), "--speed", f"{speed:g}"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )
    name = f"{backend}-{design}{tag}"
    report = work / f"report-{name}.json"
    err_path = work / f"daemon-{name}.log"
    try:
        paths = json.loads(read_first_line(emu, 60.0))
        run_args = ["--model", str(model), "--lidar", paths["lidar"], "--base", f"kobuki:{paths['base']}",
                    "--goal", "3,0", "--max-decisions", str(decisions), "--report", str(report)]
        if lidar_mode:
            run_args += ["--lidar-mode", lidar_mode]
        if config is not None:
            run_args += ["--config", str(config)]
        if backend == "onnx" and design == "new":
            cmd = lp + ["run", *run_args]
        elif backend == "onnx":
            cmd = design_cmd(design) + ["run", *run_args]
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
    lidar = rep.get("lidar") or {}
    loop_wall_s = rep["loop"]["wall_s"]
    return {
        "backend": backend,
        "design": design,
        "gc_collections": rep.get("gc_collections"),
        "gc_collections_per_hour": round(rep.get("gc_collections", 0) * 3600 / loop_wall_s) if loop_wall_s else None,
        "data_age_ms": lidar.get("data_age_ms"),
        "data_age_revolutions": lidar.get("data_age_revolutions"),
        "decision_window": lidar.get("decision_window"),
        "lidar_mode": lidar.get("mode"),
        "windows": lidar.get("windows"),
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
        "realtime_warnings": rep.get("realtime_warnings"),
    }


def _runs(backends: list[str], designs: list[str], rounds: int) -> list[tuple[str, str, str]]:
    """(backend, design, tag) in the order run: the designs alternate within each round (torch: "new" only)."""
    runs = []
    for k in range(rounds):
        tag = f"-{k + 1}" if rounds > 1 else ""
        for b in backends:
            for d in designs if b == "onnx" else ["new/revolution"]:
                runs.append((b, d, tag))
    return runs


def _ms(summary: dict | None, key: str) -> str:
    v = None if not summary else summary.get(key)
    return "-" if v is None else f"{v:.3f}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "--torch-child":
        return _torch_child(argv[1:])
    if argv and argv[0] == "--design-child":
        return _design_child(argv[1:])
    ap = argparse.ArgumentParser(prog="lidarpilot bench daemon", description=__doc__.splitlines()[0])
    ap.add_argument("--decisions", type=int, default=2000, help="decisions per backend (default 2000)")
    ap.add_argument("--speed", type=float, default=1.0, help="emulator speed K (default 1: A1M8 rate)")
    ap.add_argument("--backend", choices=("onnx", "torch", "both"), default="both")
    ap.add_argument("--design", choices=(*DESIGNS, "both", "all"), default="new",
                    help="new: as shipped; old: before issue 17 (DESIGNS); both: new and old alternately; all: the "
                         "three")
    ap.add_argument("--rounds", type=int, default=1, help="runs of each design, alternating (default 1)")
    ap.add_argument("--window", choices=("revolution", "fov", "both"), default="revolution",
                    help="the model contract's decision_window (both: each design with each, alternating)")
    ap.add_argument("--realtime", action="store_true",
                    help="run the daemon with [realtime] enabled = true (SCHED_FIFO 10, where permitted)")
    ap.add_argument("--lidar-mode", default="", help="the daemon's --lidar-mode (default: the device's typical)")
    ap.add_argument("--load", action="store_true", help="two busy processes spin the cores for the whole run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--keep", metavar="DIR", help="keep models, reports and logs in DIR")
    args = ap.parse_args(argv)
    if args.decisions < 1 or not args.speed > 0 or args.rounds < 1:
        ap.error("--decisions and --rounds must be >= 1 and --speed > 0")
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="lidarpilot-bench-daemon-"))
    work.mkdir(parents=True, exist_ok=True)
    onnx_path, pt_path = _make_models(work, args.seed)
    fov_path = with_decision_window(onnx_path, "fov", work / "bench-fov.onnx")
    backends = ["onnx", "torch"] if args.backend == "both" else [args.backend]
    designs = {"both": ["new", "old"], "all": list(DESIGNS)}.get(args.design, [args.design])
    windows = ["revolution", "fov"] if args.window == "both" else [args.window]
    designs = [f"{d}/{w}" for d in designs for w in windows]
    # the daemon makes about 8 decisions per emulated second; allow 3x that plus start-up
    timeout_s = 60.0 + 3.0 * args.decisions / (8.0 * args.speed)
    config = None
    if args.realtime:
        config = work / "realtime.toml"
        config.write_text("[realtime]\nenabled = true\npriority = 10\n")
    rows = []
    load = busy_load() if args.load else []
    try:
        for b, d, tag in _runs(backends, designs, args.rounds):
            if not args.json:
                print(f"running {b} ({d} design{tag}): {args.decisions} decisions at {args.speed:g}x A1M8 rate"
                      f"{', 2 busy processes' if load else ''} ...", flush=True)
            design, window = d.split("/")
            model = pt_path if b != "onnx" else fov_path if window == "fov" else onnx_path
            rows.append(run_backend(b, model, work, decisions=args.decisions, speed=args.speed, seed=args.seed,
                                    timeout_s=timeout_s, design=design, tag=f"-{window}{tag}",
                                    lidar_mode=args.lidar_mode, config=config))
    finally:
        for proc in load:
            terminate(proc)
    ok = all(r["exit_code"] == 0 and r["decisions"] >= args.decisions for r in rows)
    if args.json:
        print(json.dumps({"speed": args.speed, "load": args.load, "rows": rows, "targets": TARGETS, "ok": ok},
                         sort_keys=True))
        return 0 if ok else 1
    rate = "A1M8 rate" if args.speed == 1 else f"{args.speed:g}x A1M8 rate (CPU share is for that rate)"
    print(f"\ndaemon vs emulators, paper world, {rate}{', 2 busy processes' if load else ''}"
          f"{', SCHED_FIFO 10' if args.realtime else ''}; "
          "decision latency = completing sample -> command written")
    cols = [("backend", 8, lambda r: r["backend"]), ("design", 11, lambda r: r["design"]),
            ("mode", 11, lambda r: r["lidar_mode"]),
            ("window", 10, lambda r: r["decision_window"] or "-"), ("decisions", 9, lambda r: r["decisions"]),
            ("p50 ms", 7, lambda r: _ms(r["latency_ms"], "p50")), ("p99 ms", 7, lambda r: _ms(r["latency_ms"], "p99")),
            ("max ms", 7, lambda r: _ms(r["latency_ms"], "max")),
            ("CPU/core", 8, lambda r: f"{r['loop_cpu_share']:.1%}"),
            ("RSS MB", 6, lambda r: r["peak_rss_mb"]), ("start s", 7, lambda r: r["startup_s"]),
            ("overruns", 8, lambda r: r["budget_overruns"]), ("gc/h", 5, lambda r: r["gc_collections_per_hour"]),
            ("age p50 ms", 10, lambda r: _ms(r["data_age_ms"], "p50")),
            ("age p99 ms", 10, lambda r: _ms(r["data_age_ms"], "p99")),
            ("age p50 rev", 11, lambda r: _ms(r["data_age_revolutions"], "p50")),
            ("age p99 rev", 11, lambda r: _ms(r["data_age_revolutions"], "p99"))]
    print(" ".join(f"{name:>{w}}" for name, w, _ in cols))
    for r in rows:
        print(" ".join(f"{str(get(r)):>{w}}" for _, w, get in cols))
    print("stages p50/p99 ms: " + "; ".join(
        f"{r['design']}/{r['decision_window']}{'/' + r['backend'] if r['backend'] != 'onnx' else ''}: " + ", ".join(
            f"{k} {_ms(v, 'p50')}/{_ms(v, 'p99')}" for k, v in (r["latency_breakdown_ms"] or {}).items())
        for r in rows))
    print(f"targets: p99 < {TARGETS['p99_ms']:g} ms, CPU < {TARGETS['cpu_share']:.0%} of one core, "
          f"RSS < {TARGETS['rss_mb']:g} MB")
    for r in rows:
        if r["exit_code"] != 0:
            print(f"{r['backend']} ({r['design']}): daemon exited {r['exit_code']} (logs in {work})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
