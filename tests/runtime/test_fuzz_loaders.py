"""Fuzzing the loaders of config files, contract metadata and flight records (harness/fuzz/loaders.py and
record.py state the properties): mutated and random documents are refused only with the loader's own error,
and what is accepted means what it says."""

from __future__ import annotations

import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from harness.fuzz import loaders, record
from harness.fuzz.loaders import config_seed, contract_seed, encode_metadata
from harness.fuzz.mutate import to_toml
from runtime.config import ConfigError, load_config
from tests.fuzzing import check, documents, fuzz, mutated_bytes, mutated_tree

T = {t.name: t for t in (*loaders.TARGETS, *record.TARGETS)}
CONFIG_TOML = to_toml(config_seed()).encode()


def test_the_valid_documents_are_accepted():
    """The seeds the mutations start from load: a refusal in the fuzz tests is the mutation's doing."""
    for case in (("dict", config_seed()), ("file", CONFIG_TOML)):
        assert check(T["config"], case) == "ok"
    assert check(T["contract"], encode_metadata(contract_seed())) == "ok"
    assert check(T["record"], record.record_seed()) == "ok"


@fuzz(300)
@given(mutated_tree(config_seed()))
def test_config_from_mutated_documents(tree):
    check(T["config"], ("dict", tree))


@fuzz(100)
@given(documents(("lidar", "base", "supervisor", "realtime", "model", "goals", "device", "cpus")))
def test_config_from_random_documents(tree):
    check(T["config"], ("dict", tree))


@fuzz(150)
@given(mutated_bytes(CONFIG_TOML))
def test_config_files_with_mutated_bytes(data):
    check(T["config"], ("file", data))


OVERRIDES = st.dictionaries(st.sampled_from(loaders._OVERRIDES), st.sampled_from(loaders._OVERRIDE_VALUES),
                            min_size=1, max_size=3)


@fuzz(100)
@given(mutated_tree(config_seed(), max_ops=3), OVERRIDES)
def test_config_files_under_run_flags(tree, overrides):
    check(T["config"], ("overrides", to_toml(tree).encode(), overrides))


@pytest.mark.parametrize("text", ["lidar = 5\n", "base = \"x\"\n", "lidar = [1, 2]\n"])
def test_a_flag_into_a_key_that_is_not_a_table_is_a_config_error(tmp_path, text):
    """Found by this fuzzing: `lidar = 5` in the file and `--lidar DEV` on the command line raised TypeError
    ('int' object does not support item assignment) instead of naming the key."""
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="lidar|base"):
        load_config(path, {"lidar.device": "/dev/ttyUSB0", "base.device": "kobuki:/dev/ttyUSB1"})


@pytest.mark.parametrize("key", ["supervisor.stop_distance_m", "lidar.baudrate", "startup_timeout_s"])
def test_an_integer_too_large_for_a_float_is_a_config_error(tmp_path, key):
    """Found by this fuzzing (bench fuzz): TOML integers have no bound in tomllib, and one of 400 digits for a
    number field raised OverflowError (float(value) for a float field, math.isfinite for an int field)."""
    *section, name = key.split(".")
    path = tmp_path / "c.toml"
    path.write_text((f"[{section[0]}]\n" if section else "") + f"{name} = 1{'0' * 400}\n")
    with pytest.raises(ConfigError, match=name):
        load_config(path)


def test_an_accepted_contract_may_round_an_int_to_its_float():
    """The accepted-contract property compares a float field with the float of its JSON value: 10**30 is read
    as 1e30, which is not equal to the int 10**30 (a false finding of the first 10^6 run)."""
    tree = contract_seed() | {"lidarpilot.observation": contract_seed()["lidarpilot.observation"]
                              | {"max_goal_distance_m": 10**30}}
    assert check(T["contract"], encode_metadata(tree)) == "ok"


@fuzz(300)
@given(mutated_tree(contract_seed()))
def test_contract_from_mutated_metadata(tree):
    check(T["contract"], encode_metadata(tree))


@fuzz(100)
@given(st.sampled_from(sorted(contract_seed())), st.data())
def test_contract_with_one_entry_text_mutated(key, data):
    md = encode_metadata(contract_seed())
    md[key] = data.draw(mutated_bytes(md[key].encode())).decode("utf-8", "replace")
    check(T["contract"], md)


@fuzz(100)
@given(mutated_tree(contract_seed(), max_ops=3))
def test_contract_from_metadata_of_any_type(tree):
    """As a record header carries it: parsed JSON, values not re-encoded as strings."""
    check(T["contract"], tree)


def test_contract_property_catches_a_string_taken_for_a_list():
    """The accepted-contract property is strict: a number list given as a string is refused, not read per
    character (issue 11, item 7: v_m_s="03333" was read as (0, 3, 3, 3, 3))."""
    md = encode_metadata(contract_seed())
    actions = json.loads(md["lidarpilot.actions"])
    actions["v_m_s"] = "03333"
    md["lidarpilot.actions"] = json.dumps(actions)
    assert check(T["contract"], md) == "refused"


RECORD = record.record_seed()


@fuzz(200)
@given(mutated_bytes(RECORD, max_ops=4))
def test_records_with_mutated_bytes(data):
    check(T["record"], data)


@st.composite
def records_with_a_line_mutated(draw):
    lines = RECORD.split(b"\n")[:-1]
    k = draw(st.integers(0, len(lines) - 1))
    lines[k] = json.dumps(draw(mutated_tree(json.loads(lines[k]), max_ops=3))).encode()
    return b"\n".join(lines) + b"\n"


@fuzz(200)
@given(records_with_a_line_mutated())
def test_records_with_one_line_mutated(data):
    check(T["record"], data)


@fuzz(50)
@given(st.permutations(RECORD.split(b"\n")[:-1]), st.integers(0, 5))
def test_records_with_lines_reordered_or_cut(lines, keep_from):
    check(T["record"], b"\n".join(lines[keep_from:]) + b"\n")
