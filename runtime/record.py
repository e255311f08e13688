"""Flight record: every decision the daemon made, in a file that `lidarpilot replay` re-runs offline.

Format (JSON lines, docs/runtime.md "Flight record"):
  line 1   {"format": "lidarpilot-flight-record", "version": 1, "model": {...}, "contract": {...}, ...}
  then     one object per decision:
           {"i", "t", "seq", "gen", "n_samples", "n_valid", "pose", "goal", "bins", "goal_features",
            "action", "q", "proposed", "command", "stop", "latency_ms"}
  last     {"end": true, "decisions": N} (absent if the daemon was killed; replay does not need it)

`bins` is the network's float32 bin vector, little-endian, base64 (exact and ~4x smaller than decimal
text); `goal_features` and `q` are lists of numbers (float32 values written exactly as doubles). `action`
and `q` are null when the network's output was not finite. `command` is what was sent (after the
supervisor), `stop` the stop's reason or null, `latency_ms` null when nothing could be written.

Replay streams the record (`RecordReader`: one line at a time, at most MAX_LINE_BYTES each, so a month-long
record needs no more memory than a short one), feeds each recorded observation (bins + goal features) to a
model and reports every decision whose action differs or whose Q-values differ beyond a tolerance; the
supervisor is not re-run (its inputs - reader state, base state, timing - are not all in the record).
`lidarpilot replay` exits 0 when every decision is reproduced, 1 when any differs, and 2 on bad input: a
model or record that cannot be read, or any malformed record (a line that is not JSON or not an object, a
missing or wrong-typed field, bad base64, the wrong number of bins, no header, ...), with one line
`lidarpilot replay: error: record FILE: line N: ...` and never a traceback.

`lidarpilot replay` reads the MCAP record (v2) too, chosen by the file's first bytes, and with `--rebin`
rebuilds observations from its raw samples: runtime/flight/replay.py, docs/replay.md.
"""

from __future__ import annotations

import argparse
import base64
import binascii
import json
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from runtime.contract import ContractError, PolicyContract
from runtime.files import InputFileError, describe_size, open_regular

__all__ = [
    "FlightRecorder",
    "RecordReader",
    "RecordedDecision",
    "read_record",
    "replay",
    "ReplayResult",
    "replay_command",
    "RecordError",
    "MAX_LINE_BYTES",
]

FORMAT = "lidarpilot-flight-record"
VERSION = 1


class RecordError(ValueError):
    """A flight record that cannot be read (the message names the file and line)."""


def _f32_b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype="<f4").tobytes()).decode("ascii")


