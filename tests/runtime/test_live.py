"""The live view (runtime/flight/live.py) against an independent client: the `websockets` package's sync client
speaking `foxglove.websocket.v1`, and raw sockets where a client must misbehave (never read, send garbage).

Message counts, not timings: the rate limit is checked with a fake clock; "dropped while decisions keep coming"
by the decisions that went on being handed over after the client stopped reading.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import json
import os
import re
import socket
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import websockets.exceptions
from hypothesis import given, settings
from hypothesis import strategies as st
from websockets.sync.client import connect

from runtime.contract import PolicyContract
from runtime.flight import websocket as ws
from runtime.flight.channels import CHANNELS, points_to_samples
from runtime.flight.live import LiveServer, LiveServerError, daemon_live_server, parse_address
from runtime.lidar.revolution import Revolution
from runtime.telemetry import DecisionFrame, Event
from tests.waits import wait_until

ROOT = Path(__file__).resolve().parents[2]
SUB = ["foxglove.websocket.v1"]
CONTRACT = PolicyContract()
SCHEMA_OF = {c.topic: c.schema for c in CHANNELS}


def make_frame(i: int, t_s: float = 100.0) -> DecisionFrame:
    n = 360
    angle = np.linspace(0.0, 359.0, n)
    dist = np.where(np.arange(n) % 7 == 0, 0.0, 1000.0 + np.arange(n))
    rev = Revolution(angle_deg=angle, distance_mm=dist, quality=np.where(dist > 0, 47, 0).astype(np.int16),
                     t_s=t_s - 0.125 + np.arange(n) * 0.125 / n, t_complete_s=t_s)
    nb = CONTRACT.observation.n_bins
    obs = np.concatenate([np.full(nb, 0.5, np.float32), np.zeros(CONTRACT.observation.obs_size - nb, np.float32)])
    return DecisionFrame(i=i, t_s=t_s, seq=i, generation=0, revolution=rev, new_scan=None, obs=obs, n_bins=nb,
                         pose=(0.1 * i, 0.0, 0.0), goal_xy=(2.0, 0.0), action=2,
                         q=np.arange(5, dtype=np.float32), proposed=(0.2, 0.0), command=(0.2, 0.0), stop=None,
                         latency_ms=1.5, stages_ms={"policy": 0.3}, t_written_s=t_s + 0.0015)


class FakeClock:
    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def server():
    srv = daemon_live_server("127.0.0.1:0", 10.0, CONTRACT).start()
    srv.open({"model": {"path": "m.onnx"}})
    yield srv
    srv.close()


def uri(srv: LiveServer) -> str:
    return f"ws://127.0.0.1:{srv.port}"


def hello(client, model: str | None = None, name: str = "lidarpilot") -> dict[str, dict]:
    """serverInfo (naming `model` if given), then the advertise; returns the channels by topic."""
    info = json.loads(client.recv(timeout=5))
    assert info["op"] == "serverInfo" and info["name"] == name
    assert model is None or info["metadata"]["model"] == model
    adv = json.loads(client.recv(timeout=5))
    assert adv["op"] == "advertise"
    return {c["topic"]: c for c in adv["channels"]}


def data_message(raw: bytes) -> tuple[int, int, dict]:
    assert isinstance(raw, bytes) and raw[0] == 0x01, raw[:16]
    sid, ts = struct.unpack_from("<IQ", raw, 1)
    return sid, ts, json.loads(raw[13:])


def check_schema(value, schema: dict, where: str = "$") -> None:
    """The parts of JSON Schema the channels use: type (or a list of types), properties, required, items."""
    types = schema.get("type")
    if types is not None:
        kinds = {"object": dict, "array": list, "string": str, "integer": int, "number": (int, float),
                 "null": type(None), "boolean": bool}
        allowed = types if isinstance(types, list) else [types]
        assert any(isinstance(value, kinds[t]) and not (t in ("integer", "number") and isinstance(value, bool))
                   for t in allowed), f"{where}: {value!r:.60} is not {types}"
    if isinstance(value, dict):
        for key in schema.get("required", ()):
            assert key in value, f"{where}: '{key}' missing"
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                check_schema(value[key], sub, f"{where}.{key}")
    if isinstance(value, list) and "items" in schema:
        for k, v in enumerate(value):
            check_schema(v, schema["items"], f"{where}[{k}]")


# -- RFC 6455 pieces -------------------------------------------------------------------------------
def test_accept_key_is_rfc_6455s_example():
    assert ws.accept_key("dGhlIHNhbXBsZSBub25jZQ==") == "s3pPLMBiTxaQ9kYGzzhZRbK+xOo="


def masked(opcode: int, payload: bytes, fin: bool = True, mask: bytes = b"\x11\x22\x33\x44") -> bytes:
    n = len(payload)
    head = bytes([(0x80 if fin else 0) | opcode])
    head += bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack("!H", n)
    return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


def test_reader_joins_fragments_around_a_ping_fed_byte_by_byte():
    data = (masked(ws.OP_TEXT, b"hel", fin=False) + masked(ws.OP_PING, b"p") + masked(ws.OP_CONT, b"lo ", fin=False)
            + masked(ws.OP_CONT, "wörld".encode(), fin=True) + masked(ws.OP_BINARY, bytes(300)))
    reader = ws.FrameReader()
    out = []
    for b in data:
        out += reader.feed(bytes([b]))
    assert out == [(ws.OP_PING, b"p"), (ws.OP_TEXT, "hello wörld".encode()), (ws.OP_BINARY, bytes(300))]


@pytest.mark.parametrize("data, code", [
    (bytes([0x81, 0x01, 0x41]), 1002),  # unmasked
    (masked(ws.OP_CONT, b"x"), 1002),  # nothing to continue
    (masked(ws.OP_PING, b"x", fin=False), 1002),  # fragmented control frame
    (masked(0x3, b"x"), 1002),  # reserved opcode
    (masked(ws.OP_TEXT, b"\xff\xfe"), 1007),  # not UTF-8
    (masked(ws.OP_BINARY, bytes(2000)), 1009),  # over the reader's limit below
])
def test_reader_refuses_broken_frames(data, code):
    with pytest.raises(ws.ProtocolError) as e:
        ws.FrameReader(max_message_bytes=1000).feed(data)
    assert e.value.code == code


def test_server_frames_use_the_three_length_forms():
    for n, head_len in ((125, 2), (126, 4), (70000, 10)):
        f = ws.encode_frame(ws.OP_BINARY, bytes(n))
        assert len(f) == head_len + n and f[0] == 0x82


@pytest.mark.parametrize("text, addr", [("8765", ("127.0.0.1", 8765)), ("0.0.0.0:9", ("0.0.0.0", 9)),
                                        ("[::1]:80", ("::1", 80)), ("localhost:0", ("localhost", 0))])
def test_parse_address(text, addr):
    assert parse_address(text) == addr


@pytest.mark.parametrize("text", ["", "x", "1:2:3", ":80", "host:65536", "host:-1", "host:8o"])
def test_parse_address_refuses(text):
    with pytest.raises(ValueError, match="live"):
        parse_address(text)


# -- the protocol ----------------------------------------------------------------------------------
def test_advertise_subscribe_messages_unsubscribe(server):
    with connect(uri(server), subprotocols=SUB, open_timeout=5) as client:
        assert client.subprotocol == "foxglove.websocket.v1"
        channels = hello(client, model="m.onnx")
        assert set(channels) == {c.topic for c in CHANNELS}
        for c in CHANNELS:
            adv = channels[c.topic]
            assert (adv["encoding"], adv["schemaEncoding"], adv["schemaName"]) == ("json", "jsonschema", c.schema_name)
            assert json.loads(adv["schema"]) == c.schema
        dec, pts = channels["/policy/decision"]["id"], channels["/lidar/points"]["id"]
        client.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": dec},
                                                                     {"id": 9, "channelId": pts}]}))
        wait_until(lambda: server.subscribed == {dec, pts}, 5.0, "the subscriptions seen")
        frame = make_frame(3)
        server.decision(frame)
        got = {}
        for _ in range(2):
            sid, ts, msg = data_message(client.recv(timeout=5))
            got[sid] = (ts, msg)
        assert set(got) == {7, 9}
        ts, decision = got[7]
        check_schema(decision, SCHEMA_OF["/policy/decision"])
        assert decision["i"] == 3 and decision["action"] == 2 and decision["q"] == [0, 1, 2, 3, 4]
        assert ts == server._ns(frame.t_s)  # the decision's time, as Unix ns
        ts, cloud = got[9]
        check_schema(cloud, SCHEMA_OF["/lidar/points"])
        angle, dist, _q, _new, _t = points_to_samples(cloud)
        np.testing.assert_array_equal(dist, frame.revolution.distance_mm)
        assert base64.b64decode(cloud["data"])  # packed points, not empty
        client.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [7, 9]}))
        wait_until(lambda: not server.subscribed, 5.0, "the unsubscription seen")
        server.decision(make_frame(4, 200.0))
        client.ping()  # the pong comes after anything sent before it: nothing was
        with pytest.raises(TimeoutError):
            client.recv(timeout=0.3)
    assert server.stats()["messages_sent"] == 2


def test_events_and_bad_subscriptions_get_answers(server):
    with connect(uri(server), subprotocols=SUB, open_timeout=5) as client:
        ev_id = hello(client)["/events"]["id"]
        client.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 999}]}))
        assert "no channel 999" in json.loads(client.recv(timeout=5))["message"]
        client.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": ev_id}]}))
        client.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": ev_id}]}))
        assert json.loads(client.recv(timeout=5))["message"] == "subscription id 1 is in use"
        client.send(json.dumps({"op": "subscribe", "subscriptions": 5}))
        assert json.loads(client.recv(timeout=5))["level"] == 2
        client.send(json.dumps({"op": "getParameters"}))
        assert "not supported" in json.loads(client.recv(timeout=5))["message"]
        server.event(Event(100.0, "stop", "warning", "obstacle", "stop: obstacle"))
        sid, _ts, log_msg = data_message(client.recv(timeout=5))
        assert sid == 1 and log_msg["name"] == "obstacle" and log_msg["level"] == 3


def test_a_client_without_the_subprotocol_is_refused(server):
    with pytest.raises(websockets.exceptions.InvalidStatus) as e:
        connect(uri(server), subprotocols=["other.v1"], open_timeout=5)
    assert e.value.response.status_code == 400
    assert b"foxglove.websocket.v1 required" in e.value.response.body


def test_a_protocol_violation_closes_that_client_only(server):
    with connect(uri(server), subprotocols=SUB, open_timeout=5) as good:
        hello(good)
        raw = socket.create_connection(("127.0.0.1", server.port), timeout=5)
        raw.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                    b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
                    b"Sec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n")
        raw.sendall(bytes([0x81, 0x02]) + b"hi")  # unmasked: RFC 6455 says close
        got = b""
        while b"\x88" not in got[-40:]:
            chunk = raw.recv(65536)
            assert chunk, "closed without a close frame"
            got += chunk
        close = got[got.rindex(b"\x88"):]
        assert struct.unpack("!H", close[2:4])[0] == 1002
        raw.close()
        good.ping().wait(5)  # the other client is still served


# -- bounds ----------------------------------------------------------------------------------------
def test_rate_limit_holds_per_channel_by_count():
    clock = FakeClock()
    srv = daemon_live_server("127.0.0.1:0", 10.0, CONTRACT, clock=clock).start()
    try:
        with connect(uri(srv), subprotocols=SUB, open_timeout=5) as client:
            ch = hello(client)
            ids = {ch[t]["id"]: t for t in ("/policy/decision", "/robot/pose")}
            client.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": k, "channelId": k} for k in ids]}))
            wait_until(lambda: len(srv.subscribed) == 2, 5.0, "subscribed")
            for i in range(100):  # 100 decisions over 1 s of the fake clock: 100 Hz against 10 Hz
                clock.t = 1000.0 + i * 0.01
                srv.decision(make_frame(i, clock.t))
            counts = dict.fromkeys(ids, 0)
            frames = set()
            while sum(counts.values()) < 20:
                sid, _ts, msg = data_message(client.recv(timeout=5))
                counts[sid] += 1
                if ids[sid] == "/policy/decision":
                    frames.add(msg["i"])
            assert counts == dict.fromkeys(ids, 10)
            assert frames == set(range(0, 100, 10))
            with pytest.raises(TimeoutError):
                client.recv(timeout=0.3)
        st = srv.stats()
        assert st["frames_rate_limited"] == 90 and st["frames_sent"] == 10 and st["frames_overtaken"] == 0
    finally:
        srv.close()


def test_a_client_that_never_reads_is_dropped_while_decisions_go_on():
    srv = daemon_live_server("127.0.0.1:0", 1e6, CONTRACT, max_queue_bytes=256 << 10, socket_sndbuf=16 << 10).start()
    try:
        sleeper = socket.socket()
        sleeper.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sleeper.connect(("127.0.0.1", srv.port))
        key = base64.b64encode(os.urandom(16))
        sleeper.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                        b"Sec-WebSocket-Key: " + key + b"\r\nSec-WebSocket-Version: 13\r\n"
                        b"Sec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n")
        sleeper.sendall(masked(ws.OP_TEXT, json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": i + 1} for i in range(len(CHANNELS))]}).encode()))
        wait_until(lambda: len(srv.subscribed) == len(CHANNELS), 5.0, "subscribed")
        with connect(uri(srv), subprotocols=SUB, open_timeout=5) as reader:
            dec = hello(reader)["/policy/decision"]["id"]
            reader.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 0, "channelId": dec}]}))
            wait_until(lambda: srv.stats()["subscriptions"] == len(CHANNELS) + 1, 5.0, "both")
            handed = 0
            while srv.stats()["clients_dropped"] == 0:
                assert handed < 2000, "the sleeping client was never dropped"
                srv.decision(make_frame(handed, 100.0 + handed))  # ~10 kB of messages each to the sleeper
                handed += 1
                if handed % 16 == 0:  # let the server thread encode what was handed over
                    wait_until(lambda h=handed: srv.stats()["frames_sent"] + srv.stats()["frames_overtaken"] >= h,
                               5.0, "frames encoded")
            for k in range(5):  # decisions go on after the drop, and reach the reading client
                srv.decision(make_frame(handed + k, 5000.0 + k))
            seen = []
            while not seen or seen[-1] != handed + 4:
                seen.append(data_message(reader.recv(timeout=5))[2]["i"])
        st = srv.stats()
        assert st["clients_dropped"] == 1 and st["clients_total"] == 2
        sleeper.close()
    finally:
        srv.close()


def test_a_port_in_use_is_a_one_line_error(server):
    message = rf"live 127.0.0.1:{server.port}: cannot listen: the port is already in use"
    with pytest.raises(LiveServerError, match=message):
        daemon_live_server(f"127.0.0.1:{server.port}", 10.0, CONTRACT).start()


def test_run_with_a_port_in_use_exits_2_before_any_device(server, tmp_path):
    model = ROOT / "models" / "paper-room.onnx"
    proc = subprocess.run([sys.executable, "-m", "runtime.cli", "run", "--model", model, "--lidar", "/dev/null/x",
                           "--base", "kobuki:/dev/null/y", "--goal", "1,0", "--live", f"127.0.0.1:{server.port}"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert f"live 127.0.0.1:{server.port}: cannot listen: the port is already in use" in proc.stderr
    assert "Traceback" not in proc.stderr and "waiting for lidar" not in proc.stderr


def test_binding_beyond_loopback_is_a_warning(caplog):
    srv = daemon_live_server("0.0.0.0:0", 10.0, CONTRACT)
    with caplog.at_level("WARNING", logger="lidarpilot.live"):
        srv.start()
    srv.close()
    assert any("reachable from the network" in r.getMessage() for r in caplog.records)


# -- with the real daemon and the emulators --------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def connect_when_up(url: str, timeout_s: float = 30.0, proc: subprocess.Popen | None = None):
    """The first connection that succeeds (the process is still starting)."""
    found = []

    def attempt() -> bool:
        assert proc is None or proc.poll() is None, f"exited {proc.returncode} before serving"
        try:
            found.append(connect(url, subprotocols=SUB, open_timeout=2))
        except OSError:
            return False
        return True

    wait_until(attempt, timeout_s, f"a live view at {url}", poll_s=0.1)
    return found[0]


@pytest.mark.hil
@pytest.mark.timeout(120)
def test_a_real_daemon_serves_its_decisions(tmp_path):
    from tests.policy_models import make_goal_seeking_model
    from tests.runtime.live_loop import LiveLoop

    model = make_goal_seeking_model(tmp_path / "g.onnx")
    port = free_port()
    with LiveLoop(tmp_path / "loop") as loop:
        d = loop.start(model, args=["--live", f"127.0.0.1:{port}", "--max-decisions", "60"])
        with connect_when_up(f"ws://127.0.0.1:{port}", proc=d.proc) as client:
            ch = hello(client)
            subs = {1: "/policy/decision", 2: "/lidar/points", 3: "/robot/pose"}
            client.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": k, "channelId": ch[t]["id"]} for k, t in subs.items()]}))
            got: dict[str, list[dict]] = {t: [] for t in subs.values()}
            while len(got["/policy/decision"]) < 5:
                sid, ts, msg = data_message(client.recv(timeout=20))
                check_schema(msg, SCHEMA_OF[subs[sid]])
                got[subs[sid]].append(msg)
            is_ = [m["i"] for m in got["/policy/decision"]]
            assert is_ == sorted(is_) and len(set(is_)) == len(is_)
            assert all(m["n_bins"] == 181 and m["command"] is not None for m in got["/policy/decision"])
            assert all(len(points_to_samples(m)[0]) > 100 for m in got["/lidar/points"])
        assert d.wait(60) == 0, d.stderr
    live = [s for s in d.report()["sinks"] if s["kind"] == "LiveServer"]
    assert len(live) == 1 and live[0]["clients_total"] == 1 and live[0]["messages_sent"] >= 15, live
    assert live[0]["error"] is None and live[0]["clients_dropped"] == 0
    assert f"live view on ws://127.0.0.1:{port}" in d.stderr


@pytest.mark.hil
@pytest.mark.timeout(90)
def test_emulate_live_serves_the_world_and_the_true_pose(tmp_path):
    from harness.closed_loop import lidarpilot_cmd, read_first_line, terminate
    from sim.devices.live_truth import TRUTH_CHANNELS
    from sim.world.world import paper_world

    schema_of = {c.topic: c.schema for c in TRUTH_CHANNELS}
    port = free_port()
    emu = subprocess.Popen(lidarpilot_cmd() + ["emulate", "--world", "paper", "--pose=-1.4,0,0", "--no-base",
                                               "--live", f"127.0.0.1:{port}"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "lidar" in json.loads(read_first_line(emu, 30.0))
        with connect_when_up(f"ws://127.0.0.1:{port}", proc=emu) as client:
            ch = hello(client, name="lidarpilot emulate")
            assert {t: c["schemaName"] for t, c in ch.items()} == {
                "/sim/scene": "foxglove.SceneUpdate", "/sim/pose": "foxglove.PoseInFrame",
                "/tf": "foxglove.FrameTransform", "/tf_static": "foxglove.FrameTransform"}
            client.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 10, "channelId": ch["/sim/scene"]["id"]}, {"id": 11, "channelId": ch["/sim/pose"]["id"]},
                {"id": 12, "channelId": ch["/tf"]["id"]}, {"id": 13, "channelId": ch["/tf_static"]["id"]}]}))
            got: dict[int, list[dict]] = {10: [], 11: [], 12: [], 13: []}
            topic_of = {10: "/sim/scene", 11: "/sim/pose", 12: "/tf", 13: "/tf_static"}
            while not (got[10] and len(got[11]) >= 3 and got[12] and got[13]):
                sid, _ts, msg = data_message(client.recv(timeout=10))
                check_schema(msg, schema_of[topic_of[sid]])
                got[sid].append(msg)
        (entity,) = got[10][0]["entities"]
        world = paper_world()
        assert entity["frame_id"] == "world" and len(entity["cubes"]) == 4  # the room's walls
        assert sorted((c["pose"]["position"]["x"], c["pose"]["position"]["y"], c["size"]["x"] / 2)
                      for c in entity["cylinders"]) == sorted((c.x, c.y, c.radius) for c in world.cylinders)
        pose = got[11][-1]
        assert pose["frame_id"] == "world"
        assert abs(pose["pose"]["position"]["x"] + 1.4) < 1e-6 and abs(pose["pose"]["position"]["y"]) < 1e-6
        tf = got[12][-1]
        assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "sim_base_link")
        (odom,) = got[13]  # latched: once, to the subscriber that came after it
        assert (odom["parent_frame_id"], odom["child_frame_id"]) == ("world", "odom")
        assert odom["translation"] == {"x": -1.4, "y": 0.0, "z": 0.0}
    finally:
        terminate(emu)
    assert emu.returncode == 0, emu.stderr.read()


def test_emulate_live_port_in_use_exits_2(server):
    proc = subprocess.run([sys.executable, "-m", "sim.devices.cli", "--world", "paper", "--pose=0,0,0", "--no-base",
                           "--live", f"127.0.0.1:{server.port}"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "already in use" in proc.stderr and "Traceback" not in proc.stderr
    assert proc.stdout == ""  # no device was served


def test_the_shipped_layout_names_only_served_topics_and_fields():
    from sim.devices.live_truth import TRUTH_CHANNELS

    layout = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    served = {c.topic: c.schema for c in (*CHANNELS, *TRUTH_CHANNELS)}
    panels = layout["configById"]

    def panel_ids(node) -> list[str]:
        return [node] if isinstance(node, str) else panel_ids(node["first"]) + panel_ids(node["second"])

    assert sorted(panel_ids(layout["layout"])) == sorted(panels)
    (three_d,) = [v for k, v in panels.items() if k.startswith("3D!")]
    assert {"/lidar/points", "/policy/bins", "/sim/scene"} <= set(three_d["topics"]) <= set(served)
    (plot,) = [v for k, v in panels.items() if k.startswith("Plot!")]
    for path in plot["paths"]:
        topic, *fields = path["value"].split(".")
        assert topic in served and fields[0] in served[topic]["properties"], path["value"]
    (log,) = [v for k, v in panels.items() if k.startswith("RosOut!")]
    assert served[log["topicToRender"]]["title"] == "foxglove.Log"
    (raw,) = [v for k, v in panels.items() if k.startswith("RawMessages!")]
    assert raw["topicPath"] == "/policy/decision"


# -- bad input -------------------------------------------------------------------------------------
def raw_reply(port: int, data: bytes) -> bytes:
    """What the server answers `data` with, until it closes the connection."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(data)
        out = b""
        while chunk := s.recv(65536):
            out += chunk
    return out


