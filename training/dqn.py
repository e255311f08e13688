"""The paper's deep Q-network and the DQN learner, CleanRL-style: everything on one page.

Network (paper 3.2, Figure 2): 183 -> 124 -> 124 -> 5, ReLU, He-normal weights N(0, 2/fan_in) [11],
zero biases. Learner (eq. 8 and 9 as docs/paper.md reads them):

    y = r + gamma^k * (1 - terminated) * max_a' Q_target(s', a')        (k = n-step length, 1 in the paper)
    loss = mean (y - Q(s, a))^2            ('mse', eq. 9) or Huber
    target <- tau * online + (1 - tau) * target    after every gradient step (Polyak, eq. 8 fixed)

with double DQN as an option (argmax by the online net, value by the target net). Truncation (the
200-step limit) bootstraps; only a collision (or a reached goal in one-goal mode) is terminal.

Seeding: `seed_everything(seed)` plus the seeded `np.random.Generator`s passed in give identical weights
for the same seed and preset on the same machine (tests/training/test_dqn.py trains twice and compares).
"""

from __future__ import annotations

import copy
import random
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from training.presets import PaperPreset

__all__ = [
    "QNetwork",
    "ReplayBuffer",
    "NStepAccumulator",
    "DQNAgent",
    "linear_schedule",
    "seed_everything",
]


def seed_everything(seed: int) -> None:
    """Seed Python, numpy's legacy global RNG and torch; one thread, deterministic kernels."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)


def linear_schedule(start: float, end: float, duration: int, t: int) -> float:
    """Linear from start (t = 0) to end (t >= duration)."""
    if duration <= 0:
        return end
    return start + (end - start) * min(t / duration, 1.0)


class QNetwork(nn.Module):
    """obs float32[obs_size] -> Q-value per action. He-normal weights, zero biases (paper 4)."""

    def __init__(self, obs_size: int = 183, n_actions: int = 5, hidden_sizes: tuple[int, ...] = (124, 124)):
        super().__init__()
        layers: list[nn.Module] = []
        width = obs_size
        for h in hidden_sizes:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, n_actions))
        self.net = nn.Sequential(*layers)
        for m in self.net:
            if isinstance(m, nn.Linear):
                nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")
                nn.init.zeros_(m.bias)
        self.obs_size = obs_size
        self.n_actions = n_actions
        self.hidden_sizes = tuple(hidden_sizes)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


@dataclass
class Batch:
    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor
    discounts: torch.Tensor
    """gamma^k for a k-step transition (k < n only where the episode ended first)."""

    @staticmethod
    def cat(a: Batch, b: Batch) -> Batch:
        """a's transitions, then b's."""
        return Batch(*(torch.cat([getattr(a, f), getattr(b, f)]) for f in
                       ("obs", "actions", "rewards", "next_obs", "terminated", "discounts")))


class ReplayBuffer:
    """A ring buffer of (s, a, R, s', terminated, gamma^k) in preallocated numpy arrays."""

    def __init__(self, capacity: int, obs_size: int):
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, obs_size), np.float32)
        self.next_obs = np.zeros((capacity, obs_size), np.float32)
        self.actions = np.zeros(capacity, np.int64)
        self.rewards = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        self.discounts = np.zeros(capacity, np.float32)
        self.pos = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray, terminated: bool,
            discount: float) -> None:
        i = self.pos
        self.obs[i] = obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.next_obs[i] = next_obs
        self.terminated[i] = float(terminated)
        self.discounts[i] = discount
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        idx = rng.integers(0, self.size, size=batch_size)
        return Batch(
            obs=torch.from_numpy(self.obs[idx]),
            actions=torch.from_numpy(self.actions[idx]),
            rewards=torch.from_numpy(self.rewards[idx]),
            next_obs=torch.from_numpy(self.next_obs[idx]),
            terminated=torch.from_numpy(self.terminated[idx]),
            discounts=torch.from_numpy(self.discounts[idx]),
        )

    def state_dict(self) -> dict[str, torch.Tensor | int]:
        n = self.size
        return {
            "obs": torch.from_numpy(self.obs[:n].copy()),
            "next_obs": torch.from_numpy(self.next_obs[:n].copy()),
            "actions": torch.from_numpy(self.actions[:n].copy()),
            "rewards": torch.from_numpy(self.rewards[:n].copy()),
            "terminated": torch.from_numpy(self.terminated[:n].copy()),
            "discounts": torch.from_numpy(self.discounts[:n].copy()),
            "pos": self.pos,
            "size": self.size,
        }

    def load_state_dict(self, d: dict) -> None:
        n = int(d["size"])
        if n > self.capacity:
            raise ValueError(f"replay state holds {n} transitions, more than the capacity {self.capacity}")
        for k in ("obs", "next_obs", "actions", "rewards", "terminated", "discounts"):
            getattr(self, k)[:n] = d[k].numpy()
        self.size = n
        self.pos = int(d["pos"]) % self.capacity


