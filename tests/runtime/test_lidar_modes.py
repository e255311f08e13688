"""The reader finds the device and runs its mode: runtime/lidar/setup.py's rules, the stream's breaks, and the
LidarReader on real ptys, against a scripted device (tests/runtime/lidar_scripted.py: the GET_LIDAR_CONF
nonsense and refusals) and against the emulator (sim/devices/rplidar_emulator.py: every profile at its baud
rate, its faults lidar-conf-garbage / lidar-no-modes / lidar-reject-mode).
"""

from __future__ import annotations

import contextlib
import dataclasses
import struct
import threading
import time

import numpy as np
import pytest

from runtime.config import LidarSettings
from runtime.lidar import protocol as p
from runtime.lidar.frames import BREAK_CHECKSUM, BREAK_NEW_SCAN, BREAK_SYNC, LegacyScanDecoder
from runtime.lidar.profiles import GENERIC, PROFILES, ScanMode
from runtime.lidar.reader import LidarReader
from runtime.lidar.setup import (
    ConfNonsense,
    ModeNotListed,
    answers_conf,
    assumed_setup,
    baud_candidates,
    choose_mode,
    identify,
    make_decoder,
    modes_without_conf,
    parse_mode_count,
    parse_scan_mode,
    parse_typical,
    stream_settings,
)
from runtime.lidar.stream import BAD_CHECKSUM, RESYNC, ScanStream
from sim.body.simulation import Simulation
from sim.devices.rplidar_protocol import encode_samples
from sim.world.world import load_world
from tests import waits
from tests.runtime.lidar_scripted import NO_ANSWER, Raw, ScriptedLidar
from tests.runtime.test_lidar_reader import reader_on_emulator

pytestmark = pytest.mark.timeout(60)

A1 = PROFILES["A1M8"]
POSE = (0.3, -0.2, 0.4)


def wait_until(cond, timeout_s=15.0, what="condition"):
    return waits.wait_until(cond, timeout_s, what, poll_s=0.01)


# -- what the device is, and which mode runs (runtime/lidar/setup.py) ----------------------------------------
def test_the_profile_comes_from_the_model_byte_and_the_device_wins_over_lidar_model():
    info = {"model": 0x2C, "firmware": (1, 32), "hardware": 6, "serialnumber": "00"}
    assert identify(info, LidarSettings()) == (PROFILES["A2M12"], True, "")
    profile, identified, warning = identify(info, LidarSettings(model="A1M8"))
    assert profile is PROFILES["A2M12"] and identified and "A1M8" in warning and "A2M12" in warning
    profile, identified, warning = identify({**info, "model": 0x5F}, LidarSettings())
    assert profile is GENERIC and not identified and "0x5F" in warning and "C2M15" in warning


def test_which_devices_answer_get_lidar_conf():
    assert answers_conf(0x18, (1, 29)) and answers_conf(0x18, (1, 24)) and not answers_conf(0x18, (1, 23))
    assert answers_conf(0x41, (1, 2)) and answers_conf(0x71, (1, 0))  # C and S series whatever the firmware


def _q8(x: float) -> bytes:
    return struct.pack("<I", round(x * 256))


GOOD = (_q8(125.0), _q8(12.0), bytes((p.TYPE_ULTRA_CAPSULED,)), b"Sensitivity\0")


@pytest.mark.parametrize("field,value,needle", [
    (0, _q8(0.0), "us per sample"),
    (0, _q8(5.0), "200000 Hz"),  # faster than any lidar
    (0, _q8(20000.0), "50 Hz"),
    (0, b"\x01\x02", "2-byte answer"),
    (1, _q8(0.0), "max distance 0"),
    (2, b"", "SCAN_MODE_ANS_TYPE"),
    (3, b"Sens\xe9tivity\0", "ASCII"),
    (3, b"\0", "ASCII"),
    (3, b"x" * 70, "ASCII"),
])
def test_a_scan_mode_answer_that_makes_no_sense_is_refused(field, value, needle):
    answers = list(GOOD)
    answers[field] = value
    with pytest.raises(ConfNonsense, match=needle):
        parse_scan_mode(3, *answers)
    assert parse_scan_mode(3, *GOOD) == ScanMode("Sensitivity", 8000.0, p.TYPE_ULTRA_CAPSULED, 12.0)


