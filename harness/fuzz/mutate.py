"""Mutations of valid inputs: byte strings (bit flips, truncation, insertion, ...) and parsed documents (JSON and
TOML trees: type swaps, values swapped for extremes, deletions, nesting), plus random documents.

Each mutation is a plain function of explicit parameters (`mutate_bytes`, `mutate_tree`), so that hypothesis can
draw the parameters (and shrink them) in the tests, and `random_*` draws them from a seeded numpy Generator for
the benchmark. Positions are taken modulo the input's size, so any integer is a valid parameter.
"""

from __future__ import annotations

import copy
import json
import math
import re
from typing import Any

import numpy as np

__all__ = ["blocks", "random_stream_case", "BYTE_OPS", "TREE_OPS", "EXTREMES", "KEYS", "mutate_bytes",
           "random_bytes_mutation", "tree_paths", "mutate_tree", "random_tree_mutation", "random_tree", "to_toml"]

BYTE_OPS = ("flip", "set", "interesting", "truncate", "insert", "delete", "duplicate", "long_number")
INTERESTING_BYTES = bytes((0x00, 0x01, 0x7F, 0x80, 0xFE, 0xFF, 0xAA, 0x55, 0x5A, 0xA5, 0x0A, 0x22, 0x5B, 0x3D))
"""Boundaries, both frame headers' bytes, and the JSON/TOML punctuation (newline, quote, '[', '=')."""

EXTREMES: tuple[Any, ...] = (
    1e300, -1e300, -0.0, 0.0, math.nan, math.inf, -math.inf, 5e-324, 1.7976931348623157e308,
    0, 1, -1, 2**31, 2**63 - 1, -(2**63), 2**64, 10**30, 9e18,
    True, False, None,
    "", "x", "0.3", "03333", "nan", "1e300", "\x00", "\u00e9\U0001f600",
    [], [0.3], [1, [2, [3]]], ["0.3", "x"], {}, {"k": 1}, {"v_m_s": [0.3]},
)
"""What a value is swapped for: float and int extremes, -0, NaN, infinities, strings that look like numbers,
booleans (which are ints in Python), nothing, and nested containers."""

KEYS = ("x", "", "device", "model", "v_m_s", "n_bins", "width", "radius", "end", "format", "bins", "cpus")
"""Keys to insert: some the loaders know (in the wrong place), some they do not."""

TREE_OPS = ("replace", "delete", "insert", "wrap_list", "wrap_dict", "stringify", "swap", "duplicate")


def mutate_bytes(data: bytes, op: str, pos: int, arg: bytes) -> bytes:
    """One byte-level mutation of `data` at `pos` (modulo its length); `arg` supplies the bytes it needs."""
    n = len(data)
    b = arg or b"\x00"
    if op in ("flip", "set", "interesting") and n == 0:
        return bytes(b[:1])
    i = pos % max(n, 1)
    if op == "flip":
        return data[:i] + bytes((data[i] ^ (1 << (b[0] % 8)),)) + data[i + 1:]
    if op == "set":
        return data[:i] + b[:1] + data[i + 1:]
    if op == "interesting":
        return data[:i] + bytes((INTERESTING_BYTES[b[0] % len(INTERESTING_BYTES)],)) + data[i + 1:]
    j = pos % (n + 1)
    if op == "truncate":
        return data[:j]
    if op == "insert":
        return data[:j] + arg + data[j:]
    if op == "delete":
        return data[:j] + data[j + 1 + b[0] % 16:]
    if op == "duplicate":
        return data[:j] + data[j:j + 1 + b[0] % 64] + data[j:]
    if op == "long_number":  # more digits than Python converts to an int (4300): parsers raise plain ValueError
        return data[:j] + b"9" * (4000 + 100 * (b[0] % 8)) + data[j:]
    raise ValueError(f"unknown byte op {op!r}")


def blocks(data: bytes, cuts: list[int]):
    """`data` in blocks of the sizes `cuts` gives, cycled; a 0 is an empty read (all zeros: one block)."""
    if not any(c > 0 for c in cuts):
        cuts = [len(data)]
    pos, i = 0, 0
    while pos < len(data):
        k = cuts[i % len(cuts)]
        yield data[pos:pos + k]
        pos, i = pos + k, i + 1


def random_bytes_mutation(rng: np.random.Generator, data: bytes, n_ops: int) -> bytes:
    """`n_ops` random `mutate_bytes` steps."""
    for _ in range(n_ops):
        op = BYTE_OPS[int(rng.integers(len(BYTE_OPS)))]
        arg = rng.bytes(int(rng.integers(1, 9)))
        data = mutate_bytes(data, op, int(rng.integers(0, 2**31)), arg)
    return data


def random_stream_case(rng: np.random.Generator, valid: bytes, n_ops: int, max_block: int) -> tuple[bytes, list[int]]:
    """A stream and the block sizes it is read in: `valid` after `n_ops` mutations, or (one in ten) random bytes
    of up to its length."""
    if rng.random() < 0.1:
        data = rng.bytes(int(rng.integers(0, len(valid) + 1)))
    else:
        data = random_bytes_mutation(rng, valid, n_ops)
    return data, [int(c) for c in rng.integers(0, max_block + 1, size=int(rng.integers(1, 6)))]


def tree_paths(tree: Any) -> list[tuple]:
    """The path (keys and indices) of every node, the root () first, depth first in document order."""
    out: list[tuple] = [()]
    stack = [((), tree)]
    while stack:
        path, node = stack.pop()
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        children = [(path + (k,), v) for k, v in items]
        out += [p for p, _ in children]
        stack += reversed(children)
    return out


