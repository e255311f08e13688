"""Training presets: every hyperparameter in one documented dataclass per preset, "paper" first.

Each field's docstring says where its value comes from: the paper or its errata (docs/paper.md; the
errata win where the two differ), or, where the paper is silent, the practice it cites or our own
measurements (docs/training.md). A preset is a frozen dataclass; change a
value with `dataclasses.replace(get_preset("paper"), learning_rate=3e-4)` or `--set learning_rate=3e-4`
on the command line, and the checkpoint and the exported ONNX file record every value used.

Presets:
- `paper`: the paper as the errata read it (plain DQN, MSE, Polyak target, lr 1e-4, batch 32).
- `fast`: the same network, task and reward, trained the way current practice would (double DQN, Huber
  loss, 3-step returns, reward scaling, larger batch and learning rate, several envs in parallel).
- `robust`: `fast` plus domain randomisation of the lidar and the base, for the real device.
- `dqfd`: `fast` seeded with demonstrations of the DWA controller (Deep Q-learning from Demonstrations).
- `indoor`: `dqfd` with an action table beyond the paper's (ACTION_TABLES["indoor10"]: the paper's five, two slow
  turns, two rotations in place and a stop), taught by dwa2; chosen by measurement (docs/training.md, "Action
  tables").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from runtime.body import BODIES
from runtime.contract import DECISION_WINDOWS
from runtime.lidar.profiles import PROFILES
from training.baselines import BASELINES

__all__ = ["PaperPreset", "FastPreset", "RobustPreset", "DqfdPreset", "IndoorPreset", "PRESETS", "ACTION_TABLES",
           "get_preset", "preset_from_dict"]

ACTION_TABLES: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "paper5": ((0.3,) * 5, (1.5, 0.75, 0.0, -0.75, -1.5)),
    "rot8": ((0.3,) * 5 + (0.0,) * 3, (1.5, 0.75, 0.0, -0.75, -1.5, 1.5, 0.0, -1.5)),
    "grid9": ((0.3,) * 3 + (0.15,) * 3 + (0.0,) * 3, (1.5, 0.0, -1.5) * 3),
    "indoor15": ((0.3,) * 5 + (0.15,) * 5 + (0.0,) * 5, (1.5, 0.75, 0.0, -0.75, -1.5) * 3),
    "indoor10": ((0.3,) * 5 + (0.15, 0.15, 0.0, 0.0, 0.0), (1.5, 0.75, 0.0, -0.75, -1.5, 0.75, -0.75, 1.5, 0.0, -1.5)),
}
"""(v_m_s, omega_rad_s) of the candidate action tables measured in docs/training.md ("Action tables"): the paper's
five; the paper's plus two rotations in place and a stop; v in {0.3, 0.15, 0} x omega in {1.5, 0, -1.5}; the
same speeds x the paper's five turn rates; and the paper's five plus slow turns (0.15 m/s, +-0.75 rad/s), rotations
in place (+-1.5 rad/s) and a stop, the `indoor` preset's (the measurement's best). Action order is fixed: a model's
outputs are in table order. A v = 0 entry is a rotation in place, (0, 0) a stop (runtime/supervisor.py
sends both at once). Every rate is within the Kobuki's limits (runtime/body.py: 0.7 m/s, 3.0 rad/s) and the
supervisor's defaults (0.5 m/s, 2.0 rad/s)."""