def test_a_mode_count_or_typical_mode_that_makes_no_sense_is_refused():
    assert parse_mode_count(struct.pack("<H", 5)) == 5
    for body in (struct.pack("<H", 0), struct.pack("<H", 17), b"\x05"):
        with pytest.raises(ConfNonsense):
            parse_mode_count(body)
    assert parse_typical(struct.pack("<H", 3), 5) == 3
    with pytest.raises(ConfNonsense, match="mode 5 of 5"):
        parse_typical(struct.pack("<H", 5), 5)


def test_the_mode_run_is_lidar_mode_or_the_typical_one_and_falls_back_when_it_cannot_be_decoded():
    modes = A1.scan_modes
    c = choose_mode(A1, "", modes, "Standard", conf=True)
    assert (c.mode.name, c.mode_id, c.working_mode, c.fallback) == ("Standard", 0, 0, "")
    with pytest.raises(ModeNotListed) as e:
        choose_mode(A1, "DenseBoost", modes, "Sensitivity", conf=True)
    assert "DenseBoost" in str(e.value) and all(m.name in str(e.value) for m in modes)
    hq = modes + (ScanMode("HQ", 4000.0, p.TYPE_HQ, 12.0),)
    c = choose_mode(A1, "HQ", hq, "Sensitivity", conf=True)
    assert c.mode.name == "Standard" and "0x83" in c.fallback and "HQ" in c.fallback
    legacy, typical = modes_without_conf(A1)  # a firmware before 1.24: Standard and the legacy Express
    assert [m.name for m in legacy] == ["Standard", "Express"] and typical == "Express"
    with pytest.raises(ModeNotListed, match="without GET_LIDAR_CONF"):
        choose_mode(A1, "Boost", legacy, typical, conf=False)


def test_baud_rates_tried_set_alone_or_remembered_then_configured_then_the_profiles():
    assert baud_candidates(LidarSettings(baudrate=57600)) == [57600]
    assert baud_candidates(LidarSettings()) == [115200, 256000, 460800, 1_000_000]
    assert baud_candidates(LidarSettings(model="S2M1")) == [1_000_000, 115200, 256000, 460800]
    assert baud_candidates(LidarSettings(model="C1M1"), remembered=256000) == [256000, 460800, 115200, 1_000_000]


def test_the_stream_is_judged_by_the_mode_run_unless_the_config_sets_the_figures():
    setup = dataclasses.replace(assumed_setup(LidarSettings()), mode=A1.mode("Sensitivity"))
    s = stream_settings(LidarSettings(), setup)
    assert (s.min_samples_per_revolution, s.max_samples_per_revolution) == A1.plausible_samples("Sensitivity")
    assert (s.min_samples_per_revolution, s.max_samples_per_revolution) == (600, 1800)
    assert s.sample_rate_hz == 8000.0 and s.model == "A1M8" and s.mode == "Sensitivity"
    s = stream_settings(LidarSettings(min_samples_per_revolution=700, sample_rate_hz=7900.0), setup)
    assert (s.min_samples_per_revolution, s.max_samples_per_revolution, s.sample_rate_hz) == (700, 1800, 7900.0)
    s = stream_settings(LidarSettings(min_samples_per_revolution=2000), setup)  # above the mode's most: unusable
    assert (s.min_samples_per_revolution, s.max_samples_per_revolution) == (600, 1800)


# -- breaks in a capsule stream: refused, counted, dropped (runtime/lidar/stream.py) ------------------------
class _Breaking:
    """The legacy decoder, with breaks marked where a test says (the capsule decoders' resync marks)."""

    descriptor_type = p.TYPE_SCAN

    def __init__(self, at: dict[int, str]):
        self.inner, self.at, self.pos = LegacyScanDecoder(), dict(at), 0

    def feed(self, data: bytes):
        dec = self.inner.feed(data)
        if dec is None:
            return None
        lo, self.pos = self.pos, self.pos + len(dec)
        breaks = tuple((i - lo, k) for i, k in sorted(self.at.items()) if lo <= i < self.pos)
        return dataclasses.replace(dec, breaks=breaks, bad_frames=sum(k == BREAK_CHECKSUM for _, k in breaks))

    def reset(self) -> None:
        self.inner.reset()


