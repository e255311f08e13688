"""Classical reactive controllers over the same observation and action table as the learned policy.

Both see exactly what the network sees (the contract's 181 bins, right to left, and the goal's
normalised distance and heading) and choose one of the same discrete (v, omega) actions, so
`lidarpilot evaluate --policy dwa` compares the DQN with what a user would otherwise pick.

- DWA (Fox, Burgard, Thrun 1997, restricted to the action table): roll each action's arc forward over
  a horizon, reject arcs that come within a safety margin of a lidar point, score the rest by goal
  heading, clearance and progress.
- DWA2 (`dwa2`): the same with a two-stage look-ahead: every action for 0.6 s, then every action for
  1.2 s; an action scores its best continuation and is rejected when none is clear. Plain DWA can pick an
  arc that is clear yet ends where every next move is blocked; looking one decision further catches
  most of those (500 unseen arenas, seeds 0-499: 0.994 success against DWA's 0.988). It is the DQfD
  teacher of the `dqfd` preset.
- VFH (Borenstein and Koren 1991, simplified): a direction is free when a robot-wide corridor along it
  is clear for a look-ahead distance; steer to the free direction nearest the goal, i.e. the action
  whose turn rate best matches it.

Points behind the robot are unknown (the field of view is 180 deg), as they are for the network.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.contract import PolicyContract

__all__ = ["BASELINES", "DWAPolicy", "VFHPolicy", "make_baseline", "decode_observation"]


def decode_observation(obs: np.ndarray, contract: PolicyContract) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(angles_rad, ranges_m, goal_distance_m, goal_heading_rad) from one observation vector."""
    spec = contract.observation
    o = np.asarray(obs, dtype=np.float64).ravel()
    if o.shape[0] != spec.obs_size:
        raise ValueError(f"observation has {o.shape[0]} entries, the contract says {spec.obs_size}")
    ranges = spec.min_range_m + o[: spec.n_bins] * (spec.max_range_m - spec.min_range_m)
    angles = np.radians(np.asarray(spec.bin_centres_deg()))
    goal_d = float(o[spec.n_bins]) * spec.max_goal_distance_m
    goal_h = float(o[spec.n_bins + 1]) * math.pi
    return angles, ranges, goal_d, goal_h


@dataclass
class DWAPolicy:
    """Dynamic-window approach over the discrete action table."""

    contract: PolicyContract
    robot_radius_m: float = 0.177
    """Kobuki footprint (sim.body.robot.RobotParams)."""
    safety_margin_m: float = 0.05
    """Arcs closer than radius + this to any lidar point are rejected."""
    horizon_s: float = 1.2
    """How far ahead each arc is rolled out."""
    dt_s: float = 0.1
    w_heading: float = 1.0
    """Weight of the goal heading at the arc's end (1 = facing the goal)."""
    w_clearance: float = 0.6
    """Weight of the arc's clearance (capped at clearance_cap_m, normalised)."""
    w_progress: float = 1.5
    """Weight of the reduction in goal distance along the arc (normalised by the arc length)."""
    clearance_cap_m: float = 0.6

    second_stage_s: float = 0.0
    """0: plain DWA, one arc per action. > 0: a two-stage look-ahead ('dwa2'): each action's arc over
    horizon_s is followed by every action's arc over this long, and an action is scored by its best
    continuation, so it is kept only if some second move is still clear after it (a plain arc can be
    clear and still end where every next move is blocked, e.g. nosing into a corner)."""

    def __post_init__(self) -> None:
        vs, ws = self.contract.actions.v_m_s, self.contract.actions.omega_rad_s
        first = [_arc(v, w, self.horizon_s, self.dt_s) for v, w in zip(vs, ws)]
        self._paths: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, float]] = []
        for i, (x1, y1, th1) in enumerate(first):
            length1 = vs[i] * self.horizon_s
            if self.second_stage_s <= 0:
                self._paths.append((i, x1, y1, th1, length1))
                continue
            c, s = math.cos(th1[-1]), math.sin(th1[-1])
            for v, w in zip(vs, ws):
                x2, y2, th2 = _arc(v, w, self.second_stage_s, self.dt_s)
                self._paths.append((i, np.concatenate([x1, x1[-1] + c * x2 - s * y2]),
                                    np.concatenate([y1, y1[-1] + s * x2 + c * y2]),
                                    np.concatenate([th1, th1[-1] + th2]), length1 + v * self.second_stage_s))
        # progress is scored per the fastest path's length, not per each path's own: with every action at one
        # speed (the paper's table) that is the same ranking; with slow actions, rotations in place and a stop
        # (the indoor tables) a path's own length would reward crawling (measured: dwa2 stalls on indoor10)
        fastest_m = max(p[4] for p in self._paths)
        self._paths = [(i, x, y, th, fastest_m) for i, x, y, th, _ in self._paths]

    def act(self, obs: np.ndarray) -> tuple[int, np.ndarray]:
        angles, ranges, goal_d, goal_h = decode_observation(obs, self.contract)
        spec = self.contract.observation
        near = ranges < spec.max_range_m - 1e-6
        px, py = ranges[near] * np.cos(angles[near]), ranges[near] * np.sin(angles[near])
        gx, gy = goal_d * math.cos(goal_h), goal_d * math.sin(goal_h)
        n_actions = self.contract.actions.n
        scores = np.full(n_actions, -np.inf)
        clear_all = np.full(n_actions, -np.inf)
        for i, x, y, th, length in self._paths:
            if px.size:
                d = np.hypot(x[:, None] - px[None, :], y[:, None] - py[None, :]).min(axis=1)
                clearance = float(d.min()) - self.robot_radius_m
            else:
                clearance = self.clearance_cap_m
            clear_all[i] = max(clear_all[i], clearance)
            # stop early at the goal: only the part of the path before reaching it matters
            dg = np.hypot(gx - x, gy - y)
            k = int(np.argmax(dg < self.contract.goal_radius_m)) if (dg < self.contract.goal_radius_m).any() \
                else len(x) - 1
            if px.size and k < len(x) - 1:
                clearance = float(d[: k + 1].min()) - self.robot_radius_m
            if clearance < self.safety_margin_m:
                continue
            bearing = math.atan2(gy - y[k], gx - x[k]) - th[k]
            bearing = (bearing + math.pi) % (2 * math.pi) - math.pi
            heading = 1.0 - abs(bearing) / math.pi
            progress = (goal_d - float(dg[k])) / max(length, 1e-6)
            scores[i] = max(scores[i], self.w_heading * heading
                            + self.w_clearance * min(clearance, self.clearance_cap_m) / self.clearance_cap_m
                            + self.w_progress * progress)
        if not np.isfinite(scores).any():  # every path blocked: turn towards the most open one
            return int(np.argmax(clear_all)), clear_all
        return int(np.argmax(scores)), scores