@dataclass(frozen=True)
class PaperPreset:
    """The paper's DQN (section 3.2 and 4) as docs/paper.md reads it."""

    name: str = "paper"
    """Preset name, recorded in checkpoints and model files."""

    # --- network -------------------------------------------------------------------------------
    hidden_sizes: tuple[int, ...] = (124, 124)
    """Two fully connected ReLU layers of 124 units (paper 3.2, Figure 2)."""
    # --- optimisation --------------------------------------------------------------------------
    learning_rate: float = 1e-4
    """Adam learning rate (paper 4: l = 0.0001; the optimiser is not named, Adam per the errata)."""
    adam_eps: float = 1e-8
    """Adam epsilon (torch default; the paper is silent)."""
    batch_size: int = 32
    """Samples per gradient step (paper 4)."""
    gamma: float = 0.99
    """Discount factor (paper 3.2; missing from eq. 9, restored by the errata)."""
    tau: float = 0.001
    """Polyak rate, target <- tau*online + (1-tau)*target every gradient step (eq. 8 as the errata
    reads it; the paper only says tau << 1, 0.001 is the DDPG value of the same rule)."""
    loss: str = "mse"
    """TD loss: 'mse' (eq. 9) or 'huber' (smooth L1, delta 1)."""
    double_dqn: bool = False
    """Pick the bootstrap action with the online net and value it with the target net (van Hasselt
    2016). The paper's eq. 9 is plain DQN: max over the target net."""
    n_step: int = 1
    """Steps of real reward before bootstrapping (paper: 1-step TD, eq. 9)."""
    reward_scale: float = 1.0
    """Rewards are multiplied by this before learning (paper: unscaled eq. 7)."""
    max_grad_norm: float = 0.0
    """Clip the gradient's global norm to this; 0 disables (the paper does not clip)."""
    buffer_size: int = 100_000
    """Replay capacity in transitions (the paper uses a replay buffer [4] but gives no size)."""
    learning_starts: int = 2_000
    """Env steps of random actions before the first gradient step (not in the paper; ~10 episodes)."""
    train_frequency: int = 1
    """Env steps (summed over parallel envs) per gradient step (not in the paper)."""
    # --- exploration -------------------------------------------------------------------------
    epsilon_start: float = 1.0
    """Initial epsilon of the epsilon-greedy policy (standard DQN, Mnih 2015)."""
    epsilon_end: float = 0.05
    """Final epsilon (TurtleBot3 DQN example; the paper is silent)."""
    exploration_steps: int = 200_000
    """Env steps over which epsilon decays linearly (not in the paper: ~1/3 of its ~6,000 learning
    episodes' worth of steps)."""
    # --- rollouts ----------------------------------------------------------------------------
    num_envs: int = 1
    """Parallel environments in the gymnasium.vector env (paper: one simulated robot)."""
    vector_mode: str = "sync"
    """'sync' (SyncVectorEnv) or 'async' (AsyncVectorEnv); see `lidarpilot bench env`."""
    # --- task (the env; paper 3.2 eq. 7 and 4) ------------------------------------------------
    goal_radius_m: float = 0.2
    """Goal reached within this distance (errata: 0.2 m; the paper's 0.02 m is below one step)."""
    reward_mode: str = "paper"
    """'paper': eq. 7 (reward_closer / reward_not_closer); 'progress': reward_progress_per_m times the
    distance gained this step (potential-based shaping, Ng 1999: same optimal policy, no reward for
    circling). Goal and collision rewards are the same in both."""
    reward_closer: float = 1.0
    """Reward when the step ends closer to the goal (eq. 7)."""
    reward_not_closer: float = 0.0
    """Reward otherwise (eq. 7)."""
    reward_progress_per_m: float = 25.0
    """'progress' mode: reward per metre gained; ~1 per full-speed step (0.3 m/s x 1/8 s) straight at the
    goal, the scale of eq. 7's +1."""
    reward_goal: float = 200.0
    """Reward for reaching the goal; the goal then respawns and the episode goes on (eq. 7, 4)."""
    reward_collision: float = -200.0
    """Reward for a collision, which terminates the episode (eq. 7, 4)."""
    max_episode_steps: int = 200
    """Episode truncation, in decisions (paper 4: 200 move steps)."""
    v_m_s: tuple[float, ...] = (0.3, 0.3, 0.3, 0.3, 0.3)
    """Forward speed of each action (paper 3.2: constant 0.3 m/s)."""
    omega_rad_s: tuple[float, ...] = (1.5, 0.75, 0.0, -0.75, -1.5)
    """Turn rate of each action (errata: the TurtleBot DQN table, 5 actions)."""
    max_range_m: float = 3.5
    """Observation range clip (paper 4: 3.5 m)."""
    lidar_model: str = "A1M8"
    """Simulated lidar profile (runtime/lidar/profiles.py; the paper's RPLidar, A1 is the common one)."""
    lidar_mode: str = "Standard"
    """The profile's scan mode simulated (its sample rate): Standard, the legacy SCAN every model has and the
    shipped model was trained in; a device's own default is its typical mode (docs/training.md)."""
    lidar_profile: str = ""
    """A calibrated lidar profile file (`lidarpilot calibrate`, docs/calibrate.md): the simulated lidar is that
    unit (its options and beam geometry; the randomisation draws its ranges over them). "": the lidar_model's own."""
    base: str = "kobuki"
    """The base whose body is simulated (runtime/body.py: its radius, wheel track and limits) and recorded in
    the contract: 'kobuki' (the paper's TurtleBot 2) or 'arduino' (the ROSArduinoBridge reference robot), so a
    policy is trained for the robot it will drive (`--set base=arduino`)."""
    decision_window: str = "revolution"
    """When the env decides, recorded in the contract (runtime/contract.py DECISION_WINDOWS): 'revolution', at
    the start flag (every model trained before); 'fov', when the field of view's last angle has been swept
    (runtime/lidar/window.py), on data about half a revolution younger (`--set decision_window=fov`)."""
    start_clearance_m: float = 0.35
    """Starts are sampled at least this far from obstacles (robot radius ~0.18 m plus margin)."""
    goal_clearance_m: float = 0.3
    """Goals are sampled at least this far from obstacles, so each is reachable without contact."""
    min_goal_distance_m: float = 0.5
    """New goals are sampled at least this far from the robot (a goal under the robot teaches nothing)."""
    world_mix_paper_fraction: float = 0.5
    """With --world mix: fraction of episodes in the paper room; the rest in fresh random arenas."""
    # --- domain randomisation (off in the paper preset: the paper trains on one ideal sensor) -----
    dr_range_noise_scale: tuple[float, float] = (1.0, 1.0)
    """Per-episode multiplier range of the lidar model's range noise (1, 1 = its default)."""
    dr_dropout_rate: tuple[float, float] = (0.0, 0.0)
    """Per-episode range of the lidar model's dropout rate (runs of samples lost to dark surfaces);
    (0, 0) keeps the model's default (0.38, matching the recorded A1)."""
    dr_mount_yaw_error_deg: float = 0.0
    """Per-episode mount yaw error, uniform in +-this (the contract still assumes the nominal mount)."""
    dr_scan_rate_hz: tuple[float, float] = (0.0, 0.0)
    """Per-episode scan-rate range; (0, 0) keeps the lidar preset's default."""
    dr_action_latency_ms: tuple[float, float] = (0.0, 0.0)
    """Per-episode delay between a revolution's completion and its command taking effect."""
    dr_wheel_slip: float = 0.0
    """Per-episode velocity shortfall, uniform in [0, this]: the base moves (1 - slip) x the command."""
    # --- demonstrations (DQfD, Hester 2018; off in the paper preset: the paper learns from scratch) ---
    demo_policy: str = ""
    """Classical controller whose driving seeds the learner (training/demos.py): '' (none), 'dwa' or 'vfh'."""
    demo_steps: int = 0
    """Env steps of the demonstrator collected once before training (in the training world)."""
    demo_pretrain_updates: int = 0
    """Gradient steps on the demonstrations alone before the first env step (DQfD's pre-training)."""
    demo_batch_fraction: float = 0.0
    """Share of every later batch drawn from the demonstrations (the rest from the agent's replay)."""
    demo_margin: float = 0.0
    """Large-margin loss: the demonstrator's action must beat the others by this much Q (scaled rewards)."""
    demo_margin_weight: float = 1.0
    """Weight of the large-margin loss beside the TD loss (DQfD's lambda_2)."""
    # --- evaluation during training ---------------------------------------------------------------
    eval_interval_steps: int = 20_000
    """Greedy evaluation every this many env steps; the best evaluated checkpoint is kept."""
    eval_episodes: int = 50
    """One-goal episodes per greedy evaluation (fixed seeds, disjoint from `evaluate`'s)."""
    eval_worlds: tuple[str, ...] = ("paper",)
    """Worlds each greedy evaluation runs in ('paper', 'random' = unseen arenas, or a TOML path);
    the best checkpoint maximises the mean success rate over them."""
    checkpoint_interval_steps: int = 50_000
    """Save last.pt every this many env steps (also on Ctrl-C and at the end)."""

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (tuples become lists)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    def __post_init__(self) -> None:
        if self.loss not in ("mse", "huber"):
            raise ValueError(f"preset.loss must be 'mse' or 'huber', got {self.loss!r}")
        if self.reward_mode not in ("paper", "progress"):
            raise ValueError(f"preset.reward_mode must be 'paper' or 'progress', got {self.reward_mode!r}")
        if self.vector_mode not in ("sync", "async"):
            raise ValueError(f"preset.vector_mode must be 'sync' or 'async', got {self.vector_mode!r}")
        if len(self.v_m_s) != len(self.omega_rad_s):
            raise ValueError("preset.v_m_s and preset.omega_rad_s must have the same length")
        for name in ("batch_size", "buffer_size", "n_step", "num_envs", "train_frequency", "max_episode_steps",
                     "eval_episodes", "eval_interval_steps", "checkpoint_interval_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"preset.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.demo_policy not in ("", *BASELINES):
            raise ValueError(f"preset.demo_policy must be '' or one of {', '.join(BASELINES)}, "
                             f"got {self.demo_policy!r}")
        if not 0.0 <= self.demo_batch_fraction < 1.0:
            raise ValueError(f"preset.demo_batch_fraction must be in [0, 1), got {self.demo_batch_fraction!r}")
        if self.demo_margin < 0 or self.demo_steps < 0 or self.demo_pretrain_updates < 0:
            raise ValueError("preset.demo_margin, demo_steps and demo_pretrain_updates must be >= 0")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"preset.tau must be in (0, 1], got {self.tau!r}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"preset.gamma must be in [0, 1], got {self.gamma!r}")
        if self.decision_window not in DECISION_WINDOWS:
            raise ValueError(f"preset.decision_window must be one of {', '.join(DECISION_WINDOWS)}, "
                             f"got {self.decision_window!r}")
        if self.base not in BODIES:
            raise ValueError(f"preset.base must be one of {', '.join(BODIES)}, got {self.base!r}")
        if self.lidar_model not in PROFILES:
            raise ValueError(f"preset.lidar_model must be one of {', '.join(PROFILES)}, got {self.lidar_model!r}")
        if PROFILES[self.lidar_model].scan_mode(self.lidar_mode) is None:
            modes = ", ".join(m.name for m in PROFILES[self.lidar_model].scan_modes)
            raise ValueError(f"preset.lidar_mode: {self.lidar_model} has no scan mode {self.lidar_mode!r} "
                             f"(modes: {modes})")


@dataclass(frozen=True)
class FastPreset(PaperPreset):
    """Same network, task and reward as `paper`, trained with current DQN practice.

    Measured on the 2-core workstation (docs/training.md): this is the preset that reaches the
    paper-room targets within the wall-clock budget; `paper` learns, but slower and less reliably.
    """

    name: str = "fast"
    """Preset name."""
    learning_rate: float = 5e-4
    """Larger step (prototype: 3e-4 with batch 64 learnt ~2x faster than the paper's 1e-4)."""
    batch_size: int = 128
    """Larger batch: a gradient step costs little more on one core and the gradient is smoother."""
    tau: float = 0.005
    """Faster Polyak target (SB3/CleanRL continuous-control default); fine with double DQN."""
    loss: str = "huber"
    """Huber loss: robust to the +-200 terminal rewards (Mnih 2015 clips the TD error the same way)."""
    double_dqn: bool = True
    """Double DQN: removes the max-operator over-estimation that stalls plain DQN here."""
    n_step: int = 3
    """3-step returns carry the goal/collision reward back faster (Rainbow, Hessel 2018)."""
    reward_scale: float = 0.01
    """Rewards divided by 100 for learning, so Q stays O(1) inside Huber's quadratic zone."""
    reward_mode: str = "progress"
    """Potential-based progress reward: eq. 7's +1/0 pays ~0.5 per step for circling the room, a local
    optimum the paper-reward runs got stuck in (docs/training.md); this pays nothing for a loop."""
    max_grad_norm: float = 10.0
    """Gradient clipping (SB3 DQN default)."""
    buffer_size: int = 200_000
    """Larger replay: holds the whole run at this budget, so early collisions are never forgotten."""
    learning_starts: int = 5_000
    """A broader random first buffer."""
    train_frequency: int = 2
    """One gradient step per 2 env steps: balances env and network CPU on one core (measured)."""
    exploration_steps: int = 60_000
    """Decay epsilon within the first ~10% of a 15-minute run: the task needs little exploration."""
    epsilon_end: float = 0.02
    """Lower final epsilon: greedy behaviour is what is evaluated."""
    num_envs: int = 4
    """Four envs in one SyncVectorEnv: batched action selection, more diverse replay."""


@dataclass(frozen=True)
class RobustPreset(FastPreset):
    """`fast` plus domain randomisation, for a policy that survives the real A1 and Kobuki."""

    name: str = "robust"
    """Preset name."""
    dr_range_noise_scale: tuple[float, float] = (0.5, 2.0)
    """Noise between half and twice the lidar model's default (real units differ)."""
    dr_dropout_rate: tuple[float, float] = (0.2, 0.55)
    """Dropout 20-55% (docs/rplidar.md: 10-50% invalid indoors, 42-48% on the recorded A1)."""
    dr_mount_yaw_error_deg: float = 3.0
    """A hand-mounted lidar is easily 2-3 degrees off."""
    dr_scan_rate_hz: tuple[float, float] = (5.5, 8.5)
    """The A1's scan-rate range (docs/rplidar.md: datasheet 5.5 Hz, measured 7.7-8.4)."""
    dr_action_latency_ms: tuple[float, float] = (0.0, 40.0)
    """Compute + serial latency on the robot, up to 40 ms (latency budget of the runtime issue)."""
    dr_wheel_slip: float = 0.1
    """Up to 10% velocity shortfall (carpet, battery)."""
    eval_worlds: tuple[str, ...] = ("paper", "random")
    """Select the kept checkpoint on both the paper room and unseen arenas."""


@dataclass(frozen=True)
class DqfdPreset(FastPreset):
    """`fast` seeded with demonstrations of the DWA controller (DQfD, Hester 2018; training/demos.py).

    The same network, task, reward and TD learner; the demonstrations add a large-margin loss that
    starts the learner at the teacher's behaviour, from which the TD loss improves on it."""

    name: str = "dqfd"
    """Preset name."""
    demo_policy: str = "dwa"
    """The DWA baseline of `lidarpilot evaluate --policy dwa` (same bins, goal features, actions)."""
    demo_steps: int = 50_000
    """~260 multi-goal teacher episodes of the training world (~1-2 min of env time here)."""
    demo_pretrain_updates: int = 10_000
    """DQfD pre-trains for 750k steps on Atari; 10k batches of 128 pass over the 50k demos ~25 times."""
    demo_batch_fraction: float = 0.25
    """A quarter of every batch stays demonstration (DQfD keeps them in replay for the whole run)."""
    demo_margin: float = 0.1
    """In scaled-reward Q units (rewards / 100): a goal is worth 2, a step of progress ~0.01."""
    learning_starts: int = 1_000
    """The pre-trained network drives from the start; only a short uniform-random first buffer."""
    epsilon_start: float = 0.2
    """Exploration around the pre-trained policy, not from scratch."""
    exploration_steps: int = 40_000
    """Epsilon 0.2 -> 0.02 over the first 40k steps."""
    start_clearance_m: float = 0.5
    """Starts the robot can always drive out of (see EVAL_START_CLEARANCE_M)."""
    reward_collision: float = -400.0
    """Collisions cost twice a goal (measured for the first shipped run, fast preset: models/fast-v1/README.md)."""
    eval_worlds: tuple[str, ...] = ("paper", "random")
    """Select the kept checkpoint on both the paper room and unseen arenas."""
    eval_episodes: int = 100
    """100 episodes per world per evaluation: the best checkpoint is chosen on less noise."""


@dataclass(frozen=True)
class IndoorPreset(DqfdPreset):
    """`dqfd` with an action table that can rotate in place, slow down and stop (issue 14), taught by dwa2.

    The same network shape apart from the output size (one Q-value per action); the contract carries the
    table. The paper's robot could not turn in place; the Kobuki can, and the paper table's early collisions
    (goal behind the robot, an obstacle 0.5-0.7 m away) are what the slower and in-place actions avoid."""

    name: str = "indoor"
    """Preset name."""
    v_m_s: tuple[float, ...] = ACTION_TABLES["indoor10"][0]
    """The paper's five at 0.3 m/s, two slow turns at 0.15 m/s, two rotations in place and a stop at 0: of the
    tables measured, the one the dwa2 teacher succeeds most with, without a collision (docs/training.md)."""
    omega_rad_s: tuple[float, ...] = ACTION_TABLES["indoor10"][1]
    """+-1.5, +-0.75, 0 at 0.3 m/s (the paper's); +-0.75 at 0.15 m/s; +-1.5 and 0 (the stop) in place."""
    demo_policy: str = "dwa2"
    """The two-stage DWA over the same table (training/baselines.py), the strongest classical controller here. On
    a table with slow and v = 0 actions it must score progress per the fastest path, not per metre, or it stalls
    (docs/training.md, "Action tables")."""


PRESETS: dict[str, type[PaperPreset]] = {"paper": PaperPreset, "fast": FastPreset, "robust": RobustPreset,
                                         "dqfd": DqfdPreset, "indoor": IndoorPreset}


def get_preset(name: str, **overrides: Any) -> PaperPreset:
    """The preset called `name`, with field overrides; unknown names or fields raise ValueError."""
    try:
        cls = PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None
    fields = {f.name: f for f in dataclasses.fields(cls)}
    bad = [k for k in overrides if k not in fields]
    if bad:
        raise ValueError(f"preset {name!r} has no field(s) {', '.join(bad)}")
    return cls(**{k: _coerce(cls(), k, v) for k, v in overrides.items()})


def preset_from_dict(d: dict[str, Any]) -> PaperPreset:
    """Rebuild a preset from `to_dict()` output (e.g. from a checkpoint)."""
    d = dict(d)
    name = d.pop("name", "paper")
    cls = PRESETS.get(name, PaperPreset)
    known = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: _coerce(cls(), k, v) for k, v in d.items() if k in known})


