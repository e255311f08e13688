"""The real daemon writing its flight record in MCAP against the emulated devices: a normal run (every decision
in the report is one /policy/decision and one /lidar/points message, log times increasing, Foxglove's schema
names, the raw samples of each revolution there), and a daemon killed with SIGKILL mid-run (the file reads to
its last complete chunk, with `lidarpilot record check` and with the `mcap` package's streaming reader)."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from runtime.flight.channels import points_to_samples
from runtime.flight.mcap_reader import RecordError, open_record
from runtime.flight.mcap_writer import ZSTD_AVAILABLE
from tests.policy_models import make_goal_seeking_model
from tests.runtime.live_loop import LiveLoop
from tests.runtime.test_record_errors import file_size_limit
from tests.waits import wait_until

pytestmark = [pytest.mark.timeout(120), pytest.mark.hil]

SCHEMAS = {"/lidar/points": "foxglove.PointCloud", "/policy/bins": "foxglove.LaserScan",
           "/robot/pose": "foxglove.PoseInFrame", "/tf": "foxglove.FrameTransform",
           "/policy/decision": "lidarpilot.Decision", "/events": "foxglove.Log"}
PER_DECISION = ("/lidar/points", "/policy/bins", "/robot/pose", "/policy/decision")


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return make_goal_seeking_model(tmp_path_factory.mktemp("m") / "g.onnx")


def _check(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "runtime.cli", "record", "check", "--json", str(path)],
                          capture_output=True, text=True, timeout=60)


def _decisions_in(path: Path) -> int:
    try:
        with open_record(path) as rf:
            return rf.check().decisions
    except RecordError:  # not even the header written yet
        return 0


def test_a_run_records_every_decision_in_mcap(model, tmp_path):
    n = 30
    record = tmp_path / "run.mcap"
    with LiveLoop(tmp_path) as loop:
        d = loop.start(model, args=["--max-decisions", str(n), "--record", str(record)])
        rc = d.wait()
    assert rc == 0, d.stderr
    rep = d.report()
    assert rep["decisions"] == n
    assert rep["record"]["format"] == "mcap" and rep["record"]["decisions_written"] == n
    assert rep["record"]["decisions_dropped"] == 0 and rep["record"]["error"] is None
    with open(record, "rb") as f:  # the independent reader, CRCs checked
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()} == SCHEMAS
        by_topic: dict[str, list] = {t: [] for t in SCHEMAS}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            by_topic[channel.topic].append(message)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert all(len(by_topic[t]) == n for t in PER_DECISION) and len(by_topic["/tf"]) == 2 * n
    decisions = [json.loads(m.data) for m in by_topic["/policy/decision"]]
    assert [x["i"] for x in decisions] == list(range(n))
    times = [m.log_time for m in by_topic["/policy/decision"]]
    assert all(a < b for a, b in zip(times, times[1:])), "log times increase"
    assert [x["t_s"] for x in decisions] == sorted(x["t_s"] for x in decisions)
    for cloud, dec in zip(by_topic["/lidar/points"], decisions):
        angle, dist, _, new_scan, t = points_to_samples(json.loads(cloud.data))
        assert len(angle) == dec["n_samples"] and int((dist > 0).sum()) == dec["n_valid"]
        assert new_scan[0] and all(a <= b for a, b in zip(t, t[1:]))
    header = {k: json.loads(v) for k, v in meta["lidarpilot"].items()}
    assert header["format"] == "lidarpilot-flight-record" and header["version"] == 2
    assert header["model"]["sha256"] and header["contract"]["lidarpilot.lidar_model"] == "A1M8"
    assert json.loads(meta["lidar_setup"]["model"]) == "A1M8"
    chk = _check(record)
    assert chk.returncode == 0, chk.stderr
    out = json.loads(chk.stdout)
    assert out["complete"] and out["decisions"] == n and out["messages"]["/lidar/points"] == n


def test_a_killed_daemon_leaves_a_record_readable_to_its_last_chunk(model, tmp_path):
    record = tmp_path / "killed.mcap"
    with LiveLoop(tmp_path) as loop:
        d = loop.start(model, args=["--max-decisions", "100000", "--record", str(record)])
        wait_until(lambda: _decisions_in(record) >= 12 or d.proc.poll() is not None, 60.0,
                   "12 decisions in the record's chunks")
        assert d.proc.poll() is None, d.stderr
        os.kill(d.pid, signal.SIGKILL)
        assert d.wait() == -signal.SIGKILL
    chk = _check(record)
    assert chk.returncode == 1, chk.stdout + chk.stderr  # readable, but cut
    out = json.loads(chk.stdout)
    assert not out["complete"] and out["truncated_at_offset"] is not None
    n = out["decisions"]
    assert n >= 12 and out["unreadable_decisions"] == 0
    assert all(out["messages"][t] == n for t in PER_DECISION) and out["messages"]["/tf"] == 2 * n
    with open_record(record) as rf:
        assert [m.json()["i"] for m in rf.messages(["/policy/decision"])] == list(range(n))
    # the mcap package's streaming reader reads the same messages, then meets the cut
    count = 0
    with open(record, "rb") as f:
        try:
            for rec in StreamReader(f, validate_crcs=True).records:
                count += type(rec).__name__ == "Message"
        except (McapError, struct.error):
            pass
    assert count == sum(out["messages"].values())


def test_a_record_over_the_file_size_limit_keeps_its_complete_chunks_and_the_run_goes_on(model, tmp_path):
    n = 40
    record = tmp_path / "limited.mcap"
    with LiveLoop(tmp_path) as loop:
        # ~1 s chunks of ~0.35 MB at A1M8 Sensitivity (~0.15 MB in zstd where zstandard is installed, as it is
        # with the dev extra): two fit, the third hits the limit (EFBIG)
        d = loop.start(model, args=["--max-decisions", str(n), "--record", str(record)],
                       preexec_fn=file_size_limit(1_000_000 if not ZSTD_AVAILABLE else 350_000))
        rc = d.wait()
    assert rc == 0, d.stderr
    rep = d.report()
    assert rep["decisions"] == n and rep["commands_sent"] == n, "decisions kept coming after the failure"
    rec = rep["record"]
    assert "File too large" in rec["error"], rec
    assert 0 < rec["decisions_written"] < n and rec["decisions_dropped"] == n - rec["decisions_written"]
    assert rep["faults_by_kind"].get("record_write_failed") == 1
    chk = _check(record)
    assert chk.returncode == 1, chk.stdout + chk.stderr
    assert json.loads(chk.stdout)["decisions"] == rec["decisions_written"], "each decision counted as written is there"
