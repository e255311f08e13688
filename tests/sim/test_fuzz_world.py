"""Fuzzing the world loader (harness/fuzz/loaders.py `check_world`): mutated and random TOML, as text and as
files, is refused only with WorldError; an accepted world has finite geometry."""

from __future__ import annotations

import pytest
import tomllib
from hypothesis import given
from hypothesis import strategies as st

from harness.fuzz import loaders
from harness.fuzz.loaders import world_seeds
from harness.fuzz.mutate import to_toml
from sim.world.world import WorldError, parse_world
from tests.fuzzing import check, documents, fuzz, mutated_bytes, mutated_tree

TARGET = {t.name: t for t in loaders.TARGETS}["world"]
SEED = world_seeds()[0]
ARENA = world_seeds()[1]


def test_the_valid_worlds_load():
    for text in world_seeds():
        assert check(TARGET, ("text", text)) == "ok"
        assert check(TARGET, ("text", to_toml(tomllib.loads(text)))) == "ok"


@fuzz(250)
@given(st.sampled_from([SEED, ARENA]).flatmap(lambda t: mutated_tree(tomllib.loads(t))))
def test_worlds_from_mutated_documents(tree):
    check(TARGET, ("text", to_toml(tree)))


@fuzz(200)
@given(mutated_bytes(ARENA.encode()))
def test_world_files_with_mutated_bytes(data):
    check(TARGET, ("file", data))


@fuzz(100)
@given(documents(("room", "cylinder", "box", "x", "y", "width", "height", "radius", "yaw")))
def test_worlds_from_random_documents(tree):
    check(TARGET, ("text", to_toml(tree)))


def test_integers_too_large_are_world_errors():
    """Found by this fuzzing: TOML integers have no bound in tomllib. `width = 1000...0` (400 digits) raised
    OverflowError from math.isfinite, and one of over 4300 digits a plain ValueError from tomllib itself (not a
    TOMLDecodeError), instead of a WorldError."""
    big = "[room]\nwidth = 1" + "0" * 400 + "\nheight = 4\n"
    with pytest.raises(WorldError, match=r"big.toml:2: room.width: must be a finite number, got 1000.*\(401 char"):
        parse_world(big, "big.toml")
    with pytest.raises(WorldError, match="huge.toml:.*4300 digits"):
        parse_world("[room]\nwidth = 1" + "0" * 5000 + "\nheight = 4\n", "huge.toml")