def parse_override(text: str) -> tuple[str, Any]:
    """'field=value' -> (field, value) with value parsed as a Python literal when possible."""
    import ast

    if "=" not in text:
        raise ValueError(f"override {text!r} must look like field=value")
    key, raw = text.split("=", 1)
    try:
        value: Any = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw
    return key.strip(), value


_TRUE = ("true", "yes", "on", "1")
_FALSE = ("false", "no", "off", "0")


def _as_bool(key: str, value: Any) -> bool:
    """A bool field's value: a bool, 0 / 1, or true/false, yes/no, on/off (any case, e.g. from --set).

    bool(value) would turn the string 'false' into True, so anything else is an error naming the field."""
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in _TRUE + _FALSE:
        return value.strip().lower() in _TRUE
    raise ValueError(f"preset.{key} must be true or false, got {value!r}")


def _coerce(default_obj: PaperPreset, key: str, value: Any) -> Any:
    """The value for field `key`, of the type its default has: lists become tuples, ints floats, true/false text
    bools; anything else (text for a number, a number for text, a float for a count) is an error naming the
    field, so `--set learning_rate=fast` fails at once instead of deep inside training."""
    default = getattr(default_obj, key)
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"preset.{key} must be a list, got {value!r}")
        return tuple(value)
    if isinstance(default, bool):
        return _as_bool(key, value)
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"preset.{key} must be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"preset.{key} must be a number, got {value!r}")
        return float(value)
    if isinstance(default, str) and not isinstance(value, str):
        raise ValueError(f"preset.{key} must be text, got {value!r}")
    return value

