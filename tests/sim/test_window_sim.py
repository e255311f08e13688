"""Decisions timed to the field of view in the simulator (Simulation.next_window) and the env that trains on
them: the window's samples cover the FOV and every sample comes once, the decision is at the closing sample,
the oldest FOV sample is about half a revolution old (against most of one at the start flag), and the same
seed gives the same observations."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.contract import ObservationSpec
from runtime.lidar.profiles import get_profile
from runtime.lidar.window import FovWindow
from sim.body.simulation import Simulation
from sim.world.world import load_world
from training.env import LidarNavEnv, contract_from_preset
from training.presets import get_preset

PAPER = load_world("paper")
A1 = get_profile("A1M8")
SPEC = ObservationSpec()


def _windows(window: FovWindow, n: int, *, seed: int = 3, scan_rate=None, command=(0.25, 0.6)):
    options = {"scan_rate_range_hz": scan_rate} if scan_rate else None
    sim = Simulation(PAPER, (0.0, 0.0, 0.0), seed=seed, lidar_options=options,
                     lidar_mount_yaw_deg=0.0)
    sim.set_command(*command)
    out = []
    for _ in range(n):
        w = sim.next_window(window)
        assert sim.t_s == w.t_complete_s  # the decision is at the closing sample: the pose is the decision's
        out.append(w)
    return sim, out


def _robot_deg(angle_deg: np.ndarray, mount_yaw_deg: float) -> np.ndarray:
    return np.mod(mount_yaw_deg - angle_deg + 180.0, 360.0) - 180.0


@pytest.mark.parametrize("mount_yaw_deg", [0.0, 180.0, -50.0])
def test_each_window_holds_the_whole_fov_once_and_every_sample_comes_once(mount_yaw_deg):
    window = FovWindow.for_spec(SPEC, mount_yaw_deg, profile=A1)
    sim, wins = _windows(window, 12)
    assert sim.window_overshoots == 0
    t = np.concatenate([w.t_s for w in wins])
    period = sim.lidar.sample_period_s
    np.testing.assert_allclose(np.diff(t), period, rtol=1e-6)  # contiguous: nothing lost, nothing twice
    for w, nxt in zip(wins, wins[1:]):
        assert nxt.t_s[0] == w.t_complete_s  # the closing sample begins the next window
        inside = window.contains(w.angle_deg)
        theta = _robot_deg(w.angle_deg[inside], mount_yaw_deg)
        assert theta.min() < -80.0 and theta.max() > 80.0  # both edges, within the lag and a dropout run
        # one sweep of the FOV: the window opens on the rear (the 180 deg outside the FOV) and ends in it
        assert np.flatnonzero(inside)[0] > 0.4 * len(w) and inside[-len(w) // 10:].sum() > 0
        # never early: the next window's first samples (the encoder just past the close) bin nowhere in the FOV
        assert not window.contains(nxt.angle_deg[:20]).any()


def test_the_oldest_fov_sample_is_about_half_a_revolution_old_not_most_of_one():
    window = FovWindow.for_spec(SPEC, profile=A1)
    sim, wins = _windows(window, 25)
    rev_s = 1.0 / sim.lidar.base_scan_rate_hz
    fov_age = [window.data_age_ms(w.t_s[window.contains(w.angle_deg)], w.t_complete_s) / 1000 / rev_s
               for w in wins[1:]]
    assert np.percentile(fov_age, 99) <= 0.55
    # the nominal figure, less up to the lag for a far return at the first edge (measured later)
    assert window.age_fraction_of_oldest() - 0.03 < np.median(fov_age) <= window.age_fraction_of_oldest() + 0.005
    # today's rule (the start flag): the right-front samples (device 0..90) are 0.75 to 1 revolution old
    sim = Simulation(PAPER, (0.0, 0.0, 0.0), seed=3)
    sim.set_command(0.25, 0.6)
    revs = [sim.next_revolution() for _ in range(25)][1:]
    right_front = [(r.t_complete_s - r.t_s[(r.angle_deg > 85) & (r.angle_deg < 90)].mean()) / rev_s for r in revs]
    oldest = [window.data_age_ms(r.t_s[window.contains(r.angle_deg)], r.t_complete_s) / 1000 / rev_s for r in revs]
    assert np.mean(right_front) > 0.74 and np.median(oldest) > 0.97


def test_a_drifting_scan_rate_keeps_the_rule():
    window = FovWindow.for_spec(SPEC, profile=A1)
    sim, wins = _windows(window, 15, scan_rate=(5.5, 8.5), seed=11)
    assert sim.window_overshoots == 0
    for w in wins[1:]:
        assert 200 < len(w) < 400
        theta = _robot_deg(w.angle_deg[window.contains(w.angle_deg)], 0.0)
        assert theta.min() < -80.0 and theta.max() > 80.0


def test_a_full_fov_is_the_revolution():
    full = FovWindow.for_spec(ObservationSpec(fov_deg=360.0), profile=A1)
    a = Simulation(PAPER, (0.0, 0.0, 0.0), seed=5)
    b = Simulation(PAPER, (0.0, 0.0, 0.0), seed=5)
    for _ in range(3):
        x, y = a.next_window(full), b.next_revolution()
        np.testing.assert_array_equal(x.angle_deg, y.angle_deg)
        assert x.t_complete_s == y.t_complete_s


def test_one_simulation_measures_one_kind_of_window():
    sim = Simulation(PAPER, (0.0, 0.0, 0.0), seed=5)
    sim.next_revolution()
    with pytest.raises(RuntimeError, match="already measuring revolutions"):
        sim.next_window(FovWindow.for_spec(SPEC, profile=A1))
    sim = Simulation(PAPER, (0.0, 0.0, 0.0), seed=5)
    sim.next_window(FovWindow.for_spec(SPEC, profile=A1))
    with pytest.raises(RuntimeError, match="measures"):
        sim.next_window(FovWindow.for_spec(SPEC, 180.0, profile=A1))


# -- the env -----------------------------------------------------------------------------------------------
def _run(preset, seed, actions=(2, 2, 1, 3, 2, 0, 4, 2)):
    env = LidarNavEnv("paper", preset)
    obs, _ = env.reset(seed=seed)
    out, times = [obs], [env.sim.t_s]
    for a in actions:
        obs, *_ = env.step(a)
        out.append(obs)
        times.append(env.sim.t_s)
    return env, np.array(out), np.array(times)


def test_the_env_decides_when_the_contract_says_and_records_it():
    fov = get_preset("paper", decision_window="fov")
    assert contract_from_preset(fov).decision_window == "fov"
    assert contract_from_preset(get_preset("paper")).decision_window == "revolution"
    env, obs_a, times = _run(fov, 5)
    _, obs_b, _ = _run(fov, 5)
    np.testing.assert_array_equal(obs_a, obs_b)  # same seed, same episode
    assert not np.array_equal(obs_a, _run(fov, 6)[1])
    _, obs_rev, _ = _run(get_preset("paper"), 5)
    assert not np.array_equal(obs_a[1:], obs_rev[1:])  # another decision time: other samples, other poses
    window = env.decision_window()
    assert window is not None and window.close_deg == 90.0
    rev = env.last_revolution
    assert env.sim.t_s == rev.t_complete_s and env.sim.window_overshoots == 0
    assert 1 / 8.6 < float(np.median(np.diff(times))) < 1 / 7.5  # one decision a revolution


def test_action_latency_stays_inside_the_window_being_measured():
    preset = get_preset("paper", decision_window="fov", dr_action_latency_ms=(40.0, 40.0))
    env = LidarNavEnv("paper", preset)
    env.reset(seed=1)
    assert env._latency_s == pytest.approx(0.040)
    starts = []
    for a in (2, 1, 2, 3):
        env.step(a)
        starts.append(env.last_revolution.t_s[0])
        rev = env.last_revolution
        np.testing.assert_allclose(np.diff(rev.t_s), env.sim.lidar.sample_period_s, rtol=1e-6)
        assert 1 / 8.6 < rev.t_complete_s - rev.t_s[0] + env.sim.lidar.sample_period_s < 1 / 7.5


def test_evaluate_overrides_the_models_decision_window(tmp_path, capsys):
    from training.cli import evaluate_command

    runs = {}
    for dw in ("revolution", "fov"):
        out = tmp_path / f"{dw}.json"
        assert evaluate_command(["--model", "models/paper-room.onnx", "--episodes", "1", "--seed", "3",
                                 "--decision-window", dw, "--json", str(out), "--png", str(tmp_path / "x.png")]) == 0
        assert f"decided per {dw}" in capsys.readouterr().out
        runs[dw] = json.loads(out.read_text())
        assert runs[dw]["decision_window"] == dw
    # the data age of the decisions (the oldest field-of-view sample, as a fraction of a revolution)
    assert runs["fov"]["data_age_rev_p99"] <= 0.55 and runs["revolution"]["data_age_rev_p50"] > 0.97
    assert 55.0 < runs["fov"]["data_age_ms_p50"] < 75.0
    # the same network and seed, other decision times: another path
    assert runs["fov"]["per_episode"][0]["path_length_m"] != runs["revolution"]["per_episode"][0]["path_length_m"]
    with pytest.raises(SystemExit) as e:
        evaluate_command(["--model", "models/paper-room.onnx", "--decision-window", "flag"])
    assert e.value.code == 2 and "--decision-window: invalid choice: 'flag'" in capsys.readouterr().err


def test_export_copies_a_model_with_another_decision_window(tmp_path, capsys):
    import onnx

    from runtime.policy import Policy
    from training.cli import export_command

    out = tmp_path / "fov.onnx"
    assert export_command(["--model", "models/paper-room.onnx", "--decision-window", "fov", "--out", str(out)]) == 0
    assert "max abs error 0" in capsys.readouterr().out  # the same network
    assert Policy.load(out).contract.decision_window == "fov"
    md = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    old = {p.key: p.value for p in onnx.load("models/paper-room.onnx").metadata_props}
    assert md["lidarpilot.training"] == old["lidarpilot.training"]  # the run's record kept
    assert md["lidarpilot.evaluation"] == old["lidarpilot.evaluation"]
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00garbage" * 10)
    assert export_command(["--model", str(bad), "--decision-window", "fov", "--out", str(tmp_path / "o.onnx")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"lidarpilot export: {bad}: ") and err.count("\n") == 1
    with pytest.raises(SystemExit) as e:
        export_command(["--model", "models/paper-room.onnx", "--out", str(tmp_path / "o.onnx")])
    assert e.value.code == 2 and "--decision-window goes with --model" in capsys.readouterr().err


@pytest.mark.timeout(120)
def test_training_on_fov_windows_records_them(tmp_path):
    from runtime.contract import PolicyContract
    from training.train import train

    preset = get_preset("robust", decision_window="fov", learning_starts=100, buffer_size=2_000,
                        eval_interval_steps=200, eval_episodes=2, checkpoint_interval_steps=200,
                        exploration_steps=200, num_envs=2, max_episode_steps=40, batch_size=32, train_frequency=1,
                        vector_mode="sync")
    assert preset.dr_action_latency_ms[1] > 0  # the latency path runs under the window too
    res = train(preset, "paper", 200, 0, tmp_path / "run", progress=False)
    assert res.steps == 200
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["preset"]["decision_window"] == "fov"
    assert PolicyContract.from_metadata(config["contract"]).decision_window == "fov"


def test_a_bad_decision_window_in_a_preset_is_named():
    with pytest.raises(ValueError, match=r"^preset.decision_window must be one of revolution, fov, got 'flag'$"):
        get_preset("paper", decision_window="flag")
