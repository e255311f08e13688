"""`lidarpilot bench env`: env steps/s (single, SyncVectorEnv, AsyncVectorEnv) and training steps/s.

- env: random actions in the paper room, one env, and n envs in each gymnasium.vector flavour (steps
  counted over all envs);
- gradient steps/s of each preset's update (batch from its preset) on random replay data;
- train: the whole loop (env + updates + bookkeeping) of a preset for a fixed number of steps, without
  evaluations, i.e. the rate the progress bar shows.
torch uses one thread, as in training. Numbers depend on the machine's load: run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time

import numpy as np

__all__ = ["main"]


def _env_rate(n_envs: int, mode: str | None, seconds: float) -> float:
    from training.env import LidarNavEnv, make_vector_env
    from training.presets import get_preset

    preset = get_preset("paper")
    rng = np.random.default_rng(0)
    if mode is None:
        env = LidarNavEnv("paper", preset)
        env.reset(seed=0)
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            _, _, term, trunc, _ = env.step(int(rng.integers(5)))
            steps += 1
            if term or trunc:
                env.reset()
        return steps / (time.perf_counter() - t0)
    envs = make_vector_env("paper", preset, n_envs, mode)
    envs.reset(seed=0)
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        envs.step(rng.integers(0, 5, n_envs))
        steps += n_envs
    rate = steps / (time.perf_counter() - t0)
    envs.close()
    return rate


def _update_rate(preset_name: str, seconds: float) -> tuple[float, int]:
    from training.dqn import DQNAgent, ReplayBuffer
    from training.presets import get_preset

    p = get_preset(preset_name)
    agent = DQNAgent(p, 183, 5, seed=0)
    rb = ReplayBuffer(4096, 183)
    rng = np.random.default_rng(0)
    for _ in range(4096):
        rb.add(rng.random(183, dtype=np.float32), int(rng.integers(5)), 0.0, rng.random(183, dtype=np.float32),
               False, 0.99)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        agent.update(rb.sample(p.batch_size, rng))
        n += 1
    return n / (time.perf_counter() - t0), p.batch_size


def _train_rate(preset_name: str, steps: int) -> float:
    from training.presets import get_preset
    from training.train import train

    p = dataclasses.replace(get_preset(preset_name), learning_starts=min(1000, steps // 4),
                            eval_interval_steps=10**9, checkpoint_interval_steps=10**9, buffer_size=20_000)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = train(p, "paper", steps, 0, d, progress=False)
        loop_s = time.perf_counter() - t0 - res.eval_s  # without the run's final evaluation
    return res.steps / loop_s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="lidarpilot bench env", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="per env/update measurement")
    ap.add_argument("--train-steps", type=int, default=4000, help="steps of each timed training loop")
    ap.add_argument("--envs", type=int, default=4, help="envs in the vector measurements")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    print(f"env steps/s, paper room, random actions (1 torch thread, {args.seconds:g} s each)")
    print(f"  single env                 {_env_rate(1, None, args.seconds):8.0f}")
    for mode in ("sync", "async"):
        for n in sorted({2, args.envs}):
            print(f"  {mode:5s} vector, {n} envs      {_env_rate(n, mode, args.seconds):8.0f}")
    print("gradient steps/s (random replay)")
    for name in ("paper", "fast"):
        rate, bs = _update_rate(name, args.seconds)
        print(f"  {name:6s} (batch {bs:3d})         {rate:8.0f}")
    print(f"train steps/s (whole loop, {args.train_steps} env steps, no evaluation)")
    for name in ("paper", "fast"):
        print(f"  {name:6s}                     {_train_rate(name, args.train_steps):8.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
