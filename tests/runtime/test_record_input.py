"""The flight record's read side on malformed input: every kind is a RecordError naming the file and the line,
and `lidarpilot replay` answers it with exit 2 and one line, never a traceback (exit 1 means "decisions
differ" and only that). Records are written by the real FlightRecorder, then broken one way at a time."""

from __future__ import annotations

import base64
import json
import os
import random
import subprocess
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from harness.closed_loop import lidarpilot_cmd
from runtime.policy import Policy
from runtime.record import MAX_LINE_BYTES, FlightRecorder, RecordError, RecordReader, read_record, replay
from tests.fifo import error_from_call_on_fifo
from tests.policy_models import make_mlp_model

N_DECISIONS = 6


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    return make_mlp_model(tmp_path_factory.mktemp("m") / "m.onnx", seed=1, hidden=(16,))


@pytest.fixture(scope="module")
def policy(model) -> Policy:
    return Policy.load(model)


@pytest.fixture(scope="module")
def good_lines(tmp_path_factory, policy) -> list[str]:
    """The lines of a real record of N_DECISIONS decisions (header first, end line last)."""
    path = tmp_path_factory.mktemp("r") / "good.jsonl"
    rec = FlightRecorder(path, {"model": policy.describe(), "contract": policy.contract.to_metadata(), "config": {}})
    rng = np.random.default_rng(0)
    for k in range(N_DECISIONS):
        obs = rng.random(policy.obs_size, dtype=np.float32)
        action, q = policy.act(obs)
        rec.write(t_s=k / 8, seq=k, generation=0, n_samples=250, n_valid=200, pose=(0.0, 0.0, 0.0),
                  goal_xy=(1.0, 0.0), obs=obs, n_bins=policy.contract.observation.n_bins, action=action, q=q,
                  proposed=(0.3, 0.0), command=(0.3, 0.0), stop=None, latency_ms=1.0)
    rec.close()
    return path.read_text().splitlines()


def decision(lines: list[str], k: int = 0) -> dict:
    return json.loads(lines[1 + k])


def with_decision(lines: list[str], k: int = 0, **changes) -> list[str]:
    """The record with decision k's fields changed (a value of ... deletes the field)."""
    rec = decision(lines, k)
    for key, value in changes.items():
        if value is ...:
            del rec[key]
        else:
            rec[key] = value
    out = list(lines)
    out[1 + k] = json.dumps(rec)
    return out


def write(tmp_path: Path, content: list[str] | bytes, name: str = "r.jsonl") -> Path:
    p = tmp_path / name
    p.write_bytes(content if isinstance(content, bytes) else ("\n".join(content) + "\n").encode())
    return p


def b64_floats(n: int) -> str:
    return base64.b64encode(np.zeros(n, dtype="<f4").tobytes()).decode()


