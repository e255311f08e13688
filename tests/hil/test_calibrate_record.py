"""`lidarpilot calibrate` on real flight records: the emulator serves a device (a calibrated profile with
non-default parameters, and the default A1M8), the real daemon drives on it in Standard mode and records
`--record run.mcap`, and the calibration of that record gives the device's parameters back within the
tolerances docs/calibrate.md states for a 30 s record (about 190 revolutions at 6.5 Hz, 240 at 8 Hz).

The two closed loops run side by side (~35 s in all).
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor

import pytest

from harness.closed_loop import run_closed_loop
from sim.body.simulation import Simulation
from sim.lidar.calibrate import LIDAR_KEYS, calibrate_command
from sim.lidar.calibrated import load_lidar_profile
from sim.lidar.model import LidarOptions
from sim.world.world import paper_world

from .hil_config import tail

START = (-1.4, -1.4, 0.785)
SECONDS = 30.0

# docs/calibrate.md, "Tolerances", a 30 s record: (absolute, relative), the larger applies. The sample rate comes
# from the daemon's arrival times (host clock, in bursts): the scan rate's standard error there was 0.002-0.005 Hz,
# so its tolerance is 0.02 Hz; the others are the unit test's (800 revolutions) scaled by sqrt(800/190) ~ 2.
TOLERANCE = {
    "scan_rate_hz": (0.02, 0.0),
    "rate_jitter_rel": (0.0, 0.3),
    "dropout_rate": (0.04, 0.0),
    "dropout_run_samples": (0.0, 0.2),
    "zero_quality_share": (0.02, 0.0),
    "low_quality_share": (0.006, 0.0),
    "beam_offset_mm": (0.1, 0.0),
    "beam_angle_deg": (0.01, 0.0),
}

NONDEFAULT = """[lidar]
base = "A1M8"
scan_rate_hz = 6.5
rate_jitter_rel = 0.005
dropout_rate = 0.30
dropout_run_samples = 8.0
zero_quality_share = 0.5
low_quality_share = 0.05
beam_offset_mm = 28.0
beam_angle_deg = 7.9
"""
# (28 mm, not more: the daemon's integrity check holds a legacy revolution to the A1M8's recorded geometry with
# lidar.angle_grid_tolerance_deg = 1.5 of slack, and a 30 mm beam leaves it at 0.2 m)
DEFAULT = '[lidar]\nbase = "A1M8"\n'


def _truth(profile_text: str, path) -> dict:
    path.write_text(profile_text, encoding="utf-8")
    profile, options = load_lidar_profile(path)
    opts = dataclasses.asdict(options)
    # the emulator draws the device's scan rate as this Simulation does (its seed 0), where the profile has none
    rate = options.scan_rate_hz or Simulation(paper_world(), START, seed=0,
                                              lidar_options=options).lidar.base_scan_rate_hz
    return {**opts, "scan_rate_hz": rate, "beam_offset_mm": profile.beam_offset_m * 1000,
            "beam_angle_deg": profile.beam_angle_deg}


def _run(model, work, name: str, profile_text: str):
    work.mkdir(parents=True, exist_ok=True)
    truth = _truth(profile_text, work / f"{name}.toml")
    record = work / f"{name}.mcap"
    res = run_closed_loop(model, [(1.4, 1.4)], start_pose=START, emulator_args=["--lidar-profile",
                          str(work / f"{name}.toml")], daemon_args=["--record", str(record), "--lidar-mode",
                          "Standard"], exit_on_goal=False, stop_after_s=SECONDS, timeout_s=SECONDS + 60,
                          workdir=work / name)
    return name, truth, record, res


@pytest.fixture(scope="module")
def records(model, tmp_path_factory):
    work = tmp_path_factory.mktemp("calibrate")
    with ThreadPoolExecutor(2) as pool:
        runs = list(pool.map(lambda a: _run(model, work, *a), [("nondefault", NONDEFAULT), ("default", DEFAULT)]))
    return work, runs


@pytest.mark.parametrize("name", ["nondefault", "default"])
def test_a_record_of_the_emulator_calibrates_back_to_its_device(records, name, capsys):
    work, runs = records
    _, truth, record, res = next(r for r in runs if r[0] == name)
    assert res.daemon_rc == 0, tail(res.daemon_stderr)
    assert res.report["record"]["format"] == "mcap" and res.report["record"]["decisions_written"] > 150
    assert res.report["lidar"]["rejected_revolutions"] == 0
    out = work / f"{name}-fit.toml"
    assert calibrate_command([str(record), "--out", str(out)]) == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    assert "calibrated A1M8 (Standard)" in printed
    profile, options = load_lidar_profile(out)
    fitted = {**dataclasses.asdict(options), "beam_offset_mm": profile.beam_offset_m * 1000,
              "beam_angle_deg": profile.beam_angle_deg}
    bad = []
    for key in LIDAR_KEYS:
        absolute, relative = TOLERANCE[key]
        tol = max(absolute, relative * abs(truth[key]))
        if not abs(fitted[key] - truth[key]) <= tol:
            bad.append(f"{key}: fitted {fitted[key]:.6g}, true {truth[key]:.6g}, tolerance {tol:g}")
    assert not bad, "\n".join(bad) + "\n" + printed
    assert truth["dropout_rate"] == (0.30 if name == "nondefault" else LidarOptions.dropout_rate)
