"""Training on a calibrated lidar profile (docs/calibrate.md): the env's simulated lidar is the profile's device."""

from __future__ import annotations

import json

import pytest

from training.cli import train_command
from training.env import LidarNavEnv
from training.presets import FastPreset, RobustPreset
from training.train import train

PROFILE = """[lidar]
base = "A1M8"
mode = "Standard"
scan_rate_hz = 6.5
rate_jitter_rel = 0.005
dropout_rate = 0.30
dropout_run_samples = 8.0
zero_quality_share = 0.5
low_quality_share = 0.05
beam_offset_mm = 30.0
beam_angle_deg = 9.0

[fit]
revolutions = 800
"""

TINY = dict(learning_starts=100, buffer_size=2_000, eval_interval_steps=250, eval_episodes=2,
            checkpoint_interval_steps=250, exploration_steps=300, num_envs=2, max_episode_steps=40,
            batch_size=32, train_frequency=1)


@pytest.fixture
def profile_path(tmp_path):
    path = tmp_path / "my-lidar.toml"
    path.write_text(PROFILE, encoding="utf-8")
    return path


def _assert_is_the_profile(env: LidarNavEnv, *, randomised: bool = False) -> None:
    o, p = env.sim.lidar.options, env.sim.lidar.profile
    assert (p.name, p.beam_offset_m, p.beam_angle_deg) == ("A1M8", 0.030, 9.0)
    assert (o.rate_jitter_rel, o.dropout_run_samples, o.zero_quality_share, o.low_quality_share) == \
        (0.005, 8.0, 0.5, 0.05)
    if not randomised:
        assert (o.scan_rate_hz, o.dropout_rate) == (6.5, 0.30)
        assert env.sim.lidar.base_scan_rate_hz == 6.5


@pytest.mark.timeout(120)
def test_a_few_hundred_training_steps_on_the_profile(tmp_path, profile_path):
    preset = FastPreset(**TINY, lidar_profile=str(profile_path))
    res = train(preset, "paper", 300, 0, tmp_path / "run", progress=False)
    assert res.steps == 300
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["preset"]["lidar_profile"] == str(profile_path)
    env = LidarNavEnv("paper", preset)
    env.reset(seed=1)
    _assert_is_the_profile(env)
    env.step(2)
    _assert_is_the_profile(env)


def test_randomisation_draws_its_ranges_and_keeps_the_rest_of_the_profile(profile_path):
    env = LidarNavEnv("paper", RobustPreset(lidar_profile=str(profile_path)))
    env.reset(seed=4)
    _assert_is_the_profile(env, randomised=True)
    o = env.sim.lidar.options
    lo, hi = RobustPreset.dr_dropout_rate
    assert lo <= o.dropout_rate <= hi and o.scan_rate_hz is None
    assert 5.5 <= env.sim.lidar.base_scan_rate_hz <= 8.5


def test_a_profile_of_another_model_than_the_presets_is_refused(tmp_path):
    path = tmp_path / "c1.toml"
    path.write_text('[lidar]\nbase = "C1M1"\n', encoding="utf-8")
    with pytest.raises(ValueError, match="base: C1M1, but the preset simulates a A1M8"):
        LidarNavEnv("paper", FastPreset(lidar_profile=str(path)))


def test_train_with_a_bad_profile_exits_2_with_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[lidar]\nbase = "A1M8"\ndropout_rate = 2\n', encoding="utf-8")
    assert train_command(["--out", str(tmp_path / "r"), "--lidar-profile", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("lidarpilot train: --lidar-profile") and "dropout_rate" in err and "\n" not in err
    assert not (tmp_path / "r").exists()
