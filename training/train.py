"""The training loop (CleanRL-style, top to bottom): vector env -> epsilon-greedy -> replay -> TD updates.

Writes into the run directory:
- config.json: preset (every hyperparameter), world, seed, steps;
- episodes.csv: one row per training episode (return, length, goals reached, collision, epsilon, ...);
- eval.csv: one row per greedy evaluation (success/collision/timeout rates per world, wall-clock);
- last.pt (+ replay.pt): the latest state, saved every checkpoint_interval_steps, at the end and on
  Ctrl-C; `--resume` continues from it. best.pt: the online network of the best greedy evaluation.
All checkpoints load with torch.load(weights_only=True): only tensors, numbers, strings, lists, dicts.

The wall-clock columns count everything (env, updates, evaluations, checkpoints), because that is
what a user waits for.
"""

from __future__ import annotations

import csv
import json
import math
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from training.dqn import DQNAgent, NStepAccumulator, ReplayBuffer, linear_schedule, seed_everything
from training.env import TRAIN_EVAL_ARENA_SEED_BASE, contract_from_preset, make_vector_env
from training.evaluate import evaluate_policy, summarise
from training.presets import PaperPreset, preset_from_dict

__all__ = ["train", "TrainResult", "TorchGreedyPolicy", "load_checkpoint", "TRAIN_EVAL_SEED"]

TRAIN_EVAL_SEED = 1_000_000
"""Greedy evaluations during training use episode seeds from here (evaluate's are the user's)."""

EPISODE_FIELDS = ["episode", "step", "wall_s", "env", "return", "length", "goals_reached", "success",
                  "collision", "epsilon", "world"]
EVAL_FIELDS = ["step", "episode", "wall_s", "world", "episodes", "success_rate", "collision_rate",
               "timeout_rate", "mean_steps_to_goal", "mean_path_ratio", "score", "best"]


class TorchGreedyPolicy:
    """The online network as a Policy-like object: act(obs) -> (argmax action, q_values)."""

    def __init__(self, q: torch.nn.Module):
        self.q = q

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> tuple[int, np.ndarray]:
        q = self.q(torch.from_numpy(np.asarray(obs, np.float32)[None]))[0].numpy()
        return int(q.argmax()), q


@dataclass
class TrainResult:
    out_dir: Path
    steps: int
    episodes: int
    wall_s: float
    best_score: float
    best_step: int
    interrupted: bool
    eval_s: float = 0.0
    """Wall-clock spent in greedy evaluations (this session)."""


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint dict, loaded safely (weights_only=True)."""
    return torch.load(Path(path), map_location="cpu", weights_only=True)


def _np_state(rng: np.random.Generator) -> dict:
    return rng.bit_generator.state


def _set_np_state(rng: np.random.Generator, state: dict) -> None:
    rng.bit_generator.state = state


class _Csv:
    def __init__(self, path: Path, fields: list[str], append: bool):
        new = not (append and path.exists())
        self.f = path.open("a" if not new else "w", newline="", encoding="utf-8")
        self.w = csv.DictWriter(self.f, fieldnames=fields)
        if new:
            self.w.writeheader()

    def row(self, **kw: Any) -> None:
        self.w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in kw.items()})
        self.f.flush()

    def close(self) -> None:
        self.f.close()


class _StopRequests:
    """While the loop runs, Ctrl-C (SIGINT) and `kill` (SIGTERM) set `requested`, read between steps.

    Raising KeyboardInterrupt wherever the signal lands loses it: most of a step runs in pymunk, whose
    cffi callbacks print and drop any exception raised in them, and the run would go on. A second signal
    raises KeyboardInterrupt at once (e.g. during a long evaluation). Handlers can be set only in the
    main thread; elsewhere `requested` stays False and KeyboardInterrupt is the only way, as before."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def _request(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def install(self) -> None:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._request) for s in self.SIGNALS}

    def restore(self) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}


def _truncate_csv(path: Path, max_step: int) -> None:
    """On resume, drop rows logged after the checkpoint being resumed (they will be logged again)."""
    if not path.exists():
        return
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
        fields = rows[0].keys() if rows else None
    if fields is None:
        return
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(fields))
        w.writeheader()
        for r in rows:
            if int(r["step"]) <= max_step:
                w.writerow(r)


