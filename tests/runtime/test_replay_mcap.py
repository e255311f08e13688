"""`lidarpilot replay` of a flight record v2 (MCAP) and `--rebin` (runtime/flight/replay.py, samples.py).

Records are written by the real McapRecorder from decision frames whose action and Q-values are the real
model's (onnxruntime), then read back: the raw revolutions come back exactly, a plain replay and a --rebin
replay with the recorded model reproduce every decision (the rebuilt observations bit-identical: the proof
that the raw samples are complete), a model of another contract is replayed through --rebin and its
agreement reported. Bad input, one way at a time: a cut record, a file that is neither format, an MCAP
without our header (written by the `mcap` package's writer, an independent implementation), a decision
with a field missing or of the wrong type, --rebin on a v1 record. One real run: the daemon with
`--record run.mcap` against the emulators, replayed."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import subprocess
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from harness.bench.record import synthetic_frames
from harness.closed_loop import lidarpilot_cmd
from runtime.cli import main as cli_main
from runtime.contract import ActionTable, ObservationSpec, PolicyContract
from runtime.flight.channels import T_DECISION, T_POINTS
from runtime.flight.mcap_reader import open_record
from runtime.flight.mcap_writer import McapWriter
from runtime.flight.recorder import McapRecorder
from runtime.flight.replay import record_format, replay_file
from runtime.flight.samples import decisions, revolutions
from runtime.observation import build_observation
from runtime.policy import Policy
from runtime.record import FlightRecorder, RecordError
from tests.policy_models import make_goal_seeking_model, make_mlp_model

N = 24
SAMPLES = 360
OTHER = PolicyContract(observation=ObservationSpec(n_bins=91, fov_deg=240.0, max_range_m=6.0, mount_yaw_deg=5.0))
"""A contract that differs in every observation figure a lidar policy is likely to change."""


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("m")
    return {"mlp": make_mlp_model(d / "mlp.onnx", seed=1, hidden=(16,)),
            "goal": make_goal_seeking_model(d / "goal.onnx"),
            "goal_other": make_goal_seeking_model(d / "goal_other.onnx", OTHER),
            "mlp_other": make_mlp_model(d / "mlp_other.onnx", OTHER, seed=3, hidden=(16,))}


def frames_of(policy: Policy, n: int = N, *, seed: int = 0):
    """Synthetic decision frames (harness/bench/record.py) with the policy's own action and Q-values, the goal
    beside the path and, every third frame, the device's start flags given per sample."""
    out = []
    for f in synthetic_frames(n, seed=seed, samples=SAMPLES, contract=policy.contract):
        goal = (2.0, 1.5 if f.i % 2 else -1.5)
        obs = build_observation(f.revolution.angle_deg, f.revolution.distance_mm, f.revolution.quality, f.pose, goal,
                                policy.contract.observation)
        action, q = policy.act(obs)
        new_scan = None
        if f.i % 3 == 0:
            new_scan = np.zeros(len(f.revolution), dtype=bool)
            new_scan[[0, 7]] = True
        out.append(dataclasses.replace(f, goal_xy=goal, obs=obs, action=action, q=q, new_scan=new_scan,
                                       proposed=policy.contract.actions.command(action)))
    return out


def write_record(path: Path, policy: Policy, frames, **kw) -> Path:
    rec = McapRecorder(path, {"model": policy.describe(), "contract": policy.contract.to_metadata(), "config": {}},
                       **kw)
    for f in frames:
        rec.decision(f)
    rec.close()
    assert rec.error is None and rec.decisions_written == len(frames)
    return path


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, models):
    """(record path, its frames) of the goal-seeking model, in chunks of about 3 decisions."""
    policy = Policy.load(models["goal"])
    frames = frames_of(policy)
    path = write_record(tmp_path_factory.mktemp("r") / "run.mcap", policy, frames, chunk_interval_s=0.3)
    return path, frames


def lidarpilot_replay(*args) -> subprocess.CompletedProcess:
    """The real console script, in its own process."""
    return subprocess.run([*lidarpilot_cmd(), "replay", *map(str, args)], capture_output=True, text=True, timeout=120)


