"""The paper's task as a Gymnasium env: one step = one lidar revolution of the driver-faithful model.

Timing is the robot's: the action chosen on revolution k drives the base while revolution k+1 is
measured (optionally after an action latency), and the observation is built from revolution k+1 by
`runtime.observation.build_observation`, the very function the robot daemon calls, with the pose at the
revolution's completion and the goal. A "revolution" is the contract's `decision_window`: 'revolution' ends
at the start flag (`Simulation.next_revolution`); 'fov' ends when the field of view's last angle has been
swept (`Simulation.next_window`, the robot reader's rule in runtime/lidar/window.py), the 360 degrees of
samples before that, so the network reads data about half a revolution old instead of most of one.

Task (paper eq. 7, docs/paper.md): +reward_goal when the robot comes within goal_radius_m of the goal
(the goal then respawns and the episode goes on), reward_collision on a collision (terminated),
reward_closer when the step ends closer to the goal, reward_not_closer otherwise (reward_mode 'paper';
'progress' pays reward_progress_per_m per metre gained instead); max_episode_steps truncates. With
`one_goal=True` (evaluation), reaching the goal terminates the episode instead.

The supervisor's `lidar_blind` rule (runtime/stops.py `is_blind`) holds here too: an action chosen on a
revolution with fewer valid returns than the device profile's floor is not driven; the base is commanded
to stop for that step instead (counted in info's `blind_stops`), as the daemon would. So a policy never
learns that a covered lens, or nothing in range, is open space to drive through.

Worlds: 'paper', a TOML path, 'random:SEED' (one fixed arena), 'random' (a fresh arena every episode)
or 'mix' (the paper room or a fresh arena, per episode); the indoor families alike: 'rooms:SEED' one fixed
world, 'rooms' a fresh one every episode (corridor, clutter, maze, crowd too; docs/worlds.md). In a world
of these families, or any with walls or movers, the start and goal come from `World.sample_start_goal`: the
goal reachable at the robot's radius (a grid path search, sim/world/reachability.py), up to 6 m away, often
behind a wall; info's `shortest_path_m` is that path's length (there only). Training arenas are drawn
with seeds below 2**32; with `arena_seed_base` set (evaluation), the arena of an episode reset with seed s
is `random_world(arena_seed_base + s)` (for a family F, world F:(arena_seed_base + s)), so evaluation arenas
are unseen by construction when the base is >= 2**32 (EVAL_ARENA_SEED_BASE).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from runtime.contract import ActionTable, ObservationSpec, PolicyContract
from runtime.lidar.profiles import get_profile
from runtime.lidar.revolution import Revolution
from runtime.lidar.window import FovWindow
from runtime.observation import build_observation, goal_features, observation_bounds
from runtime.stops import is_blind
from sim.body.robot import RobotParams
from sim.body.simulation import Simulation
from sim.lidar.model import LidarOptions
from sim.world.reachability import sample_goal
from sim.world.world import World, WorldError, family_names, family_world, load_world
from training.presets import PaperPreset

__all__ = [
    "LidarNavEnv",
    "EVAL_ARENA_SEED_BASE",
    "TRAIN_ARENA_SEEDS",
    "contract_from_preset",
    "make_env",
    "make_vector_env",
]

TRAIN_ARENA_SEEDS = 2**32
"""Training draws random-arena seeds in [0, this)."""
MAX_GOAL_DISTANCE_M = 6.0
"""In a world with walls or movers, goals are drawn up to this far (straight line) from the start."""
EVAL_ARENA_SEED_BASE = 2**40
"""`evaluate` uses arenas random_world(EVAL_ARENA_SEED_BASE + episode seed): never a training arena."""
TRAIN_EVAL_ARENA_SEED_BASE = 2**41
"""Greedy evaluation during training uses its own arenas (checkpoint selection never sees evaluate's)."""


def _calibrated_lidar(preset: PaperPreset):
    """(LidarProfile, LidarOptions) of the preset's calibrated lidar profile file, or (None, None) without one.

    An empty `lidar_profile` (the default, and what runs saved before it existed load with) has none.
    ValueError (one line, naming the file and key) for a file that cannot be used or whose base is not the
    preset's lidar_model."""
    path = preset.lidar_profile
    if not path:
        return None, None
    from sim.lidar.calibrated import load_lidar_profile

    profile, options = load_lidar_profile(path)
    if profile.name != preset.lidar_model:
        raise ValueError(f"{path}: [lidar] base: {profile.name}, but the preset simulates a {preset.lidar_model}")
    return profile, options


def contract_from_preset(preset: PaperPreset) -> PolicyContract:
    """The observation/action contract a policy trained with this preset runs under: the lidar trained on
    is the preset's profile in its scan mode (the contract takes that mode's sample rate and the device's
    range from the profile)."""
    lidar = get_profile(preset.lidar_model)
    lo, hi = lidar.scan_rate_range_hz
    return PolicyContract(
        observation=ObservationSpec(max_range_m=preset.max_range_m, min_range_m=lidar.min_range_m),
        actions=ActionTable(v_m_s=preset.v_m_s, omega_rad_s=preset.omega_rad_s),
        decision_rate_hz=round((lo + hi) / 2, 3),
        lidar_model=preset.lidar_model,
        lidar_mode=preset.lidar_mode,
        goal_radius_m=preset.goal_radius_m,
        base_kind=preset.base,
        decision_window=preset.decision_window,
    )


class LidarNavEnv(gym.Env[np.ndarray, np.int64]):
    """Reach goals in a world without collisions, from the lidar bins and goal features.

    Observation: float32[183] (the runtime contract: 181 bins right to left, goal distance, heading).
    Action: Discrete(n) indexes the preset's (v, omega) table.
    terminated: a collision (or, with one_goal, reaching the goal). truncated: max_episode_steps reached.
    info: pose, goal, goals_reached, collision, distance_m, path_length_m, start_goal_distance_m,
    is_success (at least one goal reached), world (its name), blind_stops (steps of this episode whose
    action was replaced by a stop: the revolution it was chosen on was blind).

    The simulated lidar is the preset's `lidar_model` in its `lidar_mode`. `contract` (evaluation of a
    model on another lidar than its own) builds the observations for that contract instead of the
    preset's: the network sees what it was trained to read, from the samples of the device simulated.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        world: str = "paper",
        preset: PaperPreset | None = None,
        *,
        one_goal: bool = False,
        arena_seed_base: int | None = None,
        domain_randomisation: bool = True,
        contract: PolicyContract | None = None,
    ) -> None:
        self.preset = preset or PaperPreset()
        self.world_spec = str(world)
        self.one_goal = bool(one_goal)
        self.arena_seed_base = arena_seed_base
        self.domain_randomisation = bool(domain_randomisation)
        self.contract = contract or contract_from_preset(self.preset)
        self.spec_obs: ObservationSpec = self.contract.observation
        self.actions: ActionTable = self.contract.actions
        self.min_valid_returns = get_profile(self.preset.lidar_model).min_valid_returns_for(self.preset.lidar_mode)
        """The lidar_blind floor: the simulated device's in its mode (the daemon's default,
        lidar.min_valid_returns = 0)."""
        self.lidar_profile, self.lidar_profile_options = _calibrated_lidar(self.preset)
        """A calibrated device (the preset's `lidar_profile` file, docs/calibrate.md): its LidarProfile (the beam
        geometry) and LidarOptions, the base the randomisation draws around; (None, None) for the default."""
        self.blind_stops = 0
        self.robot_radius_m = RobotParams.for_base(self.preset.base).radius_m
        self.shortest_path_m = math.nan
        """The shortest path to the goal at the robot's radius, in a world with walls or movers (else NaN)."""
        self._fixed_world: World | None = None
        self._fresh_family = "random" if self.world_spec == "mix" else self.world_spec
        """The family a fresh world is drawn from every episode ('random' for 'mix')."""
        if self.world_spec != "mix" and self.world_spec not in family_names():
            self._fixed_world = load_world(self.world_spec)
        self._paper_world = load_world("paper") if self.world_spec == "mix" else None
        low, high = observation_bounds(self.spec_obs)
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float32)
        self.action_space = spaces.Discrete(self.actions.n)
        self.sim: Simulation | None = None
        self.world: World | None = None
        self.last_revolution: Revolution | None = None
        """The revolution the latest observation was built from (raw samples, for the runtime's shield)."""
        self.last_data_age_ms = math.nan
        """Age at the decision of the oldest sample of that revolution in the field of view (the daemon
        report's data_age_ms); NaN with none."""
        self.last_data_age_rev = math.nan
        """... as a fraction of that revolution's duration."""
        self._reset_seed: int | None = None

    # -- episode set-up ---------------------------------------------------------------------------
    def _choose_world(self) -> World:
        if self._fixed_world is not None:
            return self._fixed_world
        if self.world_spec == "mix" and self.np_random.random() < self.preset.world_mix_paper_fraction:
            assert self._paper_world is not None
            return self._paper_world
        if self.arena_seed_base is not None and self._reset_seed is not None:
            return family_world(self._fresh_family, self.arena_seed_base + self._reset_seed)
        return family_world(self._fresh_family, int(self.np_random.integers(TRAIN_ARENA_SEEDS)))

    def _walled(self) -> bool:
        """Starts and goals drawn by reachability (a world with walls or movers, or of an indoor family:
        clutter has neither), not by clearance alone as in the paper room and the random arenas."""
        w = self.world
        return w is not None and bool(w.walls or w.movers or w.name.split(":")[0] in family_names()[1:])

    def _lidar_options(self) -> tuple[LidarOptions, float]:
        """Per-episode lidar options and action latency (s) from the preset's randomisation ranges."""
        p, rng = self.preset, self.np_random
        base = self.lidar_profile_options or LidarOptions()
        if not self.domain_randomisation:
            return base, 0.0
        kw: dict[str, Any] = {}
        lo, hi = p.dr_range_noise_scale
        if (lo, hi) != (1.0, 1.0):
            kw["range_noise_scale"] = float(rng.uniform(lo, hi))
        lo, hi = p.dr_dropout_rate
        if hi > 0:
            kw["dropout_rate"] = float(rng.uniform(lo, hi))
        if p.dr_mount_yaw_error_deg > 0:
            kw["mount_yaw_error_deg"] = float(rng.uniform(-p.dr_mount_yaw_error_deg, p.dr_mount_yaw_error_deg))
        lo, hi = p.dr_scan_rate_hz
        if hi > 0:
            kw["scan_rate_range_hz"] = (float(lo), float(hi))
            kw["scan_rate_hz"] = None  # drawn from the range, also where a calibrated profile fixes it
        lo, hi = p.dr_action_latency_ms
        latency_s = float(rng.uniform(lo, hi)) * 1e-3 if hi > 0 else 0.0
        return dataclasses.replace(base, **kw), latency_s

    def _sample_goal(self, x: float, y: float) -> tuple[float, float]:
        assert self.world is not None
        p = self.preset
        if self._walled():
            goal, self.shortest_path_m = sample_goal(self.world, self.np_random, (x, y), self.robot_radius_m,
                                                     MAX_GOAL_DISTANCE_M, p.min_goal_distance_m)
            return goal
        best, best_d = None, -1.0
        for _ in range(200):
            g = self.world.sample_free_point(self.np_random, p.goal_clearance_m)
            d = math.hypot(g[0] - x, g[1] - y)
            if d >= p.min_goal_distance_m:
                return g
            if d > best_d:
                best, best_d = g, d
        assert best is not None
        return best

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode. options: 'start_pose' (x, y, yaw) and/or 'goal' (x, y) override sampling."""
        super().reset(seed=seed)
        self._reset_seed = seed
        options = options or {}
        p = self.preset
        self.world = self._choose_world()
        self.shortest_path_m = math.nan
        try:
            if self._walled() and "start_pose" not in options:
                sg = self.world.sample_start_goal(self.np_random, self.robot_radius_m, MAX_GOAL_DISTANCE_M,
                                                  p.min_goal_distance_m, start_clearance_m=p.start_clearance_m)
                start = sg.start_pose
                if "goal" not in options:
                    self.goal, self.shortest_path_m = sg.goal, sg.path_length_m
            else:
                start = tuple(float(v) for v in options["start_pose"]) if "start_pose" in options else \
                    self.world.sample_free_pose(self.np_random, p.start_clearance_m)
        except WorldError as e:
            raise WorldError(f"{e} (start pose)") from None
        if "goal" in options:
            self.goal = tuple(float(v) for v in options["goal"])
        elif not (self._walled() and "start_pose" not in options):
            self.goal = self._sample_goal(start[0], start[1])
        lidar_opts, self._latency_s = self._lidar_options()
        self._slip = float(self.np_random.uniform(0.0, p.dr_wheel_slip)) \
            if self.domain_randomisation and p.dr_wheel_slip > 0 else 0.0
        self.sim = Simulation(
            self.world,
            start,
            lidar_model=p.lidar_model,
            lidar_mode=p.lidar_mode,
            lidar_mount_yaw_deg=self.spec_obs.mount_yaw_deg,
            seed=int(self.np_random.integers(2**31)),
            lidar_options=lidar_opts,
            robot_params=RobotParams.for_base(p.base),
        )
        if self.lidar_profile is not None:
            self.sim.lidar.profile = self.lidar_profile  # the calibrated unit's beam geometry
        self.steps = 0
        self.goals_reached = 0
        self.blind_stops = 0
        self.path_length_m = 0.0
        self.start_pose = start
        self.start_goal_distance_m = math.hypot(self.goal[0] - start[0], self.goal[1] - start[1])
        obs = self._observe()
        self._dist = self.sim.distance_to(self.goal)
        return obs, self._info(collision=False)

    # -- stepping ---------------------------------------------------------------------------------
    def _observe(self) -> np.ndarray:
        assert self.sim is not None
        fov = self.fov_window()
        rev = self.sim.next_window(fov) if self.contract.decision_window == "fov" else self.sim.next_revolution()
        self.last_revolution = rev
        self.last_data_age_ms = fov.data_age_ms(rev.t_s[fov.contains(rev.angle_deg)], rev.t_complete_s)
        period_s = rev.t_complete_s - float(rev.t_s[0]) + self.sim.lidar.sample_period_s if len(rev) else math.nan
        self.last_data_age_rev = self.last_data_age_ms / 1000.0 / period_s
        return build_observation(rev.angle_deg, rev.distance_mm, rev.quality, self.sim.pose, self.goal,
                                 self.spec_obs)

    def fov_window(self) -> FovWindow:
        """The contract's field of view as a decision window (runtime/lidar/window.py) for the simulated
        device: its beam geometry sets the close margin, as the robot's reader takes its device's. The mount is
        the contract's (what the robot is configured with)."""
        assert self.sim is not None
        return FovWindow.for_spec(self.spec_obs, profile=self.sim.lidar.profile)

    def decision_window(self) -> FovWindow | None:
        """The window the contract decides on (None: the revolution, at the start flag)."""
        return self.fov_window() if self.contract.decision_window == "fov" else None

    def _apply(self, v: float, w: float) -> None:
        """Command (v, w) (after the episode's action latency, the previous command still in force)."""
        assert self.sim is not None
        if self._latency_s > 0:
            # The samples of the latency window belong to the revolution (or decision window) being measured.
            self.sim.advance_held(self._latency_s)
        k = 1.0 - self._slip
        self.sim.set_command(v * k, w * k)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        assert self.sim is not None, "call reset() before step()"
        a = int(action)
        if not 0 <= a < self.actions.n:
            raise ValueError(f"action must be in [0, {self.actions.n}), got {action!r}")
        return self._step(*self.actions.command(a))

    def stop_step(self) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One revolution with the base commanded to stop: what the runtime's supervisor sends when no
        action is safe (`lidarpilot evaluate --shield`). Not an action of the policy's table."""
        assert self.sim is not None, "call reset() before stop_step()"
        return self._step(0.0, 0.0)

    def _step(self, v: float, w: float) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        p = self.preset
        if self.last_revolution is not None and is_blind(self.last_revolution, self.min_valid_returns):
            if (v, w) != (0.0, 0.0):
                self.blind_stops += 1
            v, w = 0.0, 0.0
        prev_pose = self.sim.pose
        prev_collisions = self.sim.collisions
        prev_mover = self.sim.collisions_mover
        self._apply(v, w)
        obs = self._observe()
        pose = self.sim.pose
        self.path_length_m += math.hypot(pose[0] - prev_pose[0], pose[1] - prev_pose[1])
        self.steps += 1
        d = self.sim.distance_to(self.goal)
        collision = self.sim.collisions > prev_collisions or self.sim.in_collision
        collision_mover = collision and (self.sim.collisions_mover > prev_mover or self.sim.in_collision_mover)
        terminated = False
        if collision:
            reward = p.reward_collision
            terminated = True
        elif d < p.goal_radius_m:
            reward = p.reward_goal
            self.goals_reached += 1
            if self.one_goal:
                terminated = True
            else:
                self.goal = self._sample_goal(pose[0], pose[1])
                d = self.sim.distance_to(self.goal)
                # the observation must show the new goal
                obs[self.spec_obs.n_bins:] = goal_features(pose, self.goal, self.spec_obs)
        elif p.reward_mode == "progress":
            reward = p.reward_progress_per_m * (self._dist - d)
        elif d < self._dist:
            reward = p.reward_closer
        else:
            reward = p.reward_not_closer
        self._dist = d
        truncated = (not terminated) and self.steps >= p.max_episode_steps
        return obs, float(reward), bool(terminated), bool(truncated), \
            self._info(collision=collision, collision_mover=collision_mover)

    def _info(self, *, collision: bool, collision_mover: bool = False) -> dict[str, Any]:
        assert self.sim is not None and self.world is not None
        extra = {"shortest_path_m": float(self.shortest_path_m)} if math.isfinite(self.shortest_path_m) else {}
        return extra | {
            "pose": np.asarray(self.sim.pose, dtype=np.float64),
            "goal": np.asarray(self.goal, dtype=np.float64),
            "goals_reached": self.goals_reached,
            "is_success": self.goals_reached > 0,
            "collision": bool(collision),
            "collision_mover": bool(collision_mover),
            "distance_m": float(self.sim.distance_to(self.goal)),
            "path_length_m": float(self.path_length_m),
            "start_goal_distance_m": float(self.start_goal_distance_m),
            "steps": self.steps,
            "world": self.world.name,
            "blind_stops": self.blind_stops,
        }