@pytest.fixture(scope="module")
def legacy_bytes():
    s = Simulation(load_world("paper"), POSE, seed=11).advance(1.2)
    return s, encode_samples(s.new_scan, s.quality, s.angle_deg, s.distance_mm)


@pytest.mark.parametrize("kind,fault", [(BREAK_CHECKSUM, BAD_CHECKSUM), (BREAK_SYNC, RESYNC), (BREAK_NEW_SCAN, None)])
def test_a_break_refuses_or_drops_the_revolution_in_progress_and_the_next_one_is_whole(legacy_bytes, kind, fault):
    s, data = legacy_bytes
    flags = np.flatnonzero(s.new_scan)
    at = int(flags[2]) + 40  # inside the third complete revolution
    broken = int(np.searchsorted(flags, at, side="right")) - 1
    clean = ScanStream(LidarSettings(device="x"))
    ok = [c for c in clean.feed(data, 1.0).completed if c.revolution is not None]
    st = ScanStream(LidarSettings(device="x"), _Breaking({at: kind}))
    done = []
    for i in range(0, len(data), 500):  # blocks of 100 samples
        done += st.feed(data[i:i + 500], float(i)).completed
    refused = [c for c in done if c.revolution is None]
    accepted = [c.revolution for c in done if c.revolution is not None]
    if fault is None:
        assert refused == [] and len(accepted) == len(ok) - 1  # dropped silently
    else:
        assert [c.kind for c in refused] == [fault] and "gap" in refused[0].why and not refused[0].held_off
        assert len(accepted) == len(ok) - 1
        assert st.bad_frames == (kind == BREAK_CHECKSUM)
    # the others are the clean stream's own, the broken one missing
    keys = [r.angle_deg.tobytes() for r in accepted]
    assert broken == 2 and keys == [c.revolution.angle_deg.tobytes() for i, c in enumerate(ok) if i != broken]


# -- the reader on a scripted device ------------------------------------------------------------------------
@contextlib.contextmanager
def reader_on(device: ScriptedLidar, **kw):
    changes = threading.Event()
    r = LidarReader(LidarSettings(device=device.path, command_timeout_s=kw.pop("command_timeout_s", 0.3), **kw),
                    on_change=changes.set)
    r.start()
    try:
        yield r
    finally:
        r.close()


def _echo(conf_type: int) -> bytes:
    return struct.pack("<I", conf_type)


NONSENSE = {
    "the type echoed is another": {(p.CONF_SCAN_MODE_COUNT, None): _echo(p.CONF_SCAN_MODE_TYPICAL) + b"\x04\x00"},
    "a short body": {(p.CONF_SCAN_MODE_COUNT, None): b"\x70\x00"},
    "no modes": {(p.CONF_SCAN_MODE_COUNT, None): _echo(p.CONF_SCAN_MODE_COUNT) + b"\x00\x00"},
    "17 modes": {(p.CONF_SCAN_MODE_COUNT, None): _echo(p.CONF_SCAN_MODE_COUNT) + b"\x11\x00"},
    "a name not ASCII": {(p.CONF_SCAN_MODE_NAME, 2): _echo(p.CONF_SCAN_MODE_NAME) + b"B\xf6\xf6st\0"},
    "a sample rate of 40 Hz": {(p.CONF_SCAN_MODE_US_PER_SAMPLE, 1): _echo(p.CONF_SCAN_MODE_US_PER_SAMPLE)
                               + _q8(25000.0)},
    "the typical mode beyond the list": {(p.CONF_SCAN_MODE_TYPICAL, None): _echo(p.CONF_SCAN_MODE_TYPICAL)
                                         + b"\x09\x00"},
    "no answer": {(p.CONF_SCAN_MODE_ANS_TYPE, 0): NO_ANSWER},
}


@pytest.mark.parametrize("conf", NONSENSE.values(), ids=NONSENSE.keys())
def test_a_mode_list_that_makes_no_sense_falls_back_to_legacy_scan_said_once(conf, caplog):
    with ScriptedLidar("A1M8", conf=conf) as dev, reader_on(dev) as r:
        assert r.wait_ready(10.0), r.last_error
        setup = r.setup
        assert setup.mode.name == "Standard" and setup.fallback.startswith("GET_LIDAR_CONF")
        assert setup.modes_reported == () and setup.identified and setup.profile is A1
        assert r.faults["lidar_mode_fallback"] == 1 and r.stats()["fallback"] == setup.fallback
        assert dev.count("SCAN") == 1 and dev.count("EXPRESS_SCAN") == 0
    assert sum("falling back to legacy SCAN" in m for m in caplog.messages) == 1


