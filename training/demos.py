"""Demonstrations for DQfD (Hester et al. 2018, "Deep Q-learning from Demonstrations"): transitions of a
classical controller (training/baselines.py) driving the training env, kept in their own replay buffer.

The learner (training/dqn.py, `DQNAgent.update(..., demo=...)`) trains on them with the same n-step TD
loss as on its own transitions plus a large-margin loss that ranks the demonstrator's action above the
others by `demo_margin`:

    J_E = mean over demo samples of  max_a [Q(s, a) + margin * (a != a_E)] - Q(s, a_E)

first alone for `demo_pretrain_updates` gradient steps, then as `demo_batch_fraction` of every batch.
The TD loss, not the teacher, has the last word: where the demonstrator's action scores lower than
another by more than the margin in return, the learner keeps the better one, which is how DQfD ends up
above its teacher. The demonstrations are a pure function of the run's seed and preset, so a resumed run
collects the same ones again instead of storing them.
"""

from __future__ import annotations

from training.baselines import make_baseline
from training.dqn import NStepAccumulator, ReplayBuffer
from training.env import LidarNavEnv, contract_from_preset
from training.presets import PaperPreset

__all__ = ["collect_demonstrations", "DEMO_SEED_OFFSET"]

DEMO_SEED_OFFSET = 500_000
"""Demonstration episode k of a run with seed S is env.reset(seed=S * 1000 + DEMO_SEED_OFFSET + k)."""


def collect_demonstrations(preset: PaperPreset, world: str, seed: int) -> tuple[ReplayBuffer, dict[str, float]]:
    """`preset.demo_steps` env steps of `preset.demo_policy` in `world` (the training world, its domain
    randomisation, several goals per episode as in training), as n-step transitions with scaled rewards.

    Returns the buffer and a summary (episodes, goals per episode, collision rate) for the log."""
    if preset.demo_policy == "" or preset.demo_steps <= 0:
        raise ValueError("preset has no demonstrations (demo_policy and demo_steps)")
    contract = contract_from_preset(preset)
    teacher = make_baseline(preset.demo_policy, contract)
    env = LidarNavEnv(world, preset, domain_randomisation=True)
    rb = ReplayBuffer(preset.demo_steps + preset.n_step, contract.observation.obs_size)
    acc = NStepAccumulator(preset.n_step, preset.gamma)
    episodes = goals = collisions = 0
    obs, _ = env.reset(seed=seed * 1000 + DEMO_SEED_OFFSET)
    for _ in range(preset.demo_steps):
        action, _ = teacher.act(obs)
        next_obs, reward, terminated, truncated, info = env.step(action)
        for tr in acc.push(obs, int(action), float(reward) * preset.reward_scale, next_obs, terminated,
                           terminated or truncated):
            rb.add(*tr)
        obs = next_obs
        if terminated or truncated:
            episodes += 1
            goals += int(info["goals_reached"])
            collisions += int(info["collision"])  # (push() flushed the n-step queue at the episode's end)
            obs, _ = env.reset(seed=seed * 1000 + DEMO_SEED_OFFSET + episodes)
    env.close()
    summary = {"transitions": float(len(rb)), "episodes": float(episodes),
               "goals_per_episode": goals / max(episodes, 1), "collision_rate": collisions / max(episodes, 1)}
    return rb, summary
