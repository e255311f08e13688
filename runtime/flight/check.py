"""`lidarpilot record check FILE`: is a flight record complete, or cut, and how much of it can be read.

Reads every message (runtime/flight/mcap_reader.py) and prints: complete, or cut at which offset (and how
many bytes after the last complete record are lost, and why); the header's model and the lidar found; the
decisions; the time span; the messages per topic. Exit 0: complete; 1: readable but cut (a killed daemon,
a full disk: everything up to the offset is there); 2: not a flight record or damaged (one line, no
traceback).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from runtime.flight.mcap_reader import RecordCheck, RecordError, open_record

__all__ = ["record_command", "describe_check", "EXIT_COMPLETE", "EXIT_CUT", "EXIT_BAD_INPUT"]

EXIT_COMPLETE, EXIT_CUT, EXIT_BAD_INPUT = 0, 1, 2
_EPILOG = """exit status:
  0  the record is complete (footer and summary there)
  1  the record is cut (a killed daemon, a full disk): readable up to the offset printed
  2  not a flight record, or damaged (one line naming the file and the offset)"""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2, like every other bad input
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT)


def _utc(t_ns: int | None) -> str:
    if t_ns is None:
        return "-"
    return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(t_ns / 1e9)) + f".{t_ns // 1_000_000 % 1000:03d} UTC"


def _model_line(header: dict[str, Any]) -> str:
    model = header.get("model") if isinstance(header.get("model"), dict) else {}
    parts = [str(model.get("path") or model.get("name") or "?")]
    if model.get("sha256"):
        parts.append(f"sha256 {str(model['sha256'])[:12]}")
    if model.get("lidar_model"):
        parts.append(f"trained for {model['lidar_model']} {model.get('lidar_mode', '')}".rstrip())
    return ", ".join(parts)


def _lidar_line(chk: RecordCheck) -> str:
    if not chk.lidar_setups:
        lidar = (chk.header.get("config") or {}).get("lidar") if isinstance(chk.header.get("config"), dict) else None
        return f"not identified in the record (configured: {lidar.get('device', '?')})" if isinstance(lidar, dict) \
            else "not identified in the record"
    s = chk.lidar_setups[-1]
    text = " ".join(str(s[k]) for k in ("model", "mode") if s.get(k))
    if s.get("sample_rate_hz"):
        text += f", {float(s['sample_rate_hz']):g} Hz"
    more = len(chk.lidar_setups) - 1
    return (text or "?") + (f" (identified {more + 1} times)" if more else "")


def describe_check(chk: RecordCheck) -> list[str]:
    """The lines `record check` prints."""
    if chk.complete:
        state = "complete"
    else:
        state = (f"cut at offset {chk.truncated_at_offset} of {chk.file_bytes} bytes: {chk.bytes_lost} bytes lost "
                 f"after the last complete record ({chk.cut_reason})")
    lines = [f"record {chk.path}: {state}",
             f"  version: {chk.header.get('version')}, "
             f"written by lidarpilot {chk.header.get('lidarpilot_version', '?')}",
             f"  model: {_model_line(chk.header)}",
             f"  lidar: {_lidar_line(chk)}",
             f"  decisions: {chk.decisions}" + (f" ({chk.unreadable_decisions} unreadable)"
                                               if chk.unreadable_decisions else ""),
             f"  time span: {chk.span_s:.3f} s, {_utc(chk.t_first_ns)} to {_utc(chk.t_last_ns)}",
             f"  {chk.chunks} chunks, {chk.file_bytes} bytes",
             "  messages per topic:"]
    lines += [f"    {topic:18s} {n}" for topic, n in chk.messages.items()]
    return lines


def record_command(argv: list[str]) -> int:
    """`lidarpilot record check FILE [--json]`."""
    ap = _Parser(prog="lidarpilot record", description="Flight record tools.", epilog=_EPILOG,
                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="action", required=True, parser_class=_Parser)
    check = sub.add_parser("check", help="is a record complete or cut, and what it holds", epilog=_EPILOG,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    check.add_argument("record", help="a flight record (.mcap) written by `lidarpilot run --record FILE`")
    check.add_argument("--json", action="store_true", help="print the result as one JSON object")
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    try:
        with open_record(args.record) as rf:
            chk = rf.check()
    except RecordError as e:
        print(f"lidarpilot record check: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.json:
        print(json.dumps(chk.to_dict(), sort_keys=True))
    else:
        print("\n".join(describe_check(chk)))
    return EXIT_COMPLETE if chk.complete else EXIT_CUT
