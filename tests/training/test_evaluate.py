"""Evaluation: metrics, seeded fairness across policies, the CLI through the runtime loader, baselines, plots."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from runtime.config import SupervisorSettings
from runtime.lidar.revolution import Revolution
from runtime.observation import build_observation
from training.baselines import DWAPolicy, VFHPolicy, decode_observation, make_baseline
from training.cli import evaluate_command
from training.dqn import QNetwork
from training.env import EVAL_ARENA_SEED_BASE, contract_from_preset
from training.evaluate import EpisodeResult, evaluate_policy, shielded_action, summarise
from training.export import export_network
from training.plots import moving_average, plot_training
from training.presets import get_preset

CONTRACT = contract_from_preset(get_preset("paper"))


def _r(outcome, steps=10, path=2.0, straight=1.0):
    return EpisodeResult(seed=0, outcome=outcome, steps=steps, path_length_m=path,
                         start_goal_distance_m=straight, world="paper", start=(0, 0, 0), goal=(1, 0))


def test_summarise_rates_and_success_only_means():
    m = summarise([_r("success", 10, 1.5, 1.0), _r("success", 30, 3.0, 1.0), _r("collision", 5, 9, 1),
                   _r("timeout", 200, 9, 1)])
    assert m == {"episodes": 4, "success_rate": 0.5, "collision_rate": 0.25, "timeout_rate": 0.25,
                 "mean_steps_to_goal": 20.0, "mean_path_ratio": 2.25}
    none = summarise([_r("collision")])
    assert none["mean_steps_to_goal"] is None and none["mean_path_ratio"] is None
    with pytest.raises(ValueError):
        summarise([])


def test_same_seeds_give_every_policy_the_same_episodes():
    preset = get_preset("paper")
    a = evaluate_policy(DWAPolicy(CONTRACT), "random", preset, 3, 40)
    b = evaluate_policy(VFHPolicy(CONTRACT), "random", preset, 3, 40)
    assert [(r.world, r.start, r.goal) for r in a] == [(r.world, r.start, r.goal) for r in b]
    assert [r.world for r in a] == [f"random:{EVAL_ARENA_SEED_BASE + 40 + i}" for i in range(3)]
    assert all(r.outcome in ("success", "collision", "timeout") for r in a)
    assert all(r.outcome != "success" or r.path_length_m >= r.start_goal_distance_m - 0.25 for r in a)


def test_dwa_steers_around_an_obstacle_ahead_and_towards_a_clear_goal():
    dwa = DWAPolicy(CONTRACT)
    spec = CONTRACT.observation
    ang = np.arange(0, 360, 1.0)
    # a wall 0.35 m ahead spanning -30..+30 degrees, open elsewhere; goal 2 m straight ahead
    dist = np.where((ang < 30) | (ang > 330), 350.0, 0.0)
    obs = build_observation(ang, dist, None, (0, 0, 0), (2.0, 0.0), spec)
    action, _ = dwa.act(obs)
    assert CONTRACT.actions.omega_rad_s[action] != 0.0
    # nothing near, goal 90 degrees to the left: turn left (positive omega)
    obs = build_observation(ang, np.zeros_like(ang), None, (0, 0, 0), (0.0, 2.0), spec)
    assert CONTRACT.actions.omega_rad_s[dwa.act(obs)[0]] > 0
    angles, ranges, gd, gh = decode_observation(obs, CONTRACT)
    assert gd == pytest.approx(2.0, abs=1e-5) and gh == pytest.approx(np.pi / 2, abs=1e-5)
    assert ranges.max() == pytest.approx(spec.max_range_m) and angles[0] == pytest.approx(-np.pi / 2)


def test_dwa_reaches_goals_in_the_paper_room():
    m = summarise(evaluate_policy(DWAPolicy(CONTRACT), "paper", get_preset("paper"), 6, 0))
    assert m["success_rate"] >= 0.8


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("m") / "random-net.onnx"
    export_network(QNetwork(), CONTRACT, path, n_compare=10)
    return path


def test_evaluate_command_runs_the_onnx_file_and_writes_json_and_png(model, tmp_path, capsys):
    out = tmp_path / "eval.json"
    rc = evaluate_command(["--model", str(model), "--world", "paper", "--episodes", "3", "--seed", "5",
                           "--json", str(out)])
    assert rc == 0
    d = json.loads(out.read_text())
    for k in ("episodes", "success_rate", "collision_rate", "timeout_rate", "mean_steps_to_goal",
              "mean_path_ratio"):
        assert k in d
    assert d["episodes"] == 3 and len(d["per_episode"]) == 3
    assert d["success_rate"] + d["collision_rate"] + d["timeout_rate"] == pytest.approx(1.0)
    assert (tmp_path / "eval.png").stat().st_size > 1000
    assert "success" in capsys.readouterr().out
    # the classical controller on the same seeds meets the same starts and goals
    out2 = tmp_path / "dwa.json"
    assert evaluate_command(["--policy", "dwa", "--world", "paper", "--episodes", "3", "--seed", "5",
                             "--json", str(out2)]) == 0
    d2 = json.loads(out2.read_text())
    assert [(e["start"], e["goal"]) for e in d2["per_episode"]] == \
        [(e["start"], e["goal"]) for e in d["per_episode"]]


def test_evaluate_command_refuses_bad_input(tmp_path, capsys):
    assert evaluate_command(["--model", str(tmp_path / "missing.onnx"), "--episodes", "1"]) == 2
    assert "not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate_command(["--episodes", "1"])  # no model and no classical policy
    with pytest.raises(SystemExit):
        evaluate_command(["--policy", "dwa", "--world", str(tmp_path / "nope.toml")])


def test_training_plots(tmp_path):
    (tmp_path / "episodes.csv").write_text(
        "episode,step,wall_s,env,return,length,goals_reached,success,collision,epsilon,world\n"
        + "".join(f"{i},{i * 50},{i * 0.1},0,{i - 100},50,{i % 2},{i % 2},{1 - i % 2},0.5,paper\n"
                  for i in range(1, 120)))
    (tmp_path / "eval.csv").write_text(
        "step,episode,wall_s,world,episodes,success_rate,collision_rate,timeout_rate,mean_steps_to_goal,"
        "mean_path_ratio,score,best\n1000,10,5.0,paper,50,0.2,0.5,0.3,80,1.5,0.2,1\n"
        "2000,20,10.0,paper,50,0.6,0.2,0.2,70,1.3,0.6,1\n")
    made = plot_training(tmp_path)
    assert [p.name for p in made] == ["reward.png", "success.png"]
    assert all(p.stat().st_size > 1000 for p in made)
    np.testing.assert_allclose(moving_average([1, 2, 3, 4], 2), [1, 1.5, 2.5, 3.5])


def _rev(points_deg_mm):
    """A revolution with returns at (clockwise deg, mm) and nothing elsewhere."""
    samples = [(15, a, d, 0.0) for a, d in points_deg_mm]
    return Revolution.from_samples(samples, t_complete_s=0.0)


def test_shielded_action_keeps_a_clear_choice_and_replaces_a_blocked_one_by_score():
    actions = contract_from_preset(get_preset("paper")).actions  # +1.5, +0.75, 0, -0.75, -1.5 rad/s
    s = SupervisorSettings()
    scores = np.array([0.1, 0.2, 0.9, 0.5, 0.3])  # straight ahead first, then a gentle right turn
    assert shielded_action(_rev([(90.0, 1000.0)]), 2, scores, actions, s, mount_yaw_deg=0.0) == 2
    # a post 0.27 m away, 35 deg to the left (325 deg clockwise): only the two right turns are clear
    post = _rev([(325.0 + k, 270.0) for k in np.linspace(-3, 3, 7)])
    clear = [k for k in range(5) if shielded_action(post, k, np.eye(5)[k], actions, s, mount_yaw_deg=0.0) == k]
    assert clear == [3, 4]
    assert shielded_action(post, 2, scores, actions, s, mount_yaw_deg=0.0) == 3  # the best-scored clear one
    assert shielded_action(post, 0, np.array([0.9, 0.1, 0.2, 0.3, 0.8]), actions, s, mount_yaw_deg=0.0) == 4
    # a wall across the whole front at 0.15 m: nothing is clear, the base is stopped
    wall = _rev([(a % 360.0, 150.0 / max(np.cos(np.radians(a)), 0.2)) for a in np.arange(-90.0, 91.0, 1.0)])
    assert shielded_action(wall, 2, scores, actions, s, mount_yaw_deg=0.0) is None


def test_shield_turns_a_policy_that_only_drives_straight_away_from_walls():
    preset = get_preset("paper", start_clearance_m=0.5)

    def straight(obs):
        return 2, np.array([0.0, 0.1, 1.0, 0.1, 0.0])  # straight, else a gentle turn, else a hard one

    plain = evaluate_policy(straight, "paper", preset, 8, 0)
    shielded = evaluate_policy(straight, "paper", preset, 8, 0, shield=SupervisorSettings())
    assert sum(r.outcome == "collision" for r in plain) >= 6
    assert sum(r.outcome == "collision" for r in shielded) < sum(r.outcome == "collision" for r in plain)
    assert sum(r.shield_overrides for r in shielded) > 0 and all(r.shield_overrides == 0 for r in plain)
    assert [r.start for r in plain] == [r.start for r in shielded]  # the same episodes


def _dead_end_scan(half_width_m: float, depth_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A 1-degree RPLidar scan (clockwise degrees, mm) from the mouth of a dead-end corridor: side walls at
    y = +-half_width_m, an end wall at x = depth_m, robot at the origin facing +x."""
    ang = np.arange(0, 360, 1.0)
    bearing = -np.radians(ang)  # robot frame, counter-clockwise
    c, s = np.cos(bearing), np.sin(bearing)
    with np.errstate(divide="ignore", invalid="ignore"):
        to_end = np.where(c > 1e-9, depth_m / c, np.inf)
        to_end = np.where(np.abs(to_end * s) <= half_width_m, to_end, np.inf)
        to_side = np.where(np.abs(s) > 1e-9, half_width_m / np.abs(s), np.inf)
        to_side = np.where(to_side * c <= depth_m, to_side, np.inf)
    r = np.minimum(to_end, to_side)
    return ang, np.where(r < 6.0, r * 1000.0, 0.0)