@pytest.mark.parametrize("request_head, status", [
    (b"hello there\r\n\r\n", b"400"),
    (b"POST / HTTP/1.1\r\nHost: x\r\n\r\n", b"405"),
    (b"GET / HTTP/1.1\r\nHost: x\r\n\r\n", b"426"),  # a plain HTTP GET: no upgrade
    (b"GET / HTTP/1.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\n"
     b"Sec-WebSocket-Key: short\r\nSec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n", b"400"),
    (b"GET / HTTP/1.1\r\n" + b"X-Pad: " + b"a" * 9000 + b"\r\n", b"431"),
])
def test_garbage_requests_get_an_http_error_and_the_server_goes_on(server, request_head, status):
    reply = raw_reply(server.port, request_head)
    assert reply.startswith(b"HTTP/1.1 " + status), reply[:80]
    with connect(uri(server), subprotocols=SUB, open_timeout=5) as client:
        hello(client)


def test_a_silent_connection_and_a_ninth_client_are_dropped():
    srv = daemon_live_server("127.0.0.1:0", 10.0, CONTRACT, handshake_timeout_s=0.2, max_clients=2).start()
    try:
        assert raw_reply(srv.port, b"") == b""  # no handshake: closed after 0.2 s
        with connect(uri(srv), subprotocols=SUB, open_timeout=5) as a, \
                connect(uri(srv), subprotocols=SUB, open_timeout=5) as b:
            hello(a), hello(b)
            assert raw_reply(srv.port, b"").startswith(b"HTTP/1.1 503")
        assert srv.stats()["clients_refused"] == 1
    finally:
        srv.close()


