"""`lidarpilot calibrate`: the fit recovers the lidar model's parameters from raw revolutions within the
tolerances docs/calibrate.md states, and the profile file round-trips through its loader."""

from __future__ import annotations

import dataclasses
import math

import pytest

from runtime.lidar.profiles import PROFILES
from sim.body.simulation import Simulation
from sim.lidar.calibrate import (
    LIDAR_KEYS,
    CalibrationError,
    calibrate_command,
    calibration_toml,
    encoder_grid,
    fit_revolutions,
)
from sim.lidar.calibrated import LidarProfileError, load_lidar_profile
from sim.lidar.model import LidarOptions
from sim.world.world import paper_world

REVOLUTIONS = 800

# docs/calibrate.md, "Tolerances": (absolute tolerance, relative tolerance) at 800 revolutions; a value passes
# within the larger of the two. Each is at least 3 standard errors of the fit at that count.
TOLERANCE = {
    "scan_rate_hz": (0.01, 0.0),
    "rate_jitter_rel": (0.0, 0.15),
    "dropout_rate": (0.02, 0.0),
    "dropout_run_samples": (0.0, 0.10),
    "zero_quality_share": (0.01, 0.0),
    "low_quality_share": (0.003, 0.0),
    "beam_offset_mm": (0.05, 0.0),
    "beam_angle_deg": (0.005, 0.0),
}

NONDEFAULT = dict(scan_rate_hz=6.5, rate_jitter_rel=0.005, dropout_rate=0.30, dropout_run_samples=8.0,
                  zero_quality_share=0.5, low_quality_share=0.05, beam_offset_mm=30.0, beam_angle_deg=9.0)
_A1 = PROFILES["A1M8"]
DEFAULT = dict(scan_rate_hz=8.0, rate_jitter_rel=LidarOptions.rate_jitter_rel,
               dropout_rate=LidarOptions.dropout_rate, dropout_run_samples=LidarOptions.dropout_run_samples,
               zero_quality_share=LidarOptions.zero_quality_share, low_quality_share=LidarOptions.low_quality_share,
               beam_offset_mm=_A1.beam_offset_m * 1000, beam_angle_deg=_A1.beam_angle_deg)


def _revolutions(truth: dict, n: int = REVOLUTIONS, seed: int = 3):
    """n revolutions of a device with `truth`'s parameters, the robot turning slowly in the paper room."""
    opts = LidarOptions(**{k: v for k, v in truth.items() if not k.startswith("beam_")})
    sim = Simulation(paper_world(), (-1.0, -0.8, 0.4), seed=seed, lidar_options=opts)
    sim.lidar.profile = dataclasses.replace(_A1, beam_offset_m=truth["beam_offset_mm"] / 1000,
                                            beam_angle_deg=truth["beam_angle_deg"])
    sim.set_command(0.0, 0.3)
    return [sim.next_revolution() for _ in range(n)]


def _assert_within(cal, truth: dict) -> None:
    bad = []
    for key in LIDAR_KEYS:
        fv, want = cal.values[key], truth[key]
        absolute, relative = TOLERANCE[key]
        tol = max(absolute, relative * abs(want))
        if not abs(fv.value - want) <= tol:
            bad.append(f"{key}: fitted {fv.value:.6g} +- {fv.se:.2g}, true {want:g}, tolerance {tol:g}")
        # the stated tolerance is justified by the fit's own standard error at this count
        if not (0.0 < fv.se <= tol / 3):
            bad.append(f"{key}: standard error {fv.se:.3g} not within a third of the tolerance {tol:g}")
    assert not bad, "\n".join(bad)


@pytest.fixture(scope="module")
def nondefault_revs():
    return _revolutions(NONDEFAULT)


def test_non_default_parameters_come_back_within_the_tolerances(nondefault_revs):
    cal = fit_revolutions(nondefault_revs, base="A1M8", mode="Standard")
    assert cal.revolutions == REVOLUTIONS and cal.rejected == 0 and cal.without_grid == 0
    _assert_within(cal, NONDEFAULT)
    assert cal.values["sample_rate_hz"].value == pytest.approx(2000.0, rel=1e-6)
    assert cal.values["samples_per_revolution"].value == pytest.approx(2000.0 / 6.5, rel=0.002)


