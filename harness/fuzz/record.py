"""Fuzz target: flight records (runtime/record.py) read back and replayed through the shipped model.

The valid record is one the daemon's FlightRecorder writes: a header with the model's contract, four decisions
(a driving one, a stop, one whose network output was not finite) and the end line. Cases mutate its bytes,
one line's JSON document, or its lines (dropped, repeated, swapped).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from harness.fuzz.loaders import scratch_file
from harness.fuzz.mutate import random_bytes_mutation, random_tree_mutation
from harness.fuzz.targets import Target, mutation_count
from runtime.record import FlightRecorder, RecordError, read_record, replay

__all__ = ["TARGETS", "MODEL", "policy", "record_seed", "check_record"]

MODEL = Path(__file__).resolve().parents[2] / "models" / "paper-room.onnx"


@lru_cache(maxsize=1)
def policy():
    """The shipped model, loaded once (imported here: the other targets need no onnxruntime)."""
    from runtime.policy import Policy

    return Policy.load(MODEL)


@lru_cache(maxsize=1)
def record_seed() -> bytes:
    p = policy()
    spec = p.contract.observation
    path = scratch_file("seed.jsonl", b"")
    # the same bytes on every run and machine (the mutations index into them): no clock, no absolute path
    model = p.describe() | {"path": "models/paper-room.onnx"}
    rec = FlightRecorder(path, {"created_unix_s": 0.0, "model": model, "contract": p.contract.to_metadata()})
    rng = np.random.default_rng(0)
    for i in range(4):
        obs = rng.uniform(0, 1, spec.obs_size).astype(np.float32)
        action, q = p.act(obs)
        if i == 3:
            action, q = None, None
        cmd = p.contract.actions.command(action) if action is not None and i != 2 else (0.0, 0.0)
        rec.write(t_s=10.0 + i / 8, seq=i + 1, generation=1, n_samples=250, n_valid=140, pose=(0.1 * i, 0.0, 0.2),
                  goal_xy=(1.0, 0.5), obs=obs, n_bins=spec.n_bins, action=action, q=q,
                  proposed=None if action is None else p.contract.actions.command(action), command=cmd,
                  stop=None if i < 2 else "too_close", latency_ms=1.5 if i != 3 else None)
    rec.close()
    return path.read_bytes()


def draw_record_case(rng: np.random.Generator) -> bytes:
    seed = record_seed()
    r = rng.random()
    if r < 0.5:
        return random_bytes_mutation(rng, seed, mutation_count(rng))
    lines = seed.split(b"\n")[:-1]
    if r < 0.9:
        k = int(rng.integers(len(lines)))
        tree = random_tree_mutation(rng, json.loads(lines[k]), mutation_count(rng))
        lines[k] = json.dumps(tree).encode()
    else:
        for _ in range(mutation_count(rng)):
            i, j = (int(x) for x in rng.integers(0, len(lines), size=2))
            op = int(rng.integers(3))
            if op == 0 and len(lines) > 1:
                del lines[i]
            elif op == 1:
                lines.insert(i, lines[j])
            else:
                lines[i], lines[j] = lines[j], lines[i]
    return b"\n".join(lines) + b"\n"


def check_record(data: bytes) -> None:
    """Only RecordError refuses, in reading and in replaying; an accepted record replays every decision."""
    path = scratch_file("record.jsonl", data)
    _, decisions = read_record(path)
    result = replay(path, policy())
    assert result.decisions == len(decisions) and len(result.differing) <= result.decisions


TARGETS = (
    Target("record", "read_record / replay on mutated flight records", (RecordError,), draw_record_case,
           check_record),
)