class FlightRecorder:
    """Appends decisions to a JSON-lines file, each line handed to the OS as it is written (one write per
    decision, ~1.3 kB at 8 Hz: nothing to the loop, and a killed daemon loses no decision).

    A record that cannot be written (disk full: ENOSPC; file size limit: EFBIG; any OSError, from the open on)
    never raises into the control loop: the file is closed, `error` says what happened, later decisions are
    counted in `decisions_dropped`, and the daemon decides whether the robot goes on (config
    `on_record_error`). `decisions_written` counts the decisions whose line is in the file (a failing
    write can leave part of one line, which `read_record` ignores as a cut last line).
    """

    def __init__(self, path: str | Path, header: dict[str, Any]):
        self.path = str(path)
        self.decisions = 0
        """Decisions handed to the recorder (written or dropped)."""
        self.decisions_written = 0
        self.error: str | None = None
        self._f: IO[str] | None = None
        head = {"format": FORMAT, "version": VERSION, "created_unix_s": time.time(), **header}
        try:
            self._f = open(self.path, "w", encoding="utf-8")  # noqa: SIM115 - closed in close()
            self._f.write(json.dumps(head, sort_keys=True) + "\n")
            self._f.flush()
        except OSError as e:
            self._failed("header", e)

    @property
    def failed(self) -> bool:
        return self.error is not None

    @property
    def decisions_dropped(self) -> int:
        return self.decisions - self.decisions_written

    def stats(self) -> dict[str, Any]:
        """For the daemon's report: {path, decisions_written, decisions_dropped, error}."""
        return {"path": self.path, "decisions_written": self.decisions_written,
                "decisions_dropped": self.decisions_dropped, "error": self.error}

    def _failed(self, what: str, e: OSError) -> None:
        """Close the file after a write error, without raising; keep the first error."""
        if self.error is None:
            self.error = f"{what} not written: {e.strerror or e}" + (f" (errno {e.errno})" if e.errno else "")
        f, self._f = self._f, None
        if f is not None:
            try:
                f.close()
            except OSError:
                return  # flushing what was buffered failed again; the descriptor is closed all the same

    def _flush(self, what: str) -> None:
        try:
            self._f.flush()
        except OSError as e:
            self._failed(what, e)
            return
        self.decisions_written = self.decisions

    # the daemon's Sink interface (runtime/telemetry.py): this format keeps decisions only
    def open(self, header: dict[str, Any]) -> None:
        """Opened in __init__ (the header is its first line)."""

    def lidar_setup(self, setup: dict[str, Any]) -> None:
        """Not kept in this format."""

    def event(self, event: Any) -> None:
        """Not kept in this format."""

    def decision(self, frame: Any) -> None:
        """One decision line from a runtime.telemetry.DecisionFrame."""
        rev = frame.revolution
        self.write(t_s=frame.t_s, seq=frame.seq, generation=frame.generation, n_samples=len(rev),
                   n_valid=rev.n_valid, pose=frame.pose, goal_xy=frame.goal_xy, obs=frame.obs, n_bins=frame.n_bins,
                   action=frame.action, q=frame.q, proposed=frame.proposed, command=frame.command, stop=frame.stop,
                   latency_ms=frame.latency_ms)

    def write(
        self,
        *,
        t_s: float,
        seq: int,
        generation: int,
        n_samples: int,
        n_valid: int,
        pose: tuple[float, float, float],
        goal_xy: tuple[float, float],
        obs: np.ndarray,
        n_bins: int,
        action: int | None,
        q: np.ndarray | None,
        proposed: tuple[float, float] | None,
        command: tuple[float, float],
        stop: str | None,
        latency_ms: float | None,
    ) -> None:
        if self._f is None:  # failed earlier: counted as dropped
            self.decisions += 1
            return
        rec = {
            "i": self.decisions,
            "t": round(t_s, 6),
            "seq": seq,
            "gen": generation,
            "n_samples": n_samples,
            "n_valid": n_valid,
            "pose": [round(float(v), 6) for v in pose],
            "goal": [float(goal_xy[0]), float(goal_xy[1])],
            "bins": _f32_b64(obs[:n_bins]),
            "goal_features": [float(v) for v in obs[n_bins:]],
            "action": action,
            "q": None if q is None else [float(v) for v in q],
            "proposed": None if proposed is None else [float(proposed[0]), float(proposed[1])],
            "command": [float(command[0]), float(command[1])],
            "stop": stop,
            "latency_ms": None if latency_ms is None else round(float(latency_ms), 4),
        }
        self.decisions += 1
        try:
            self._f.write(json.dumps(rec, separators=(",", ":")) + "\n")
        except OSError as e:
            self._failed(f"decision {rec['i']}", e)
            return
        self._flush(f"decision {rec['i']}")

    def close(self) -> None:
        """Write the end line and close (never raises; a failure is kept in `error`)."""
        if self._f is None:
            return
        try:
            self._f.write(json.dumps({"end": True, "decisions": self.decisions}) + "\n")
        except OSError as e:
            self._failed("end line", e)
            return
        self._flush("end line")
        if self._f is not None:
            f, self._f = self._f, None
            try:
                f.close()
            except OSError as e:
                self._failed("close", e)


MAX_LINE_BYTES = 1 << 20
"""Longest line a record may hold (a decision is ~1.3 kB, the header a few kB; 100000 bins would be ~0.5 MB):
a longer one - binary garbage, /dev/zero copied in - is refused, so reading never holds more than this."""
_F32_MAX = float(np.finfo(np.float32).max)