# Each case: (name, builds the file's bytes or lines from the good record's lines, the line named, text in the error)
CASES = [
    ("truncated_middle_line", lambda ls: [*ls[:2], ls[2][:70], *ls[3:]], 3, "not JSON"),
    ("blank_line", lambda ls: [*ls[:2], "", *ls[2:]], 3, "not JSON"),
    ("i_text", lambda ls: with_decision(ls, 1, i="1"), 3, "'i' must be a decision number"),
    ("i_negative", lambda ls: with_decision(ls, 1, i=-1), 3, "'i' must be a decision number"),
    ("i_bool", lambda ls: with_decision(ls, 1, i=True), 3, "'i' must be a decision number"),
    ("bins_number", lambda ls: with_decision(ls, 0, bins=5), 2, "'bins' must be a base64 string"),
    ("bins_bad_base64", lambda ls: with_decision(ls, 0, bins="!!not base64!!"), 2, "'bins' is not base64"),
    ("bins_bad_padding", lambda ls: with_decision(ls, 0, bins="AAA"), 2, "'bins' is not base64"),
    ("bins_too_few", lambda ls: with_decision(ls, 2, bins=b64_floats(180)), 4, "'bins' holds 720 bytes"),
    ("bins_too_many", lambda ls: with_decision(ls, 2, bins=b64_floats(361)), 4, "the recorded contract's 181 bins"),
    ("goal_features_text", lambda ls: with_decision(ls, 0, goal_features="0.5,0.1"), 2, "'goal_features' must be a"),
    ("goal_features_short", lambda ls: with_decision(ls, 0, goal_features=[0.5]), 2, "'goal_features' must be a"),
    ("goal_features_item", lambda ls: with_decision(ls, 0, goal_features=[0.5, "x"]), 2, "'goal_features'[1] must be"),
    ("action_text", lambda ls: with_decision(ls, 0, action="2"), 2, "'action' must be null or an action index"),
    ("action_out_of_range", lambda ls: with_decision(ls, 0, action=5), 2, "0 to 4, got 5"),
    ("action_float", lambda ls: with_decision(ls, 0, action=1.0), 2, "'action' must be null or an action index"),
    ("q_text", lambda ls: with_decision(ls, 0, q="1,2,3,4,5"), 2, "'q' must be a list of 5 numbers"),
    ("q_short", lambda ls: with_decision(ls, 0, q=[1.0, 2.0]), 2, "'q' must be a list of 5 numbers"),
    ("q_item", lambda ls: with_decision(ls, 0, q=[1.0, 2.0, None, 4.0, 5.0]), 2, "'q'[2] must be a float32 number"),
    ("q_huge_int", lambda ls: with_decision(ls, 0, q=[10**400, 0, 0, 0, 0]), 2, "'q'[0] must be a float32 number"),
    ("q_beyond_float32", lambda ls: with_decision(ls, 0, q=[1e39, 0, 0, 0, 0]), 2, "'q'[0] must be a float32"),
    ("missing_bins", lambda ls: with_decision(ls, 0, bins=...), 2, "the decision has no 'bins'"),
    ("missing_q", lambda ls: with_decision(ls, 4, q=...), 6, "the decision has no 'q'"),
    ("decision_is_a_list", lambda ls: [*ls[:2], "[1, 2, 3]", *ls[2:]], 3, "must be a JSON object, got a list"),
    ("decision_is_a_number", lambda ls: [*ls[:2], "42", *ls[2:]], 3, "must be a JSON object, got a number"),
    ("decision_is_null", lambda ls: [*ls[:2], "null", *ls[2:]], 3, "got null"),
    ("missing_header", lambda ls: ls[1:], 1, "not a lidarpilot flight record header (format=None)"),
    ("header_is_a_list", lambda ls: ["[1, 2]", *ls[1:]], 1, "the header must be a JSON object, got a list"),
    ("header_is_a_string", lambda ls: ['"lidarpilot-flight-record"', *ls[1:]], 1, "the header must be a JSON object"),
    ("header_wrong_version", lambda ls: [json.dumps({**json.loads(ls[0]), "version": 9}), *ls[1:]], 1,
     "record version 9"),
    ("header_without_contract", lambda ls: [json.dumps({**json.loads(ls[0]), "contract": None}), *ls[1:]], 1,
     "contract in the header: model metadata must be an object"),
    ("header_bad_contract", lambda ls: [json.dumps({**json.loads(ls[0]), "contract": {
        **json.loads(ls[0])["contract"], "lidarpilot.actions": '{"v_m_s": "0.3", "omega_rad_s": [1]}'}}), *ls[1:]],
     1, "actions.v_m_s must be a list of numbers"),
    ("header_cut_short", lambda ls: ls[0][:40].encode(), 1, "the header is cut short"),
    ("not_utf8", lambda ls: ("\n".join(ls[:3]) + "\n").encode() + b'{"i": "\xff\xfe"}\n' + ls[3].encode() + b"\n",
     4, "not UTF-8 text"),
    ("deeply_nested", lambda ls: [*ls[:2], "[" * 100_000 + "]" * 100_000, *ls[2:]], 3, "not JSON"),
    ("huge_line", lambda ls: ("\n".join(ls[:2]) + "\n").encode() + b"x" * (MAX_LINE_BYTES + 10), 3,
     "longer than 1 MiB (MAX_LINE_BYTES)"),
    ("binary_garbage", lambda ls: bytes(random.Random(7).randrange(256) for _ in range(20_000)), 1, ""),
]


@pytest.mark.parametrize("name,build,line,needle", CASES, ids=[c[0] for c in CASES])
def test_every_malformed_record_is_a_record_error_naming_file_and_line(tmp_path, good_lines, policy, name, build,
                                                                         line, needle):
    # before: most of these escaped as KeyError/TypeError/binascii.Error/AttributeError tracebacks (exit 1, the
    # code for "decisions differ"), a list on line 1 as AttributeError, and none named the line
    path = write(tmp_path, build(good_lines))
    with pytest.raises(RecordError) as e:
        replay(path, policy)
    msg = str(e.value)
    assert msg.startswith(f"record {path}: line {line}: "), msg
    assert needle in msg
    assert "\n" not in msg and len(msg) < 400


def test_the_good_record_replays_and_a_cut_last_line_is_ignored(tmp_path, good_lines, policy):
    result = replay(write(tmp_path, good_lines), policy)
    assert result.decisions == N_DECISIONS and result.n_differing == 0
    # a killed daemon or a full disk: the last line has no newline (and no end line follows)
    cut = ("\n".join(good_lines[:-1]) + "\n").encode()[:-300]
    header, decisions = read_record(write(tmp_path, cut, "cut.jsonl"))
    assert header["format"] == "lidarpilot-flight-record" and len(decisions) == N_DECISIONS - 1
    assert [d["i"] for d in decisions] == list(range(N_DECISIONS - 1))
    # a policy fault is recorded as null action and Q-values: valid, read as None
    with RecordReader(write(tmp_path, with_decision(good_lines, 3, action=None, q=None), "fault.jsonl")) as r:
        read = list(r)
    assert read[3].action is None and read[3].q is None and read[2].q.shape == (5,) and read[3].line == 5


