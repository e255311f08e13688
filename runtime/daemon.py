"""The control loop: one decision per complete lidar revolution, within a latency budget.

    revolution (reader thread) -> bins + goal features from odometry -> policy -> supervisor -> base command

Threads: the lidar reader and the base driver own their devices; this loop never blocks on either. It
sleeps on an event the reader sets when it publishes a revolution or changes state, with a timeout that
ends when the newest revolution would turn stale, so a stop goes out at once when data stops coming.

Latency of a decision = time the base driver reports its command bytes written - arrival time of the
sample that completed the revolution (both time.monotonic()). Every decision's latency and each stage's go
into fixed histograms (runtime/latency.py: the same few kB after a month as after a minute) for the report;
the supervisor counts overruns of the budget.

Exit codes: 0 normal (signal, --exit-on-goal, --max-decisions), 2 the lidar found refuses the model (a
lidar.mode the device does not list, or a difference from the model's lidar that its contract marks unsafe:
runtime/compat.py), 3 a device did not come up within startup_timeout_s, 1 an unexpected error. A report is
written on every exit (docs/runtime.md "Report").

The lidar: once the reader has identified the device (`reader.setup`: model, mode, sample rate, range), each
difference from the lidar the model was trained on is logged as a warning; an unsafe one ends the start-up
(exit 2, nothing driven). A later setup (a reconnect to another unit) is judged the same way: an unsafe
difference is then the `lidar_mismatch` stop, held while that device is the one connected. The blind floor
follows the setup's mode (runtime/stops.py `valid_returns_floor`).

The base: the body `[base]` drives (runtime/body.py `body_from_settings`) is compared with the body the model
was trained for (runtime/compat.py `base_differences`: kind, radius, wheel track); each difference is logged as
a warning at start-up and listed in the report's base section (`body_differences`), never refused by itself;
a `supervisor.robot_radius_m` smaller than the body's radius is widened to it (the stop corridor is never
narrower than the robot), and said.

Every exit stops the robot: zero velocity to the base first, then the lidar's scan and motor. A stop asked for
before start-up (a signal while the policy loaded) still opens both devices, only to stop them: the base
gets its zero (waited for at most DEVICE_STOP_TIMEOUT_S), the lidar STOP and motor off; nothing drives.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import resource
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from itertools import islice
from typing import Any

import numpy as np

from firmware_bridge.base import BaseDriver, BaseState
from runtime.atomic import write_json_atomic
from runtime.body import body_from_settings
from runtime.compat import base_differences, device_differences
from runtime.config import DaemonConfig, LidarSettings
from runtime.flight.recorder import McapRecorder
from runtime.flight.recorder import open_record as open_flight_record
from runtime.latency import LatencyHistogram
from runtime.lidar.reader import LidarReader
from runtime.lidar.window import FovWindow
from runtime.observation import build_observation
from runtime.policy import NonFiniteOutput, PolicyLike
from runtime.realtime import GcControl, config_realtime_process
from runtime.record import FlightRecorder
from runtime.stops import valid_returns_floor
from runtime.supervisor import Goals, LidarView, Supervisor, shield_ranking
from runtime.telemetry import DecisionFrame, Event, Sink, SinkLogHandler

__all__ = ["Daemon", "StartupError", "DeviceRefused", "process_age_s", "latency_summary", "EXIT_OK", "EXIT_STARTUP",
           "EXIT_ERROR", "EXIT_REFUSED"]

log = logging.getLogger("lidarpilot")

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_REFUSED = 2
EXIT_STARTUP = 3
STAGES = ("reader", "wake", "observation", "policy", "supervisor", "write")
"""Parts of a decision's latency: sample that completed the revolution read -> revolution validated and
published by the reader -> control loop awake -> observation built -> policy -> supervisor verdict ->
command written."""
GOAL_ODOMETRY_MARGIN = 0.75
"""Without a configured goal radius the daemon aims for this fraction of the model's trained radius: the
goal is judged by where the robot truly is, and the daemon only knows odometry (a few cm off after metres)."""
WARM_UP_DECISIONS = 5
DECISION_THREADS = ("reader", "loop")
"""Where the decision runs (Daemon `decision_thread`; docs/runtime.md "Latency"): "reader" decides in the lidar
reader's thread the moment it publishes a revolution (no thread to wake); "loop" is the old design, the
control loop woken by an event the reader sets."""
MAX_WAIT_S = 0.05
"""Longest sleep of the loop between events: how soon a base fault or a stop request is noticed."""
STOP_PROBE_TIMEOUT_S = 0.15
"""GET_INFO's deadline at each baud rate when the lidar is opened only to be stopped (four rates fit within
DEVICE_STOP_TIMEOUT_S)."""
DEVICE_STOP_TIMEOUT_S = 2.0
"""On exit, how long a device that is not open (yet) is waited for to take its stop: the base's zero, the
lidar's STOP and motor off when the reader did not send them. Then it is given up, with a warning."""


class StartupError(RuntimeError):
    """A device did not come up in time (exit 3)."""


class DeviceRefused(RuntimeError):
    """The lidar found cannot run this model: a lidar.mode it does not list, or an unsafe difference from the
    model's lidar (exit 2, as a bad configuration or model is)."""


