"""Fuzz targets: the loaders of what a person writes or a file carries (config, world, contract metadata).

Each is fed mutated valid documents (as parsed trees, as TOML text, as raw bytes in a file) and random ones;
its one documented refusal is its own error type. What it accepts must mean what it says: finite numbers,
values of the type the field documents, and (for the config) values the daemon can use as they are.
"""

from __future__ import annotations

import atexit
import dataclasses
import json
import math
import shutil
import tempfile
import threading
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import tomllib

from harness.fuzz.mutate import random_bytes_mutation, random_tree, random_tree_mutation, to_toml
from harness.fuzz.targets import Target, mutation_count
from runtime.config import (
    BaseSettings,
    ConfigError,
    DaemonConfig,
    LidarSettings,
    RealtimeSettings,
    config_from_dict,
    load_config,
)
from runtime.contract import ActionTable, ContractError, ObservationSpec, PolicyContract
from runtime.lidar.assembly import Assembler
from sim.world.world import WorldError, load_world, parse_world, random_world

__all__ = ["TARGETS", "scratch_file", "config_seed", "check_config", "world_seeds", "check_world",
           "contract_seed", "check_contract", "encode_metadata", "lists"]


@lru_cache(maxsize=1)
def _scratch_dir() -> Path:
    d = Path(tempfile.mkdtemp(prefix="lidarpilot-fuzz-"))
    atexit.register(shutil.rmtree, d, True)
    return d


def scratch_file(name: str, data: bytes) -> Path:
    """`data` written to a file in this process's scratch folder (removed at exit), for the loaders of paths."""
    path = _scratch_dir() / name
    path.write_bytes(data)
    return path