def test_a_decision_after_a_cut_line_is_an_error_not_ignored(tmp_path, good_lines, policy):
    # a line cut short with more lines after it is damage in the middle of the file, not a kill
    lines = [*good_lines[:3], good_lines[3][:100] + good_lines[4]]
    with pytest.raises(RecordError, match=r"line 4: not JSON"):
        replay(write(tmp_path, lines), policy)


@pytest.mark.parametrize("what", ["empty", "directory", "fifo", "dev_zero", "missing"])
def test_files_that_are_not_records(tmp_path, policy, what):
    # before: /dev/zero was read until memory ran out and a FIFO blocked forever; a directory and a missing
    # file were "cannot open: ..." with the OS's words
    path = {"empty": tmp_path / "e.jsonl", "directory": tmp_path, "fifo": tmp_path / "f.jsonl",
            "dev_zero": Path("/dev/zero"), "missing": tmp_path / "absent.jsonl"}[what]
    if what == "empty":
        path.write_bytes(b"")
    if what == "fifo":
        os.mkfifo(path)
    needle = {"empty": "empty file", "directory": "not a regular file (a directory)",
              "fifo": "not a regular file (a FIFO)", "dev_zero": "not a regular file (a character device)",
              "missing": "file not found"}[what]
    e = error_from_call_on_fifo(lambda: replay(path, policy), path)
    assert isinstance(e, RecordError) and str(e) == f"record {path}: {needle}"


def test_replay_streams_the_record(tmp_path, good_lines, policy):
    # before: the whole file was read into memory, then split into lines, then every decision kept as a dict
    lines = [good_lines[0]] + [json.dumps({**decision(good_lines, k % 3), "i": k}) for k in range(1600)]
    path = write(tmp_path, lines)
    size = path.stat().st_size
    tracemalloc.start()
    try:
        result = replay(path, policy)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert result.decisions == 1600
    assert size > 2_000_000 and peak < size / 8, f"peak {peak} B traced while replaying a {size} B record"


def test_a_record_reader_closes_its_file(tmp_path, good_lines):
    path = write(tmp_path, good_lines)
    before = len(os.listdir("/proc/self/fd"))
    for _ in range(20):
        with RecordReader(path) as r:
            next(iter(r))
        with pytest.raises(RecordError):
            RecordReader(write(tmp_path, good_lines[1:], "nohead.jsonl"))
    assert len(os.listdir("/proc/self/fd")) == before


# -- through the real CLI ----------------------------------------------------------------------------------
def run_replay(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*lidarpilot_cmd(), "replay", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("name", ["truncated_middle_line", "bins_bad_base64", "header_is_a_list",
                                  "decision_is_a_number", "q_huge_int", "binary_garbage"])
def test_replay_cli_malformed_record_exits_2_with_one_line(tmp_path, good_lines, model, name):
    _, build, line, needle = next(c for c in CASES if c[0] == name)
    path = write(tmp_path, build(good_lines))
    r = run_replay(str(path), "--model", str(model))
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"lidarpilot replay: error: record {path}: line {line}: ")
    assert needle in lines[0]


def test_replay_cli_exit_0_reproduced_1_differs(tmp_path, good_lines, model):
    path = write(tmp_path, good_lines)
    same = run_replay(str(path), "--model", str(model))
    assert same.returncode == 0 and f"{N_DECISIONS} decisions replayed, 0 differ" in same.stdout
    other = make_mlp_model(tmp_path / "other.onnx", seed=2, hidden=(16,))
    diff = run_replay(str(path), "--model", str(other), "--json")
    assert diff.returncode == 1 and json.loads(diff.stdout)["differing"] >= 1
    h = run_replay("--help")
    assert h.returncode == 0 and "exit status:" in h.stdout and "2  bad input" in h.stdout


@pytest.mark.parametrize("args,needle", [
    (["/dev/zero", "--model", "{model}"], "record /dev/zero: not a regular file (a character device)"),
    (["{record}", "--model", "/dev/zero"], "model /dev/zero: not a regular file (a character device)"),
    (["{record}", "--model", "{model}", "--atol", "nan"], "--atol must be a finite number >= 0, got nan"),
    (["{record}", "--model", "{model}", "--rtol", "x"], "argument --rtol: invalid float value: 'x'"),
    (["{record}"], "the following arguments are required: --model"),
])
def test_replay_cli_bad_arguments_exit_2_with_one_line(tmp_path, good_lines, model, args, needle):
    record = write(tmp_path, good_lines)
    r = run_replay(*[a.format(model=model, record=record) for a in args])
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [f"lidarpilot replay: error: {needle}"]