def test_the_default_a1m8_parameters_are_recovered():
    _assert_within(fit_revolutions(_revolutions(DEFAULT, seed=5)), DEFAULT)


def test_a_revolution_cut_anywhere_has_the_same_grid(nondefault_revs):
    """A decision window need not start at the start flag: the grid of a revolution's second half is the
    grid of the whole one (the zeros' angles unwrapped through 360)."""
    rev = nondefault_revs[10]
    a0, step = encoder_grid(rev)
    half = len(rev) // 2
    cut = dataclasses.replace(rev, angle_deg=rev.angle_deg[half:], distance_mm=rev.distance_mm[half:],
                              quality=rev.quality[half:], t_s=rev.t_s[half:])
    b0, step2 = encoder_grid(cut)
    assert step2 == pytest.approx(step, rel=1e-4)
    assert (b0 - (a0 + half * step) + 180) % 360 - 180 == pytest.approx(0.0, abs=0.01)


def test_the_profile_file_round_trips_through_the_loader(nondefault_revs, tmp_path):
    cal = fit_revolutions(nondefault_revs, source="run.mcap")
    path = tmp_path / "my-lidar.toml"
    path.write_text(calibration_toml(cal), encoding="utf-8")
    profile, options = load_lidar_profile(path)
    v = {k: fv.value for k, fv in cal.values.items()}
    assert profile.name == "A1M8"
    assert profile.beam_offset_m * 1000 == pytest.approx(v["beam_offset_mm"], rel=1e-7)
    assert profile.beam_angle_deg == pytest.approx(v["beam_angle_deg"], rel=1e-7)
    assert profile.scan_rate_range_hz[0] <= options.scan_rate_hz <= profile.scan_rate_range_hz[1]
    for key in ("scan_rate_hz", "rate_jitter_rel", "dropout_rate", "dropout_run_samples", "zero_quality_share",
                "low_quality_share"):
        assert getattr(options, key) == pytest.approx(v[key], rel=1e-7), key
    text = path.read_text()
    assert f"revolutions = {REVOLUTIONS}" in text and "[fit.se]" in text and 'source = "run.mcap"' in text


def test_a_simulated_device_from_the_profile_behaves_like_it(nondefault_revs, tmp_path):
    """Calibrate, load, simulate the profile, calibrate again: the second fit agrees with the first."""
    first = fit_revolutions(nondefault_revs)
    path = tmp_path / "p.toml"
    path.write_text(calibration_toml(first), encoding="utf-8")
    profile, options = load_lidar_profile(path)
    sim = Simulation(paper_world(), (0.9, 0.3, 2.0), seed=11, lidar_options=options)
    sim.lidar.profile = profile
    second = fit_revolutions([sim.next_revolution() for _ in range(400)])
    for key in LIDAR_KEYS:
        a, b = first.values[key], second.values[key]
        assert abs(a.value - b.value) <= 5 * math.hypot(a.se, b.se) + 1e-9, (key, a, b)


def test_too_few_revolutions_is_a_clear_error(nondefault_revs):
    with pytest.raises(CalibrationError, match="at least 20 are needed"):
        fit_revolutions(nondefault_revs[:5])


@pytest.mark.parametrize(("text", "message"), [
    ("[lidar\nbase = 1", "not valid TOML"),
    ("[lidar]\nbase = \"A1M8\"\nscan_rate = 6.5\n", r"\[lidar\] scan_rate: unknown key"),
    ("[lidar]\nbase = \"A1M8\"\ndropout_rate = 1.5\n", r"\[lidar\] dropout_rate = 1.5: outside \[0, 0.99\]"),
    ("[lidar]\nbase = \"A1M8\"\nbeam_offset_mm = \"24\"\n", r"\[lidar\] beam_offset_mm: expected a number"),
    ("[lidar]\nbase = \"A9\"\n", r"\[lidar\] base: unknown profile 'A9'"),
    ("[lidar]\nscan_rate_hz = 7.0\n", r"\[lidar\] base: required"),
    ("[lidar]\nbase = \"A1M8\"\nmode = \"Turbo\"\n", r"\[lidar\] mode: 'Turbo' is not a scan mode of A1M8"),
    ("[fit]\nrevolutions = 3\n", r"\[lidar\]: missing"),
    ("[lidar]\nbase = \"A1M8\"\n[extra]\n", r"\[extra\]: unknown table"),
])
def test_a_bad_profile_file_is_one_line_naming_the_file_and_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(LidarProfileError, match=message) as e:
        load_lidar_profile(path)
    assert str(e.value).startswith(str(path)) and "\n" not in str(e.value)