def test_dwa2_rejects_a_clear_arc_that_ends_in_a_dead_end():
    ang, dist = _dead_end_scan(0.4, 0.7)
    obs = build_observation(ang, dist, None, (0, 0, 0), (3.0, 0.0), CONTRACT.observation)
    straight = CONTRACT.actions.omega_rad_s.index(0.0)
    one_stage, one_scores = make_baseline("dwa", CONTRACT).act(obs)
    two_stage, two_scores = make_baseline("dwa2", CONTRACT).act(obs)
    # plain DWA: 1.2 s straight on is clear, so it drives deeper into the corridor, towards the goal
    assert one_stage == straight and np.isfinite(one_scores[straight])
    # two stages: after 0.6 s straight on no move is clear any more, so it turns while it still can
    assert not np.isfinite(two_scores[straight])
    assert two_stage != straight and np.isfinite(two_scores[two_stage])
    # in the open both agree with the goal's side
    obs = build_observation(ang, np.zeros_like(ang), None, (0, 0, 0), (0.0, 2.0), CONTRACT.observation)
    assert CONTRACT.actions.omega_rad_s[make_baseline("dwa2", CONTRACT).act(obs)[0]] > 0


def test_dwa2_reaches_goals_in_the_paper_room():
    m = summarise(evaluate_policy(make_baseline("dwa2", CONTRACT), "paper", get_preset("paper"), 6, 0))
    assert m["success_rate"] >= 0.8


def test_evaluate_json_into_a_missing_directory_keeps_the_json_and_the_png(tmp_path, monkeypatch, capsys):
    out = tmp_path / "new" / "dir" / "x.json"
    assert evaluate_command(["--policy", "dwa", "--episodes", "2", "--seed", "3", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["episodes"] == 2 and d["trajectories_png"] == str(out.with_suffix(".png"))
    assert out.with_suffix(".png").stat().st_size > 1000
    # the metrics are written before the picture: a plot that fails loses no JSON
    import training.plots

    def broken(*a, **k):
        raise RuntimeError("no display")

    monkeypatch.setattr(training.plots, "plot_trajectories", broken)
    out2 = tmp_path / "other" / "y.json"
    png = tmp_path / "pngs" / "y.png"
    assert evaluate_command(["--policy", "dwa", "--episodes", "2", "--json", str(out2), "--png", str(png)]) == 1
    assert json.loads(out2.read_text())["episodes"] == 2
    assert "no display" in capsys.readouterr().err
