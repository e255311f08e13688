"""SerialLink on its own: a toy line protocol ("ok" is a valid frame, "bad" a damaged one) over real ptys.

No timing assertions: every wait is a bounded poll (a guard against hangs), and the degraded-link window
is checked with given times.
"""

from __future__ import annotations

import os
import pty
import select
import threading
import time
import tty

import pytest

from firmware_bridge.link import LINK_DAMAGE_LIMIT, LINK_DAMAGE_WINDOW_S, SerialLink
from tests.waits import wait_until


class Pty:
    """The far end: a pty's master side; `path` is its slave (or a symlink to it)."""

    def __init__(self, link_path=None):
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self.pts = os.ttyname(self.slave)
        self.path = self.pts
        if link_path is not None:
            os.symlink(self.pts, link_path)
            self.path = str(link_path)
        self.link_path = link_path

    def send(self, data: bytes) -> None:
        os.write(self.master, data)

    def read(self, n: int, timeout_s: float = 5.0) -> bytes:
        out = b""
        end = time.monotonic() + timeout_s
        while len(out) < n and time.monotonic() < end:
            r, _, _ = select.select([self.master], [], [], 0.02)
            if r:
                out += os.read(self.master, 4096)
        return out

    def unplug(self) -> None:
        """The device vanishes: the pty hangs up and its path goes away."""
        if self.link_path is not None:
            os.unlink(self.link_path)
        os.close(self.master)
        os.close(self.slave)


class Lines:
    """A toy protocol on the link: one frame per line; b"bad" is damaged, anything else valid."""

    def __init__(self, device: str, **kw):
        self.events: list[str] = []
        self.lines: list[bytes] = []
        self.locked_in_callbacks: list[bool] = []
        self._buf = b""
        kw.setdefault("reconnect_s", 0.05)
        self.link = SerialLink(device, on_bytes=self.on_bytes, on_open=self.on_open, on_lost=self.on_lost,
                               on_contact_lost=self.on_contact_lost, name="toy", **kw)

    def on_bytes(self, port, data: bytes, now: float) -> int:
        self._buf += data
        *lines, self._buf = self._buf.split(b"\n")
        damaged = 0
        for line in lines:
            if line == b"bad":
                damaged += 1
                continue
            with self.link.lock:
                self.link.heard(now)
            self.lines.append(line)
            if line == b"ping":
                self.link.write(port, b"pong\n")
        return damaged

    def _event(self, name: str) -> None:
        self.locked_in_callbacks.append(self.link.lock.locked())
        self.events.append(name)

    def on_open(self, now: float) -> None:
        self._buf = b""
        self._event("open")

    def on_lost(self, now: float) -> None:
        self._event("lost")

    def on_contact_lost(self, now: float, t_loss: float) -> None:
        assert t_loss <= now
        self._event("contact_lost")

    def alive(self) -> bool:
        with self.link.lock:
            return self.link.alive(time.monotonic())


@pytest.fixture
def far():
    p = Pty()
    yield p
    p.unplug()


@pytest.fixture
def toy(far):
    t = Lines(far.path)
    t.link.start()
    yield t
    t.link.close()


def feed_until(far: Pty, pred) -> bool:
    """Keep sending valid frames until pred() (contact is a frame within 0.1 s, whatever the load)."""
    return wait_until(lambda: (far.send(b"ok\n"), pred())[1])


@pytest.mark.timeout(30)
def test_contact_needs_a_frame_is_lost_in_silence_and_comes_back(far, toy):
    link = toy.link
    assert wait_until(lambda: link.connected)
    assert link.connects == 1 and toy.events == ["open"]
    assert not toy.alive() and link.frames_since_open == 0  # open, but nothing heard yet
    assert feed_until(far, toy.alive)
    assert link.frames_since_open >= 1 and link.t_last_frame is not None
    # the far end goes silent: contact is lost once, and the protocol hears of it
    assert wait_until(lambda: link.contact_losses == 1)
    assert not toy.alive() and toy.events == ["open", "contact_lost"]
    # bytes return: contact is back, without another connect
    assert feed_until(far, toy.alive)
    assert link.connects == 1 and link.contact_losses == 1 and link.link_losses == 0
    assert wait_until(lambda: link.contact_losses == 2)
    assert all(toy.locked_in_callbacks)  # the callbacks ran with the link's lock held


@pytest.mark.timeout(30)
def test_write_is_timestamped_and_answers_go_out(far, toy):
    link = toy.link
    assert wait_until(lambda: link.port is not None)
    port = link.port
    t0 = time.monotonic()
    t = link.write(port, b"hello\n")
    assert t is not None and t >= t0
    assert far.read(6) == b"hello\n"
    far.send(b"ping\n")  # the protocol answers from the I/O thread
    assert far.read(5) == b"pong\n"
    assert wait_until(lambda: link.writes == 2)