def run_replay(*args) -> subprocess.CompletedProcess:
    """The command's code (runtime.cli -> runtime/record.py replay_command) in this process: its exit status and
    what it printed (the console script costs a process start, ~0.4 s, per call)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli_main(["replay", *map(str, args)])
    return subprocess.CompletedProcess(args, rc, out.getvalue(), err.getvalue())


def one_error_line(r: subprocess.CompletedProcess, prefix: str) -> str:
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"lidarpilot replay: error: {prefix}"), r.stderr
    return lines[0]


# -- the raw revolutions come back exactly ----------------------------------------------------------------
def test_revolutions_give_back_every_frames_samples_pose_goal_and_decision_exactly(recorded):
    path, frames = recorded
    got = list(revolutions(path))
    assert [r.i for r in got] == [f.i for f in frames]
    for r, f in zip(got, frames):
        rev, want = r.revolution, f.revolution
        for name in ("angle_deg", "distance_mm", "quality", "t_s"):
            assert np.array_equal(getattr(rev, name), getattr(want, name)), (f.i, name)
        assert rev.t_complete_s == f.t_s and r.t_s == f.t_s
        flags = np.zeros(len(want), bool) if f.new_scan is None else f.new_scan
        if f.new_scan is None:
            flags[0] = True  # the revolution starts at the flag
        assert np.array_equal(r.new_scan, flags)
        assert r.pose == f.pose and r.goal_xy == f.goal_xy
        assert r.obs.dtype == np.float32 and r.obs.tobytes() == f.obs.tobytes()
        assert r.action == f.action and r.q.tobytes() == f.q.tobytes()
        assert r.command == f.command and r.proposed == f.proposed and r.seq == f.seq
        assert r.contract == PolicyContract()
    assert [d.i for d in decisions(path)] == [f.i for f in frames]


def test_rebuilt_from_the_raw_samples_each_observation_is_the_recorded_one_bit_for_bit(recorded):
    for r in revolutions(recorded[0]):
        rev = r.revolution
        obs = build_observation(rev.angle_deg, rev.distance_mm, rev.quality, r.pose, r.goal_xy, r.contract.observation)
        assert obs.tobytes() == r.obs.tobytes(), r.i


# -- replay and --rebin -----------------------------------------------------------------------------------
def test_replay_and_rebin_with_the_recorded_model_reproduce_every_decision(recorded, models):
    path, _ = recorded
    same = lidarpilot_replay(path, "--model", models["goal"])
    assert same.returncode == 0, same.stdout + same.stderr
    assert same.stdout.splitlines()[-1] == f"{N} decisions replayed, 0 differ (max |dq| 0)" and same.stderr == ""
    rebin = lidarpilot_replay(path, "--model", models["goal"], "--rebin", "--json")
    assert rebin.returncode == 0, rebin.stdout + rebin.stderr
    out = json.loads(rebin.stdout)
    assert out["decisions"] == N and out["differing"] == 0 and out["max_abs_q_diff"] == 0.0
    assert out["rebin"] and out["same_observation"] and out["observations_differing"] == 0
    assert out["agreement"] == 1.0 and out["cut"] is None and out["contract_differences"] == []


def test_rebin_says_so_when_the_raw_samples_do_not_give_the_recorded_observation(tmp_path, models):
    # the check that proves the samples complete can fail: frame 5's recorded bins built without its last sample
    policy = Policy.load(models["goal"])
    frames = frames_of(policy, 8)
    f = frames[5]
    rev = f.revolution
    obs = f.obs.copy()
    obs[:181] = build_observation(rev.angle_deg[:-40], rev.distance_mm[:-40], rev.quality[:-40], f.pose, f.goal_xy,
                                  policy.contract.observation)[:181]
    assert obs.tobytes() != f.obs.tobytes()
    frames[5] = dataclasses.replace(f, obs=obs)
    path = write_record(tmp_path / "r.mcap", policy, frames)
    r = run_replay(path, "--model", models["goal"], "--rebin")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "decision 5: recorded action" in r.stdout and "the rebuilt observation differs" in r.stdout
    assert r.stdout.splitlines()[-1].startswith("8 decisions re-binned from the raw samples with the recorded "
                                                "observation spec: 7 observations bit-identical")
    assert run_replay(path, "--model", models["goal"]).returncode == 0, "plain replay feeds the recorded bins"


def test_rebin_with_another_contract_reports_the_agreement(recorded, models):
    path, frames = recorded
    # the goal-seeking model acts on the goal's heading alone: re-binned with other bins it agrees everywhere
    agree = run_replay(path, "--model", models["goal_other"], "--rebin", "--json")
    assert agree.returncode == 0, agree.stdout + agree.stderr
    out = json.loads(agree.stdout)
    assert out["agreement"] == 1.0 and out["agreeing"] == N and out["differing"] == 0
    assert not out["same_observation"] and out["max_abs_q_diff"] is None
    assert out["contract_differences"] == ["n_bins 181 -> 91", "fov_deg 180.0 -> 240.0", "mount_yaw_deg 0.0 -> 5.0",
                                           "max_range_m 3.5 -> 6.0"]
    other = run_replay(path, "--model", models["mlp_other"], "--rebin")
    assert other.returncode == 1, other.stdout + other.stderr
    policy = Policy.load(models["mlp_other"])
    want = []
    for f in frames:
        obs = build_observation(f.revolution.angle_deg, f.revolution.distance_mm, f.revolution.quality, f.pose,
                                f.goal_xy, OTHER.observation)
        want.append(policy.act(obs)[0] == f.action)
    assert 0 < sum(want) < N, "the test needs a model that agrees on some decisions and not on others"
    last = other.stdout.splitlines()[-1]
    assert f"agreement with the recorded actions {100 * sum(want) / N:.1f}% ({sum(want)} of {N}), " \
           f"{N - sum(want)} differ" in last, last
    assert "n_bins 181 -> 91" in last
    listed = [int(ln.split(":")[0].split()[1]) for ln in other.stdout.splitlines() if ln.startswith("decision ")]
    assert listed == [f.i for f, ok in zip(frames, want) if not ok][:20]


def test_across_action_tables_rebin_compares_the_commands_not_the_indices(recorded, tmp_path):
    # the same five commands in the opposite order: the goal-seeker chooses the same command at another index
    table = ActionTable(v_m_s=(0.3,) * 5, omega_rad_s=(-1.5, -0.75, 0.0, 0.75, 1.5))
    reordered = PolicyContract(actions=table, decision_window="fov")
    model = make_goal_seeking_model(tmp_path / "reordered.onnx", reordered)
    r = run_replay(recorded[0], "--model", model, "--rebin", "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    out = json.loads(r.stdout)
    assert out["agreement"] == 1.0 and out["same_observation"] and out["observations_differing"] == 0
    assert out["max_abs_q_diff"] is None, "another action table's Q-values are not compared"
    assert out["contract_differences"] == ["decision_window 'revolution' -> 'fov'", "actions 5 -> 5 (other commands)"]
    assert any(f.action != 2 for f in recorded[1]), "the record needs turns for the indices to differ"
    plain = run_replay(recorded[0], "--model", model)  # the same bins: no --rebin needed, the choice compared
    assert plain.returncode == 0, plain.stdout + plain.stderr
    assert plain.stdout.splitlines()[-1] == (f"{N} decisions replayed with the model's action table (decision_window "
                                             f"'revolution' -> 'fov'; actions 5 -> 5 (other commands)): agreement "
                                             f"with the recorded actions 100.0% ({N} of {N}), 0 differ")


def test_another_contract_without_rebin_is_bad_input_that_names_rebin(recorded, models):
    line = one_error_line(run_replay(recorded[0], "--model", models["mlp_other"]), f"record {recorded[0]}: ")
    assert "observation spec differs" in line and "n_bins 181 -> 91" in line and "--rebin" in line


def test_a_v1_json_lines_record_replays_by_its_content_and_refuses_rebin(tmp_path, models):
    policy = Policy.load(models["goal"])
    path = tmp_path / "v1.mcap"  # named .mcap, JSON lines inside: the first bytes decide
    rec = FlightRecorder(path, {"model": {}, "contract": policy.contract.to_metadata(), "config": {}})
    for f in frames_of(policy, 5):
        rec.decision(f)
    rec.close()
    assert record_format(path) == "jsonl"
    r = run_replay(path, "--model", models["goal"])
    assert r.returncode == 0 and "5 decisions replayed, 0 differ" in r.stdout, r.stdout + r.stderr
    line = one_error_line(run_replay(path, "--model", models["goal"], "--rebin"), f"record {path}: ")
    assert "holds the bins, not the raw samples: --rebin needs an MCAP record" in line


@pytest.mark.parametrize("compression", ["", "zstd"])
def test_replay_and_rebin_stream_the_record(tmp_path, models, compression):
    policy = Policy.load(models["goal"])
    chunk = 1 << 18
    path = write_record(tmp_path / "long.mcap", policy, frames_of(policy, 300), chunk_size=chunk,
                        compression=compression)
    size = path.stat().st_size if not compression else 16 * chunk + 1  # chunk_size counts the records uncompressed
    tracemalloc.start()
    try:
        result = replay_file(path, policy, rebin=True)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert result.decisions == 300 and result.n_differing == 0
    # a chunk and its parts at a time (~2.6 chunks measured), not the file (19 chunks)
    assert size > 16 * chunk and peak < 4 * chunk, f"peak {peak} B traced while re-binning a {size} B record"


# -- bad input --------------------------------------------------------------------------------------------
def test_a_cut_record_replays_to_its_last_complete_decision_with_a_warning(recorded, tmp_path, models):
    path, frames = recorded
    data = path.read_bytes()
    with open_record(path) as f:
        assert f.complete
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with open_record(cut) as f:
        n_whole = sum(1 for _ in f.messages([T_DECISION]))
    assert 0 < n_whole < N
    for extra in ([], ["--rebin"]):
        r = run_replay(cut, "--model", models["goal"], "--json", *extra)
        assert r.returncode == 0, r.stdout + r.stderr
        assert json.loads(r.stdout)["decisions"] == n_whole and json.loads(r.stdout)["cut"]["offset"] > 0
        warn = r.stderr.strip().splitlines()
        assert len(warn) == 1 and warn[0].startswith(f"lidarpilot replay: warning: record {cut}: cut at offset ")
        assert warn[0].endswith(f"replayed the {n_whole} decisions before the cut")
    # what was cut replays as it was recorded: a model that differs still says so (exit by the decisions read)
    assert run_replay(cut, "--model", models["mlp"]).returncode == 1


@pytest.mark.parametrize("content,needle", [
    (b"\x7fELF\x02\x01\x01" + bytes(200), "begins with byte 0x7f"),
    (b"\x89MCAP", "begins like MCAP but its magic is cut short"),
    (b"\x00" * 64, "begins with byte 0x00"),
], ids=["elf", "cut_magic", "zeros"])
def test_a_file_neither_mcap_nor_json_lines_is_one_line_exit_2(tmp_path, models, content, needle):
    path = tmp_path / "x.mcap"
    path.write_bytes(content)
    line = one_error_line(run_replay(path, "--model", models["goal"]), f"record {path}: line 1: ")
    assert needle in line and "not a flight record" in line


def test_an_mcap_file_without_our_header_is_one_line_exit_2(tmp_path, models):
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:  # the `mcap` package's writer: a valid MCAP file, but not a flight record
        w = Writer(f)
        w.start(profile="", library="someone else")
        sid = w.register_schema("foxglove.Log", "jsonschema", b"{}")
        cid = w.register_channel("/log", "json", sid)
        w.add_message(cid, log_time=1, publish_time=1, data=b"{}")
        w.finish()
    line = one_error_line(run_replay(path, "--model", models["goal"]), f"record {path}: ")
    assert "an MCAP file without a lidarpilot header: not a flight record" in line
    assert one_error_line(run_replay(path, "--model", models["goal"], "--rebin"), f"record {path}: ")


def rewrite(src: Path, dst: Path, change) -> Path:
    """A copy of record `src` through our McapWriter, each message's JSON passed through change(topic, k, msg)
    (k: the message's number on its topic; None drops it)."""
    with open_record(src) as f:
        header = {k: json.dumps(v) for k, v in f.header.items()}
        w = McapWriter(dst)
        ids = {}
        for topic in (T_POINTS, T_DECISION):
            ids[topic] = w.register_channel(topic, "json", w.register_schema(topic, "jsonschema", b"{}"))
        w.add_metadata("lidarpilot", header)
        counts = dict.fromkeys(ids, 0)
        for m in f.messages(ids):
            msg = change(m.topic, counts[m.topic], m.json())
            counts[m.topic] += 1
            if msg is not None:
                data = msg if isinstance(msg, bytes) else json.dumps(msg).encode()
                w.add_message(ids[m.topic], m.log_time_ns, m.publish_time_ns, data)
        w.finish()
    return dst


def decision_change(k_bad: int, **changes):
    def change(topic, k, msg):
        if topic == T_DECISION and k == k_bad:
            for key, value in changes.items():
                if value is ...:
                    del msg[key]
                else:
                    msg[key] = value
        return msg
    return change


BAD_DECISIONS = [
    ("missing_q", decision_change(3, q=...), "message 3 (i=3): the decision has no 'q'"),
    ("missing_pose", decision_change(1, pose=...), "message 1 (i=1): the decision has no 'pose'"),
    ("i_text", decision_change(2, i="2"), "message 2: 'i' must be an integer >= 0, got '2'"),
    ("action_out_of_range", decision_change(0, action=7), "'action' must be null or an action index, 0 to 4, got 7"),
    ("action_float", decision_change(0, action=1.0), "'action' must be null or an action index"),
    ("q_short", decision_change(4, q=[1.0, 2.0]), "message 4 (i=4): 'q' must be a list of 5 numbers"),
    ("q_item_text", decision_change(4, q=[1.0, "x", 0, 0, 0]), "'q[1]' must be a number, got 'x'"),
    ("q_beyond_float32", decision_change(4, q=[1e39, 0, 0, 0, 0]), "'q[0]' must be a float32 number"),
    ("q_huge_int", decision_change(4, q=[10**400, 0, 0, 0, 0]), "'q[0]' must be a number within a double's"),
    ("pose_text", decision_change(2, pose="0,0,0"), "'pose' must be a list of 3 numbers"),
    ("goal_xy_bool", decision_change(2, goal_xy=[True, 0.0]), "'goal_xy[0]' must be a number, got True"),
    ("bins_bad_base64", decision_change(1, bins="!!"), "'bins' is not base64"),
    ("bins_short", decision_change(1, n_bins=90), "'n_bins' is 90, the recorded contract's is 181"),
    ("goal_features_short", decision_change(1, goal_features=[0.5]), "'goal_features' must be a list of 2"),
    ("stop_number", decision_change(1, stop=3), "'stop' must be null or a reason, got 3"),
    ("t_s_null", decision_change(1, t_s=None), "'t_s' must be a number, got None"),
    ("not_json", lambda t, k, m: b"{not json" if (t, k) == (T_DECISION, 2) else m, "message 2: not JSON"),
    ("a_list", lambda t, k, m: [1, 2] if (t, k) == (T_DECISION, 2) else m, "message 2: a decision must be a JSON "
                                                                           "object, got a list"),
]


@pytest.mark.parametrize("name,change,needle", BAD_DECISIONS, ids=[c[0] for c in BAD_DECISIONS])
def test_a_malformed_decision_is_a_record_error_naming_the_message(recorded, tmp_path, models, name, change, needle):
    path = rewrite(recorded[0], tmp_path / f"{name}.mcap", change)
    policy = Policy.load(models["goal"])
    for rebin in (False, True):
        with pytest.raises(RecordError) as e:
            replay_file(path, policy, rebin=rebin)
        msg = str(e.value)
        assert msg.startswith(f"record {path}: /policy/decision message ") and needle in msg, msg
        assert "\n" not in msg and len(msg) < 400
        line = one_error_line(run_replay(path, "--model", models["goal"], *["--rebin"] * rebin), "")
        assert line == f"lidarpilot replay: error: {msg}"


BAD_PAIRING = [
    ("points_missing", lambda t, k, m: None if (t, k) == (T_POINTS, 2) else m,
     "/policy/decision message 2 (i=2): no /lidar/points message before it: the raw samples are missing"),
    ("points_cut", lambda t, k, m: {**m, "data": m["data"][:400]} if (t, k) == (T_POINTS, 1) else m,
     "/lidar/points message 1: 'data' holds 300 bytes, not a whole number of 26-byte points"),
    ("points_fewer", lambda t, k, m: {**m, "data": m["data"][:52 * 4 * 10]} if (t, k) == (T_POINTS, 1) else m,
     f"/lidar/points message 1: 60 samples, its decision (/policy/decision message 1 (i=1)) says n_samples {SAMPLES}"),
    ("points_other_layout", lambda t, k, m: {**m, "point_stride": 12} if (t, k) == (T_POINTS, 0) else m,
     "/lidar/points message 0: 'fields'/'point_stride' are not lidarpilot's raw sample layout"),
    ("decision_missing", lambda t, k, m: None if (t, k) == (T_DECISION, 3) else m,
     "/lidar/points message 3 has no /policy/decision message after it"),
]


@pytest.mark.parametrize("name,change,needle", BAD_PAIRING, ids=[c[0] for c in BAD_PAIRING])
def test_rebin_on_raw_samples_missing_or_malformed_is_one_line_exit_2(recorded, tmp_path, models, name, change,
                                                                       needle):
    path = rewrite(recorded[0], tmp_path / f"{name}.mcap", change)
    line = one_error_line(run_replay(path, "--model", models["goal"], "--rebin"), f"record {path}: ")
    assert needle in line, line
    if name != "decision_missing":  # the decisions alone are whole: a plain replay does not need the samples
        assert run_replay(path, "--model", models["goal"]).returncode == 0


# -- one real run ---------------------------------------------------------------------------------------------
@pytest.mark.hil
@pytest.mark.timeout(120)
def test_a_real_runs_mcap_record_replays_and_rebins(models, tmp_path):
    from tests.runtime.live_loop import LiveLoop

    record = tmp_path / "run.mcap"
    with LiveLoop(tmp_path / "loop") as loop:
        d = loop.start(models["goal"], args=["--max-decisions", "40", "--record", str(record)])
        assert d.wait() == 0, d.stderr
    n = d.report()["decisions"]
    assert n == 40 and record.read_bytes().startswith(b"\x89MCAP0\r\n")
    same = lidarpilot_replay(record, "--model", models["goal"], "--json")
    assert same.returncode == 0, same.stdout + same.stderr
    assert json.loads(same.stdout)["decisions"] == n and json.loads(same.stdout)["differing"] == 0
    rebin = run_replay(record, "--model", models["goal"], "--rebin", "--json")
    assert rebin.returncode == 0, rebin.stdout + rebin.stderr
    out = json.loads(rebin.stdout)
    assert out["decisions"] == n and out["observations_differing"] == 0 and out["cut"] is None
    # another contract: the goal-seeker's choice rests on the goal alone, so it agrees; the MLP's is reported
    agree = json.loads(run_replay(record, "--model", models["goal_other"], "--rebin", "--json").stdout)
    assert agree["agreement"] == 1.0 and agree["decisions"] == n
    other = run_replay(record, "--model", models["mlp_other"], "--rebin", "--json")
    assert other.returncode in (0, 1) and other.stderr == "", other.stderr
    out = json.loads(other.stdout)
    assert out["decisions"] == n and out["agreeing"] == n - out["differing"]
    assert out["agreement"] == out["agreeing"] / n and out["contract_differences"][0] == "n_bins 181 -> 91"