def test_calibrate_of_a_file_that_is_not_a_record_exits_2_with_one_line(tmp_path, capsys):
    bad = tmp_path / "notes.mcap"
    bad.write_bytes(b"this is not an MCAP file at all\n" * 10)
    out = tmp_path / "p.toml"
    assert calibrate_command([str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("lidarpilot calibrate: ") and str(bad) in err and "\n" not in err
    assert not out.exists()


def test_emulate_with_a_bad_profile_exits_2_before_any_pty(tmp_path, capsys):
    from sim.devices.cli import emulate_command

    bad = tmp_path / "bad.toml"
    bad.write_text("[lidar]\nbase = \"A1M8\"\nrate_jitter_rel = -1\n", encoding="utf-8")
    assert emulate_command(["--world", "paper", "--pose", "0,0,0", "--lidar-profile", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "--lidar-profile" in err and "rate_jitter_rel" in err and "\n" not in err
    good = tmp_path / "c1.toml"
    good.write_text("[lidar]\nbase = \"C1M1\"\n", encoding="utf-8")
    assert emulate_command(["--world", "paper", "--pose", "0,0,0", "--lidar-model", "A1M8",
                            "--lidar-profile", str(good)]) == 2
    assert "is a C1M1" in capsys.readouterr().err


@pytest.mark.parametrize(("make", "message"), [
    (lambda p: p / "missing.toml", "lidar profile: file not found"),
    (lambda p: p, r"lidar profile: not a regular file \(a directory\)"),
])
def test_a_profile_path_that_is_no_file_is_one_line(tmp_path, make, message):
    with pytest.raises(LidarProfileError, match=message):
        load_lidar_profile(make(tmp_path))


def test_the_scan_mode_is_told_from_the_sample_rate_and_a_capsule_mode_fits_no_quality():
    sim = Simulation(paper_world(), (-1.0, -0.8, 0.4), seed=2, lidar_mode="Sensitivity")
    revs = [sim.next_revolution() for _ in range(60)]
    cal = fit_revolutions(revs, base="A1M8", mode=None)
    assert cal.mode == "Sensitivity"  # 8000 samples/s: Boost's rate too; the A1M8's typical mode wins
    assert any("inferred from the sample rate" in n for n in cal.notes)
    assert math.isnan(cal.values["zero_quality_share"].value) and math.isnan(cal.values["low_quality_share"].value)
    assert "# zero_quality_share: not determined" in calibration_toml(cal)
    assert cal.values["beam_offset_mm"].value == pytest.approx(24.0, abs=0.05)
    assert fit_revolutions(_revolutions(DEFAULT, n=40), mode=None).mode == "Standard"


def test_bench_lidar_with_a_bad_profile_exits_2(tmp_path, capsys):
    from harness.bench.lidar import main

    bad = tmp_path / "bad.toml"
    bad.write_text("[lidar]\nbase = \"A1M8\"\nbeam_angle_deg = 90\n", encoding="utf-8")
    with pytest.raises(SystemExit) as e:
        main(["--profile", str(bad)])
    assert e.value.code == 2 and "beam_angle_deg = 90: outside [-45, 45]" in capsys.readouterr().err


def test_a_fast_turn_is_undone_where_the_heading_is_known():
    """In a corridor (9% geometric zeros) turning at 1.5 rad/s the scene turns 13 deg between revolutions: with
    the headings (a record's odometry) the dropouts still come back within the tolerances (without: 0.342)."""
    from sim.lidar.calibrate import PosedRevolution
    from sim.world.world import Cylinder, World

    opts = LidarOptions(**{k: v for k, v in NONDEFAULT.items() if not k.startswith("beam_")})
    sim = Simulation(World(30.0, 3.0, cylinders=(Cylinder(1.0, 0.8, 0.2),)), (0.0, 0.0, 0.3), seed=2,
                     lidar_options=opts)
    sim.set_command(0.0, 1.5)
    revs = []
    for _ in range(REVOLUTIONS):
        r = sim.next_revolution()
        revs.append(PosedRevolution(r.angle_deg, r.distance_mm, r.quality, r.t_s, sim.pose[2]))
    cal = fit_revolutions(revs)
    assert cal.values["geometric_zero_share"].value > 0.05
    assert cal.values["dropout_rate"].value == pytest.approx(0.30, abs=TOLERANCE["dropout_rate"][0])
    assert cal.values["dropout_run_samples"].value == pytest.approx(8.0, rel=TOLERANCE["dropout_run_samples"][1])


def _record_of(revs, path, *, setup: dict | None, config_lidar: dict):
    """A flight record (runtime/flight/recorder.py McapRecorder, as the daemon writes it) of these revolutions."""
    import time

    import numpy as np

    from runtime.contract import PolicyContract
    from runtime.flight.recorder import McapRecorder
    from runtime.observation import build_observation
    from runtime.telemetry import DecisionFrame

    contract = PolicyContract()
    rec = McapRecorder(path, {"model": {"name": "test"}, "contract": contract.to_metadata(),
                              "config": {"lidar": config_lidar}})
    if setup is not None:
        rec.lidar_setup(setup)
    for i, r in enumerate(revs):
        pose = (0.0, 0.0, 0.01 * i)
        obs = build_observation(r.angle_deg, r.distance_mm, r.quality, pose, (2.0, 0.0), contract.observation)
        rec.decision(DecisionFrame(
            i=i, t_s=r.t_complete_s, seq=i, generation=1, revolution=r, new_scan=None, obs=obs,
            n_bins=contract.observation.n_bins, pose=pose, goal_xy=(2.0, 0.0), action=2,
            q=np.zeros(contract.actions.n, np.float32), proposed=(0.3, 0.0), command=(0.3, 0.0), stop=None,
            latency_ms=1.0, stages_ms={}, t_written_s=r.t_complete_s))
        time.sleep(0.002)  # the recorder's writer thread keeps up (its queue drops rather than wait)
    rec.close()
    assert rec.error is None and rec.stats()["decisions_dropped"] == 0


def test_calibrate_reads_the_device_from_the_record_and_fits_a_cut_one_to_its_end(nondefault_revs, tmp_path,
                                                                                  capsys):
    path = tmp_path / "run.mcap"
    _record_of(nondefault_revs[:150], path, setup={"model": "A1M8", "mode": "Standard"}, config_lidar={"model": ""})
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    out = tmp_path / "p.toml"
    assert calibrate_command([str(cut), "--out", str(out)]) == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    assert "calibrated A1M8 (Standard)" in printed and "the record is cut" in printed
    profile, options = load_lidar_profile(out)
    assert profile.beam_offset_m * 1000 == pytest.approx(30.0, abs=0.1)
    assert options.scan_rate_hz == pytest.approx(6.5, abs=0.02)
    n = int(next(line for line in out.read_text().splitlines() if line.startswith("revolutions =")).split("=")[1])
    assert 60 < n < 150


@pytest.mark.parametrize(("setup", "config", "contract", "want"), [
    ({"model": "A2M8", "mode": "Boost"}, {"model": "A1M8", "mode": "Standard"}, "A1M8", ("A2M8", "Boost")),
    ({}, {"model": "A1M8", "mode": "Express"}, "C1M1", ("A1M8", "Express")),
    ({}, {"model": "", "mode": ""}, "S2M1", ("S2M1", None)),
    ({}, {}, "", ("A1M8", None)),
])
def test_the_records_device_first_from_what_the_device_said(setup, config, contract, want):
    from sim.lidar.calibrate import record_device

    assert record_device({"config": {"lidar": config}}, setup, contract) == want


def test_a_profile_with_arrays_nested_too_deep_is_a_one_line_error(tmp_path):
    from sim.lidar.calibrated import LidarProfileError, load_lidar_profile

    deep = tmp_path / "deep.toml"
    deep.write_text("[lidar]\nx = " + "[" * 2000 + "]" * 2000 + "\n", encoding="utf-8")
    with pytest.raises(LidarProfileError, match=r"deep.toml: not valid TOML: RecursionError"):
        load_lidar_profile(deep)