def _arc(v: float, w: float, duration_s: float, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses (x, y, theta) every dt_s along a constant (v, omega) arc from the origin, robot frame."""
    t = np.arange(1, int(round(duration_s / dt_s)) + 1) * dt_s
    if abs(w) < 1e-9:
        return v * t, np.zeros_like(t), np.zeros_like(t)
    return v / w * np.sin(w * t), v / w * (1 - np.cos(w * t)), w * t


@dataclass
class VFHPolicy:
    """Vector-field-histogram style steering over the discrete action table."""

    contract: PolicyContract
    robot_radius_m: float = 0.177
    safety_margin_m: float = 0.08
    lookahead_m: float = 0.8
    """A direction is free when a corridor of the robot's width is clear this far along it."""
    gain: float = 2.0
    """Desired turn rate = gain * (chosen direction), rad/s per rad."""

    def act(self, obs: np.ndarray) -> tuple[int, np.ndarray]:
        angles, ranges, goal_d, goal_h = decode_observation(obs, self.contract)
        spec = self.contract.observation
        near = ranges < spec.max_range_m - 1e-6
        px, py = ranges[near] * np.cos(angles[near]), ranges[near] * np.sin(angles[near])
        half = self.robot_radius_m + self.safety_margin_m
        look = min(self.lookahead_m, max(goal_d, 0.3))
        free = np.ones(angles.size, bool)
        if px.size:
            c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
            along = px[None, :] * c + py[None, :] * s  # (directions, points)
            across = -px[None, :] * s + py[None, :] * c
            blocked = (along > 0) & (along < look + half) & (np.abs(across) < half)
            free = ~blocked.any(axis=1)
        omegas = np.asarray(self.contract.actions.omega_rad_s)
        if free.any():
            target = angles[free][np.argmin(np.abs(angles[free] - goal_h))]
            if abs(goal_h) > math.pi / 2 and free[0 if goal_h < 0 else -1]:
                target = goal_h  # goal behind: turn on the spot-ish towards it
            desired = self.gain * target
        else:
            # everything blocked: turn to the side with more room
            desired = omegas.max() if ranges[angles > 0].mean() > ranges[angles < 0].mean() else omegas.min()
        cost = np.abs(omegas - desired)
        return int(np.argmin(cost)), -cost


BASELINES = ("dwa", "dwa2", "vfh")


def make_baseline(name: str, contract: PolicyContract):
    """'dwa', 'dwa2' (DWA with a two-stage look-ahead: 0.6 s, then 1.2 s) or 'vfh' over the given contract."""
    if name == "dwa":
        return DWAPolicy(contract)
    if name == "dwa2":
        return DWAPolicy(contract, horizon_s=0.6, second_stage_s=1.2)
    if name == "vfh":
        return VFHPolicy(contract)
    raise ValueError(f"unknown baseline {name!r} (choose one of {', '.join(BASELINES)})")