@pytest.fixture
def fast_server():
    """No rate limit to speak of: every frame handed over is served."""
    srv = daemon_live_server("127.0.0.1:0", 1e6, CONTRACT).start()
    yield srv
    srv.close()


def test_a_frame_that_cannot_be_encoded_is_counted_and_the_view_goes_on(fast_server):
    server = fast_server
    with connect(uri(server), subprotocols=SUB, open_timeout=5) as client:
        dec = hello(client)["/policy/decision"]["id"]
        client.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": dec}]}))
        wait_until(lambda: server.subscribed, 5.0, "subscribed")
        server.decision(None)  # not a frame at all: counted in the loop's thread, never raised into it
        server.decision(dataclasses.replace(make_frame(7), revolution=None))  # the server thread cannot encode it
        wait_until(lambda: server.stats()["encode_errors"] == 1, 5.0, "the error counted")
        assert server.stats()["decision_errors"] == 1
        server.decision(make_frame(8, 300.0))
        assert data_message(client.recv(timeout=5))[2]["i"] == 8
    assert server.error is None and server.running


@given(st.binary(max_size=300))
@settings(max_examples=300)
def test_any_bytes_into_the_frame_reader_are_messages_or_a_protocol_error(data):
    reader = ws.FrameReader(max_message_bytes=200)
    try:
        for op, payload in reader.feed(data):
            assert op in (ws.OP_TEXT, ws.OP_BINARY, ws.OP_CLOSE, ws.OP_PING, ws.OP_PONG) and len(payload) <= 200
    except ws.ProtocolError as e:
        assert e.code in (1002, 1007, 1009)