class NStepAccumulator:
    """Turns one env's 1-step transitions into n-step ones (n = 1 passes them through)."""

    def __init__(self, n: int, gamma: float):
        self.n = int(n)
        self.gamma = float(gamma)
        self.queue: deque[tuple[np.ndarray, int, float]] = deque()

    def push(self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray, terminated: bool,
             done: bool) -> list[tuple[np.ndarray, int, float, np.ndarray, bool, float]]:
        """Add a step; returns the transitions now complete. `done` = terminated or truncated."""
        self.queue.append((obs, action, reward))
        out = []
        if len(self.queue) == self.n:
            out.append(self._emit(next_obs, terminated))
            self.queue.popleft()
        if done:
            while self.queue:
                out.append(self._emit(next_obs, terminated))
                self.queue.popleft()
        return out

    def _emit(self, next_obs: np.ndarray, terminated: bool):
        ret = 0.0
        for k, (_, _, r) in enumerate(self.queue):
            ret += (self.gamma ** k) * r
        obs, action, _ = self.queue[0]
        return obs, action, ret, next_obs, terminated, self.gamma ** len(self.queue)

    def clear(self) -> None:
        self.queue.clear()


class DQNAgent:
    """Online and target Q-networks, Adam, and the TD update of the preset."""

    def __init__(self, preset: PaperPreset, obs_size: int, n_actions: int, seed: int):
        seed_everything(seed)
        self.preset = preset
        self.q = QNetwork(obs_size, n_actions, preset.hidden_sizes)
        self.target = copy.deepcopy(self.q)
        for p in self.target.parameters():
            p.requires_grad_(False)
        self._params = list(self.q.parameters())
        self._target_params = list(self.target.parameters())
        # fused: one kernel for all parameters (3x faster than the loop on one CPU core, same maths)
        self.optimizer = torch.optim.Adam(self._params, lr=preset.learning_rate, eps=preset.adam_eps, fused=True)
        self.n_actions = n_actions
        self.gradient_steps = 0

    @torch.no_grad()
    def act(self, obs: np.ndarray, epsilon: float, rng: np.random.Generator) -> np.ndarray:
        """Epsilon-greedy actions for a batch of observations (B, obs_size)."""
        q = self.q(torch.from_numpy(np.asarray(obs, np.float32)))
        greedy = q.argmax(dim=1).numpy()
        explore = rng.random(greedy.shape[0]) < epsilon
        random_actions = rng.integers(0, self.n_actions, size=greedy.shape[0])
        return np.where(explore, random_actions, greedy).astype(np.int64)

    @torch.no_grad()
    def greedy(self, obs: np.ndarray) -> tuple[int, np.ndarray]:
        """(action, q_values) for one observation, like runtime Policy.act."""
        q = self.q(torch.from_numpy(np.asarray(obs, np.float32)[None]))[0].numpy()
        return int(q.argmax()), q

    @torch.no_grad()
    def td_target(self, batch: Batch, q_next_online: torch.Tensor | None = None) -> torch.Tensor:
        """y = R + gamma^k (1 - terminated) Q_target(s', a*), a* = argmax of the target net (eq. 9)
        or, with double DQN, of the online net (`q_next_online`, computed here when not given)."""
        q_next_target = self.target(batch.next_obs)
        if self.preset.double_dqn:
            if q_next_online is None:
                q_next_online = self.q(batch.next_obs)
            next_v = q_next_target.gather(1, q_next_online.argmax(dim=1, keepdim=True)).squeeze(1)
        else:
            next_v = q_next_target.max(dim=1).values
        return batch.rewards + batch.discounts * (1.0 - batch.terminated) * next_v

    def update(self, batch: Batch | None, demo: Batch | None = None) -> dict[str, float]:
        """One gradient step on a batch (and/or demonstrations: TD on both plus DQfD's large-margin loss
        on the demonstrations, training/demos.py); then the Polyak target update."""
        p = self.preset
        n_demo = 0 if demo is None else demo.obs.shape[0]
        if demo is not None:
            batch = demo if batch is None else Batch.cat(batch, demo)
        assert batch is not None
        b = batch.obs.shape[0]
        if p.double_dqn:
            # one online forward over s and s' (cheaper than two); the s' half only picks a*
            q_both = self.q(torch.cat([batch.obs, batch.next_obs]))
            q_all = q_both[:b]
            y = self.td_target(batch, q_both[b:].detach())
        else:
            q_all = self.q(batch.obs)
            y = self.td_target(batch)
        q_sa = q_all.gather(1, batch.actions[:, None]).squeeze(1)
        loss = F.mse_loss(q_sa, y) if p.loss == "mse" else F.smooth_l1_loss(q_sa, y)
        margin_loss = torch.zeros(())
        if n_demo:
            q_demo, a_demo = q_all[b - n_demo:], batch.actions[b - n_demo:]
            margins = torch.full_like(q_demo, p.demo_margin).scatter_(1, a_demo[:, None], 0.0)
            margin_loss = ((q_demo + margins).max(dim=1).values - q_sa[b - n_demo:]).mean()
            loss = loss + p.demo_margin_weight * margin_loss
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if p.max_grad_norm > 0:
            nn.utils.clip_grad_norm_(self._params, p.max_grad_norm, foreach=True)
        self.optimizer.step()
        self.soft_update()
        self.gradient_steps += 1
        return {"loss": float(loss.detach()), "q_mean": float(q_sa.detach().mean()),
                "margin_loss": float(margin_loss.detach())}

    @torch.no_grad()
    def soft_update(self) -> None:
        """target <- tau * online + (1 - tau) * target (eq. 8 as the errata reads it)."""
        torch._foreach_lerp_(self._target_params, self._params, self.preset.tau)

    def state_dict(self) -> dict:
        return {
            "q": self.q.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "gradient_steps": self.gradient_steps,
        }

    def load_state_dict(self, d: dict) -> None:
        self.q.load_state_dict(d["q"])
        self.target.load_state_dict(d["target"])
        self.optimizer.load_state_dict(d["optimizer"])
        self.gradient_steps = int(d["gradient_steps"])