@dataclass(frozen=True)
class RecordedDecision:
    """One decision line, validated: the observation the network saw, what it chose and its Q-values."""

    line: int
    i: int
    obs: np.ndarray
    """float32[obs_size]: the bins, then the goal features."""
    action: int | None
    q: np.ndarray | None
    """float32[n_actions], or None when the recorded output was not finite."""
    raw: dict[str, Any]


class RecordReader:
    """Streams a flight record line by line: the header is read and checked on open (`header`, `contract`),
    each decision when iterated; memory stays bounded by MAX_LINE_BYTES whatever the file's size. Every
    malformed line is a RecordError naming the file and the line; a last line cut short (no newline at the
    end of the file: a killed daemon, a full disk) is ignored. Use as a context manager."""

    def __init__(self, path: str | Path):
        self.path = str(path)
        try:
            self._f = open_regular(path)
        except InputFileError as e:
            raise RecordError(f"record {self.path}: {e}") from None
        self._n = 0
        try:
            self.header, self.contract = self._read_header()
        except BaseException:
            self._f.close()
            raise

    def __enter__(self) -> RecordReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._f.close()

    def _error(self, message: str, line: int | None = None) -> RecordError:
        return RecordError(f"record {self.path}: line {self._n if line is None else line}: {message}")

    def _next_line(self) -> tuple[Any, bool] | None:
        """(parsed JSON, complete) of the next line, None at the end of the file. A line without its newline
        (the file's last) that does not parse comes back as (None, False)."""
        try:
            raw = self._f.readline(MAX_LINE_BYTES + 1)
        except OSError as e:
            raise self._error(f"cannot read: {e.strerror or e}", self._n + 1) from None
        if not raw:
            return None
        self._n += 1
        complete = raw.endswith(b"\n")
        body = raw[:-1] if complete else raw
        if len(body) > MAX_LINE_BYTES:
            raise self._error(f"longer than {describe_size(MAX_LINE_BYTES)} (MAX_LINE_BYTES): not a flight record line")
        try:
            return json.loads(body.decode("utf-8")), complete
        except UnicodeDecodeError as e:
            if not complete:
                return None, False
            raise self._error(f"not UTF-8 text (byte {e.start})") from None
        except (ValueError, RecursionError):  # JSONDecodeError, an over-long integer, nesting too deep
            if not complete:
                return None, False
            raise self._error("not JSON (a line cut short in the middle of the file?)") from None

    def _read_header(self) -> tuple[dict[str, Any], PolicyContract]:
        got = self._next_line()
        if got is None:
            raise RecordError(f"record {self.path}: empty file")
        header, complete = got
        if not complete and header is None:
            raise self._error("the header is cut short")
        if not isinstance(header, dict):
            raise self._error(f"the header must be a JSON object, got {_json_kind(header)}: not a flight record")
        if header.get("format") != FORMAT:
            raise self._error(f"not a lidarpilot flight record header (format={header.get('format')!r})")
        if header.get("version") != VERSION:
            raise self._error(f"record version {header.get('version')!r}, this replay reads {VERSION}")
        try:
            contract = PolicyContract.from_metadata(header.get("contract", {}))
        except ContractError as e:
            raise self._error(f"contract in the header: {e}") from None
        return header, contract

    def __iter__(self) -> Iterator[RecordedDecision]:
        while (got := self._next_line()) is not None:
            rec, complete = got
            if rec is None and not complete:
                return  # the last line, cut short
            if isinstance(rec, dict) and rec.get("end") is True:
                return
            yield self._decision(rec)

    def _decision(self, rec: Any) -> RecordedDecision:
        if not isinstance(rec, dict):
            raise self._error(f"a decision must be a JSON object, got {_json_kind(rec)}")
        for key in ("i", "bins", "goal_features", "action", "q"):
            if key not in rec:
                raise self._error(f"the decision has no {key!r}")
        i, action = rec["i"], rec["action"]
        if not _is_int(i) or i < 0:
            raise self._error(f"'i' must be a decision number (an integer >= 0), got {_short(i)}")
        obs_spec, n_actions = self.contract.observation, self.contract.actions.n
        obs = np.empty(obs_spec.obs_size, dtype=np.float32)
        obs[: obs_spec.n_bins] = self._bins(rec["bins"], obs_spec.n_bins)
        obs[obs_spec.n_bins:] = self._numbers(rec["goal_features"], 2, "goal_features")
        if action is not None and not (_is_int(action) and 0 <= action < n_actions):
            raise self._error(f"'action' must be null or an action index, 0 to {n_actions - 1}, got {_short(action)}")
        q = None if rec["q"] is None else self._numbers(rec["q"], n_actions, "q")
        return RecordedDecision(self._n, i, obs, action, q, rec)

    def _bins(self, text: Any, n_bins: int) -> np.ndarray:
        if not isinstance(text, str):
            raise self._error(f"'bins' must be a base64 string, got {_short(text)}")
        try:
            raw = base64.b64decode(text, validate=True)
        except (binascii.Error, ValueError) as e:
            raise self._error(f"'bins' is not base64: {e}") from None
        if len(raw) != 4 * n_bins:
            raise self._error(f"'bins' holds {len(raw)} bytes, the recorded contract's {n_bins} bins are "
                              f"{4 * n_bins} (float32 each)")
        return np.frombuffer(raw, dtype="<f4")

    def _numbers(self, value: Any, n: int, key: str) -> np.ndarray:
        if not isinstance(value, list) or len(value) != n:
            raise self._error(f"{key!r} must be a list of {n} numbers, got {_short(value)}")
        for k, v in enumerate(value):
            # a float32 value written as a double, or NaN/inf (an int is compared exactly, never converted)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                abs(v) <= _F32_MAX or (isinstance(v, float) and not math.isfinite(v))
            ):
                raise self._error(f"{key!r}[{k}] must be a float32 number, got {_short(v)}")
        return np.asarray(value, dtype=np.float32)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _json_kind(v: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null"}.get(
        type(v), "a number")


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def read_record(path: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(header, decisions as the dicts in the file) of a flight record, every line checked; a cut last line
    is ignored. Holds every decision in memory: `RecordReader` streams them."""
    with RecordReader(path) as reader:
        return reader.header, [d.raw for d in reader]


MAX_KEPT_DIFFERENCES = 100
"""replay keeps the first differing decisions in full (and counts all of them)."""


@dataclass
class ReplayResult:
    decisions: int = 0
    differing: list[dict[str, Any]] = field(default_factory=list)
    """The first MAX_KEPT_DIFFERENCES differing decisions."""
    n_differing: int = 0
    max_abs_q_diff: float = 0.0
    warnings: list[str] = field(default_factory=list)
    """Said on stderr beside the result (an MCAP record cut short: runtime/flight/replay.py)."""

    def to_dict(self, limit: int = 20) -> dict[str, Any]:
        return {
            "decisions": self.decisions,
            "differing": self.n_differing,
            "max_abs_q_diff": self.max_abs_q_diff,
            "first_differences": self.differing[:limit],
            "warnings": list(self.warnings),
        }

    def summary(self) -> str:
        """The last line `lidarpilot replay` prints."""
        return (f"{self.decisions} decisions replayed, {self.n_differing} differ "
                f"(max |dq| {self.max_abs_q_diff:.3g})")


def replay(record_path: str | Path, policy, *, atol: float = 1e-5, rtol: float = 1e-5) -> ReplayResult:
    """Re-run every recorded observation through `policy` (runtime.policy.Policy or alike), streaming the
    record; RecordError names the file and line of anything malformed."""
    from runtime.policy import NonFiniteOutput

    out = ReplayResult()
    with RecordReader(record_path) as reader:
        if reader.contract.observation != policy.contract.observation:
            raise RecordError(
                f"record {record_path}: the model's observation spec differs from the recorded one: "
                "its inputs would mean something else"
            )
        for rec in reader:
            out.decisions += 1
            try:
                action, q = policy.act(rec.obs)
            except NonFiniteOutput:
                action, q = None, None
            diff = _difference(rec, action, q, out, atol=atol, rtol=rtol)
            if diff is not None:
                out.n_differing += 1
                if len(out.differing) < MAX_KEPT_DIFFERENCES:
                    out.differing.append(diff)
    return out


def _difference(rec: RecordedDecision, action: int | None, q: np.ndarray | None, out: ReplayResult, *,
                atol: float, rtol: float) -> dict[str, Any] | None:
    """What differs between a recorded decision and its replay (None if nothing); tracks max |dq| in `out`."""
    want_a, want_q = rec.action, rec.q
    diff: dict[str, Any] | None = None
    if action != want_a:
        diff = {"i": rec.i, "recorded_action": want_a, "replayed_action": action}
    if q is not None and want_q is not None:
        if want_q.shape != q.shape:
            diff = diff or {"i": rec.i, "recorded_action": want_a, "replayed_action": action}
        else:
            d = float(np.max(np.abs(want_q - q))) if q.size else 0.0
            out.max_abs_q_diff = max(out.max_abs_q_diff, d)
            if not np.allclose(q, want_q, atol=atol, rtol=rtol):
                diff = diff or {"i": rec.i, "recorded_action": want_a, "replayed_action": action}
                diff["max_abs_q_diff"] = d
    if diff is not None:
        if q is not None:
            diff["replayed_q"] = [float(v) for v in q]
        diff["recorded_q"] = rec.raw["q"]
    return diff


EXIT_REPRODUCED = 0
EXIT_DIFFERS = 1
EXIT_BAD_INPUT = 2
_EPILOG = """The record's format is read from its first bytes: MCAP (v2, the default of `run --record`) or JSON
lines (v1). --rebin (MCAP only) rebuilds each observation from the raw samples with the model's contract: with the
recorded contract they must come out bit-identical; with another one the share of decisions whose action
equals the recorded one is the agreement (docs/replay.md).

exit status:
  0  every decision reproduced (with --rebin and another contract: every action agrees)
  1  some decision differs (listed)
  2  bad input: the model or the record cannot be read or is malformed (one line naming the file and line),
     the model's observation spec differs from the recorded one (without --rebin), or --rebin on a v1 record
A record cut short (a killed daemon) is replayed to its last complete decision, with a warning line."""


class _ReplayParser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2, like every other bad input
        print(f"lidarpilot replay: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT)


def replay_command(argv: list[str]) -> int:
    """`lidarpilot replay FILE --model M`: exit 0 if every decision is reproduced, 1 if any differs, 2 on
    bad input (one line `lidarpilot replay: error: ...`)."""
    from runtime.policy import Policy, PolicyError

    ap = _ReplayParser(prog="lidarpilot replay", epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Re-run a flight record's decisions offline through a model.")
    ap.add_argument("record", help="flight record written by `lidarpilot run --record FILE` (MCAP or JSON lines)")
    ap.add_argument("--model", required=True, help="ONNX model to replay with")
    ap.add_argument("--atol", type=float, default=1e-5, help="Q-value tolerance, absolute (default 1e-5)")
    ap.add_argument("--rtol", type=float, default=1e-5, help="Q-value tolerance, relative (default 1e-5)")
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    ap.add_argument("--rebin", action="store_true",
                    help="build each observation again from the raw samples with the model's contract (an MCAP "
                         "record only; docs/replay.md)")
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    try:
        for name in ("atol", "rtol"):
            if not (math.isfinite(getattr(args, name)) and getattr(args, name) >= 0):
                raise RecordError(f"--{name} must be a finite number >= 0, got {getattr(args, name)!r}")
        policy = Policy.load(args.model)
        from runtime.flight.replay import replay_file  # either format, by the file's first bytes

        result = replay_file(args.record, policy, rebin=args.rebin, atol=args.atol, rtol=args.rtol)
    except (PolicyError, RecordError) as e:
        print(f"lidarpilot replay: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for w in result.warnings:
        print(f"lidarpilot replay: warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(result.to_dict(), sort_keys=True))
    else:
        for d in result.differing[:20]:
            print(f"decision {d['i']}: recorded action {d['recorded_action']}, replayed {d['replayed_action']}"
                  + (f", max |dq| {d['max_abs_q_diff']:.3g}" if "max_abs_q_diff" in d else "")
                  + (f"; {d['observation']}" if "observation" in d else ""))
        if result.n_differing > 20:
            print(f"... and {result.n_differing - 20} more")
        print(result.summary())
    return EXIT_DIFFERS if result.n_differing else EXIT_REPRODUCED