def stop_lidar_motor(settings: LidarSettings, timeout_s: float = DEVICE_STOP_TIMEOUT_S) -> bool:
    """Open the lidar only to stop it (STOP, motor off, DTR kept on close: runtime/lidar/device.py
    `Device.shutdown`), on a thread given up after timeout_s. True if the motor was stopped; never raises.
    lidar.baudrate 0: at the first of the profiles' rates where it answers GET_INFO (short deadlines), or,
    none answering, at the first rate tried (lidar.model's, else 115200), as a device that is not asked."""
    from runtime.lidar.device import Device, NoAnswer, open_answering
    from runtime.lidar.setup import baud_candidates

    done: list[bool] = []

    def open_it() -> Device:
        if settings.baudrate:
            return Device.open(settings)
        rates = baud_candidates(settings)
        try:
            return open_answering(settings, rates, probe_timeout_s=STOP_PROBE_TIMEOUT_S)[0]
        except NoAnswer:
            return Device.open(settings, baudrate=rates[0])

    def stop() -> None:
        try:
            done.append(open_it().shutdown())
        except Exception as e:  # a missing or broken device: nothing more can be done from here
            log.warning("lidar %s: cannot stop the motor on exit: %s", settings.device, e)
            done.append(False)

    th = threading.Thread(target=stop, name="lidar-stop", daemon=True)
    th.start()
    th.join(timeout_s)
    if not done:
        log.warning("lidar %s: no answer to STOP / motor off within %g s: given up", settings.device, timeout_s)
    return bool(done and done[0])