def test_an_address_not_of_this_machine_is_a_one_line_error():
    message = r"^live 192\.0\.2\.1:8765: cannot listen: not an address of this machine$"
    with pytest.raises(LiveServerError, match=message):
        daemon_live_server("192.0.2.1:8765", 10.0, CONTRACT).start()  # TEST-NET-1: nobody's


@pytest.mark.parametrize("value, message", [
    ("abc", "key 'live' 'abc': expected [HOST:]PORT"), (8765, "key 'live' must be a string"),
    ("[::1]:70000", "key 'live' '[::1]:70000': expected [HOST:]PORT with PORT 0-65535"),
])
def test_config_live_is_checked_naming_the_key(value, message):
    from runtime.config import ConfigError, load_config

    with pytest.raises(ConfigError, match=re.escape(message)):
        load_config(None, {"live": value})
    assert load_config(None, {"live": "0.0.0.0:1"}).live == "0.0.0.0:1"


def test_events_wait_for_their_rate_and_none_is_lost():
    clock = FakeClock()
    srv = daemon_live_server("127.0.0.1:0", 10.0, CONTRACT, clock=clock).start()
    try:
        with connect(uri(srv), subprotocols=SUB, open_timeout=5) as client:
            ev = hello(client)["/events"]["id"]
            client.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 5, "channelId": ev}]}))
            wait_until(lambda: srv.subscribed, 5.0, "subscribed")
            for k in range(3):  # a goal, a stop and a warning at one instant
                srv.event(Event(clock.t, "log", "warning", "lidarpilot", f"event {k}"))
            names = [data_message(client.recv(timeout=5))[2]["message"]]
            with pytest.raises(TimeoutError):  # the fake clock stands still: the next one waits
                client.recv(timeout=0.3)
            for _ in range(2):
                clock.t += 0.1
                names.append(data_message(client.recv(timeout=5))[2]["message"])
            assert names == ["event 0", "event 1", "event 2"]
        assert srv.stats()["events_sent"] == 3 and srv.stats()["events_dropped"] == 0
    finally:
        srv.close()


