"""The training env: Gymnasium's own checker, the paper's reward (eq. 7), timing, worlds, vector rollouts."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import training  # noqa: F401  (registers the env ids)
from runtime.contract import ObservationSpec
from training.env import EVAL_ARENA_SEED_BASE, TRAIN_ARENA_SEEDS, LidarNavEnv, make_vector_env
from training.presets import get_preset


def test_check_env_paper_and_randomised():
    check_env(LidarNavEnv("paper"), skip_render_check=True)
    check_env(LidarNavEnv("random", get_preset("robust")), skip_render_check=True)


def test_registered_ids():
    for env_id, prefix in (("lidarpilot/PaperRoom-v0", "paper"), ("lidarpilot/RandomArena-v0", "random:"),
                           ("lidarpilot/Mixed-v0", "")):
        env = gym.make(env_id)
        obs, info = env.reset(seed=3)
        assert obs.shape == (183,) and obs.dtype == np.float32
        assert info["world"].startswith(prefix)
        assert env.action_space.n == 5
        env.close()


def test_same_seed_same_trajectory_different_seed_differs():
    def run(seed):
        env = LidarNavEnv("paper")
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for a in [2, 2, 1, 3, 2, 0]:
            obs, *_ = env.step(a)
            out.append(obs)
        return np.array(out)

    np.testing.assert_array_equal(run(5), run(5))
    assert not np.array_equal(run(5), run(6))


def test_one_step_is_one_revolution_and_bins_see_the_wall():
    env = LidarNavEnv("paper")
    # 1.0 m from the east wall (x = 2), facing it; goal behind
    obs, info = env.reset(seed=0, options={"start_pose": (1.0, 1.5, 0.0), "goal": (-1.0, 1.5)})
    t0 = env.sim.t_s
    obs, reward, terminated, truncated, info = env.step(2)  # straight on
    dt = env.sim.t_s - t0
    assert 1 / 8.6 < dt < 1 / 7.5, dt  # one A1 revolution at 7.7-8.4 Hz
    spec = ObservationSpec()
    ahead = spec.min_range_m + float(np.median(obs[85:96])) * (spec.max_range_m - spec.min_range_m)
    x = info["pose"][0]
    assert ahead == pytest.approx(2.0 - x, abs=0.05)
    # the goal is straight behind: heading feature near +-1, distance = 2 m / 6 m
    assert abs(obs[182]) > 0.97
    assert obs[181] == pytest.approx(math.hypot(-1.0 - x, 1.5 - info["pose"][1]) / 6.0, abs=1e-3)
    assert reward == 0.0  # moved away from the goal: eq. 7 gives 0
    assert not terminated and not truncated


def test_closer_gives_one_and_goal_respawns():
    env = LidarNavEnv("paper")
    env.reset(seed=0, options={"start_pose": (-1.5, 1.5, 0.0), "goal": (-0.6, 1.5)})
    rewards = []
    for _ in range(40):
        _, r, terminated, truncated, info = env.step(2)
        rewards.append(r)
        if r == 200.0:
            break
    assert not terminated and not truncated
    assert set(rewards[:-1]) == {1.0} and rewards[-1] == 200.0
    assert info["goals_reached"] == 1
    assert not np.allclose(info["goal"], (-0.6, 1.5))  # a new goal
    assert math.hypot(*(info["goal"] - info["pose"][:2])) >= env.preset.min_goal_distance_m
    assert env.world.clearance_m(*info["goal"]) >= env.preset.goal_clearance_m


def test_one_goal_mode_terminates_on_the_goal():
    env = LidarNavEnv("paper", one_goal=True)
    env.reset(seed=0, options={"start_pose": (-1.5, 1.5, 0.0), "goal": (-1.0, 1.5)})
    for _ in range(40):
        _, r, terminated, truncated, info = env.step(2)
        if terminated:
            break
    assert terminated and r == 200.0 and info["is_success"] and not info["collision"]


def test_collision_terminates_with_minus_200():
    env = LidarNavEnv("paper")
    env.reset(seed=0, options={"start_pose": (1.5, 0.0, 0.0), "goal": (-1.0, -1.0)})
    for _ in range(40):
        _, r, terminated, truncated, info = env.step(2)
        if terminated:
            break
    assert terminated and not truncated
    assert r == -200.0 and info["collision"]
    assert info["pose"][0] < 2.0 - 0.17  # stopped at the wall, not through it


def test_truncates_at_max_episode_steps():
    env = LidarNavEnv("paper", get_preset("paper", max_episode_steps=12))
    # circling on the spot-ish (0.3 m/s at 1.5 rad/s: 0.2 m radius) in the open middle
    env.reset(seed=0, options={"start_pose": (0.0, 0.0, 0.0), "goal": (1.5, 1.5)})
    for i in range(12):
        _, _, terminated, truncated, _ = env.step(0)
        assert not terminated
        assert truncated == (i == 11)


def test_starts_and_goals_are_clear_of_obstacles_in_random_arenas():
    env = LidarNavEnv("random")
    names = set()
    for s in range(15):
        _, info = env.reset(seed=s)
        names.add(info["world"])
        seed = int(info["world"].split(":")[1])
        assert 0 <= seed < TRAIN_ARENA_SEEDS
        assert env.world.clearance_m(*info["pose"][:2]) >= env.preset.start_clearance_m
        assert env.world.clearance_m(*info["goal"]) >= env.preset.goal_clearance_m
    assert len(names) == 15


def test_evaluation_arenas_come_from_the_reset_seed_and_are_unseen():
    env = LidarNavEnv("random", arena_seed_base=EVAL_ARENA_SEED_BASE)
    _, info = env.reset(seed=7)
    assert info["world"] == f"random:{EVAL_ARENA_SEED_BASE + 7}"


def test_mix_uses_both_worlds():
    env = LidarNavEnv("mix")
    kinds = {env.reset(seed=s)[1]["world"].split(":")[0] for s in range(12)}
    assert kinds == {"paper", "random"}


def test_domain_randomisation_draws_per_episode_and_is_off_in_paper():
    env = LidarNavEnv("paper", get_preset("robust"))
    drawn = set()
    for s in range(4):
        env.reset(seed=s)
        o = env.sim.lidar.options
        drawn.add((round(o.range_noise_scale, 6), round(o.dropout_rate, 6), round(o.mount_yaw_error_deg, 6),
                   round(env._latency_s, 6), round(env._slip, 6)))
        assert 0 <= env._latency_s <= 0.040 and 0 <= env._slip <= 0.1
        assert 5.5 <= env.sim.lidar.base_scan_rate_hz <= 8.5
        env.step(2)
    assert len(drawn) == 4
    plain = LidarNavEnv("paper")
    plain.reset(seed=0)
    assert plain._latency_s == 0.0 and plain._slip == 0.0
    assert plain.sim.lidar.options.mount_yaw_error_deg == 0.0
    off = LidarNavEnv("paper", get_preset("robust"), domain_randomisation=False)
    off.reset(seed=0)
    assert off._latency_s == 0.0


def test_action_latency_keeps_the_whole_revolution():
    env = LidarNavEnv("paper", get_preset("paper", dr_action_latency_ms=(30.0, 30.0)))
    env.reset(seed=1)
    env.step(2)
    # the revolution measured across the latency window still covers the full 360 degrees
    rev_angles = []
    sim = env.sim
    env._apply(*env.actions.command(2))
    rev = sim.next_revolution()
    rev_angles = np.sort(rev.angle_deg)
    assert len(rev) > 200 and rev_angles[0] < 5 and rev_angles[-1] > 355


def test_sync_vector_env_autoresets_with_final_obs():
    envs = make_vector_env("paper", get_preset("paper", num_envs=2))
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (2, 183)
    done_seen = False
    for _ in range(300):
        obs, r, term, trunc, infos = envs.step(np.array([2, 2]))  # straight on: hits a wall soon
        if (term | trunc).any():
            i = int(np.flatnonzero(term | trunc)[0])
            assert infos["final_obs"][i].shape == (183,)
            assert bool(infos["final_info"]["collision"][i]) == bool(term[i])
            done_seen = True
            break
    envs.close()
    assert done_seen


def test_bad_inputs_name_the_problem():
    env = LidarNavEnv("paper")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be in"):
        env.step(7)
    with pytest.raises(ValueError, match="vector mode"):
        make_vector_env("paper", get_preset("paper"), mode="threads")
    with pytest.raises(ValueError, match="unknown preset"):
        get_preset("turbo")
    with pytest.raises(ValueError, match="no field"):
        get_preset("paper", learning_rat=1.0)


def test_a_blind_revolution_is_not_driven_on(tmp_path):
    """The daemon's lidar_blind rule in the env: in a hall whose walls are beyond the lidar's 12 m every sample
    is a zero, so the action is replaced by a stop (counted) and the robot stays put; in the paper room never.
    `evaluate` reports the count per episode."""
    from training.evaluate import evaluate_policy

    hall = tmp_path / "hall.toml"
    hall.write_text("[room]\nwidth = 40.0\nheight = 40.0\n")
    env = LidarNavEnv(str(hall))
    obs, info = env.reset(seed=0, options={"start_pose": (0.0, 0.0, 0.0), "goal": (3.0, 0.0)})
    assert env.last_revolution.n_valid == 0 and info["blind_stops"] == 0
    for k in range(1, 4):
        obs, _, _, _, info = env.step(2)  # straight on, at 0.3 m/s
        assert info["blind_stops"] == k
    assert info["pose"][0] == pytest.approx(0.0, abs=1e-6) and info["path_length_m"] == pytest.approx(0.0, abs=1e-6)
    paper = LidarNavEnv("paper")
    paper.reset(seed=0, options={"start_pose": (-1.0, 1.5, 0.0), "goal": (1.0, 1.5)})
    for _ in range(3):
        *_, info = paper.step(2)
    assert info["blind_stops"] == 0 and info["pose"][0] > -1.0
    (res,) = evaluate_policy(lambda o: (2, np.zeros(5)), str(hall), env.preset, 1, seed=0)
    assert 0 < res.blind_stops < res.steps  # a random start, at the edge of range: some revolutions are blind