def process_age_s() -> float:
    """Seconds since this process was created (from /proc; since import of this module elsewhere)."""
    try:
        with open("/proc/self/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
        start_ticks = int(fields[19])  # field 22 of stat(5); fields here start at field 3
        boot_s = time.clock_gettime(time.CLOCK_BOOTTIME)
        return max(0.0, boot_s - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError, AttributeError):
        return time.monotonic() - _IMPORT_T


_IMPORT_T = time.monotonic()


def latency_summary(latencies_ms: LatencyHistogram | Iterable[float]) -> dict[str, float | int | None]:
    """{n, p50, p90, p99, max, mean} in ms of a LatencyHistogram (or of raw values, counted into one)."""
    if not isinstance(latencies_ms, LatencyHistogram):
        h = LatencyHistogram()
        h.extend(latencies_ms)
        latencies_ms = h
    return latencies_ms.summary()


class Daemon:
    """One robot run. `run()` returns the exit code; `report()` the JSON-able summary.

    policy: anything with `.contract` and `.act(obs) -> (action, q)` (runtime.policy.Policy on the
    robot; the benchmark passes a torch-backed one). base_factory: `spec -> started BaseDriver`
    (firmware_bridge.factory.open_base). reader_factory: `(settings, on_change) -> started reader`.
    """

    def __init__(
        self,
        config: DaemonConfig,
        policy: PolicyLike,
        *,
        base_factory: Callable[[str], BaseDriver] | None = None,
        reader_factory: Callable[..., LidarReader] | None = None,
        clock: Callable[[], float] = time.monotonic,
        lidar_stopper: Callable[[LidarSettings, float], bool] = stop_lidar_motor,
        sinks: Iterable[Sink] = (),
        decision_thread: str = "reader",
    ):
        if decision_thread not in DECISION_THREADS:
            raise ValueError(f"decision_thread must be one of {DECISION_THREADS}, got {decision_thread!r}")
        body = body_from_settings(config.base)
        narrow_corridor_m = config.supervisor.robot_radius_m
        if narrow_corridor_m < body.radius_m - 1e-9:  # the corridor is never narrower than the body it guards
            config = dataclasses.replace(config, supervisor=dataclasses.replace(
                config.supervisor, robot_radius_m=body.radius_m))
        self.cfg = config
        self.policy = policy
        self.contract = policy.contract
        self._base_factory = base_factory
        self._reader_factory = reader_factory
        self._lidar_stopper = lidar_stopper
        self._stop_only = False
        """Stopped before start-up: the devices are opened only to stop them."""
        self._lidar_motor_stopped: bool | None = None
        """Whether the motor was stopped here on exit (None: left to the reader)."""
        self._clock = clock
        self.decision_thread = decision_thread
        """Where decisions run: "reader" (in the lidar reader's thread, as it publishes) or "loop" (this loop's
        thread, woken by the reader: the old design, kept for the side-by-side benchmark)."""
        self._decide_lock = threading.Lock()
        """The supervisor's, the base command's and the counters' one guard: held by a decision (either thread)
        and by a watch pass of the loop, so the two never interleave."""
        self._live = False
        """Decisions may be made (set once start-up is done, cleared before the exit's stop goes out)."""
        self._decide_error: BaseException | None = None
        """An unexpected error of a decision made in the reader's thread, raised again in the loop (exit 1)."""
        self._t_start = clock()
        self._age_at_start = process_age_s()
        self._wake = threading.Event()
        self._stop_request: str | None = None
        goal_radius = config.supervisor.goal_radius_m or GOAL_ODOMETRY_MARGIN * self.contract.goal_radius_m
        self.goals = Goals(config.goals, goal_radius) if config.goals else None
        self.supervisor = Supervisor(config.supervisor, mount_yaw_deg=config.lidar.mount_yaw_deg)
        self._blind_floor = valid_returns_floor(config.lidar)
        self._setup = None
        """The reader's setup last judged (runtime/lidar/setup.py LidarSetup), None before one."""
        self._mismatch = ""
        """Why the device connected is an unsafe difference from the model's lidar ("" while it is not)."""
        self.lidar_differences: list[str] = []
        """The differences of the device connected from the model's lidar, as logged."""
        self.body_differences = [d.message for d in base_differences(self.contract, body)]
        """How the body [base] drives differs from the one the model was trained for (said at start-up), and a
        stop corridor widened to that body."""
        if narrow_corridor_m < body.radius_m - 1e-9:
            self.body_differences.append(
                f"supervisor.robot_radius_m: {narrow_corridor_m:g} m is narrower than the {body.kind} body's "
                f"{body.radius_m:g} m: the stop corridor is widened to the body (an obstacle beside the path would "
                f"touch the body unseen)")
        self.reader: LidarReader | None = None
        self.base: BaseDriver | None = None
        self.recorder: McapRecorder | FlightRecorder | None = None
        """The flight record (also one of `sinks`): MCAP, or JSON lines for a .jsonl path (runtime/flight/)."""
        self.sinks: list[Sink] = list(sinks)
        """Where each decision's frame and each event go (runtime/telemetry.py): the record, the live view."""
        self._sink_log: SinkLogHandler | None = None
        self._sinks_broken: list[Sink] = []
        self._last_stop_reason: str | None = None
        self._faults_seen: dict[str, int] = {}
        self._record_failure_seen = False
        self.gc = GcControl(config.realtime.gc)
        self.decisions = 0
        self.commands_sent = 0
        self.unsent = 0
        self.latency = LatencyHistogram()
        """Decision latencies (ms): a fixed histogram, not a list (bounded memory in a long run)."""
        self._stages = {k: LatencyHistogram() for k in STAGES}
        self._fov: FovWindow | None = None
        """The field of view as device angles (runtime/lidar/window.py), for the data age (and, for a "fov"
        contract, the reader's decision window); set when the daemon goes live."""
        self.data_age_ms = LatencyHistogram()
        """Age of the oldest field-of-view sample at each command written (ms), and as revolutions."""
        self.data_age_revolutions = LatencyHistogram()
        self._policy_fault_logged = False
        """A policy fault is logged once per episode (until a finite output), counted every time."""
        self.faults: Counter[str] = Counter()
        self.exit_code: int | None = None
        self.exit_reason = ""
        self.first_command_t: float | None = None
        self.realtime_warnings: list[str] = []
        self._last_seq = -1
        self._base_alive_seen = False
        self._last_base_alive = False
        self._last_base_degraded = False
        self._last_pose: tuple[float, float, float] | None = None
        self._t_end: float | None = None
        self._cpu_at_first_command = 0.0

    # -- control -----------------------------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        """Ask the loop to stop the robot and exit (safe from a signal handler: it only sets a flag). Asked
        before `run()`, the run only stops the devices."""
        if self._stop_request is None:
            self._stop_request = reason

    def run(self) -> int:
        try:
            self._start_devices()
            self._loop()
            code = EXIT_OK
        except StartupError as e:
            log.error("%s", e)
            self.exit_reason = str(e)
            code = EXIT_STARTUP
        except DeviceRefused as e:
            log.error("%s", e)
            self.exit_reason = str(e)
            code = EXIT_REFUSED
        except Exception as e:
            log.exception("daemon failed: %s", e)
            self.exit_reason = f"error: {type(e).__name__}: {e}"
            code = EXIT_ERROR
        finally:
            self._shutdown()
        self.exit_code = code
        return code

    # -- start-up ----------------------------------------------------------------------------------
    def _warm_up(self) -> None:
        """Run the decision path a few times on a synthetic revolution before any device is opened.

        The first calls pay for lazy work (onnxruntime's first run allocates its arena, numpy's first calls
        fill caches, pages of the code are faulted in): tens of ms that would otherwise land on the first
        real decision's latency."""
        spec = self.contract.observation
        n = 360
        angle = np.linspace(0.0, 360.0, n, endpoint=False)
        dist = np.full(n, 1500.0)
        dist[::3] = 0.0
        quality = np.where(dist > 0, 15, 0)
        for _ in range(WARM_UP_DECISIONS):
            obs = build_observation(angle, dist, quality, (0.0, 0.0, 0.0), (1.0, 0.0), spec)
            with contextlib.suppress(NonFiniteOutput):  # judged on real data; this only exercises the path
                self.policy.act(obs)

    def _open_base(self) -> BaseDriver:
        base_factory = self._base_factory
        if base_factory is None:
            from firmware_bridge.factory import open_base as base_factory
        options = self.cfg.base.driver_options()  # the arduino kind's geometry and limits ([base])
        return base_factory(self.cfg.base.spec, **options) if options else base_factory(self.cfg.base.spec)

    def _start_devices(self) -> None:
        cfg = self.cfg
        if self._stop_request is None:
            self._warm_up()
        if self._stop_request is not None:  # before any device was opened: open them only to stop them
            self.exit_reason = f"{self._stop_request} before start-up"
            log.info("%s: stopping the base and the lidar, then exiting", self.exit_reason)
            self._stop_only = True
            self.base = self._open_base()
            return
        header = {
            "model": getattr(self.policy, "describe", lambda: {})(),
            "contract": self.contract.to_metadata(),
            "config": cfg.to_dict(),
        }
        if cfg.record:
            self.recorder = open_flight_record(cfg.record, header)
            self.sinks.insert(0, self.recorder)
            self._check_record()
        self._open_sinks(header)
        rt = cfg.realtime
        if rt.enabled or rt.cpus:
            # before the I/O threads start: on Linux a new thread inherits its creator's policy and affinity,
            # so the lidar reader and the base's I/O thread get them too, not only the control loop
            self.realtime_warnings = config_realtime_process(rt.priority if rt.enabled else None, rt.cpus)
        for message in self.body_differences:
            log.warning("base %s differs from the body the model was trained for: %s", cfg.base.device, message)
        self.base = self._open_base()
        reader_factory = self._reader_factory or (lambda s, on_change: LidarReader(s, on_change=on_change).start())
        self.reader = reader_factory(cfg.lidar, self._wake.set)
        deadline = self._clock() + cfg.startup_timeout_s
        log.info("waiting for lidar %s and base %s (up to %.0f s)", cfg.lidar.device, cfg.base.device,
                 cfg.startup_timeout_s)
        while True:
            self._judge_setup(startup=True)
            base_ok = self.base.state().alive
            lidar_ok = self.reader.latest is not None
            if base_ok and lidar_ok:
                break
            if self._stop_request is not None:
                self.exit_reason = f"{self._stop_request} during start-up"
                return
            if self._clock() > deadline:
                missing = []
                if not lidar_ok:
                    why = self.reader.last_error or "no revolution"
                    missing.append(f"lidar {cfg.lidar.device} ({self.reader.state}: {why})")
                if not base_ok:
                    err = self.base.state().detail.get("error") or "no feedback frame"
                    missing.append(f"base {cfg.base.device} ({err})")
                raise StartupError(f"not up within {cfg.startup_timeout_s:g} s: {'; '.join(missing)}")
            self._wake.wait(MAX_WAIT_S)
            self._wake.clear()
        self._judge_setup(startup=True)
        self._last_base_alive = self._base_alive_seen = True
        self.base.stop()
        self.gc.start()
        info = self.reader.info or {}
        setup = self._setup
        lidar = (f"{setup.model} firmware {setup.firmware[0]}.{setup.firmware[1]:02d}, {setup.mode.name} mode, "
                 f"{setup.sample_rate_hz:g} samples/s" if setup is not None
                 else f"model {info.get('model')} firmware {info.get('firmware')}")
        log.info("up: lidar %s, base firmware %s; %d goal(s), budget %.0f ms", lidar,
                 self.base.state().firmware, len(cfg.goals), cfg.supervisor.latency_budget_ms)
        self._go_live()

    def _go_live(self) -> None:
        """Start deciding: in the reader's thread (its publish hook) or, for a reader without one (a test's
        double) or decision_thread "loop", in the loop's."""
        profile = getattr(self._setup, "profile", None)
        self._fov = FovWindow.for_spec(self.contract.observation, self.cfg.lidar.mount_yaw_deg, profile=profile)
        if getattr(self.contract, "decision_window", "revolution") == "fov":
            self.reader.set_decision_window(self._fov)
            log.info("deciding on field-of-view windows: closed at device angle %.1f (oldest sample ~%.2f "
                     "revolution)", self._fov.close_at_deg, self._fov.age_fraction_of_oldest())
        if self.decision_thread == "reader":
            hook = getattr(self.reader, "set_on_publish", None)
            if hook is None:
                self.decision_thread = "loop"
            else:
                hook(self._on_publish)
        with self._decide_lock:
            self._live = True

    def _judge_setup(self, *, startup: bool) -> None:
        """A new setup from the reader (the device identified, or another after a reconnect): its blind floor,
        and its differences from the model's lidar, each logged; an unsafe one refuses the start-up
        (DeviceRefused) or, later, holds the lidar_mismatch stop until a setup without one. A reader that gave
        up on its configuration refuses the start-up too."""
        reader = self.reader
        fatal = getattr(reader, "fatal_error", "")
        if fatal and startup:
            raise DeviceRefused(fatal)
        if fatal and self._mismatch != fatal:  # a reconnect found a unit without lidar.mode: the reader gave up
            self.faults["lidar_mismatch"] += 1
            log.error("lidar %s: %s: stopped for good", self.cfg.lidar.device, fatal)
            self._mismatch = fatal
            return
        setup = getattr(reader, "setup", None)
        if setup is None or setup is self._setup:
            return
        self._setup = setup
        self._blind_floor = valid_returns_floor(self.cfg.lidar, setup)
        self._sinks_call("lidar_setup", _setup_dict(setup))
        diffs = device_differences(self.contract, setup, stop_distance_m=self.cfg.supervisor.stop_distance_m)
        self.lidar_differences = [d.message for d in diffs]
        for d in diffs:
            log.warning("lidar %s differs from the model's: %s%s", self.cfg.lidar.device, d.message,
                        " (unsafe)" if d.unsafe else "")
        unsafe = [d.message for d in diffs if d.unsafe]
        if unsafe and startup:
            raise DeviceRefused(f"lidar {self.cfg.lidar.device} cannot run this model: {'; '.join(unsafe)}")
        if unsafe:
            if not self._mismatch:
                self.faults["lidar_mismatch"] += 1
                log.error("lidar %s: the device connected now cannot run this model: stopping while it is "
                          "connected: %s", self.cfg.lidar.device, "; ".join(unsafe))
            self._mismatch = "; ".join(unsafe)
        elif self._mismatch:
            log.info("lidar %s: the device connected now can run this model again", self.cfg.lidar.device)
            self._mismatch = ""

    # -- the loop ----------------------------------------------------------------------------------
    def _loop(self) -> None:
        try:
            while self._stop_request is None:
                wait = self.step()
                if wait is not None:
                    self._wake.wait(wait)
                    self._wake.clear()
            if self._decide_error is not None:  # the reader's thread's decision failed: exit 1, as in this one
                raise self._decide_error
        finally:
            with self._decide_lock:  # no decision after this one: the exit's stop is the last command
                self._live = False
        self.exit_reason = self.exit_reason or self._stop_request

    def _on_publish(self, upd) -> None:
        """The reader's thread, a revolution just published: decide on it here and now (decision_thread
        "reader"); the loop is woken only for a stop request (max_decisions, exit_on_goal, an error) or while
        the daemon is not deciding (start-up, exit)."""
        wake = True
        with self._decide_lock:
            if self._live and self._stop_request is None and upd.seq != self._last_seq:
                try:
                    self._decide_new(upd)
                except Exception as e:  # a bug of the decision path: the loop raises it (exit 1), not the reader
                    self._decide_error = e
                    self.request_stop(f"error: {type(e).__name__}: {e}")
                wake = self._stop_request is not None
        if wake:
            self._wake.set()

    def step(self) -> float | None:
        """One pass of the loop: decide on a new revolution (one the reader's thread has not decided on), or
        else have the supervisor watch the devices (a stop it calls for is sent at once). Returns how long to
        sleep before the next pass, None after a decision (the next pass at once)."""
        with self._decide_lock:
            return self._step()

    def _decide_new(self, upd) -> None:
        """Lock held. Decide on a revolution not decided on yet; then the exit conditions and the idle GC."""
        self._last_seq = upd.seq
        self.base.hold_io(True)  # the base's feedback is decoded after the command is written
        try:
            self._decide(upd)
        finally:
            self.base.hold_io(False)
        if self.cfg.max_decisions and self.decisions >= self.cfg.max_decisions:
            self.request_stop(f"max_decisions: {self.cfg.max_decisions} decisions made")
        elif self.cfg.exit_on_goal and self.goals is not None and self.goals.done:
            self.request_stop("exit_on_goal: last goal reached")
        self.gc.idle()

    def _step(self) -> float | None:
        reader, base, sup = self.reader, self.base, self.supervisor
        upd = reader.latest
        now = self._clock()
        if upd is not None and upd.seq != self._last_seq:
            self._decide_new(upd)
            return None
        base_state = base.state()
        self._track_base(base_state)
        self._judge_setup(startup=False)
        view = LidarView.of(reader, self._blind_floor, bool(self._mismatch))
        stop = sup.watch(now, view, None if upd is None else upd.revolution,
                         None if upd is None else upd.generation, base_state)
        if stop is not None:
            base.stop()
            sup.note_stop(stop, now)
        if self.sinks:
            self._note_events(now)
        wait = MAX_WAIT_S
        stale_at = None if upd is None else sup.stale_at(upd.revolution, view)
        if stale_at is not None:
            wait = min(wait, max(stale_at - self._clock(), 0.0) + 1e-4)
        return wait

    def _decide(self, upd) -> None:
        t_wake = self._clock()
        rev = upd.revolution
        reader, base, sup = self.reader, self.base, self.supervisor
        spec = self.contract.observation
        pose = base.pose()
        self._last_pose = pose
        goals = self.goals
        if goals is not None:
            goals.update(pose)
            if goals.just_reached and self.sinks:
                self._event(Event(t_wake, "goal", "info", "goal_reached",
                                  f"goal {goals.reached} of {len(self.cfg.goals)} reached at odometry pose "
                                  f"({pose[0]:.3f}, {pose[1]:.3f}, {pose[2]:.3f})"))
        goal = goals.current if goals is not None else (0.0, 0.0)
        obs = build_observation(rev.angle_deg, rev.distance_mm, rev.quality, pose, goal, spec)
        t_obs = self._clock()
        alternatives: Iterable[tuple[float, float]] = ()
        try:
            action, q = self.policy.act(obs)
            proposed = self.contract.actions.command(action)
            if q is not None and len(q) > 1:  # the network's ranking, for the shield; ranked only if asked
                alternatives = self._ranked_alternatives(q, action)
        except NonFiniteOutput as e:
            if not self._policy_fault_logged:
                log.error("policy fault: %s (stopping; logged once until the output is finite again)", e)
                self._policy_fault_logged = True
            self.faults["policy_nonfinite"] += 1
            action, q, proposed = None, None, None
        else:
            if self._policy_fault_logged:
                log.info("policy output finite again")
                self._policy_fault_logged = False
        t_policy = self._clock()
        base_state = base.state()
        self._track_base(base_state)
        self._judge_setup(startup=False)
        view = LidarView.of(reader, self._blind_floor, bool(self._mismatch))
        verdict = sup.decide(t_policy, view, rev, upd.generation, base_state, proposed,
                             goal_reached=goals is not None and goals.at_goal,
                             alternatives=alternatives, base_decel_m_s2=base.max_decel_m_s2)
        t_verdict = self._clock()
        # a stop goes out as the base's own stop (zero at once); everything else as a velocity
        t_written = base.stop() if verdict.is_stop else base.send_velocity(verdict.v_m_s, verdict.omega_rad_s)
        base.hold_io(False)
        self.decisions += 1
        latency_ms = None
        stages_ms: dict[str, float] = {}
        if t_written is not None:
            latency_ms = (t_written - rev.t_complete_s) * 1000.0
            self.latency.add(latency_ms)
            stages_ms = {k: dt * 1000.0 for k, dt in zip(STAGES, (
                upd.t_published_s - rev.t_complete_s, t_wake - upd.t_published_s, t_obs - t_wake,
                t_policy - t_obs, t_verdict - t_policy, t_written - t_verdict))}
            for k, ms in stages_ms.items():
                self._stages[k].add(ms)
            self.commands_sent += 1
            if self.first_command_t is None:
                self.first_command_t = t_written
                self._cpu_at_first_command = _cpu_s()
            if sup.record_latency(latency_ms):
                self.faults["latency_overrun"] += 1
            self._note_data_age(rev, t_written)
        else:
            self.unsent += 1
        if self.sinks:
            frame = DecisionFrame(
                i=self.decisions - 1, t_s=rev.t_complete_s, seq=upd.seq, generation=upd.generation, revolution=rev,
                new_scan=getattr(rev, "new_scan", None), obs=obs, n_bins=spec.n_bins, pose=pose, goal_xy=goal,
                action=action, q=q, proposed=proposed, command=(verdict.v_m_s, verdict.omega_rad_s),
                stop=None if verdict.stop_reason is None else str(verdict.stop_reason), latency_ms=latency_ms,
                stages_ms=stages_ms, t_written_s=t_written)
            self._sinks_call("decision", frame)
            self._note_events(t_verdict)
            if self.recorder is not None and self.recorder.failed:
                self._check_record()

    # -- sinks -------------------------------------------------------------------------------------
    def _open_sinks(self, header: dict[str, Any]) -> None:
        for sink in self.sinks:
            if sink is not self.recorder:
                self._sink_guard(sink, "open", header)
        if self.sinks:
            self._sink_log = SinkLogHandler(self._event, clock=self._clock)
            logging.getLogger("lidarpilot").addHandler(self._sink_log)

    def _sink_guard(self, sink: Sink, method: str, *args: Any) -> None:
        """Call one sink; a sink that raises (it should not: it keeps its own failure in `error`) is skipped
        from then on, its exception kept as its error."""
        if sink in self._sinks_broken:
            return
        try:
            getattr(sink, method)(*args)
        except Exception as e:
            self._sinks_broken.append(sink)
            with contextlib.suppress(Exception):
                sink.error = f"{method}: {type(e).__name__}: {e}"
            self.faults["sink_failed"] += 1
            log.error("%s %s failed: %s: driving on without it", type(sink).__name__, getattr(sink, "path", ""),
                      sink.error)

    def _sinks_call(self, method: str, *args: Any) -> None:
        for sink in self.sinks:
            self._sink_guard(sink, method, *args)

    def _event(self, event: Event) -> None:
        """Hand an event to every sink (from any thread: the log handler runs in the thread that logs)."""
        self._sinks_call("event", event)

    def _note_events(self, now: float) -> None:
        """A change of the supervisor's stop reason, and each fault counted since the last call, as events."""
        reason = self.supervisor.stop_reason
        reason = None if reason is None else str(reason)
        if reason != self._last_stop_reason:
            if reason is None:
                self._event(Event(now, "stop_cleared", "info", self._last_stop_reason or "",
                                  f"stop {self._last_stop_reason} cleared: driving"))
            else:
                self._event(Event(now, "stop", "warning" if reason != "goal_reached" else "info", reason,
                                  f"stop: {reason}"))
            self._last_stop_reason = reason
        faults = self.faults if self.reader is None else self.faults + self.reader.faults
        if faults != self._faults_seen:
            for kind, n in faults.items():
                new = n - self._faults_seen.get(kind, 0)
                if new > 0:
                    self._event(Event(now, "fault", "warning", kind, f"fault {kind} (+{new}, {n} in all)"))
            self._faults_seen = dict(faults)

    def _check_record(self) -> None:
        """A flight record that failed (disk full): say so once, count it, and go on or stop the run."""
        rec = self.recorder
        if rec is None or not rec.failed or self._record_failure_seen:
            return
        self._record_failure_seen = True
        self.faults["record_write_failed"] += 1
        mode = self.cfg.on_record_error
        what = "stopping the run" if mode == "stop" else "driving on without it"
        log.error("flight record %s: %s; closed with %d decisions in it; %s (on_record_error = %r)",
                  rec.path, rec.error, rec.decisions_written, what, mode)
        if mode == "stop":
            self.request_stop(f"on_record_error: flight record {rec.path}: {rec.error}")

    def _ranked_alternatives(self, q: np.ndarray, action: int) -> Iterator[tuple[float, float]]:
        """The network's other actions as commands, best Q first (lazily: most decisions never ask)."""
        for a in islice(shield_ranking(q, action), 1, None):
            yield self.contract.actions.command(a)

    def _track_base(self, st: BaseState) -> None:
        if self._last_base_alive and not st.alive:
            self.faults["base_link_lost"] += 1
            log.warning("base %s: contact lost (%s)", self.cfg.base.device, st.detail.get("error") or "no frame")
        elif st.alive and not self._last_base_alive and self._base_alive_seen:
            log.info("base %s: contact back", self.cfg.base.device)
        self._last_base_alive = st.alive
        if st.link_degraded and not self._last_base_degraded:
            self.faults["base_link_degraded"] += 1
            log.warning("base %s: link degraded (damaged frames): stopping until it is clean",
                        self.cfg.base.device)
        elif self._last_base_degraded and not st.link_degraded:
            log.info("base %s: link clean again", self.cfg.base.device)
        self._last_base_degraded = st.link_degraded

    # -- shutdown ----------------------------------------------------------------------------------
    def _shutdown(self) -> None:
        """Stop the base, stop the lidar motor, close both, close the record. Never raises."""
        if self.base is not None:
            try:
                self._stop_base()
                self._last_pose = self.base.pose()
            except Exception as e:  # a broken link must not keep the lidar motor running
                log.warning("base stop on exit failed: %s", e)
        if self.reader is not None:
            try:
                self.reader.close()
            except Exception as e:
                log.warning("lidar close failed: %s", e)
        if self._stop_only or (self.reader is not None and not getattr(self.reader, "motor_stopped_on_exit", True)):
            # the reader never had the port open (a stop before start-up, or while it waited for the device)
            self._lidar_motor_stopped = self._lidar_stopper(self.cfg.lidar, DEVICE_STOP_TIMEOUT_S)
        if self.base is not None:
            try:
                self.base.close()
            except Exception as e:
                log.warning("base close failed: %s", e)
        if self._sink_log is not None:
            logging.getLogger("lidarpilot").removeHandler(self._sink_log)
            self._sink_log = None
        for sink in self.sinks:
            if sink not in self._sinks_broken:
                with contextlib.suppress(Exception):  # never raises; a failure is in its error
                    sink.close()
        if self.recorder is not None:
            self._check_record()
        self.gc.stop()
        self._t_end = self._clock()

    def _stop_base(self) -> None:
        """Zero velocity, written: a driver whose port is not open yet (just started) is given up to
        DEVICE_STOP_TIMEOUT_S to open it (wall clock: this runs once, at exit)."""
        deadline = time.monotonic() + DEVICE_STOP_TIMEOUT_S
        while self.base.stop() is None:
            if time.monotonic() >= deadline:
                log.warning("base %s: zero velocity not written within %g s (port not open): given up",
                            self.cfg.base.device, DEVICE_STOP_TIMEOUT_S)
                return
            time.sleep(0.02)

    # -- report ------------------------------------------------------------------------------------
    def report(self) -> dict[str, Any]:
        end = self._t_end if self._t_end is not None else self._clock()
        duration = end - self._t_start + self._age_at_start
        cpu_s = _cpu_s()
        loop: dict[str, Any] = {"wall_s": None, "cpu_s": None, "cpu_share": None, "decision_rate_hz": None}
        if self.first_command_t is not None and end > self.first_command_t:
            lw, lc = end - self.first_command_t, cpu_s - self._cpu_at_first_command
            loop = {"wall_s": round(lw, 3), "cpu_s": round(lc, 3), "cpu_share": round(lc / lw, 4),
                    "decision_rate_hz": round((self.decisions - 1) / lw, 3) if self.decisions > 1 else None}
        faults = Counter(self.faults)
        if self.reader is not None:
            faults.update(self.reader.faults)
        sup = self.supervisor
        startup_s = None
        if self.first_command_t is not None:
            startup_s = round(self.first_command_t - self._t_start + self._age_at_start, 4)
        base_info: dict[str, Any] = {"device": self.cfg.base.device, "body_differences": self.body_differences}
        if self.base is not None:
            try:
                st = self.base.state()
                base_info.update(alive=st.alive, firmware=st.firmware, battery_v=st.battery_v,
                                 connects=st.detail.get("connects"), link_losses=st.detail.get("link_losses"),
                                 contact_losses=st.detail.get("contact_losses"),
                                 damaged_frames=st.detail.get("damaged_frames"),
                                 gaps_bridged=st.detail.get("gaps_bridged"),
                                 odometry_rebaselines=st.detail.get("odometry_rebaselines"),
                                 rejected_odometry_steps=st.detail.get("rejected_odometry_steps"),
                                 kind=st.detail.get("kind", self.cfg.base.protocol))
                extras = {k: v for k, v in st.detail.items() if k == base_info["kind"] and isinstance(v, dict)}
                base_info.update(extras)  # a base's own figures under its kind (e.g. "arduino")
            except Exception as e:  # pragma: no cover - report must still be written
                base_info["error"] = str(e)
        return {
            "exit_code": self.exit_code,
            "exit_reason": self.exit_reason,
            "decisions": self.decisions,
            "commands_sent": self.commands_sent,
            "unsent_commands": self.unsent,
            "latency_ms": self.latency.summary(),
            "latency_breakdown_ms": {k: v.summary() for k, v in self._stages.items()},
            "budget_ms": self.cfg.supervisor.latency_budget_ms,
            "budget_overruns": sup.budget_overruns,
            "stops_by_reason": dict(sup.stops_by_reason),
            "faults_by_kind": dict(faults),
            "goals_reached": 0 if self.goals is None else self.goals.reached,
            "goals_total": len(self.cfg.goals),
            "goals": [list(g) for g in self.cfg.goals],
            "final_pose": None if self._last_pose is None else [round(float(v), 4) for v in self._last_pose],
            "startup_s": startup_s,
            "first_command_monotonic_s": self.first_command_t,
            "duration_s": round(duration, 3),
            "cpu_s": round(cpu_s, 3),
            "cpu_share": round(cpu_s / duration, 4) if duration > 0 else None,
            "loop": loop,
            "peak_rss_mb": round(peak_rss_mb(), 1),
            "clamped_commands": sup.clamps,
            "shield_overrides": sup.shield_overrides,
            "lidar": self._lidar_stats(),
            "base": base_info,
            "policy": getattr(self.policy, "describe", lambda: {})(),
            "realtime_warnings": self.realtime_warnings,
            "gc_collections": self.gc.collections,
            "record": self._record_stats(),
            "sinks": [{"kind": type(k).__name__, **_sink_stats(k)} for k in self.sinks if k is not self.recorder],
        }

    def _note_data_age(self, rev, t_written: float) -> None:
        """The age of the oldest sample in the field of view when the command went out."""
        fov = self._fov
        if fov is None or not len(rev):
            return
        age_ms = fov.data_age_ms(rev.t_s[fov.contains(rev.angle_deg)], t_written)
        if math.isfinite(age_ms):
            self.data_age_ms.add(age_ms)
            self.data_age_revolutions.add(age_ms / (1000.0 * self.reader.revolution_period_s))

    def _lidar_stats(self) -> dict[str, Any] | None:
        stats = None if self.reader is None else self.reader.stats()
        if stats is not None:
            stats = {**stats, "data_age_ms": self.data_age_ms.summary(),
                     "data_age_revolutions": self.data_age_revolutions.summary()}
        if stats is not None and self._setup is not None:
            stats = {**stats, "differences": self.lidar_differences, "mismatch": self._mismatch}
        if self._lidar_motor_stopped is not None:  # stopped here, not by the reader
            stats = stats or {"device": self.cfg.lidar.device}
            stats["motor_stopped_on_exit"] = self._lidar_motor_stopped
        return stats

    def _record_stats(self) -> dict[str, Any] | None:
        if self.recorder is not None:
            return self.recorder.stats()
        if self.cfg.record:  # configured, never opened (a stop before start-up)
            return {"path": self.cfg.record, "decisions_written": 0, "decisions_dropped": 0, "error": None}
        return None

    def write_report(self, path: str) -> None:
        """Write the report atomically (temp file + rename); raises OSError, leaving no temp file."""
        write_json_atomic(path, self.report(), indent=2, sort_keys=True, default=_json_default)


def _setup_dict(setup: Any) -> dict[str, Any]:
    """The reader's LidarSetup as plain values, for the sinks."""
    to_dict = getattr(setup, "to_dict", None)
    if callable(to_dict):
        return to_dict()
    mode = getattr(setup, "mode", None)
    reported = getattr(setup, "modes_reported", ()) or ()
    return {"model": getattr(setup, "model", None), "identified": getattr(setup, "identified", None),
            "firmware": list(getattr(setup, "firmware", ()) or ()), "hardware": getattr(setup, "hardware", None),
            "serial": getattr(setup, "serial", None), "mode": getattr(mode, "name", None),
            "mode_id": getattr(setup, "mode_id", None), "answer_type": getattr(setup, "answer_type", None),
            "sample_rate_hz": getattr(setup, "sample_rate_hz", None), "baudrate": getattr(setup, "baudrate", None),
            "max_range_m": getattr(setup, "max_range_m", None), "min_range_m": getattr(setup, "min_range_m", None),
            "modes_reported": [getattr(m, "name", str(m)) for m in reported],
            "fallback": getattr(setup, "fallback", None)}


def _sink_stats(sink: Sink) -> dict[str, Any]:
    try:
        return {"path": getattr(sink, "path", ""), "error": getattr(sink, "error", None), **sink.stats()}
    except Exception as e:  # pragma: no cover - the report must still be written
        return {"path": getattr(sink, "path", ""), "error": f"stats: {e}"}


def peak_rss_mb() -> float:
    """Peak resident set of this process image (VmHWM: reset at exec, unlike ru_maxrss, which keeps the
    peak of the forked parent image a subprocess started from)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _json_default(o: Any):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, tuple):
        return list(o)
    return str(o)
