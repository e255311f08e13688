"""Flight record v2 (MCAP): our writer read by the `mcap` package's readers, an `mcap` Writer's file read by ours,
the channels' encoding (exact raw samples and bins), cut and damaged files, the recorder's failure semantics,
and `lidarpilot record check`."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import shutil
import struct
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from harness.bench.record import synthetic_frames
from runtime.contract import PolicyContract
from runtime.flight.channels import (
    CHANNELS,
    ChannelDecodeError,
    decision_obs,
    encode_event,
    encode_frame,
    points_to_samples,
)
from runtime.flight.mcap_reader import RecordError, open_record
from runtime.flight.mcap_writer import McapWriter
from runtime.flight.recorder import McapRecorder
from runtime.flight.recorder import open_record as open_sink
from runtime.record import FlightRecorder
from runtime.telemetry import Event
from tests.waits import wait_until

CONTRACT = PolicyContract()
HEADER = {"model": {"name": "test"}, "contract": CONTRACT.to_metadata(), "config": {"record": "x"}}
FOXGLOVE = {"/lidar/points": "foxglove.PointCloud", "/policy/bins": "foxglove.LaserScan",
            "/robot/pose": "foxglove.PoseInFrame", "/tf": "foxglove.FrameTransform",
            "/policy/decision": "lidarpilot.Decision", "/events": "foxglove.Log"}


class _Unseekable(io.RawIOBase):
    """A file read as a pipe would be: the `mcap` package then streams it (NonSeekingReader)."""

    def __init__(self, f):
        self._f = f

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return False

    def readinto(self, b) -> int:
        data = self._f.read(len(b))
        b[:len(data)] = data
        return len(data)


def _record(path: Path, n: int = 24, **kw) -> list:
    frames = synthetic_frames(n, seed=3, samples=300)
    rec = McapRecorder(path, HEADER, **kw)
    rec.event(Event(frames[0].t_s - 0.5, "goal", "info", "goal", "goal set"))
    for f in frames:
        rec.decision(f)
    rec.event(Event(frames[-1].t_s, "stop", "warning", "obstacle", "stop: obstacle"))
    rec.close()
    assert rec.error is None
    return frames


def test_mcap_package_reads_our_record_seeking_and_streaming(tmp_path):
    path = tmp_path / "run.mcap"
    frames = _record(path, chunk_interval_s=0.3)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert reader.get_header().profile == "lidarpilot"
        assert {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()} == FOXGLOVE
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        counts = {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}
        assert counts == {"/lidar/points": 24, "/policy/bins": 24, "/robot/pose": 24, "/tf": 48,
                          "/policy/decision": 24, "/events": 2}
        assert summary.statistics.chunk_count > 1 and len(summary.chunk_indexes) == summary.statistics.chunk_count
        decisions = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/policy/decision"])]
        assert [d["i"] for d in decisions] == [f.i for f in frames]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert json.loads(meta["lidarpilot"]["version"]) == 2
    # the streaming (non-seeking) reader, CRCs checked, in file order: log times never go back
    with open(path, "rb") as f:
        reader = make_reader(_Unseekable(f), validate_crcs=True)
        assert type(reader).__name__ == "NonSeekingReader"
        msgs = [m for _, _, m in reader.iter_messages()]
    times = [m.log_time for m in msgs]
    assert len(msgs) == 24 * 6 + 2
    assert times[1:-1] == sorted(times[1:-1])


def _their_file(path: Path, compression: CompressionType) -> Path:
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=300, compression=compression)
        w.start(profile="lidarpilot", library="mcap")
        w.add_metadata("lidarpilot", {"format": json.dumps("lidarpilot-flight-record"), "version": "2"})
        sid = w.register_schema("foxglove.Log", "jsonschema", b"{}")
        cid = w.register_channel("/events", "json", sid)
        for i in range(40):
            w.add_message(cid, log_time=1000 + i, publish_time=2000 + i, data=json.dumps({"i": i}).encode(), sequence=i)
        w.finish()
    return path


def test_our_reader_reads_an_mcap_writer_file(tmp_path):
    path = _their_file(tmp_path / "theirs.mcap", CompressionType.NONE)
    with open_record(path) as rf:
        assert rf.complete and rf.header == {"format": "lidarpilot-flight-record", "version": 2}
        msgs = list(rf.messages())
        assert [m.json()["i"] for m in msgs] == list(range(40))
        assert (msgs[5].topic, msgs[5].schema_name, msgs[5].log_time_ns, msgs[5].publish_time_ns, msgs[5].sequence) == (
            "/events", "foxglove.Log", 1005, 2005, 5)
        assert rf.truncated_at_offset is None
    for kind in (CompressionType.ZSTD, CompressionType.LZ4):  # other writers' compressions, read through modules
        with open_record(_their_file(tmp_path / f"{kind.name}.mcap", kind)) as rf:
            assert rf.complete and [m.json()["i"] for m in rf.messages()] == list(range(40))


def test_our_zstd_chunks_are_read_by_the_mcap_package_and_are_smaller(tmp_path):
    plain, packed = tmp_path / "plain.mcap", tmp_path / "zstd.mcap"
    _record(plain, compression="")
    _record(packed, compression="zstd")
    with open(packed, "rb") as f:
        records = StreamReader(f, emit_chunks=True, validate_crcs=True).records
        chunks = [r for r in records if type(r).__name__ == "Chunk"]
    assert chunks and {c.compression for c in chunks} == {"zstd"}

    with open(packed, "rb") as f:  # the mcap package's reading of our zstd file is ours, and has every message
        theirs = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()]
    with open_record(packed) as rf:
        ours = [(m.topic, m.log_time_ns, m.data) for m in rf.messages()]
    with open_record(plain) as rf:
        n_plain = sum(1 for _ in rf.messages())
    assert theirs == ours and len(ours) == n_plain > 0
    assert packed.stat().st_size < 0.7 * plain.stat().st_size


def test_raw_samples_and_bins_come_back_exactly():
    frame = synthetic_frames(1, seed=7, samples=997, t0_s=0.01)[0]  # times near 0: offsets not exact, kept whole
    later = synthetic_frames(1, seed=7, samples=997, t0_s=123456.789)[0]
    for f in (frame, later):
        msgs = dict(encode_frame(f, CONTRACT, 1.7e9))
        cloud = json.loads(msgs["/lidar/points"])
        angle, dist, quality, new_scan, t = points_to_samples(cloud)
        rev = f.revolution
        assert np.array_equal(angle, rev.angle_deg) and np.array_equal(dist, rev.distance_mm)
        assert np.array_equal(quality, rev.quality) and np.array_equal(t, rev.t_s)
        assert new_scan.tolist() == [True] + [False] * (len(rev) - 1)
        # x, y in the lidar frame: a clockwise device angle is a negative counter-clockwise one; no return: NaN
        pts = np.frombuffer(__import__("base64").b64decode(cloud["data"]), dtype=[("x", "<f4"), ("y", "<f4"),
                                                                               ("rest", "V18")])
        k = int(np.argmax((rev.distance_mm > 0) & (rev.angle_deg > 10) & (rev.angle_deg < 80)))
        assert pts["x"][k] > 0 and pts["y"][k] < 0
        assert np.isnan(pts["x"][rev.distance_mm == 0]).all()
        decision = json.loads(msgs["/policy/decision"])
        assert decision_obs(decision).tobytes() == f.obs.tobytes()
        scan = json.loads(msgs["/policy/bins"])
        assert len(scan["ranges"]) == 181 and scan["start_angle"] == pytest.approx(-np.pi / 2)
        assert min(scan["ranges"]) >= 0.15 and max(scan["ranges"]) <= 3.5


def test_samples_decoding_refuses_other_layouts():
    cloud = json.loads(dict(encode_frame(synthetic_frames(1, samples=10)[0], CONTRACT, 0.0))["/lidar/points"])
    with pytest.raises(ChannelDecodeError, match="layout"):
        points_to_samples({**cloud, "point_stride": 12})
    with pytest.raises(ChannelDecodeError, match="whole number"):
        points_to_samples({**cloud, "data": "AAAA"})
    with pytest.raises(ChannelDecodeError, match="base64"):
        points_to_samples({**cloud, "data": "!!"})


def test_event_is_a_foxglove_log():
    topic, data = encode_event(Event(5.0, "stop", "warning", "obstacle", "stop: obstacle"), 100.0)
    log = json.loads(data)
    assert topic == "/events"
    assert (log["level"], log["name"], log["message"], log["timestamp"]) == (3, "obstacle", "stop: obstacle",
                                                                            {"sec": 105, "nsec": 0})


def _cut(path: Path, n_bytes: int, out: Path) -> Path:
    out.write_bytes(path.read_bytes()[:n_bytes])
    return out


def test_cut_record_reads_to_its_last_complete_chunk(tmp_path):
    path = tmp_path / "run.mcap"
    _record(path, n=40, chunk_interval_s=0.4)
    full = open_record(path).check()
    assert full.complete and full.decisions == 40 and full.bytes_lost == 0
    size = path.stat().st_size
    for cut_at in (size // 2, size - 100, size * 3 // 4 + 7):
        cut = _cut(path, cut_at, tmp_path / f"cut{cut_at}.mcap")
        with open_record(cut) as rf:
            assert not rf.complete
            chk = rf.check()
        assert 0 < chk.decisions < 40 if cut_at < size - 1000 else chk.decisions == 40  # a cut summary loses none
        assert chk.truncated_at_offset is not None and chk.bytes_lost == cut_at - chk.truncated_at_offset
        # every decision's six messages are there (a chunk holds whole decisions here: each ends at a decision)
        assert chk.messages["/lidar/points"] == chk.messages["/policy/decision"] == chk.decisions
        # the mcap package's streaming reader reads the same messages, then finds the end
        got = []
        with open(cut, "rb") as f, pytest.raises((McapError, struct.error)):  # its way of saying "cut"
            for rec in StreamReader(f, validate_crcs=True).records:
                if type(rec).__name__ == "Message":
                    got.append(rec)
        assert len(got) == sum(chk.messages.values())


def test_bad_files_are_one_line_errors(tmp_path):
    not_mcap = tmp_path / "a.mcap"
    not_mcap.write_bytes(b"garbage" * 10)
    with pytest.raises(RecordError, match=r"record .*a.mcap: offset 0: not an MCAP file \(bad magic\)"):
        open_record(not_mcap)
    v1 = tmp_path / "v1.jsonl"
    FlightRecorder(v1, HEADER).close()
    with pytest.raises(RecordError, match=r"bad magic\): it begins like a JSON-lines flight record \(v1\)"):
        open_record(v1)
    plain = tmp_path / "plain.mcap"
    w = McapWriter(plain)
    w.register_channel("/x", "json", 0)
    w.add_message(0, 1, 1, b"{}")
    w.finish()
    with pytest.raises(RecordError, match="an MCAP file without a lidarpilot header: not a flight record"):
        open_record(plain)
    with pytest.raises(RecordError, match="an MCAP file without a lidarpilot header"):
        open_record(_cut(plain, 60, tmp_path / "plain_cut.mcap"))
    with pytest.raises(RecordError, match="offset 8: a Header record of 28 bytes, 13 there: the file is cut short"):
        open_record(_cut(plain, 30, tmp_path / "plain_cut.mcap"))
    good = tmp_path / "good.mcap"
    _record(good, n=4, compression="")  # stored as they are: the bit flipped below lands in a message
    data = bytearray(good.read_bytes())
    k = data.index(b'"ranges":[')  # in the first /policy/bins message
    data[k + 3] ^= 0x20  # one flipped bit inside the first chunk
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    with pytest.raises(RecordError, match=r"offset \d+: chunk CRC-32 .* damaged"), open_record(damaged) as rf:
        rf.check()
    with pytest.raises(RecordError, match="directory"):
        open_record(tmp_path)


def test_recorder_write_failure_never_raises(tmp_path):
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full")
    rec = McapRecorder("/dev/full", HEADER)
    for f in synthetic_frames(3, samples=50):
        rec.decision(f)
    rec.event(Event(1.0, "log", "warning", "x", "y"))
    rec.close()
    assert rec.failed and "No space left on device" in rec.error
    assert rec.stats()["decisions_dropped"] == 3 and rec.decisions_written == 0


def test_recorder_counts_and_factory(tmp_path):
    rec = McapRecorder(tmp_path / "r.mcap", HEADER, chunk_interval_s=10.0)
    frames = synthetic_frames(5, samples=50)
    for f in frames:
        rec.decision(f)
    assert rec.decisions == 5 and rec.decisions_written == 0  # all in the open chunk
    rec.lidar_setup({"model": "A1M8", "mode": "Sensitivity", "sample_rate_hz": 8000.0})
    rec.close()
    st = rec.stats()
    assert (st["decisions_written"], st["decisions_dropped"], st["chunks"], st["error"]) == (5, 0, 1, None)
    assert st["bytes"] == (tmp_path / "r.mcap").stat().st_size
    with open_record(tmp_path / "r.mcap") as rf:
        assert rf.header["format"] == "lidarpilot-flight-record" and rf.header["contract"] == HEADER["contract"]
        events = [m.json() for m in rf.messages(["/events"])]
        assert events[0]["kind"] == "lidar_setup" and "A1M8" in events[0]["message"]
    assert isinstance(open_sink(tmp_path / "v1.jsonl", HEADER), FlightRecorder)
    assert isinstance(open_sink(tmp_path / "v2.mcap", HEADER), McapRecorder)
    assert [c.topic for c in CHANNELS] == list(FOXGLOVE)


def _check_cli(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "runtime.cli", "record", "check", str(path)], capture_output=True,
                          text=True, timeout=60)


def test_record_check_command(tmp_path):
    path = tmp_path / "run.mcap"
    _record(path, n=12, chunk_interval_s=0.3)
    ok = _check_cli(path)
    assert ok.returncode == 0, ok.stderr
    assert "complete" in ok.stdout and "decisions: 12" in ok.stdout and "/policy/decision" in ok.stdout
    cut = _cut(path, path.stat().st_size * 2 // 3, tmp_path / "cut.mcap")
    r = _check_cli(cut)
    assert r.returncode == 1, r.stderr
    assert "cut at offset" in r.stdout and "bytes lost" in r.stdout
    bad = tmp_path / "bad.mcap"
    bad.write_text("hello")
    r = _check_cli(bad)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "bad magic" in r.stderr and "Traceback" not in r.stderr


def test_a_stalled_disk_never_blocks_the_caller_and_drops_what_does_not_fit(tmp_path):
    """The file is a pipe nobody reads yet: the writer thread blocks in write(), as on a stalled disk."""
    r_fd, w_fd = os.pipe()
    rec = McapRecorder(f"/proc/self/fd/{w_fd}", HEADER, chunk_interval_s=0.0, queue_bytes=1 << 20)
    os.close(w_fd)
    frames = synthetic_frames(80, samples=1000)  # ~3 MB of messages: ~25 fit in the queue
    for f in frames:  # returns: encoding and a queue slot, or a drop
        rec.decision(f)
    assert rec.queue_dropped > 0
    out = tmp_path / "piped.mcap"
    with open(out, "wb") as dst, os.fdopen(r_fd, "rb") as src:
        drain = threading.Thread(target=lambda: shutil.copyfileobj(src, dst))
        drain.start()
        rec.close()
        drain.join(30)
    st = rec.stats()
    assert st["error"] is None and st["decisions_written"] + st["decisions_dropped"] == len(frames)
    assert st["decisions_dropped"] == rec.queue_dropped
    with open_record(out) as rf:
        chk = rf.check()
    assert chk.complete and chk.decisions == st["decisions_written"]


def test_what_waits_in_a_chunk_is_written_when_decisions_stop_coming(tmp_path):
    rec = McapRecorder(tmp_path / "idle.mcap", HEADER, chunk_interval_s=0.2)
    for f in synthetic_frames(2, samples=50):
        rec.decision(f)
    wait_until(lambda: rec.decisions_written == 2, 10.0, "the open chunk written after 0.2 s without a decision")
    with open_record(tmp_path / "idle.mcap") as rf:
        assert not rf.complete and rf.check().decisions == 2
    rec.close()


def test_mutated_records_give_record_errors_or_read_to_a_cut_never_anything_else(tmp_path):
    good = tmp_path / "good.mcap"
    _record(good, n=6, chunk_interval_s=0.0)  # a chunk per decision
    data = good.read_bytes()
    rng = np.random.default_rng(11)
    outcomes = set()
    for case in range(150):
        b = bytearray(data)
        kind = case % 3
        if kind == 0:  # a few flipped bits
            for k in rng.integers(0, len(b), 3):
                b[k] ^= 1 << int(rng.integers(0, 8))
        elif kind == 1:  # cut anywhere
            del b[int(rng.integers(1, len(b))):]
        else:  # garbage over a stretch
            k = int(rng.integers(0, len(b) - 64))
            b[k:k + 64] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
        path = tmp_path / f"m{case}.mcap"
        path.write_bytes(bytes(b))
        try:
            with open_record(path) as rf:
                chk = rf.check()
            outcomes.add("complete" if chk.complete else "cut")
        except RecordError as e:
            assert str(e).startswith(f"record {path}: ") and "\n" not in str(e)
            outcomes.add("error")
    assert outcomes == {"complete", "cut", "error"}


def test_an_end_never_written_whole_reads_as_a_cut_before_it(tmp_path):
    """What a power loss can leave: the file's last blocks zeros, or its last chunk's bytes wrong."""
    path = tmp_path / "run.mcap"
    _record(path, n=20, chunk_interval_s=0.4)
    data = path.read_bytes()
    cut_at = len(data) // 2
    before = open_record(_cut(path, cut_at, tmp_path / "cut.mcap")).check()  # what a plain cut there reads
    assert 0 < before.decisions < 20
    zeros = tmp_path / "zeros.mcap"
    k = before.truncated_at_offset  # where the chunk the cut fell in begins
    zeros.write_bytes(data[:k] + bytes(len(data) - k))  # the file's size written, its last blocks not
    with open_record(zeros) as rf:
        chk = rf.check()
    assert not chk.complete and "zero bytes" in chk.cut_reason
    assert chk.decisions == before.decisions and chk.messages == before.messages
    # the chunk the cut fell in, whole but with a byte changed, and the rest of the file without its footer
    damaged = bytearray(data[:-64])
    damaged[k + 200] ^= 0xFF
    (tmp_path / "damaged.mcap").write_bytes(bytes(damaged))
    with open_record(tmp_path / "damaged.mcap") as rf:
        chk = rf.check()
    assert not chk.complete and chk.truncated_at_offset == k
    assert "damaged" in chk.cut_reason and chk.decisions == before.decisions


def test_a_frame_that_cannot_be_encoded_ends_the_record_whole(tmp_path):
    rec = McapRecorder(tmp_path / "r.mcap", HEADER)
    frames = synthetic_frames(4, samples=50)
    rec.decision(frames[0])
    rec.decision(dataclasses.replace(frames[1], pose=("x", 0.0, 0.0)))  # not a number: cannot be encoded
    rec.decision(frames[2])
    rec.close()
    assert rec.failed and "decision 1 not encoded: ValueError" in rec.error
    assert (rec.decisions, rec.decisions_written, rec.decisions_dropped) == (3, 1, 2)
    with open_record(tmp_path / "r.mcap") as rf:
        assert rf.complete and rf.check().decisions == 1


def test_a_summary_pointing_past_the_file_is_a_record_error(tmp_path):
    path = tmp_path / "run.mcap"
    _record(path, n=2)
    data = bytearray(path.read_bytes())
    summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]
    # the first summary record's length made huge, the footer's CRC zeroed (= not checked)
    struct.pack_into("<Q", data, summary_start + 1, 1 << 40)
    struct.pack_into("<I", data, len(data) - 8 - 4, 0)
    path.write_bytes(bytes(data))
    with pytest.raises(RecordError, match=rf"offset {summary_start}: in the summary: a Schema record of"):
        open_record(path)


_JSON_TYPES = {"object": dict, "array": list, "string": str, "integer": int, "number": (int, float), "null": type(None)}


def _conforms(value, schema: dict, where: str) -> None:
    """The parts of JSON Schema our schemas use: type (one or a list), required, properties, items, oneOf consts."""
    if "oneOf" in schema:
        assert value in [c["const"] for c in schema["oneOf"]], f"{where}: {value!r} not one of the enum"
        return
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        assert any(isinstance(value, _JSON_TYPES[t]) and not (t in ("integer", "number") and isinstance(value, bool))
                   for t in types), f"{where}: {value!r} is not {types}"
    if isinstance(value, dict):
        for key in schema.get("required", []):
            assert key in value, f"{where}: no {key!r}"
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                _conforms(value[key], sub, f"{where}.{key}")
    if isinstance(value, list) and "items" in schema:
        for k, v in enumerate(value):
            _conforms(v, schema["items"], f"{where}[{k}]")


def test_every_message_has_what_its_schema_requires():
    frame = synthetic_frames(1, samples=40)[0]
    schema_of = {c.topic: c.schema for c in CHANNELS}
    messages = encode_frame(frame, CONTRACT, 1.7e9) + [encode_event(Event(1.0, "goal", "info", "goal", "g"), 0.0)]
    assert {t for t, _ in messages} == set(schema_of)
    for topic, data in messages:
        _conforms(json.loads(data), schema_of[topic], topic)
    stopped = dict(encode_frame(dataclasses.replace(frame, action=None, q=None, proposed=None, stop="policy_fault",
                                                    latency_ms=None, stages_ms={}, t_written_s=None),
                                CONTRACT, 0.0))["/policy/decision"]
    _conforms(json.loads(stopped), schema_of["/policy/decision"], "/policy/decision (a stop)")
