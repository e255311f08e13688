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

Replay feeds each recorded observation (bins + goal features) to a model and reports every decision whose
action differs or whose Q-values differ beyond a tolerance (exit 1 if any); the supervisor is not re-run
(its inputs - reader state, base state, timing - are not all in the record).
"""

from __future__ import annotations

import argparse
import base64
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from runtime.contract import ContractError, PolicyContract

__all__ = ["FlightRecorder", "read_record", "replay", "ReplayResult", "replay_command", "RecordError"]

FORMAT = "lidarpilot-flight-record"
VERSION = 1


class RecordError(ValueError):
    """A flight record that cannot be read (the message names the file and line)."""


def _f32_b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype="<f4").tobytes()).decode("ascii")


def _b64_f32(s: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(s), dtype="<f4").astype(np.float32)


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


def read_record(path: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(header, decisions) of a flight record; a truncated last line (a killed daemon) is ignored."""
    path = str(path)
    try:
        f = open(path, encoding="utf-8")  # noqa: SIM115
    except OSError as e:
        raise RecordError(f"record {path}: cannot open: {e.strerror or e}") from None
    with f:
        lines = f.read().splitlines()
    if not lines:
        raise RecordError(f"record {path}: empty file")
    try:
        header = json.loads(lines[0])
    except json.JSONDecodeError:
        raise RecordError(f"record {path}: line 1 is not JSON") from None
    if header.get("format") != FORMAT:
        raise RecordError(f"record {path}: not a lidarpilot flight record (line 1 format={header.get('format')!r})")
    if header.get("version") != VERSION:
        raise RecordError(f"record {path}: version {header.get('version')!r}, this replay reads {VERSION}")
    decisions = []
    for n, line in enumerate(lines[1:], start=2):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if n == len(lines):
                break  # cut short by a kill
            raise RecordError(f"record {path}: line {n} is not JSON") from None
        if rec.get("end"):
            break
        for key in ("i", "bins", "goal_features", "action", "q"):
            if key not in rec:
                raise RecordError(f"record {path}: line {n} has no {key!r}")
        decisions.append(rec)
    return header, decisions


@dataclass
class ReplayResult:
    decisions: int = 0
    differing: list[dict[str, Any]] = field(default_factory=list)
    max_abs_q_diff: float = 0.0

    def to_dict(self, limit: int = 20) -> dict[str, Any]:
        return {
            "decisions": self.decisions,
            "differing": len(self.differing),
            "max_abs_q_diff": self.max_abs_q_diff,
            "first_differences": self.differing[:limit],
        }


def replay(record_path: str | Path, policy, *, atol: float = 1e-5, rtol: float = 1e-5) -> ReplayResult:
    """Re-run every recorded observation through `policy` (runtime.policy.Policy or alike)."""
    from runtime.policy import NonFiniteOutput

    header, decisions = read_record(record_path)
    try:
        recorded = PolicyContract.from_metadata(header.get("contract", {}))
    except ContractError as e:
        raise RecordError(f"record {record_path}: contract in the header: {e}") from None
    if recorded.observation != policy.contract.observation:
        raise RecordError(
            f"record {record_path}: the model's observation spec differs from the recorded one: "
            "its inputs would mean something else"
        )
    out = ReplayResult()
    n_bins = recorded.observation.n_bins
    for rec in decisions:
        obs = np.empty(recorded.observation.obs_size, dtype=np.float32)
        bins = _b64_f32(rec["bins"])
        if bins.shape[0] != n_bins or len(rec["goal_features"]) != 2:
            raise RecordError(f"record {record_path}: decision {rec['i']} has {bins.shape[0]} bins, expected {n_bins}")
        obs[:n_bins] = bins
        obs[n_bins:] = np.asarray(rec["goal_features"], dtype=np.float32)
        out.decisions += 1
        try:
            action, q = policy.act(obs)
        except NonFiniteOutput:
            action, q = None, None
        want_a, want_q = rec["action"], rec["q"]
        diff: dict[str, Any] | None = None
        if (action is None) != (want_a is None) or action != want_a:
            diff = {"i": rec["i"], "recorded_action": want_a, "replayed_action": action}
        if q is not None and want_q is not None:
            wq = np.asarray(want_q, dtype=np.float32)
            if wq.shape != q.shape:
                diff = diff or {"i": rec["i"], "recorded_action": want_a, "replayed_action": action}
            else:
                d = float(np.max(np.abs(wq - q))) if q.size else 0.0
                out.max_abs_q_diff = max(out.max_abs_q_diff, d)
                if not np.allclose(q, wq, atol=atol, rtol=rtol):
                    diff = diff or {"i": rec["i"], "recorded_action": want_a, "replayed_action": action}
                    diff["max_abs_q_diff"] = d
        if diff is not None:
            if q is not None:
                diff["replayed_q"] = [float(v) for v in q]
            diff["recorded_q"] = want_q
            out.differing.append(diff)
    return out


def replay_command(argv: list[str]) -> int:
    """`lidarpilot replay FILE --model M`: exit 0 if every decision is reproduced, 1 if any differs."""
    from runtime.policy import Policy, PolicyError

    ap = argparse.ArgumentParser(prog="lidarpilot replay",
                                 description="Re-run a flight record's decisions offline through a model.")
    ap.add_argument("record", help="flight record written by `lidarpilot run --record FILE`")
    ap.add_argument("--model", required=True, help="ONNX model to replay with")
    ap.add_argument("--atol", type=float, default=1e-5, help="Q-value tolerance, absolute (default 1e-5)")
    ap.add_argument("--rtol", type=float, default=1e-5, help="Q-value tolerance, relative (default 1e-5)")
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    args = ap.parse_args(argv)
    try:
        policy = Policy.load(args.model)
        result = replay(args.record, policy, atol=args.atol, rtol=args.rtol)
    except (PolicyError, RecordError) as e:
        print(f"lidarpilot replay: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result.to_dict(), sort_keys=True))
    else:
        for d in result.differing[:20]:
            print(f"decision {d['i']}: recorded action {d['recorded_action']}, replayed {d['replayed_action']}"
                  + (f", max |dq| {d['max_abs_q_diff']:.3g}" if "max_abs_q_diff" in d else ""))
        if len(result.differing) > 20:
            print(f"... and {len(result.differing) - 20} more")
        print(f"{result.decisions} decisions replayed, {len(result.differing)} differ "
              f"(max |dq| {result.max_abs_q_diff:.3g})")
    return 1 if result.differing else 0