def make_env(
    world: str,
    preset: PaperPreset,
    *,
    one_goal: bool = False,
    arena_seed_base: int | None = None,
    domain_randomisation: bool = True,
):
    """A thunk for gymnasium.vector (picklable, so AsyncVectorEnv can use it)."""
    return _EnvThunk(world, preset, one_goal, arena_seed_base, domain_randomisation)


class _EnvThunk:
    def __init__(self, world, preset, one_goal, arena_seed_base, domain_randomisation):
        self.args = (world, preset, one_goal, arena_seed_base, domain_randomisation)

    def __call__(self) -> LidarNavEnv:
        world, preset, one_goal, base, dr = self.args
        return LidarNavEnv(world, preset, one_goal=one_goal, arena_seed_base=base, domain_randomisation=dr)


def make_vector_env(
    world: str, preset: PaperPreset, num_envs: int | None = None, mode: str | None = None
) -> gym.vector.VectorEnv:
    """`num_envs` training envs in a Sync/AsyncVectorEnv with same-step autoreset (final_obs in info)."""
    n = num_envs or preset.num_envs
    mode = mode or preset.vector_mode
    fns = [make_env(world, preset) for _ in range(n)]
    if mode == "async":
        return gym.vector.AsyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
                                         context="fork")
    if mode == "sync":
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    raise ValueError(f"vector mode must be 'sync' or 'async', got {mode!r}")