def test_a_fragmented_subscribe_and_a_clean_close(server):
    with connect(uri(server), subprotocols=SUB, open_timeout=5) as client:
        dec = hello(client)["/policy/decision"]["id"]
        text = json.dumps({"op": "subscribe", "subscriptions": [{"id": 3, "channelId": dec}]})
        client.send(iter([text[:5], text[5:20], text[20:]]))  # the client sends one message as three frames
        wait_until(lambda: server.subscribed == {dec}, 5.0, "the fragmented subscription seen")
        server.decision(make_frame(11))
        assert data_message(client.recv(timeout=5))[:1] == (3,)
        client.close()
        assert client.protocol.close_rcvd is not None and client.protocol.close_rcvd.code == 1000
    wait_until(lambda: server.stats()["clients"] == 0, 5.0, "the client gone")


def _compose(parent: dict, child: dict) -> tuple[float, float, float]:
    """(x, y, yaw) of `child` (a pose in the frame `parent` places) in parent's parent frame; planar."""
    def planar(p):
        pos, q = p.get("position") or p["translation"], p.get("orientation") or p["rotation"]
        return pos["x"], pos["y"], 2 * np.arctan2(q["z"], q["w"])
    (px, py, pa), (cx, cy, ca) = planar(parent), planar(child)
    return px + np.cos(pa) * cx - np.sin(pa) * cy, py + np.sin(pa) * cx + np.cos(pa) * cy, pa + ca