def test_a_lidar_mode_the_device_does_not_list_is_a_configuration_error_naming_its_modes():
    with ScriptedLidar("A1M8") as dev, reader_on(dev, mode="DenseBoost") as r:
        wait_until(lambda: r.fatal_error, what="the reader gives up")
        r._thread.join(5)
        assert not r._thread.is_alive() and r.latest is None
        for name in ("DenseBoost", "Standard", "Express", "Boost", "Sensitivity", "Stability"):
            assert name in r.fatal_error
        wait_until(lambda: dev.requests[-1] == "SET_MOTOR_PWM 0", what="the motor stopped")
        assert r.motor_stopped_on_exit
        assert dev.count("SCAN") == dev.count("EXPRESS_SCAN") == 0


def test_an_unknown_model_byte_runs_as_a_generic_legacy_device_with_one_warning(caplog):
    with ScriptedLidar("A1M8", model_id=0x5F) as dev, reader_on(dev) as r:
        assert r.wait_ready(10.0), r.last_error
        setup = r.setup
        assert setup.profile is GENERIC and not setup.identified and setup.model == "C2M15"
        assert setup.mode.name == "Standard" and setup.fallback == ""
        assert dev.count("GET_LIDAR_CONF") == 0  # a generic device is not asked for modes
        assert r.stats()["model"] == "C2M15" and r.stats()["identified"] is False
    assert sum("unknown model byte 0x5F" in m for m in caplog.messages) == 1


def test_the_modes_are_asked_once_per_connection_a_stream_restart_does_not_ask_again():
    with ScriptedLidar("A1M8") as dev, reader_on(dev, mode="Standard") as r:
        assert r.wait_ready(10.0), r.last_error
        asked = dev.count("GET_LIDAR_CONF")
        assert asked == 2 + 4 * len(A1.scan_modes)  # count, 4 per mode, typical: as Slamtec's SDK asks
        assert [m.name for m in r.setup.modes_reported] == [m.name for m in A1.scan_modes]
        gen = r.generation
        r._scan.drop()
        dev._scanning = False  # the device goes silent: the reader restarts the stream
        wait_until(lambda: r.generation > gen and r.state == "ok", what="restarted")
        assert dev.count("SCAN") >= 2 and dev.count("GET_LIDAR_CONF") == asked


# -- the reader on the emulator: every profile at its baud rate --------------------------------------------
@contextlib.contextmanager
def on_emulator(model: str = "A1M8", faults=(), *, speed: float = 1.0, **settings_kw):
    """(reader, emulated device, emulation loop): tests/runtime/test_lidar_reader.py's rig, in the device's
    typical mode unless settings_kw name one."""
    settings_kw.setdefault("mode", "")
    with reader_on_emulator(faults, speed=speed, model=model, **settings_kw) as run:
        yield run.reader, run.lidar, run.emu


@pytest.mark.parametrize("model", ["A2M12", "C1M1", "S2M1"])
def test_the_baud_rate_is_found_and_the_standard_mode_runs_at_the_profiles_rate(model):
    profile = PROFILES[model]
    with on_emulator(model, mode="Standard") as (r, lidar, _):
        assert r.wait_ready(15.0), r.last_error
        setup = r.setup
        assert setup.baudrate == profile.baudrate and setup.profile is profile and setup.mode.name == "Standard"
        assert lidar.misheard_bytes > 0  # the slower rates were tried first, and not understood
        assert r.stats()["baudrate"] == profile.baudrate and r.stats()["sample_rate_hz"] == profile.sample_rate_hz
        n = len(r.latest.revolution)
        lo, hi = profile.plausible_samples("Standard")
        assert lo <= n <= hi
    assert r.motor_stopped_on_exit


@pytest.mark.parametrize("model,last", [("A1M8", "SET_MOTOR_PWM 0"), ("A2M12", "SET_MOTOR_PWM 0"),
                                        ("S2M1", "HQ_MOTOR_SPEED_CTRL 0"), ("C1M1", "STOP")])