def _get(tree: Any, path: tuple) -> Any:
    for k in path:
        tree = tree[k]
    return tree


def _set(tree: Any, path: tuple, value: Any) -> Any:
    """`tree` with the node at `path` replaced (the root is replaced by returning `value`)."""
    if not path:
        return value
    _get(tree, path[:-1])[path[-1]] = value
    return tree


def _stringify(value: Any) -> Any:
    """A value's type swapped: numbers and containers to their text, text to a number where it parses."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return [value]
    if isinstance(value, (dict, list)):
        return json.dumps(value)
    return str(value)


def mutate_tree(tree: Any, op: str, i: int, j: int, value: Any) -> Any:
    """One mutation of a deep copy of a parsed document: `op` at the node numbered `i` (modulo the node count,
    in `tree_paths` order); `j` picks a second node (swap) or a key (insert); `value` is what goes in."""
    tree = copy.deepcopy(tree)
    paths = tree_paths(tree)
    path = paths[i % len(paths)]
    node = _get(tree, path)
    if op == "replace":
        return _set(tree, path, copy.deepcopy(value))
    if op == "delete":
        if not path:
            return {} if isinstance(tree, dict) else []
        del _get(tree, path[:-1])[path[-1]]
        return tree
    if op == "insert":
        if isinstance(node, dict):
            node[KEYS[j % len(KEYS)]] = copy.deepcopy(value)
        elif isinstance(node, list):
            node.insert(j % (len(node) + 1), copy.deepcopy(value))
        else:
            return _set(tree, path, [node, copy.deepcopy(value)])
        return tree
    if op == "wrap_list":
        return _set(tree, path, [node])
    if op == "wrap_dict":
        return _set(tree, path, {KEYS[j % len(KEYS)]: node})
    if op == "stringify":
        return _set(tree, path, _stringify(node))
    if op == "swap":
        other = paths[j % len(paths)]
        if not path or not other or path[:len(other)] == other or other[:len(path)] == path:
            return tree  # a node and its ancestor (or the root) cannot trade places
        a, b = _get(tree, path), _get(tree, other)
        _set(tree, path, b)
        return _set(tree, other, a)
    if op == "duplicate":
        if path and isinstance(_get(tree, path[:-1]), list):
            _get(tree, path[:-1]).insert(path[-1], copy.deepcopy(node))
        return tree
    raise ValueError(f"unknown tree op {op!r}")


def random_tree_mutation(rng: np.random.Generator, tree: Any, n_ops: int) -> Any:
    """`n_ops` random `mutate_tree` steps; the value is an extreme or a small random document."""
    for _ in range(n_ops):
        op = TREE_OPS[int(rng.integers(len(TREE_OPS)))]
        value = EXTREMES[int(rng.integers(len(EXTREMES)))] if rng.random() < 0.8 else random_tree(rng, 2)
        tree = mutate_tree(tree, op, int(rng.integers(0, 2**31)), int(rng.integers(0, 2**31)), value)
    return tree


def random_tree(rng: np.random.Generator, depth: int = 3, keys: tuple[str, ...] = KEYS) -> Any:
    """A random JSON/TOML-shaped value: tables and arrays (up to `depth` deep) of extremes and random numbers."""
    r = rng.random()
    if depth <= 0 or r < 0.45:
        k = int(rng.integers(4))
        if k == 0:
            return EXTREMES[int(rng.integers(len(EXTREMES)))]
        if k == 1:
            return float(rng.normal(0.0, 10.0 ** int(rng.integers(-3, 6))))
        if k == 2:
            return int(rng.integers(-(2**62), 2**62)) >> int(rng.integers(0, 62))
        return rng.bytes(int(rng.integers(0, 6))).decode("latin-1")
    if r < 0.7:
        return [random_tree(rng, depth - 1, keys) for _ in range(int(rng.integers(0, 5)))]
    n = int(rng.integers(0, 5))
    return {keys[int(rng.integers(len(keys)))]: random_tree(rng, depth - 1, keys) for _ in range(n)}


# --- TOML text for a tree (enough for the documents the loaders read; None is left out, as TOML has no null) --

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: Any) -> str:
    k = str(k)
    return k if _BARE_KEY.match(k) else json.dumps(k, ensure_ascii=False)


def _value(v: Any) -> str | None:
    if v is None:
        return None
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(s for s in map(_value, v) if s is not None) + "]"
    if isinstance(v, dict):
        parts = ((_key(k), _value(x)) for k, x in v.items())
        return "{" + ", ".join(f"{k} = {s}" for k, s in parts if s is not None) + "}"
    return json.dumps(str(v))


def to_toml(tree: Any) -> str:
    """TOML text for a document: scalars first, then [tables] and [[arrays of tables]] (a non-table root is
    written as the value of a key 'value', which is itself an input worth feeding)."""
    if not isinstance(tree, dict):
        tree = {"value": tree}
    lines: list[str] = []
    _table(lines, (), tree)
    return "\n".join(lines) + "\n"


def _table(lines: list[str], prefix: tuple[str, ...], table: dict) -> None:
    subs = []
    for k, v in table.items():
        if isinstance(v, dict) and v:
            subs.append(("table", k, v))
        elif isinstance(v, list) and v and all(isinstance(e, dict) for e in v):
            subs.append(("array", k, v))
        else:
            s = _value(v)
            if s is not None:
                lines.append(f"{_key(k)} = {s}")
    for kind, k, v in subs:
        name = ".".join(_key(p) for p in (*prefix, k))
        if kind == "table":
            lines.append(f"[{name}]")
            _table(lines, (*prefix, k), v)
        else:
            for entry in v:
                lines.append(f"[[{name}]]")
                _table(lines, (*prefix, k), entry)