@pytest.mark.hil
@pytest.mark.timeout(120)
def test_both_views_compose_the_daemon_odometry_into_the_world(tmp_path):
    """emulate --live and run --live together: world -> odom (the emulator's) composed with the daemon's
    odometry lands on the true pose while the robot drives (odometry error only: a few cm)."""
    from harness.closed_loop import lidarpilot_cmd, read_first_line, terminate
    from tests.policy_models import make_goal_seeking_model

    model = make_goal_seeking_model(tmp_path / "g.onnx")
    truth_port, live_port = free_port(), free_port()
    emu = subprocess.Popen(lidarpilot_cmd() + ["emulate", "--world", "paper", "--pose=-1.4,0,0.3",
                                               "--live", f"127.0.0.1:{truth_port}"],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    daemon = None
    try:
        paths = json.loads(read_first_line(emu, 30.0))
        daemon = subprocess.Popen(lidarpilot_cmd() + [
            "run", "--model", str(model), "--lidar", paths["lidar"], "--base", f"kobuki:{paths['base']}",
            "--goal=1.0,0.0", "--max-decisions", "80", "--live", f"127.0.0.1:{live_port}"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        with connect_when_up(f"ws://127.0.0.1:{truth_port}", proc=emu) as truth, \
                connect_when_up(f"ws://127.0.0.1:{live_port}", proc=daemon) as robot:
            tch, rch = hello(truth, name="lidarpilot emulate"), hello(robot)
            truth.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 1, "channelId": tch["/tf_static"]["id"]}, {"id": 2, "channelId": tch["/sim/pose"]["id"]}]}))
            robot.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 1, "channelId": rch["/robot/pose"]["id"]}]}))
            odom = data_message(truth.recv(timeout=10))[2]  # latched: first
            assert odom["child_frame_id"] == "odom"
            # pair each odometry pose with the truth nearest in time (both stamped with this machine's Unix time)
            truths, odoms = [], []
            while len(odoms) < 30:
                _sid, ts, msg = data_message(robot.recv(timeout=10))
                odoms.append((ts, msg["pose"]))
                with contextlib.suppress(TimeoutError):
                    while True:
                        truths.append(data_message(truth.recv(timeout=0))[1:])
        moved = np.hypot(odoms[-1][1]["position"]["x"], odoms[-1][1]["position"]["y"])
        assert moved > 0.2, "the robot did not drive"
        errors = []
        for ts, pose in odoms[5:]:
            t_ts, t_msg = min(truths, key=lambda tm: abs(tm[0] - ts))
            if abs(t_ts - ts) > 0.15e9:
                continue
            x, y, _ = _compose(odom, pose)
            tx, ty = t_msg["pose"]["position"]["x"], t_msg["pose"]["position"]["y"]
            errors.append(np.hypot(x - tx, y - ty))
        assert len(errors) >= 10 and max(errors) < 0.1, errors  # 0.3 m/s x 0.1 s of pairing apart, plus odometry
    finally:
        if daemon is not None and daemon.poll() is None:
            terminate(daemon)
        terminate(emu)