def test_the_motor_runs_and_stops_as_the_model_runs_it(model, last):
    profile = PROFILES[model]
    with on_emulator(model, mode="Standard", baudrate=profile.baudrate) as (r, lidar, _):
        assert r.wait_ready(15.0), r.last_error
        log = list(lidar.request_log)
        started = {"SET_MOTOR_PWM": f"SET_MOTOR_PWM {profile.desired_pwm}",
                   "HQ_MOTOR_SPEED_CTRL": f"HQ_MOTOR_SPEED_CTRL {profile.desired_rpm}"}
        motor = [e for e in log if e.split()[0] in started]
        if model == "C1M1":
            assert motor == []  # it runs its motor itself
        else:
            assert motor == [started[last.split()[0]]]
    time.sleep(0.05)
    assert r.motor_stopped_on_exit and list(lidar.request_log)[-1] == last


@pytest.mark.parametrize("fault,needle", [("lidar-conf-garbage", "GET_LIDAR_CONF"),
                                          ("lidar-no-modes", "SCAN_MODE_COUNT: 0 modes")])
def test_emulated_conf_faults_fall_back_to_legacy_scan(fault, needle):
    with on_emulator("A1M8", [fault]) as (r, lidar, _):
        assert r.wait_ready(15.0), r.last_error
        assert r.setup.mode.name == "Standard" and needle in r.setup.fallback
        assert r.faults["lidar_mode_fallback"] == 1 and r.state == "ok"


def test_a_reconnect_asks_for_the_modes_again():
    with on_emulator("A1M8", ["lidar-hangup@1.0+0.5"], mode="Standard") as (r, lidar, emu):
        wait_until(lambda: r.reconnects >= 1 and r.state == "ok" and emu.t_s > 1.6, what="reconnected")
        counts = [e for e in lidar.request_log if e.startswith("GET_LIDAR_CONF SCAN_MODE_COUNT")]
        assert len(counts) == 2 and r.setup.mode.name == "Standard"


# -- every mode: what is published is exactly what the device sent, and the safety behaviour holds -----------
def _sent_keys(reader: LidarReader, lidar) -> set[bytes]:
    """The revolutions in the bytes the emulator queued for each scan (before any fault touched them), through
    a fresh stream of the reader's setup, in one block each."""
    keys = set()
    for scan in lidar.scans:
        mode = reader.setup.profile.scan_mode(scan.mode)
        setup = dataclasses.replace(reader.setup, mode=mode)
        st = ScanStream(reader.settings, make_decoder(mode), setup=setup)
        keys |= {_key(c.revolution) for c in st.feed(bytes(scan.data), 0.0).completed if c.revolution is not None}
    return keys


def _key(rev) -> bytes:
    return rev.angle_deg.tobytes() + rev.distance_mm.tobytes() + rev.quality.astype(np.int64).tobytes()


@pytest.mark.parametrize("model,mode", [("A1M8", ""), ("A2M12", ""), ("C1M1", ""), ("C1M1", "DenseBoost"),
                                        ("S2M1", ""), ("A1M8", "Express")])
def test_a_mode_runs_and_publishes_exactly_the_revolutions_the_device_sent(model, mode):
    profile = PROFILES[model]
    want = profile.mode(mode)
    with reader_on_emulator(model=model, mode=mode) as run:
        wait_until(lambda: len(run.updates) >= 6, what="6 revolutions")
        r = run.reader
        assert r.state == "ok" and r.setup.mode == want and r.setup.fallback == ""
        assert r.setup.baudrate == profile.baudrate and r.rejected == 0 and r.stats()["format"] == want.format_name
    sent = _sent_keys(r, run.lidar)
    assert run.lidar.scans[0].answer_type == want.answer_type
    assert all(_key(u.revolution) in sent for u in run.updates), "a published revolution the device did not send"
    lo, hi = profile.plausible_samples(want)
    n = [len(u.revolution) for u in run.updates]
    assert all(lo <= k <= hi for k in n)
    assert np.mean(n) == pytest.approx(want.sample_rate_hz / np.mean(profile.scan_rate_range_hz), rel=0.1)
    assert r.revolution_period_s == pytest.approx(1 / np.mean(profile.scan_rate_range_hz), rel=0.15)
    assert r.motor_stopped_on_exit


