"""Hypothesis strategies for the fuzz tests: mutations of a valid input, drawn as parameters of harness.fuzz.mutate
(so a failure shrinks to a short list of mutations of the valid input), and the settings every fuzz test uses.

Every fuzz test runs a bounded, derandomised number of examples (`fuzz`): the same inputs on every run, so
`make test` is deterministic and the whole fuzz set stays well under a minute on a busy 2-core machine.
`lidarpilot bench fuzz` runs the same checks on 10^6 numpy-drawn cases.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from harness.fuzz.lidar import SAMPLE_EXTREMES
from harness.fuzz.mutate import BYTE_OPS, EXTREMES, KEYS, TREE_OPS, mutate_bytes, mutate_tree
from harness.fuzz.targets import Target

__all__ = ["fuzz", "mutated_bytes", "mutated_tree", "documents", "cuts", "check", "revolutions", "special"]


def fuzz(max_examples: int):
    """A fuzz test's settings: `max_examples` derandomised examples, no deadline, no example database."""
    return settings(max_examples=max_examples, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.large_base_example])


def mutated_bytes(valid: bytes, max_ops: int = 6) -> st.SearchStrategy[bytes]:
    """`valid` after 0..max_ops mutations (bit flips, set bytes, truncation, insertion, deletion, duplication)."""
    op = st.tuples(st.sampled_from(BYTE_OPS), st.integers(0, 2**31), st.binary(min_size=1, max_size=8))

    def apply(ops: list[tuple[str, int, bytes]]) -> bytes:
        data = valid
        for name, pos, arg in ops:
            data = mutate_bytes(data, name, pos, arg)
        return data

    return st.lists(op, max_size=max_ops).map(apply)


def documents(keys: tuple[str, ...] = KEYS) -> st.SearchStrategy[Any]:
    """JSON/TOML-shaped values: scalars of every type (NaN, infinities, huge ints included) in tables and arrays."""
    scalars = st.one_of(st.sampled_from(EXTREMES), st.none(), st.booleans(), st.integers(), st.floats(),
                        st.text(max_size=6))
    return st.recursive(scalars, lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.one_of(st.sampled_from(keys), st.text(max_size=4)), inner,
                                                     max_size=4)), max_leaves=10)


def mutated_tree(valid: Any, max_ops: int = 5) -> st.SearchStrategy[Any]:
    """A parsed document after 0..max_ops mutations (values swapped for extremes, type swaps, deletions, ...)."""
    op = st.tuples(st.sampled_from(TREE_OPS), st.integers(0, 2**31), st.integers(0, 2**31),
                   st.one_of(st.sampled_from(EXTREMES), documents()))

    def apply(ops: list[tuple[str, int, int, Any]]) -> Any:
        tree = valid
        for name, i, j, value in ops:
            tree = mutate_tree(tree, name, i, j, value)
        return tree

    return st.lists(op, max_size=max_ops).map(apply)


def cuts() -> st.SearchStrategy[list[int]]:
    """Block sizes a stream is read in (0: an empty read)."""
    return st.lists(st.integers(0, 700), min_size=1, max_size=5)


special = st.one_of(st.floats(), st.sampled_from(SAMPLE_EXTREMES))


@st.composite
def revolutions(draw):
    """Ordinary samples (numpy, from a drawn seed: on the device grid or anywhere, a share of zeros) with up to
    20 drawn special values put anywhere (NaN, infinities, negative, huge, subnormal), or one special value
    filling every distance."""
    n = draw(st.integers(0, 500))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    angle = np.sort(rng.integers(0, 360 * 64, n)) / 64.0 if draw(st.booleans()) else rng.uniform(-720, 720, n)
    dist = rng.uniform(0, 16000, n) * (rng.random(n) < 0.6)
    for i, in_angle, v in draw(st.lists(st.tuples(st.integers(0, 10**6), st.booleans(), special), max_size=20)):
        if n:
            (angle if in_angle else dist)[i % n] = v
    fill = draw(st.none() | special)
    if fill is not None:
        dist[:] = fill
    quality = draw(st.none() | st.just(rng.integers(0, 64, n)))
    return angle, dist, quality


def check(target: Target, case: Any) -> str:
    """Run a target's check on one case: its documented error is a refusal ('refused'), anything else fails the
    test with its traceback; numpy's floating-point warnings on NaN input are expected and silenced."""
    with np.errstate(all="ignore"):
        try:
            target.check(case)
        except target.documented:
            return "refused"
    return "ok"
