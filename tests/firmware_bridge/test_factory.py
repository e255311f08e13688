"""open_base's table of bases: each entry loads lazily, to a BaseDriver of firmware_bridge's own."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_bridge import factory
from firmware_bridge.base import BaseDriver

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("protocol", sorted(factory.BASES))
def test_every_registered_base_loads_to_a_base_driver(protocol):
    assert factory.BASES[protocol].startswith("firmware_bridge.")
    cls = factory.driver_class(protocol)
    assert isinstance(cls, type) and issubclass(cls, BaseDriver)
    assert protocol in factory.PROTOCOLS


def test_kobuki_is_registered_and_opened_through_the_table(tmp_path):
    from firmware_bridge.kobuki.driver import KobukiDriver

    assert factory.driver_class("kobuki") is KobukiDriver
    d = factory.open_base(f" Kobuki :{tmp_path / 'absent'}", start=False)
    assert type(d) is KobukiDriver and d._thread is None  # not started


def test_a_module_outside_the_package_is_refused(monkeypatch):
    monkeypatch.setitem(factory.BASES, "stray", "json:JSONDecoder")
    with pytest.raises(ImportError, match="outside firmware_bridge"):
        factory.driver_class("stray")


@pytest.mark.timeout(60)
def test_importing_the_factory_loads_no_driver():
    probe = ("import json, sys; import firmware_bridge; "
             "print(json.dumps(sorted(m for m in sys.modules if m == 'serial' or m.endswith('.driver'))))")
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT, timeout=50)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout.strip().splitlines()[-1]) == []
