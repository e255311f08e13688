"""`lidarpilot bench fuzz`: random and mutated inputs into every parser and loader the robot has, counted.

For each target of harness/fuzz (lidar frame decoder, revolution assembler, observation builder, supervisor,
Kobuki feedback parser, config, world, contract and flight-record loaders), `--cases` / (number of targets)
cases are drawn from a seeded numpy Generator (mostly mutations of a valid input, some random ones) and fed to
the target's check. Printed per target: cases, cases/s, how many were accepted, how many refused with each
documented error, and every undocumented exception (a crash, or a broken property such as NaN reaching the
network or a command on a blinded lidar) grouped by where it was raised, with one example. The last line is
the total; exit 1 if anything undocumented was raised.
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
import time
import traceback
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from harness.fuzz.targets import Target, all_targets, outcome

__all__ = ["main", "run_target", "TargetResult", "signature", "short_repr"]


@dataclass
class TargetResult:
    name: str
    cases: int = 0
    seconds: float = 0.0
    outcomes: Counter = field(default_factory=Counter)
    """'ok' and the documented errors by name."""
    undocumented: Counter = field(default_factory=Counter)
    """Undocumented exceptions by signature (type, where raised, message with its numbers blanked)."""
    examples: dict[str, tuple[int, str, str]] = field(default_factory=dict)
    """signature -> (case index, the exception line, the case's repr)."""

    @property
    def n_undocumented(self) -> int:
        return sum(self.undocumented.values())


def signature(e: BaseException) -> str:
    """Where and what: the innermost frame of the project that raised it, the type, the message shape."""
    frames = [f for f in traceback.extract_tb(e.__traceback__) if "site-packages" not in f.filename]
    where = f"{'/'.join(Path(frames[-1].filename).parts[-2:])}:{frames[-1].lineno}" if frames else "?"
    shape = re.sub(r"[-+]?\d[\d.e+-]*", "#", str(e).splitlines()[0] if str(e) else "")[:80]
    return f"{type(e).__name__} at {where}: {shape}"


def short_repr(v, depth: int = 0) -> str:
    """A case in one line: arrays and byte strings by their size and first items."""
    if isinstance(v, np.ndarray):
        head = ", ".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v[:6].tolist())
        return f"array[{v.shape[0] if v.ndim else 1}]({head}{', ...' if v.size > 6 else ''})"
    if isinstance(v, (bytes, bytearray)):
        return f"bytes[{len(v)}]({bytes(v[:48])!r}{'...' if len(v) > 48 else ''})"
    if depth < 3 and isinstance(v, dict):
        return "{" + ", ".join(f"{k!r}: {short_repr(x, depth + 1)}" for k, x in v.items()) + "}"
    if depth < 3 and isinstance(v, (list, tuple)):
        return "(" + ", ".join(short_repr(x, depth + 1) for x in v) + ")"
    return repr(v)[:200]


def run_target(target: Target, cases: int, seed: int, index: int) -> TargetResult:
    """`cases` cases of one target, drawn from Generator([seed, index]) (so a target's cases do not depend on
    which other targets run)."""
    rng = np.random.default_rng([seed, index])
    res = TargetResult(target.name)
    t0 = time.perf_counter()
    for i in range(cases):
        case = target.draw(rng)
        r = outcome(target, case)
        if isinstance(r, BaseException):
            sig = signature(r)
            res.undocumented[sig] += 1
            if sig not in res.examples:
                res.examples[sig] = (i, f"{type(r).__name__}: {r}"[:300], short_repr(case)[:600])
        else:
            res.outcomes[r] += 1
    res.cases = cases
    res.seconds = time.perf_counter() - t0
    return res


def _line(res: TargetResult) -> str:
    refused = ", ".join(f"{k} {v:,}" for k, v in sorted(res.outcomes.items()) if k != "ok") or "-"
    rate = res.cases / res.seconds if res.seconds > 0 else float("inf")
    return (f"  {res.name:16s} {res.cases:>10,} {rate:>9,.0f}/s  ok {res.outcomes['ok']:>9,}  "
            f"refused: {refused:32s}  undocumented {res.n_undocumented:,}")


def main(argv: list[str] | None = None) -> int:
    targets = all_targets()
    ap = argparse.ArgumentParser(prog="lidarpilot bench fuzz", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=20_000, help="cases in all, split evenly over the targets "
                    "(default 20,000; the recorded run used 1,000,000)")
    ap.add_argument("--seed", type=int, default=0, help="seed of every target's Generator (default 0)")
    ap.add_argument("--targets", default=",".join(targets),
                    help=f"comma-separated subset (default all: {', '.join(targets)})")
    args = ap.parse_args(argv)
    names = [n for n in args.targets.split(",") if n]
    unknown = [n for n in names if n not in targets]
    if unknown or not names:
        print(f"lidarpilot bench fuzz: unknown target(s) {', '.join(unknown) or '(none given)'} "
              f"(known: {', '.join(targets)})", file=sys.stderr)
        return 2
    if args.cases < len(names):
        print(f"lidarpilot bench fuzz: --cases must be at least the number of targets ({len(names)})",
              file=sys.stderr)
        return 2
    share, extra = divmod(args.cases, len(names))
    print(f"fuzz: {args.cases:,} cases over {len(names)} targets, seed {args.seed}", flush=True)
    results = []
    logging.disable(logging.CRITICAL)  # the supervisor logs every stop; the counts are what matter here
    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            for k, name in enumerate(names):
                target = targets[name]
                res = run_target(target, share + (k < extra), args.seed, list(targets).index(name))
                results.append(res)
                print(_line(res), flush=True)
                for sig, n in res.undocumented.most_common():
                    i, text, case = res.examples[sig]
                    print(f"      {n:,} x {sig}\n        first at case {i}: {text}\n        case: {case}",
                          flush=True)
    finally:
        logging.disable(logging.NOTSET)
    total = sum(r.cases for r in results)
    bad = sum(r.n_undocumented for r in results)
    seconds = sum(r.seconds for r in results)
    print(f"fuzz: {total:,} cases, {bad:,} undocumented exceptions ({seconds:.0f} s, {total / seconds:,.0f} cases/s)")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
