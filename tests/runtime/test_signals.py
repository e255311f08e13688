"""SIGTERM, SIGINT, SIGHUP and SIGQUIT to a real `lidarpilot run` at three moments: just after its handlers are
installed (the policy not loaded yet), while it waits for the devices, and while it drives. Every time: exit
0, the report written with the signal's name, the emulated base's last command zero (or no motion at all),
and the emulated lidar told STOP and motor off. Ground truth is the emulator's log (tests/runtime/live_loop.py).

One emulator serves every run (its start-up is most of a run's cost); each run's checks look at the log from
its own start on.
"""

from __future__ import annotations

import signal

import pytest

from tests.policy_models import make_goal_seeking_model
from tests.runtime.live_loop import LiveLoop, handlers_installed, tmp_files
from tests.waits import wait_until

pytestmark = [pytest.mark.timeout(120), pytest.mark.hil]

SIGNALS = [signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT]


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return make_goal_seeking_model(tmp_path_factory.mktemp("m") / "g.onnx")


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    with LiveLoop(tmp_path_factory.mktemp("loop")) as lp:
        yield lp


@pytest.fixture(scope="module")
def silent_loop(tmp_path_factory):
    """The lidar is silent (its port opens, nothing answers): a daemon waits in start-up."""
    with LiveLoop(tmp_path_factory.mktemp("silent"), faults=["lidar-silence"]) as lp:
        yield lp


@pytest.fixture(scope="module")
def quick_timeouts(tmp_path_factory):
    """Short lidar request timeouts, so that a reader waiting on a silent lidar is closed sooner."""
    cfg = tmp_path_factory.mktemp("cfg") / "quick.toml"
    cfg.write_text("[lidar]\ncommand_timeout_s = 0.25\n")
    return ["--config", str(cfg)]


def _stopped_cleanly(loop: LiveLoop, d, sig: signal.Signals, pwm0_before: int, lines_before: int, *,
                     when: tuple[str, ...], drove: bool) -> dict:
    rc = d.wait()
    assert rc == 0, f"{sig.name}: rc {rc}\n{d.stderr}"
    rep = d.report()
    assert rep["exit_code"] == 0 and rep["exit_reason"] in [f"stopped by {sig.name}{w}" for w in when], rep
    loop.wait_for_event("lidar: SET_MOTOR_PWM 0", pwm0_before + 1)  # the motor stopped after the signal
    pwm = loop.events("lidar: SET_MOTOR_PWM")
    assert pwm[-1] == "lidar: SET_MOTOR_PWM 0", pwm
    assert loop.events("lidar: STOP"), "the scan was stopped"
    assert rep["lidar"]["motor_stopped_on_exit"] is True
    truth = loop.truth()
    assert truth.v_cmd[-1] == 0.0 and truth.omega_cmd[-1] == 0.0, f"{sig.name}: the base's last command is zero"
    assert loop.moving_since(lines_before) == drove, f"{sig.name}: motion during this run: {not drove}"
    assert tmp_files(loop.work) == []
    return rep


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: s.name)
def test_a_signal_before_the_policy_is_loaded_stops_the_devices_and_writes_the_report(model, loop, sig):
    pwm0, lines = len(loop.events("lidar: SET_MOTOR_PWM 0")), loop.lines()
    first_cmds = len(loop.events("base: first command"))
    d = loop.start(model, name=f"early-{sig.name}")
    # as soon as the handlers are in (first thing in `run`; the policy loads ~0.1 s later)
    wait_until(lambda: handlers_installed(d.pid, (signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT))
               or d.proc.poll() is not None, 30, "stop-signal handlers installed", poll_s=0.0005)
    d.proc.send_signal(sig)
    # usually it lands while the config and the policy load; on a slow machine maybe during start-up
    rep = _stopped_cleanly(loop, d, sig, pwm0, lines, when=(" before start-up", " during start-up"), drove=False)
    assert rep["decisions"] == 0 and rep["commands_sent"] == 0
    if first_cmds == 0:  # the emulated base's first command ever: a zero
        assert loop.events("base: first command")[0] == "base: first command v=0.000 omega=0.000"


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: s.name)
def test_a_signal_while_waiting_for_the_devices_stops_them(model, silent_loop, quick_timeouts, sig):
    loop = silent_loop
    pwm0, lines = len(loop.events("lidar: SET_MOTOR_PWM 0")), loop.lines()
    asked = len(loop.events("lidar: GET_INFO"))
    d = loop.start(model, name=f"startup-{sig.name}", args=quick_timeouts)
    loop.wait_for_event("lidar: GET_INFO", asked + 1)  # the reader has the port open
    wait_until(lambda: d.logged("waiting for lidar"), 10, "daemon waiting for the devices")
    d.proc.send_signal(sig)
    _stopped_cleanly(loop, d, sig, pwm0, lines, when=(" during start-up",), drove=False)


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: s.name)
def test_a_signal_while_driving_stops_the_base_first_then_the_motor(model, loop, sig):
    pwm0, lines = len(loop.events("lidar: SET_MOTOR_PWM 0")), loop.lines()
    d = loop.start(model, name=f"driving-{sig.name}")
    wait_until(lambda: loop.moving_since(lines), 30, "the robot driving", poll_s=0.02)
    d.proc.send_signal(sig)
    rep = _stopped_cleanly(loop, d, sig, pwm0, lines, when=("",), drove=True)
    assert rep["decisions"] > 0
