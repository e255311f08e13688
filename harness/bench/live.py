"""`lidarpilot bench live`: what the live view costs the control loop (issue 15, part 3).

Two parts, each printed with its baseline beside it, from the same run:

1. The daemon against the emulators (`lidarpilot emulate`, paper world, A1M8 at real time; the shipped model
   models/paper-room.onnx), N decisions each (`--max-decisions`): without `--live`; with `--live` and no client;
   with `--live` and one client subscribed to every channel and reading everything (the `websockets` sync
   client in this process). Printed: decision latency p50 / p99 / max (the daemon's report: sample that
   completed the revolution -> command written), the loop's CPU share of one core, and what the client got.
   `--rounds K` alternates the three K times, so a loaded machine loads each alike.
2. The sink's own cost in the calling thread, per decision handed over (`LiveServer.decision`, a client
   subscribed to everything and reading, in a process of its own): the frame's reference queued for the server
   thread to encode, which looks for it every POLL_S (what the daemon does), against waking the server thread
   for each frame (poll_s=0), and against encoding it in the calling thread (encode_in_loop=True). A1M8
   Sensitivity-sized frames (harness/bench/record.py synthetic_frames), handed over at 4x A1 rate. Printed:
   wall time per call p50 / p99 / max (GIL waits included: what the loop would see) and the calling thread's
   CPU time per call.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from harness.closed_loop import lidarpilot_cmd, read_first_line, terminate

__all__ = ["main"]

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "models" / "paper-room.onnx"
START_POSE = "-1.4,0,0"
CONDITIONS = ("no --live", "--live, no client", "--live + client")


class Reader(threading.Thread):
    """A Foxglove client that subscribes to every advertised channel and reads until the server goes away."""

    def __init__(self, url: str, timeout_s: float = 60.0):
        super().__init__(name="bench-live-client", daemon=True)
        self.url, self.timeout_s = url, timeout_s
        self.messages = 0
        self.bytes = 0
        self.error: str | None = None
        self.connected = threading.Event()

    def run(self) -> None:
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect

        deadline = time.monotonic() + self.timeout_s
        client = None
        while client is None:
            try:
                client = connect(self.url, subprotocols=["foxglove.websocket.v1"], open_timeout=2)
            except OSError:
                if time.monotonic() > deadline:
                    self.error = f"no live view at {self.url} within {self.timeout_s:g} s"
                    return
                time.sleep(0.1)
        with client:
            try:
                json.loads(client.recv(timeout=10))  # serverInfo
                adv = json.loads(client.recv(timeout=10))
                client.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": c["id"], "channelId": c["id"]} for c in adv["channels"]]}))
                self.connected.set()
                while True:
                    msg = client.recv()
                    if isinstance(msg, bytes):
                        self.messages += 1
                        self.bytes += len(msg)
            except ConnectionClosed:
                pass
            except Exception as e:  # reported in the table, never a traceback
                self.error = f"{type(e).__name__}: {e}"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_daemon(condition: str, work: Path, *, decisions: int, seed: int, tag: str) -> dict:
    lp = lidarpilot_cmd()
    emu = subprocess.Popen(lp + ["emulate", "--world", "paper", f"--pose={START_POSE}", "--seed", str(seed)],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    report = work / f"report-{tag}.json"
    reader = None
    try:
        paths = json.loads(read_first_line(emu, 60.0))
        cmd = lp + ["run", "--model", str(MODEL), "--lidar", paths["lidar"], "--base", f"kobuki:{paths['base']}",
                    "--goal", "3,0", "--max-decisions", str(decisions), "--report", str(report)]
        if condition != CONDITIONS[0]:
            port = free_port()
            cmd += ["--live", f"127.0.0.1:{port}"]
        with open(work / f"daemon-{tag}.log", "w") as err:
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
            if condition == CONDITIONS[2]:
                reader = Reader(f"ws://127.0.0.1:{port}")
                reader.start()
            code = proc.wait(timeout=decisions / 2 + 120)
        if reader is not None:
            reader.join(10)
    finally:
        terminate(emu)
    rep = json.loads(report.read_text())
    live = next((s for s in rep.get("sinks", ()) if s.get("kind") == "LiveServer"), {})
    return {"condition": condition, "exit_code": code, "decisions": rep["decisions"], "latency_ms": rep["latency_ms"],
            "loop_cpu_share": rep["loop"]["cpu_share"], "live": live,
            "client": None if reader is None else {"messages": reader.messages, "bytes": reader.bytes,
                                                   "error": reader.error}}


def sink_cost(n: int, seed: int) -> list[tuple[str, np.ndarray, float, int]]:
    """(mode, wall ms per call, CPU ms per call, messages the client got) for the two places of encoding."""
    from harness.bench.record import synthetic_frames
    from runtime.contract import PolicyContract
    from runtime.flight.live import POLL_S, daemon_live_server

    contract = PolicyContract()
    frames = synthetic_frames(n, seed=seed, contract=contract)
    out = []
    for mode, in_loop, poll_s in (("queued, polled (the default)", False, POLL_S),
                                  ("queued, server thread woken", False, 0.0),
                                  ("encoded in the calling thread", True, 0.0)):
        srv = daemon_live_server("127.0.0.1:0", 1e6, contract, encode_in_loop=in_loop, poll_s=poll_s).start()
        # the client in a process of its own, as Foxglove is: its decoding does not share this one's GIL
        child = subprocess.Popen([sys.executable, "-m", "harness.bench.live", "--reader", f"ws://127.0.0.1:{srv.port}"],
                                 stdout=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30
        while not srv.subscribed:  # the subscription reached the server thread
            if time.monotonic() > deadline or child.poll() is not None:
                raise RuntimeError("the bench's client did not subscribe")
            time.sleep(0.01)
        wall = np.empty(n)
        cpu = 0.0
        for i, f in enumerate(frames):
            c0, t0 = time.thread_time(), time.perf_counter()
            srv.decision(f)
            wall[i] = time.perf_counter() - t0
            cpu += time.thread_time() - c0
            time.sleep(0.125 / 4)  # decisions come one at a time (4x A1 rate), not in a burst
        deadline = time.monotonic() + 10
        while srv.stats()["frames_sent"] < n - srv.stats()["frames_overtaken"] and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        srv.close()
        got = json.loads(child.communicate(timeout=30)[0] or "{}")
        out.append((mode, wall * 1e3, cpu * 1e3 / n, got.get("messages", 0)))
    return out


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="lidarpilot bench live", description=__doc__.splitlines()[0])
    ap.add_argument("--decisions", type=int, default=400, help="decisions per daemon run (default 400: ~50 s)")
    ap.add_argument("--rounds", type=int, default=1, help="the three daemon runs, alternated, K times (default 1)")
    ap.add_argument("--sink-frames", type=int, default=400, help="frames handed to the sink in part 2 (default 400)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-daemon", action="store_true", help="part 2 only")
    ap.add_argument("--reader", metavar="URL", help=argparse.SUPPRESS)  # part 2's client process
    args = ap.parse_args(argv)
    if args.reader:
        reader = Reader(args.reader, timeout_s=20)
        reader.run()
        print(json.dumps({"messages": reader.messages, "bytes": reader.bytes, "error": reader.error}))
        return 0
    print(f"bench live: {time.strftime('%Y-%m-%d %H:%M')} (machine load avg {_loadavg()})")
    if not args.skip_daemon:
        print(f"1. the daemon against the emulators (A1M8, paper world, real time), {args.decisions} decisions "
              f"per run, {args.rounds} round(s)")
        print(f"  {'condition':20s} {'p50 ms':>7s} {'p99 ms':>7s} {'max ms':>7s} {'loop CPU':>8s}  client / server")
        with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp:
            for r in range(args.rounds):
                for k, cond in enumerate(CONDITIONS):
                    res = run_daemon(cond, Path(tmp), decisions=args.decisions, seed=args.seed, tag=f"{r}-{k}")
                    lat = res["latency_ms"]
                    cl, live = res["client"], res["live"]
                    extra = ""
                    if live:
                        extra = (f"server: {live.get('messages_sent', 0)} messages, {live.get('frames_sent', 0)} "
                                 f"frames, {live.get('clients_dropped', 0)} dropped")
                    if cl:
                        extra = (f"client: {cl['messages']} messages, {cl['bytes'] / 1e6:.1f} MB"
                                 f"{', ' + cl['error'] if cl['error'] else ''}; " + extra)
                    share = "-" if res["loop_cpu_share"] is None else f"{res['loop_cpu_share']:.1%}"
                    code = "" if res["exit_code"] == 0 else f"  (exit {res['exit_code']})"
                    print(f"  {cond:20s} {_fmt(lat['p50']):>7s} {_fmt(lat['p99']):>7s} {_fmt(lat['max']):>7s} "
                          f"{share:>8s}  {extra}{code}", flush=True)
    print(f"2. LiveServer.decision() in the calling thread, {args.sink_frames} frames of 1000 samples, a client "
          "subscribed to every channel and reading")
    print(f"  {'mode':32s} {'p50 ms':>7s} {'p99 ms':>7s} {'max ms':>7s} {'CPU ms/call':>11s}  client got")
    for mode, wall, cpu, got in sink_cost(args.sink_frames, args.seed):
        print(f"  {mode:32s} {np.percentile(wall, 50):7.3f} {np.percentile(wall, 99):7.3f} {wall.max():7.3f} "
              f"{cpu:11.3f}  {got} messages")
    return 0


def _loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "?"


if __name__ == "__main__":
    raise SystemExit(main())