@pytest.mark.parametrize("model", ["A1M8", "S2M1"])  # ultra capsuled, dense capsuled
def test_a_capsule_stream_with_flipped_bits_is_refused_and_counted_never_a_crash(model):
    with reader_on_emulator(["lidar-corrupt:0.0005@2.0+2.0"], model=model, mode="") as run:  # once it streams
        wait_until(lambda: run.emu.t_s > 4.2 and run.reader.state == "ok", what="fault window over")
        n = len(run.updates)
        wait_until(lambda: len(run.updates) >= n + 3, what="revolutions after the window")
        r = run.reader
        assert r.setup.answer_type in (p.TYPE_ULTRA_CAPSULED, p.TYPE_DENSE_CAPSULED)
        assert r.stats()["bad_checksums"] > 0 and r.faults["lidar_bad_checksum"] >= 1
        assert r.rejected >= r.faults["lidar_bad_checksum"] and "corrupt" in run.states
        assert r.faults["lidar_reader_crash"] == 0
    sent = _sent_keys(r, run.lidar)
    assert all(_key(u.revolution) in sent for u in run.updates[-3:])
    # a flip a checksum cannot miss (one bit of a capsule) never reaches a published revolution
    share = np.mean([_key(u.revolution) in sent for u in run.updates])
    assert share > 0.9


FAULTS_IN_MODE = {
    "silence": ("lidar-silence@1.0+0.8", "stale", "lidar_silence"),
    "hangup": ("lidar-hangup@1.0+0.6", "reconnecting", "lidar_disconnect"),
    "health error": ("lidar-health-error@1.0+0.2", "health_error", "lidar_health_error"),
    "garbage": ("lidar-garbage@1.0+0.6", None, None),
    "stale start": ("lidar-stale-start", None, "lidar_stale_stream"),
}


@pytest.mark.parametrize("fault,state,kind", FAULTS_IN_MODE.values(), ids=FAULTS_IN_MODE.keys())
def test_the_safety_behaviour_holds_in_the_typical_mode(fault, state, kind):
    with reader_on_emulator([fault], mode="") as run:  # the A1M8 in Sensitivity (ultra capsuled)
        wait_until(lambda: run.emu.t_s > 2.2 and run.reader.state == "ok", what="through the fault")
        n = len(run.updates)
        wait_until(lambda: len(run.updates) >= n + 3, what="revolutions again")
        r = run.reader
        assert r.setup.mode.name == "Sensitivity" and r.setup.fallback == ""
        if state is not None:
            assert state in run.states
        if kind is not None:
            assert r.faults[kind] >= 1
        else:
            assert r.restarts + r.reconnects + r.faults["lidar_bad_checksum"] + r.faults["lidar_resync"] >= 1
    sent = _sent_keys(r, run.lidar)
    assert all(_key(u.revolution) in sent for u in run.updates[-3:])
    assert r.motor_stopped_on_exit and list(run.lidar.request_log)[-1] == "SET_MOTOR_PWM 0"


def test_a_mode_the_device_refuses_falls_back_to_legacy_scan_said_once(caplog):
    with reader_on_emulator(["lidar-reject-mode"], mode="") as run:
        assert run.reader.wait_ready(15.0), run.reader.last_error
        r = run.reader
        assert r.setup.mode.name == "Standard" and "Sensitivity mode was refused" in r.setup.fallback
        assert r.faults["lidar_mode_fallback"] == 1 and r.state == "ok"
        log = list(run.lidar.request_log)
        # asked twice (one garbled descriptor is not a refusal), then legacy SCAN
        assert log.count("EXPRESS_SCAN 3") == 2 and log.index("SCAN") > log.index("EXPRESS_SCAN 3")
    assert sum("falling back to legacy SCAN" in m for m in caplog.messages) == 1


@pytest.mark.parametrize("reply", [NO_ANSWER, bytes.fromhex("a55a0500004081")], ids=["none", "legacy descriptor"])
def test_an_express_scan_answered_with_no_or_another_descriptor_falls_back(reply):
    with ScriptedLidar("A1M8", express={3: reply}) as dev, reader_on(dev) as r:
        assert r.wait_ready(10.0), r.last_error
        assert r.setup.mode.name == "Standard" and "refused" in r.setup.fallback
        assert dev.count("EXPRESS_SCAN 3") == 2 and dev.count("SCAN") == 1