@pytest.mark.timeout(30)
def test_damage_is_counted_and_two_in_the_window_degrade_the_link(far, toy):
    link = toy.link
    assert wait_until(lambda: link.connected)
    far.send(b"bad\nok\nbad\nbad\n")
    assert wait_until(lambda: link.damaged_frames == 3)
    assert toy.lines[-1:] == [b"ok"]
    # the window, at given times
    t = time.monotonic() + 100.0  # later than anything the thread noted
    with link.lock:
        assert not link.degraded(t)
    link.note_damage(t, 1)
    with link.lock:
        assert not link.degraded(t)  # one isolated glitch is not enough
    link.note_damage(t + 0.2, 1)
    with link.lock:
        assert LINK_DAMAGE_LIMIT == 2 and link.degraded(t + 0.2)
        assert link.degraded(t + LINK_DAMAGE_WINDOW_S)
        assert not link.degraded(t + 0.2 + LINK_DAMAGE_WINDOW_S + 0.01)  # the window is clean again
    link.note_damage(t + 5.0, 7)  # a burst counts in full, and degrades at once
    with link.lock:
        assert link.degraded(t + 5.0)
    assert link.damaged_frames == 3 + 1 + 1 + 7


@pytest.mark.timeout(30)
def test_absent_device_is_retried_and_a_replug_reconnects(tmp_path):
    path = tmp_path / "base"
    toy = Lines(str(path))
    link = toy.link
    link.start()
    first = second = None
    try:
        assert wait_until(lambda: link.last_error is not None)
        assert "cannot open" in link.last_error and not link.connected and link.connects == 0
        first = Pty(path)  # plugged in: the back-off retries find it
        assert wait_until(lambda: link.connected)
        assert link.connects == 1 and link.last_error is None
        assert feed_until(first, lambda: link.frames_since_open > 0)
        first.unplug()  # the device vanishes: the read fails, the port is closed
        first = None
        assert wait_until(lambda: link.link_losses == 1)
        assert wait_until(lambda: not link.connected)
        assert "lost" in toy.events and link.frames_since_open == 0
        assert wait_until(lambda: link.last_error is not None and "cannot open" in link.last_error)
        second = Pty(path)  # it reappears at the same path
        assert wait_until(lambda: link.connects == 2)
        assert feed_until(second, toy.alive)
        assert toy.events[:2] == ["open", "lost"] and toy.events.count("open") == 2
        assert link.link_losses == 1
    finally:
        link.close()
        for p in (first, second):
            if p is not None:
                p.unplug()


@pytest.mark.timeout(30)
def test_a_write_for_a_closed_connection_goes_nowhere(far, toy):
    link = toy.link
    assert wait_until(lambda: link.port is not None)
    stale = link.port
    link.close()
    assert link.port is None and link.write(stale, b"late\n") is None
    assert far.read(1, timeout_s=0.05) == b""


@pytest.mark.timeout(30)
def test_close_joins_the_thread_and_start_again_works(far):
    toy = Lines(far.path)
    link = toy.link
    link.start()
    link.start()  # idempotent
    thread = link.thread
    assert thread is not None and thread.name == f"toy:{far.path}"
    assert wait_until(lambda: link.connected)
    link.close()
    assert not thread.is_alive() and link.thread is None
    assert link.port is None and not link.connected
    assert thread not in threading.enumerate()
    link.close()  # twice is fine
    link.start()
    try:
        assert wait_until(lambda: link.connects == 2)
        assert feed_until(far, toy.alive)
    finally:
        link.close()
    assert link.thread is None


def test_arguments_are_checked_before_anything_opens(tmp_path):
    def make(device, **kw):
        return SerialLink(device, on_bytes=lambda port, data, now: 0, **kw)

    with pytest.raises(ValueError, match="non-empty"):
        make("  ")
    with pytest.raises(ValueError, match="toy device 'bogus://x'"):
        make("bogus://x", name="toy")
    with pytest.raises(ValueError, match="baudrate"):
        make("/dev/null", baudrate=0)
    for arg in ("contact_timeout_s", "reconnect_s", "read_timeout_s", "write_timeout_s"):
        with pytest.raises(ValueError, match=arg):
            make("/dev/null", **{arg: float("nan")})
    link = make(str(tmp_path / "absent"))
    assert link.thread is None and link.port is None and link.connects == 0  # nothing opened, no thread