def train(
    preset: PaperPreset,
    world: str,
    steps: int,
    seed: int,
    out_dir: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    resume_overrides: dict[str, Any] | None = None,
    keep_checkpoints: bool = False,
) -> TrainResult:
    """Train for `steps` env steps (summed over parallel envs). See the module docstring for outputs.

    resume_overrides: preset fields to change when resuming (a second phase, e.g. a lower learning rate);
    the run's config.json and checkpoints record the values in force.
    keep_checkpoints: also save every evaluated network as evals/step-N.pt (the format of best.pt), so a
    model can be chosen afterwards on a held-out validation set rather than on the noisy in-training score."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path, replay_path, best_path = out / "last.pt", out / "replay.pt", out / "best.pt"
    state = None
    if resume:
        if not ckpt_path.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        state = load_checkpoint(ckpt_path)
        preset = preset_from_dict(state["preset"])
        if resume_overrides:
            preset = preset_from_dict({**preset.to_dict(), **resume_overrides})
        world, seed = state["world"], int(state["seed"])
    elif ckpt_path.exists():
        raise FileExistsError(f"{out} already holds a run (last.pt); use --resume or another --out")

    p = preset
    seed_everything(seed)
    contract = contract_from_preset(p)
    obs_size, n_actions = contract.observation.obs_size, contract.actions.n
    agent = DQNAgent(p, obs_size, n_actions, seed)
    rb = ReplayBuffer(p.buffer_size, obs_size)
    act_rng = np.random.default_rng([seed, 1])
    sample_rng = np.random.default_rng([seed, 2])
    step = episode = 0
    wall_offset = 0.0
    best_score, best_step = -math.inf, -1
    next_eval = p.eval_interval_steps
    next_ckpt = p.checkpoint_interval_steps
    if state is not None:
        agent.load_state_dict(state["agent"])
        for group in agent.optimizer.param_groups:  # the optimizer's saved lr must not undo an override
            group["lr"] = p.learning_rate
        _set_np_state(act_rng, state["act_rng"])
        _set_np_state(sample_rng, state["sample_rng"])
        torch.set_rng_state(state["torch_rng"])
        step, episode = int(state["step"]), int(state["episode"])
        wall_offset = float(state["wall_s"])
        best_score, best_step = float(state["best_score"]), int(state["best_step"])
        next_eval, next_ckpt = int(state["next_eval"]), int(state["next_ckpt"])
        if replay_path.exists():
            rb.load_state_dict(torch.load(replay_path, map_location="cpu", weights_only=True))
        _truncate_csv(out / "episodes.csv", step)
        _truncate_csv(out / "eval.csv", step)
    (out / "config.json").write_text(json.dumps(
        {"preset": p.to_dict(), "world": world, "seed": seed, "steps": steps,
         "contract": json.loads(contract.to_json())}, indent=2) + "\n", encoding="utf-8")

    demo_rb, n_demo = None, 0
    if p.demo_policy and p.demo_steps > 0:
        from training.demos import collect_demonstrations

        t_demo = time.perf_counter()
        demo_rb, demo_summary = collect_demonstrations(p, world, seed)
        n_demo = int(round(p.batch_size * p.demo_batch_fraction))
        print(f"demonstrations: {p.demo_policy}, {int(demo_summary['transitions'])} transitions, "
              f"{int(demo_summary['episodes'])} episodes, {demo_summary['goals_per_episode']:.2f} goals/episode, "
              f"collisions {demo_summary['collision_rate']:.3f} ({time.perf_counter() - t_demo:.0f} s)",
              file=sys.stderr)
        if state is None and p.demo_pretrain_updates > 0:
            t_pre = time.perf_counter()
            for _ in range(p.demo_pretrain_updates):
                agent.update(None, demo_rb.sample(p.batch_size, sample_rng))
            print(f"pre-trained on the demonstrations: {p.demo_pretrain_updates} updates "
                  f"({time.perf_counter() - t_pre:.0f} s)", file=sys.stderr)
        wall_offset += time.perf_counter() - t_demo

    envs = make_vector_env(world, p)
    n = envs.num_envs
    ep_csv = _Csv(out / "episodes.csv", EPISODE_FIELDS, append=resume)
    ev_csv = _Csv(out / "eval.csv", EVAL_FIELDS, append=resume)
    obs, _ = envs.reset(seed=seed + 7919 * step)
    nsteps = [NStepAccumulator(p.n_step, p.gamma) for _ in range(n)]
    ep_ret, ep_len = np.zeros(n), np.zeros(n, np.int64)
    recent_ret: deque[float] = deque(maxlen=20)
    recent_succ: deque[float] = deque(maxlen=100)
    last_eval = float("nan")
    last_eval_step = -1
    eval_s = 0.0
    t0 = time.perf_counter()
    start_step = step
    update_credit = 0.0
    interrupted = False

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, initial=step, unit="step", dynamic_ncols=True, file=sys.stderr,
                   mininterval=0.5 if sys.stderr.isatty() else 10.0, smoothing=0.05)

    def wall() -> float:
        return wall_offset + time.perf_counter() - t0

    def save_last() -> None:
        torch.save({
            "agent": agent.state_dict(), "preset": p.to_dict(), "world": world, "seed": seed,
            "step": step, "episode": episode, "wall_s": wall(), "best_score": best_score,
            "best_step": best_step, "next_eval": next_eval, "next_ckpt": next_ckpt,
            "act_rng": _np_state(act_rng), "sample_rng": _np_state(sample_rng),
            "torch_rng": torch.get_rng_state(), "contract": contract.to_json(),
        }, ckpt_path)
        torch.save(rb.state_dict(), replay_path)

    def run_eval() -> None:
        nonlocal best_score, best_step, last_eval, last_eval_step, eval_s
        last_eval_step = step
        t_eval = time.perf_counter()
        policy = TorchGreedyPolicy(agent.q)
        metrics = {}
        for w in p.eval_worlds:
            metrics[w] = summarise(evaluate_policy(policy, w, p, p.eval_episodes, TRAIN_EVAL_SEED,
                                                   arena_seed_base=TRAIN_EVAL_ARENA_SEED_BASE))
        # score: mean success, then fewer collisions as a tie-break
        score = float(np.mean([m["success_rate"] for m in metrics.values()])) \
            - 1e-3 * float(np.mean([m["collision_rate"] for m in metrics.values()]))
        is_best = score > best_score
        snapshot = {"q": agent.q.state_dict(), "preset": p.to_dict(), "world": world, "seed": seed,
                    "step": step, "episode": episode, "wall_s": wall(), "contract": contract.to_json(),
                    "eval": json.dumps(metrics)}
        if is_best:
            best_score, best_step = score, step
            torch.save(snapshot, best_path)
        if keep_checkpoints:
            (out / "evals").mkdir(exist_ok=True)
            torch.save(snapshot, out / "evals" / f"step-{step}.pt")
        for w, m in metrics.items():
            ev_csv.row(step=step, episode=episode, wall_s=wall(), world=w, score=score, best=int(is_best),
                       **{k: ("" if v is None else v) for k, v in m.items()})
        last_eval = float(np.mean([m["success_rate"] for m in metrics.values()]))
        eval_s += time.perf_counter() - t_eval

    stop = _StopRequests()
    stop.install()
    try:
        while step < steps:
            if stop.requested:
                interrupted = True
                break
            epsilon = 1.0 if step < p.learning_starts else linear_schedule(
                p.epsilon_start, p.epsilon_end, p.exploration_steps, step - p.learning_starts)
            actions = agent.act(obs, epsilon, act_rng)
            next_obs, rewards, terminated, truncated, infos = envs.step(actions)
            done = terminated | truncated
            for i in range(n):
                real_next = infos["final_obs"][i] if done[i] else next_obs[i]
                for tr in nsteps[i].push(obs[i], int(actions[i]), float(rewards[i]) * p.reward_scale,
                                         real_next, bool(terminated[i]), bool(done[i])):
                    rb.add(*tr)
                ep_ret[i] += rewards[i]
                ep_len[i] += 1
                if done[i]:
                    fi = infos["final_info"]
                    goals = int(fi["goals_reached"][i])
                    collision = bool(fi["collision"][i])
                    episode += 1
                    recent_ret.append(float(ep_ret[i]))
                    recent_succ.append(float(goals > 0))
                    ep_csv.row(episode=episode, step=step + i + 1, wall_s=wall(), env=i,
                               **{"return": float(ep_ret[i])}, length=int(ep_len[i]), goals_reached=goals,
                               success=int(goals > 0), collision=int(collision), epsilon=epsilon,
                               world=str(fi["world"][i]) if "world" in fi else world)
                    ep_ret[i], ep_len[i] = 0.0, 0
            obs = next_obs
            step += n

            if step >= p.learning_starts and len(rb) >= p.batch_size:
                update_credit += n / p.train_frequency
                while update_credit >= 1.0:
                    if demo_rb is not None and n_demo:
                        agent.update(rb.sample(p.batch_size - n_demo, sample_rng),
                                     demo_rb.sample(n_demo, sample_rng))
                    else:
                        agent.update(rb.sample(p.batch_size, sample_rng))
                    update_credit -= 1.0

            if step >= next_eval:
                next_eval += p.eval_interval_steps
                run_eval()
            if step >= next_ckpt:
                next_ckpt += p.checkpoint_interval_steps
                save_last()
            if bar is not None:
                bar.update(n)
                if episode and (step // n) % 25 == 0:
                    sps = (step - start_step) / max(time.perf_counter() - t0, 1e-9)
                    bar.set_postfix_str(
                        f"{sps:.0f} steps/s ep {episode} ret {np.mean(recent_ret):.0f} "
                        f"succ {np.mean(recent_succ):.2f} eval {last_eval:.2f} eps {epsilon:.2f}",
                        refresh=False)
        if last_eval_step != step and not interrupted:
            run_eval()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        stop.restore()
        save_last()
        ep_csv.close()
        ev_csv.close()
        envs.close()
        if bar is not None:
            bar.close()
    return TrainResult(out, step, episode, wall(), best_score, best_step, interrupted, eval_s)
