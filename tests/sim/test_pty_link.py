"""The emulators' serial line: a pty behind a stable symlink, hang-up and reopen, writes that lose bytes."""

import os
import time

import pytest
import serial

from sim.devices.pty_link import PtyLink

pytestmark = pytest.mark.timeout(30)


def test_link_follows_the_pty_through_a_hang_up_and_is_removed_on_close():
    link = PtyLink(None, temp_prefix="lidarpilot-test-", default_name="dev")
    own_dir = os.path.dirname(link.path)
    assert link.hung_up and os.path.basename(link.path) == "dev"
    link.open()
    first = link.pts_path
    assert not link.hung_up and os.path.realpath(link.path) == first
    link.hang_up()
    assert link.hung_up and not os.path.lexists(link.path)
    assert link.read() == b"" and link.write(b"abc") == 0 and link.lost_bytes == 3
    link.open()
    assert os.path.realpath(link.path) == link.pts_path
    link.close()
    assert link.hung_up and not os.path.lexists(link.path) and not os.path.exists(own_dir)


def test_read_and_write_never_block_and_count_what_is_lost(tmp_path):
    link = PtyLink(tmp_path / "dev", temp_prefix="unused-", default_name="unused")
    link.open()
    try:
        assert link.read() == b""  # nothing written: no wait
        with serial.Serial(link.path, timeout=1) as ser:
            ser.write(b"request")
            ser.flush()
            got = b""
            for _ in range(100):
                got += link.read()
                if got == b"request":
                    break
                time.sleep(0.005)
            assert got == b"request"
            assert link.write(b"reply") == 5 and ser.read(5) == b"reply"
        # nobody reads now: the pty fills up, the rest is lost and counted, nothing blocks
        block = bytes(4096)
        for _ in range(64):
            link.write(block)
        assert link.lost_bytes > 0
        assert link.bytes_sent + link.lost_bytes == 5 + 64 * len(block)
    finally:
        link.close()
    assert not os.path.lexists(tmp_path / "dev") and tmp_path.exists()  # a given path's dir is not ours
