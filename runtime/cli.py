"""`lidarpilot`: the console script. Built in: `run` (the daemon), `replay`, `bench`.

Every other sub-command lives outside the robot's packages and is found through the entry-point group
"lidarpilot.commands" (emulate, train, evaluate, export, ...); `lidarpilot bench NAME|all` uses the group
"lidarpilot.benchmarks". Only the entry point asked for is loaded, so `lidarpilot run` and `lidarpilot
--help` never import the simulator or the training stack (tests/test_import_chain.py checks it). A missing
optional dependency gives one line naming the extra to install, and exit code 2.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from runtime import config as config_mod

__all__ = ["main", "run_command", "prepare_run", "execute_run", "setup_logging", "StopSignals", "STOP_SIGNALS"]

COMMANDS_GROUP = "lidarpilot.commands"
BENCH_GROUP = "lidarpilot.benchmarks"
BUILTIN = {
    "run": "the on-robot daemon: lidar + ONNX policy + supervisor -> base",
    "replay": "re-run a flight record's decisions offline through a model",
    "record": "flight record tools: lidarpilot record check FILE",
    "bench": "benchmarks: lidarpilot bench NAME|all [args]",
}
# Which extra provides a module that an entry point may need (the robot's base install has none of them).
EXTRA_OF_MODULE = {
    "pymunk": "sim",
    "torch": "train",
    "gymnasium": "train",
    "onnx": "train",
    "onnxscript": "train",
    "matplotlib": "train",
    "tqdm": "train",
}

log = logging.getLogger("lidarpilot")


# -- logging ---------------------------------------------------------------------------------------
_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}


class _JournalFormatter(logging.Formatter):
    """`<P>lidarpilot: message` per line, the sd-daemon(3) prefix journald turns into a priority."""

    def format(self, record: logging.LogRecord) -> str:
        pri = _PRIORITY.get(record.levelno, 6)
        text = super().format(record)
        return "\n".join(f"<{pri}>{record.name}: {line}" for line in text.splitlines() or [""])


def setup_logging(level: str = "info") -> None:
    """stderr logging without timestamps (journald adds them): sd-daemon priority prefixes under systemd
    (JOURNAL_STREAM is set), `LEVEL name: message` otherwise."""
    handler = logging.StreamHandler(sys.stderr)
    if os.environ.get("JOURNAL_STREAM"):
        handler.setFormatter(_JournalFormatter("%(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(getattr(logging, level.upper(), logging.INFO))
    if level.lower() == "debug":
        logging.getLogger("lidarpilot.rplidar").setLevel(logging.DEBUG)


# -- entry points ----------------------------------------------------------------------------------
def _entry_points(group: str) -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=group)}


def _missing_extra(e: ImportError) -> str | None:
    name = (getattr(e, "name", None) or "").split(".")[0]
    return EXTRA_OF_MODULE.get(name) and name


def _call_entry(ep: EntryPoint, argv: list[str], prog: str) -> int:
    try:
        fn = ep.load()
        return int(fn(argv) or 0)
    except ImportError as e:
        mod = _missing_extra(e)
        if mod is None:
            raise
        print(f"{prog}: needs {mod}, which is not installed: install lidarpilot[{EXTRA_OF_MODULE[mod]}]",
              file=sys.stderr)
        return 2


def _help(prog: str = "lidarpilot") -> str:
    lines = [f"usage: {prog} COMMAND [ARGS]", "", "commands:"]
    for name, text in BUILTIN.items():
        lines.append(f"  {name:10s} {text}")
    for name, ep in sorted(_entry_points(COMMANDS_GROUP).items()):
        if name not in BUILTIN:
            lines.append(f"  {name:10s} ({ep.value.split(':')[0]})")
    benches = sorted(_entry_points(BENCH_GROUP))
    lines += ["", f"benchmarks (lidarpilot bench NAME|all): {', '.join(benches) or '(none installed)'}",
              "", f"`{prog} COMMAND --help` for a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_help())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name == "run":
        return run_command(rest)
    if name == "replay":
        from runtime.record import replay_command

        return replay_command(rest)
    if name == "record":
        from runtime.flight.check import record_command

        return record_command(rest)
    if name == "bench":
        return bench_command(rest)
    eps = _entry_points(COMMANDS_GROUP)
    if name in eps:
        return _call_entry(eps[name], rest, f"lidarpilot {name}")
    known = sorted(set(BUILTIN) | set(eps))
    print(f"lidarpilot: unknown command {name!r} (known: {', '.join(known)})", file=sys.stderr)
    return 2


def bench_command(argv: list[str]) -> int:
    """`lidarpilot bench NAME [args]` runs one benchmark; `bench all` runs every installed one in turn."""
    eps = _entry_points(BENCH_GROUP)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: lidarpilot bench NAME|all [ARGS]\n\nbenchmarks: " + (", ".join(sorted(eps)) or "(none)"))
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name == "all":
        worst = 0
        for n in sorted(eps):
            print(f"== lidarpilot bench {n}", flush=True)
            code = _call_entry(eps[n], list(rest), f"lidarpilot bench {n}")
            if code:
                print(f"== lidarpilot bench {n}: exit {code}", flush=True)
            worst = max(worst, code)
        return worst
    if name not in eps:
        print(f"lidarpilot bench: unknown benchmark {name!r} (known: {', '.join(sorted(eps))})", file=sys.stderr)
        return 2
    return _call_entry(eps[name], rest, f"lidarpilot bench {name}")


# -- run -------------------------------------------------------------------------------------------
class _ArgError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (raised, printed by the caller)
        raise _ArgError(message)


def build_run_parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog="lidarpilot run",
        description="The on-robot daemon: one decision per lidar revolution (bins + goal -> ONNX policy -> "
        "safety supervisor -> base). Flags override the TOML config (docs/runtime.md).",
    )
    ap.add_argument("--model", metavar="FILE.onnx", help="the policy (its contract is checked against the lidar)")
    ap.add_argument("--lidar", metavar="DEV", help="RPLidar serial device (e.g. /dev/ttyUSB0)")
    ap.add_argument("--lidar-baudrate", "--lidar-baud", dest="lidar_baudrate", metavar="N", type=int,
                    help="lidar baud rate (default 0: the first of the profiles' rates the device answers at)")
    ap.add_argument("--lidar-mode", metavar="NAME",
                    help="lidar scan mode, e.g. Standard, Express, Boost, Sensitivity, DenseBoost (default: the "
                    "device's typical mode); one the device does not list is an error naming those it does")
    ap.add_argument("--base", metavar="KIND:DEV",
                    help="the base, KIND:DEVICE: kobuki:/dev/kobuki or arduino:/dev/ttyACM0 (docs/bases.md)")
    ap.add_argument("--goal", metavar="X,Y", action="append", default=None,
                    help="a goal in the odometry frame at start-up, metres (repeatable, visited in order)")
    ap.add_argument("--config", metavar="FILE.toml", help="configuration file")
    ap.add_argument("--report", metavar="FILE.json", help="write a JSON report on every exit")
    ap.add_argument("--record", metavar="FILE",
                    help="write a flight record of every decision: MCAP (docs/record.md), JSON lines for FILE.jsonl")
    ap.add_argument("--exit-on-goal", action="store_true", default=None, help="exit 0 once the last goal is reached")
    ap.add_argument("--log-level", choices=config_mod.LOG_LEVELS, help="default info")
    ap.add_argument("--startup-timeout", metavar="S", type=float, help="wait this long for the devices (default 30)")
    ap.add_argument("--max-decisions", metavar="N", type=int, help="exit 0 after N decisions (benchmarks)")
    ap.add_argument("--live", metavar="[HOST:]PORT",
                    help="serve a live view over the Foxglove WebSocket protocol (docs/live.md); HOST defaults to "
                    "127.0.0.1, this machine only")
    return ap


def prepare_run(argv: list[str]) -> config_mod.DaemonConfig:
    """Parse `lidarpilot run` flags and the config file into a validated config (ValueError on any problem)."""
    try:
        args = build_run_parser().parse_args(argv)
    except _ArgError as e:
        raise config_mod.ConfigError(str(e)) from None
    goals = None
    if args.goal:
        goals = [list(config_mod.parse_goal(g)) for g in args.goal]
    overrides = {
        "model": args.model,
        "lidar.device": args.lidar,
        "lidar.baudrate": args.lidar_baudrate,
        "lidar.mode": args.lidar_mode,
        "base.device": args.base,
        "goals": goals,
        "report": args.report,
        "record": args.record,
        "exit_on_goal": args.exit_on_goal,
        "log_level": args.log_level,
        "startup_timeout_s": args.startup_timeout,
        "max_decisions": args.max_decisions,
        "live": args.live,
    }
    cfg = config_mod.load_config(args.config, overrides)
    cfg.require_runnable()
    config_mod.check_output_paths(cfg, args.config)  # an output that is an input would be overwritten
    for what, path in (("report", cfg.report), ("record", cfg.record)):
        if path:
            d = os.path.dirname(os.path.abspath(path))
            if not os.path.isdir(d) or not os.access(d, os.W_OK):
                raise config_mod.ConfigError(f"{what}: cannot write {path} (directory {d} missing or not writable)")
    try:
        from firmware_bridge.factory import open_base

        open_base(cfg.base.spec, start=False, **cfg.base.driver_options())  # checks the spec; opens nothing
    except ValueError as e:
        raise config_mod.ConfigError(f"base.device: {e}") from None
    return cfg


def _fail(message: str, cfg: config_mod.DaemonConfig | None = None) -> int:
    print(f"lidarpilot run: error: {message}", file=sys.stderr, flush=True)
    if cfg is not None and cfg.report:
        from runtime.atomic import write_json_atomic

        try:
            write_json_atomic(cfg.report, {"exit_code": 2, "exit_reason": message, "decisions": 0,
                                           "commands_sent": 0})
        except OSError as e:
            print(f"lidarpilot run: report {cfg.report} not written: {e.strerror or e}", file=sys.stderr,
                  flush=True)
    return 2


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT)
"""Each one stops the robot and exits 0 with a report (systemd's stop, Ctrl-C, a closed terminal, Ctrl-\\)."""


class StopSignals:
    """The stop signals' handlers, installed first thing in `run` and kept until the report is written.

    A handler only records the first signal and passes it to the daemon once there is one (`attach`): a
    signal that arrives while the config is read or the policy loads is remembered, and the daemon then
    starts stopped (it opens the devices only to stop them). Nothing else is safe in a signal handler."""

    def __init__(self) -> None:
        self.reason: str | None = None
        self._daemon = None
        self._old: dict[signal.Signals, Any] = {}

    def install(self) -> StopSignals:
        for s in STOP_SIGNALS:
            self._old[s] = signal.signal(s, self._on_signal)
        return self

    def _on_signal(self, signum: int, _frame) -> None:
        if self.reason is None:
            self.reason = f"stopped by {signal.Signals(signum).name}"
        if self._daemon is not None:
            self._daemon.request_stop(self.reason)

    def attach(self, daemon) -> None:
        """From now on a signal stops `daemon`; one that came before is passed on now."""
        self._daemon = daemon
        if self.reason is not None:
            daemon.request_stop(self.reason)

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()


def run_command(argv: list[str]) -> int:
    """`lidarpilot run ...`; returns the exit code (2: bad flags/config/model, before any device is opened)."""
    signals = StopSignals().install()  # first: from here on a signal stops the robot cleanly
    try:
        if any(a in ("-h", "--help") for a in argv):
            build_run_parser().print_help()
            return 0
        try:
            cfg = prepare_run(argv)
        except ValueError as e:
            return _fail(str(e))
        setup_logging(cfg.log_level)
        from runtime.policy import Policy, PolicyError

        try:
            policy = Policy.load(cfg.model, cfg.lidar, supervisor=cfg.supervisor)
        except PolicyError as e:
            return _fail(str(e), cfg)
        sinks = []
        if cfg.live:  # listening before any device is opened: a port in use is bad input (exit 2)
            from runtime.flight.live import LiveServerError, daemon_live_server

            try:
                sinks.append(daemon_live_server(cfg.live, cfg.live_rate_hz, policy.contract).start())
            except LiveServerError as e:
                return _fail(str(e), cfg)
        try:
            return execute_run(cfg, policy, signals, sinks=sinks)
        finally:
            for sink in sinks:
                sink.close()
    finally:
        signals.restore()


def execute_run(cfg: config_mod.DaemonConfig, policy, signals: StopSignals | None = None, *,
                sinks: list | tuple = ()) -> int:
    """Run the daemon with a loaded policy until a signal or an exit condition; write the report.

    signals: the handlers `run_command` installed before loading the policy (a signal already received
    stops the daemon before it drives); None installs them here (the benchmark's entry). sinks: started
    runtime.telemetry Sinks besides the flight record (the live view)."""
    from runtime.daemon import Daemon

    own = signals is None
    if signals is None:
        signals = StopSignals().install()
    try:
        daemon = Daemon(cfg, policy, sinks=sinks)
        signals.attach(daemon)
        try:
            code = daemon.run()
        finally:
            if cfg.report:
                try:
                    daemon.write_report(cfg.report)
                except (OSError, TypeError, ValueError) as e:
                    log.error("report %s not written: %s", cfg.report, e)
    finally:
        if own:
            signals.restore()
    rep = daemon.report()
    lat = rep["latency_ms"]
    log.info(
        "exit %d (%s): %d decisions, latency p50 %s / p99 %s ms, %d budget overruns, goals %d/%d, stops %s",
        code, rep["exit_reason"], rep["decisions"], lat["p50"], lat["p99"], rep["budget_overruns"],
        rep["goals_reached"], rep["goals_total"], rep["stops_by_reason"],
    )
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