def test_one_garbled_express_scan_answer_is_asked_again_not_a_fallback():
    # a flipped bit in the answer descriptor once: the second EXPRESS_SCAN starts the mode, no fallback
    # (the scripted device sends no frames after it: what is judged is the start)
    with ScriptedLidar("A1M8", express={3: [bytes.fromhex("a55a0500004081"), None]}) as dev, reader_on(dev) as r:
        waits.wait_until(lambda: dev.count("EXPRESS_SCAN 3") >= 2 and r.setup is not None, what="the second start")
        assert r.setup.mode.name == "Sensitivity" and not r.setup.fallback and r.faults["lidar_mode_fallback"] == 0
        assert dev.count("SCAN") == 0


def test_a_mode_list_garbled_on_the_line_is_asked_again_not_given_up_on():
    """Bad descriptor start bytes (a byte lost or flipped on the line) are no answer of the device's: the start
    is retried and the modes asked again; the typical mode runs."""
    replies = iter([Raw(bytes.fromhex("a55b2000000020"))])  # the first SCAN_MODE_NAME 3 reply: A5 5B ...

    def name3(conf_type, mode_id):
        return next(replies, None)  # then the profile's

    with ScriptedLidar("A1M8", conf={(p.CONF_SCAN_MODE_NAME, 3): name3}) as dev, reader_on(dev) as r:
        wait_until(lambda: r.setup is not None, what="a setup")
        assert r.setup.mode.name == "Sensitivity" and r.setup.fallback == ""
        assert dev.count("GET_LIDAR_CONF SCAN_MODE_COUNT") == 2 and r.faults["lidar_mode_fallback"] == 0


def test_an_emulated_device_with_an_unknown_model_byte_runs_in_legacy_scan_and_the_daemon_would_refuse_it():
    unknown = dataclasses.replace(A1, name="A1M8-clone", model_id=0x5F)
    with reader_on_emulator(model="A1M8", profile=unknown, mode="") as run:
        wait_until(lambda: len(run.updates) >= 3, what="3 revolutions")
        r = run.reader
        assert r.setup.profile is GENERIC and not r.setup.identified and r.setup.mode.name == "Standard"
        assert not any(e.startswith("GET_LIDAR_CONF") for e in run.lidar.request_log)
        lo, hi = GENERIC.plausible_samples()
        assert all(lo <= len(u.revolution) <= hi for u in run.updates) and r.rejected == 0
    from runtime.compat import device_differences
    from runtime.contract import PolicyContract

    assert any(d.unsafe and d.field == "lidar_model" for d in device_differences(PolicyContract(), r.setup))


def test_the_lidar_opened_only_to_be_stopped_is_found_at_its_rate_and_stopped_as_its_model_is():
    from runtime.daemon import stop_lidar_motor

    with reader_on_emulator(model="S2M1", mode="Standard") as run:
        assert run.reader.wait_ready(15.0)
        run.reader.close()
        n = len(run.lidar.request_log)
        assert stop_lidar_motor(LidarSettings(device=run.lidar.path), 2.0)
        time.sleep(0.05)
        after = list(run.lidar.request_log)[n:]
    assert "GET_INFO" in after and after[-1] == "HQ_MOTOR_SPEED_CTRL 0"  # at 1000000 baud, as an S2 is stopped


def test_a_set_lidar_model_that_the_device_contradicts_is_warned_about_once_and_the_device_wins(caplog):
    with reader_on_emulator(model="A2M12", mode="Standard") as run:  # model=: the emulated device
        r = LidarReader(LidarSettings(device=run.lidar.path, model="A1M8", mode="Standard"))
        run.reader.close()  # one client on the line
        r.start()
        try:
            assert r.wait_ready(15.0), r.last_error
            assert r.setup.profile is PROFILES["A2M12"] and r.setup.baudrate == 256000
        finally:
            r.close()
    said = [m for m in caplog.messages if "lidar.model is A1M8, but the device says it is A2M12" in m]
    assert len(said) == 1