def lists(tree: Any) -> Any:
    """A document with its tuples as lists (what a parser gives)."""
    if isinstance(tree, dict):
        return {k: lists(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [lists(v) for v in tree]
    return tree


def _numbers(tree: Any):
    if isinstance(tree, dict):
        for v in tree.values():
            yield from _numbers(v)
    elif isinstance(tree, (list, tuple)):
        for v in tree:
            yield from _numbers(v)
    elif isinstance(tree, (int, float)) and not isinstance(tree, bool):
        yield tree


# --- config ---------------------------------------------------------------------------------------------------

@lru_cache(maxsize=1)
def config_seed() -> dict[str, Any]:
    """Every key of the config, with a value the daemon runs with (the defaults and a device for each part)."""
    cfg = DaemonConfig(model="models/paper-room.onnx", goals=((1.0, 0.5), (0.0, 0.0)), report="report.json",
                       lidar=LidarSettings(device="/dev/ttyUSB0"), base=BaseSettings(device="kobuki:/dev/ttyUSB1"),
                       realtime=RealtimeSettings(cpus=(0,)))
    return lists(cfg.to_dict())


_OVERRIDES = ("model", "lidar.device", "lidar.baudrate", "base.device", "goals", "report", "record", "exit_on_goal",
              "log_level", "startup_timeout_s", "max_decisions")
"""The keys `lidarpilot run`'s flags override (runtime/cli.py)."""
_OVERRIDE_VALUES = ("/dev/ttyUSB0", "kobuki:/dev/ttyUSB1", 115200, [[1.0, 0.5]], "r.json", True, "debug", 30.0, 5,
                    None)


def draw_config_case(rng: np.random.Generator) -> tuple:
    seed = config_seed()
    r = rng.random()
    if r < 0.45:
        return ("dict", random_tree_mutation(rng, seed, mutation_count(rng)))
    if r < 0.55:
        return ("dict", random_tree(rng, 4))
    if r < 0.85:
        text = to_toml(random_tree_mutation(rng, seed, int(rng.integers(0, 3)))).encode()
        return ("file", random_bytes_mutation(rng, text, mutation_count(rng)))
    overrides = {_OVERRIDES[int(i)]: _OVERRIDE_VALUES[int(rng.integers(len(_OVERRIDE_VALUES)))]
                 for i in rng.integers(0, len(_OVERRIDES), size=int(rng.integers(1, 4)))}
    return ("overrides", to_toml(random_tree_mutation(rng, seed, mutation_count(rng))).encode(), overrides)


def check_config(case: tuple) -> None:
    """Only ConfigError refuses; an accepted config has finite numbers, timeouts a thread can wait for, and
    builds the lidar reader's revolution buffer."""
    if case[0] == "dict":
        cfg = config_from_dict(case[1])
    else:
        cfg = load_config(scratch_file("config.toml", case[1]), case[2] if case[0] == "overrides" else None)
    values = cfg.to_dict()
    assert all(math.isfinite(v) for v in _numbers(values)), "an accepted config holds a non-finite number"
    for section in (cfg, cfg.lidar, cfg.supervisor):
        for f in dataclasses.fields(section):
            v = getattr(section, f.name)
            if f.name.endswith("_s") and isinstance(v, (int, float)):
                assert v <= threading.TIMEOUT_MAX, f"{f.name}={v!r} is no timeout a thread can wait for"
    try:
        Assembler(cfg.lidar)
    except (MemoryError, ValueError) as e:
        raise AssertionError(f"an accepted config cannot build the revolution buffer: {e}") from e


# --- world ----------------------------------------------------------------------------------------------------

@lru_cache(maxsize=1)
def world_seeds() -> tuple[str, ...]:
    """The shipped world file and two random arenas, as TOML text."""
    builtin = Path(__file__).resolve().parents[2] / "sim" / "world" / "builtin" / "paper.toml"
    return (builtin.read_text(encoding="utf-8"), random_world(1).to_toml(), random_world(7).to_toml())


def _world_tree(rng: np.random.Generator) -> Any:
    seeds = world_seeds()
    return tomllib.loads(seeds[int(rng.integers(len(seeds)))])


def draw_world_case(rng: np.random.Generator) -> tuple[str, Any]:
    r = rng.random()
    seeds = world_seeds()
    if r < 0.4:
        return ("text", to_toml(random_tree_mutation(rng, _world_tree(rng), mutation_count(rng))))
    if r < 0.5:
        return ("text", to_toml(random_tree(rng, 3, ("room", "cylinder", "box", "x", "y", "width", "radius"))))
    data = random_bytes_mutation(rng, seeds[int(rng.integers(len(seeds)))].encode(), mutation_count(rng))
    if r < 0.8:
        return ("text", data.decode("utf-8", "replace"))
    return ("file", data)


def check_world(case: tuple[str, Any]) -> None:
    """Only WorldError refuses; an accepted world's geometry is finite and a clearance can be asked of it."""
    world = parse_world(case[1]) if case[0] == "text" else load_world(scratch_file("world.toml", case[1]))
    assert np.all(np.isfinite(world.segments)) and np.all(np.isfinite(world.circles)), "non-finite geometry"
    assert world.width_m > 0 and world.height_m > 0
    assert not math.isnan(world.clearance_m(0.0, 0.0))


# --- contract -------------------------------------------------------------------------------------------------

_JSON_KEYS = ("lidarpilot.observation", "lidarpilot.actions")


@lru_cache(maxsize=1)
def contract_seed() -> dict[str, Any]:
    """The default contract's metadata with its JSON entries parsed (so that mutations reach their fields)."""
    md: dict[str, Any] = dict(PolicyContract().to_metadata(extra={"training": {"seed": 0}}))
    for k in _JSON_KEYS:
        md[k] = json.loads(md[k])
    return md


def encode_metadata(tree: Any) -> Any:
    """Metadata from a (mutated) contract tree: parsed entries JSON-encoded again, strings kept; a tree that is
    no longer a table is passed on as it is (a record header can carry anything)."""
    if not isinstance(tree, dict):
        return tree
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in tree.items()}


def draw_contract_case(rng: np.random.Generator) -> Any:
    seed = contract_seed()
    r = rng.random()
    if r < 0.6:
        return encode_metadata(random_tree_mutation(rng, seed, mutation_count(rng)))
    md = encode_metadata(seed)
    if r < 0.9:  # the text of one entry mutated
        keys = sorted(md)
        k = keys[int(rng.integers(len(keys)))]
        md[k] = random_bytes_mutation(rng, md[k].encode(), mutation_count(rng)).decode("utf-8", "replace")
        return md
    if r < 0.95:
        return random_tree_mutation(rng, seed, mutation_count(rng))  # not re-encoded: values of any type
    return random_tree(rng, 3)


def _is_number(v: Any, integer: bool = False) -> bool:
    """An int (integer fields), or an int or float a finite float can hold."""
    if isinstance(v, bool):
        return False
    if integer:
        return isinstance(v, int)
    try:
        return isinstance(v, (int, float)) and math.isfinite(v)
    except OverflowError:  # an int beyond the float range
        return False


def check_contract(md: Any) -> None:
    """Only ContractError refuses; an accepted contract is the metadata's own values, each of its field's JSON
    type (a number is a number, not a string or a bool; a list is a list), finite, and round-trips."""
    c = PolicyContract.from_metadata(md)
    obs, act = json.loads(md["lidarpilot.observation"]), json.loads(md["lidarpilot.actions"])
    for f in dataclasses.fields(ObservationSpec):
        v, default = obs[f.name], f.default
        if isinstance(default, str):
            assert isinstance(v, str) and v == getattr(c.observation, f.name), f"observation.{f.name}={v!r}"
        else:
            integer = isinstance(default, int)
            assert _is_number(v, integer=integer), f"observation.{f.name}={v!r} accepted"
            got = getattr(c.observation, f.name)
            assert (v if integer else float(v)) == got, f"observation.{f.name}: {v!r} read as {got!r}"
    for f in dataclasses.fields(ActionTable):
        v = act[f.name]
        assert isinstance(v, list) and all(_is_number(x) for x in v), f"actions.{f.name}={v!r} accepted"
        assert tuple(float(x) for x in v) == getattr(c.actions, f.name)
    for name in ("decision_rate_hz", "goal_radius_m"):
        v = getattr(c, name)
        assert math.isfinite(v) and v > 0, f"{name}={v!r} accepted"
    assert PolicyContract.from_metadata(c.to_metadata()) == c


TARGETS = (
    Target("config", "config_from_dict / load_config on mutated and random documents, files and flag overrides",
           (ConfigError,), draw_config_case, check_config),
    Target("world", "parse_world / load_world on mutated and random TOML", (WorldError,), draw_world_case, check_world),
    Target("contract", "PolicyContract.from_metadata on mutated metadata", (ContractError,), draw_contract_case,
           check_contract),
)

