"""Evaluation: seeded one-goal episodes of any policy (`act(obs) -> (action, q_values)`), with metrics.

`lidarpilot evaluate --model FILE.onnx` runs the exported file through the runtime's own loader
(runtime.policy.Policy: the artifact the robot runs, its contract read from the file), so the numbers
describe what ships. `--policy dwa` runs the classical controller (training/baselines.py) on the same
seeds, world and action table.

Episode i is `env.reset(seed=seed + i)` with `one_goal=True` and the 200-step limit, so every policy
meets the same start, goal (and, for 'random', the same arena random_world(EVAL_ARENA_SEED_BASE + seed
+ i), never one used in training). Metrics: success_rate, collision_rate, timeout_rate,
mean_steps_to_goal and mean_path_ratio (path length over straight-line start-goal distance), the last
two over successes only.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from runtime.config import SupervisorSettings
from runtime.contract import ActionTable, PolicyContract
from runtime.lidar.profiles import get_profile
from runtime.lidar.revolution import Revolution
from runtime.lidar.setup import LidarSetup
from runtime.supervisor import StoppingModel, first_clear, shield_ranking, stopping_model
from sim.body.robot import RobotParams
from sim.body.simulation import Simulation
from training.env import EVAL_ARENA_SEED_BASE, LidarNavEnv
from training.presets import PaperPreset

__all__ = [
    "ActPolicy",
    "EpisodeResult",
    "evaluate_policy",
    "summarise",
    "data_age",
    "preset_for_contract",
    "simulated_lidar",
    "simulated_setup",
    "load_onnx_policy",
    "shielded_action",
    "sim_stopping",
]


class ActPolicy(Protocol):
    def act(self, obs: np.ndarray) -> tuple[int, np.ndarray]: ...


@dataclasses.dataclass
class EpisodeResult:
    seed: int
    outcome: str
    """'success', 'collision' (static: walls, furniture), 'collision_mover' (with a mover: the env's
    info['collision_mover']) or 'timeout'."""
    steps: int
    path_length_m: float
    start_goal_distance_m: float
    world: str
    start: tuple[float, float, float]
    goal: tuple[float, float]
    trajectory: np.ndarray | None = None
    """(steps + 1, 3) poses, when recorded."""
    shield_overrides: int = 0
    """With the shield: decisions where another action replaced the policy's (its corridor was blocked)."""
    shield_stops: int = 0
    """With the shield: decisions where no action was clear and the base was stopped instead."""
    blind_stops: int = 0
    """Decisions on a blind revolution, stopped by the env as the daemon's lidar_blind rule does (training/env.py)."""
    data_age_ms: list[float] = dataclasses.field(default_factory=list)
    """Per decision: the age of the oldest field-of-view sample it was taken on (LidarNavEnv.last_data_age_ms)."""
    data_age_rev: list[float] = dataclasses.field(default_factory=list)
    """... as a fraction of its revolution."""

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for bulky in ("trajectory", "data_age_ms", "data_age_rev"):  # summarised instead (`summarise`)
            d.pop(bulky)
        return d


def preset_for_contract(contract: PolicyContract, base: PaperPreset | None = None) -> PaperPreset:
    """The evaluation task for a model: its contract (actions, range clip, goal radius, lidar model and
    mode, decision window), the paper task otherwise, no domain randomisation."""
    base = base or PaperPreset()
    return dataclasses.replace(
        base,
        v_m_s=tuple(contract.actions.v_m_s),
        omega_rad_s=tuple(contract.actions.omega_rad_s),
        max_range_m=contract.observation.max_range_m,
        goal_radius_m=contract.goal_radius_m,
        lidar_model=contract.lidar_model,
        lidar_mode=contract.lidar_mode,
        decision_window=contract.decision_window,
    )


def simulated_lidar(preset: PaperPreset, lidar_model: str | None = None, lidar_mode: str | None = None) -> PaperPreset:
    """`preset` with another simulated lidar: `lidar_model` (None: the preset's) in `lidar_mode` (None: the
    preset's mode, which another profile may not have: ValueError naming its modes). An unknown model or
    mode is a ValueError naming the field (the preset's own check)."""
    model = lidar_model or preset.lidar_model
    mode = lidar_mode or preset.lidar_mode
    profile = get_profile(model)
    if lidar_mode is None and profile.scan_mode(mode) is None:
        raise ValueError(f"--lidar-mode: {model} has no {mode} mode (the model's); give one of "
                         f"{', '.join(m.name for m in profile.scan_modes)}")
    return dataclasses.replace(preset, lidar_model=model, lidar_mode=mode)


def simulated_setup(preset: PaperPreset) -> LidarSetup:
    """The simulated device as the reader would find it on the robot (runtime.lidar.setup.LidarSetup): the
    preset's profile in its mode, identified (a simulated device always is), at the profile's baud rate."""
    profile = get_profile(preset.lidar_model)
    mode = profile.mode(preset.lidar_mode)
    return LidarSetup(profile=profile, mode=mode, baudrate=profile.baudrate, model_id=profile.model_id,
                      firmware=profile.firmware, hardware=profile.hardware, serial="", identified=True,
                      modes_reported=profile.scan_modes, mode_id=profile.mode_id(mode.name))


EVAL_START_CLEARANCE_M = 0.5
"""Evaluation starts are at least this far from every surface. The paper's robot cannot stop or reverse:
at 0.3 m/s its tightest turn has a 0.2 m radius, so facing a wall from a start 0.35 m clear (the training
default) no action avoids contact (0.2 m of turn + 0.177 m of robot + a revolution of latency). From 0.5 m
every start can be driven out of; the policy is judged on what it decides, not on where it was put."""


def evaluate_policy(
    policy: ActPolicy | Callable[[np.ndarray], tuple[int, np.ndarray]],
    world: str,
    preset: PaperPreset,
    episodes: int,
    seed: int,
    *,
    arena_seed_base: int = EVAL_ARENA_SEED_BASE,
    record_trajectories: int = 0,
    domain_randomisation: bool = False,
    shield: SupervisorSettings | None = None,
    contract: PolicyContract | None = None,
) -> list[EpisodeResult]:
    """Run `episodes` seeded one-goal episodes; the first `record_trajectories` keep their poses.

    shield: apply the runtime supervisor's too_close rule with these settings, as the daemon does: a
    choice whose corridor is blocked for its stopping distance gives way to the policy's next best clear
    action (by its scores), and with none clear the base is stopped for that revolution
    (runtime/supervisor.py; the stopping distance from the simulated robot: `sim_stopping`).

    contract: the policy's, where the simulated lidar (the preset's lidar_model and lidar_mode) is not the
    one it was trained on: the observations are built for it (LidarNavEnv's `contract`)."""
    act = policy.act if hasattr(policy, "act") else policy
    env = LidarNavEnv(world, preset, one_goal=True, arena_seed_base=arena_seed_base,
                      domain_randomisation=domain_randomisation, contract=contract)
    mount_yaw_deg = env.spec_obs.mount_yaw_deg
    results = []
    for i in range(episodes):
        s = seed + i
        obs, info = env.reset(seed=s)
        start = tuple(float(v) for v in info["pose"])
        goal = tuple(float(v) for v in info["goal"])
        traj = [info["pose"]] if i < record_trajectories else None
        outcome = "timeout"
        overrides = stops = 0
        ages_ms, ages_rev = [], []
        while True:
            ages_ms.append(env.last_data_age_ms)
            ages_rev.append(env.last_data_age_rev)
            action, scores = act(obs)
            if shield is None:
                obs, _, terminated, truncated, info = env.step(action)
            else:
                assert env.last_revolution is not None
                assert env.sim is not None
                chosen = shielded_action(env.last_revolution, int(action), scores, env.actions, shield,
                                         mount_yaw_deg=mount_yaw_deg,
                                         stopping=sim_stopping(env.sim, env.last_revolution, shield))
                overrides += chosen is not None and chosen != action
                stops += chosen is None
                obs, _, terminated, truncated, info = env.stop_step() if chosen is None else env.step(chosen)
            if traj is not None:
                traj.append(info["pose"])
            if terminated or truncated:
                if info["collision"]:
                    outcome = "collision_mover" if info.get("collision_mover") else "collision"
                elif info["goals_reached"] > 0:
                    outcome = "success"
                break
        assert env.world is not None
        results.append(EpisodeResult(
            seed=s, outcome=outcome, steps=int(info["steps"]), path_length_m=float(info["path_length_m"]),
            start_goal_distance_m=float(info["start_goal_distance_m"]), world=env.world.name,
            start=start, goal=goal, trajectory=np.asarray(traj) if traj is not None else None,
            shield_overrides=overrides, shield_stops=stops, blind_stops=int(info["blind_stops"]),
            data_age_ms=ages_ms, data_age_rev=ages_rev,
        ))
    return results


def shielded_action(
    revolution: Revolution,
    action: int,
    scores: np.ndarray,
    actions: ActionTable,
    settings: SupervisorSettings,
    *,
    mount_yaw_deg: float,
    stopping: StoppingModel | None = None,
) -> int | None:
    """The daemon's shield on one decision: `action` if its corridor is clear, else the clear action with
    the highest score, else None (stop). The same rule as runtime.supervisor.Supervisor.decide.

    stopping: the decision's stopping model (`sim_stopping`); None: decided as the revolution completes,
    the base at rest, braking as the simulated robot does."""
    if stopping is None:
        stopping = _stopping_at(revolution, settings, decel_m_s2=RobotParams().max_accel_m_s2, speed_m_s=0.0)
    order = list(shield_ranking(scores, action))
    i = first_clear(revolution, (actions.command(k) for k in order), settings, mount_yaw_deg=mount_yaw_deg,
                    stopping=stopping)
    return None if i is None else order[i]


def sim_stopping(sim: Simulation, revolution: Revolution, settings: SupervisorSettings) -> StoppingModel:
    """The stopping model of a decision on `revolution` in the simulator, as the daemon's supervisor builds
    it on the robot: decided when the revolution completes, revolutions as far apart as this one lasted,
    the robot's own braking (its ramp; `supervisor.base_decel_m_s2` overrides it) and its true speed."""
    return _stopping_at(revolution, settings, decel_m_s2=sim.robot.params.max_accel_m_s2,
                        speed_m_s=sim.velocity[0])


def _stopping_at(revolution: Revolution, settings: SupervisorSettings, *, decel_m_s2: float,
                 speed_m_s: float) -> StoppingModel:
    t = revolution.t_complete_s
    period_s = t - float(revolution.t_s[0]) if len(revolution) else 0.0
    return stopping_model(settings, now_s=t, period_s=period_s, base_decel_m_s2=decel_m_s2,
                          base_speed_m_s=speed_m_s)


def summarise(results: list[EpisodeResult]) -> dict[str, Any]:
    """The metrics of a list of episodes (rates in [0, 1]; means over successes, None without any).

    collision_rate counts every collision, a mover's included (so success + collision + timeout = 1 and
    training's checkpoint selection sees them); the indoor suite shows the static and the mover parts apart."""
    n = len(results)
    if n == 0:
        raise ValueError("no episodes to summarise")
    succ = [r for r in results if r.outcome == "success"]

    def rate(o: str) -> float:
        return sum(r.outcome == o for r in results) / n

    ratios = [r.path_length_m / r.start_goal_distance_m for r in succ if r.start_goal_distance_m > 0]
    return {
        "episodes": n,
        "success_rate": rate("success"),
        "collision_rate": rate("collision") + rate("collision_mover"),
        "timeout_rate": rate("timeout"),
        "mean_steps_to_goal": float(np.mean([r.steps for r in succ])) if succ else None,
        "mean_path_ratio": float(np.mean(ratios)) if ratios else None,
    }


def data_age(results: list[EpisodeResult]) -> dict[str, float]:
    """p50 and p99 over every decision of the data age (`EpisodeResult.data_age_ms`, `data_age_rev`); empty
    where the episodes carry none."""
    out = {}
    for name in ("data_age_ms", "data_age_rev"):
        v = np.asarray([a for r in results for a in getattr(r, name)], dtype=np.float64)
        if v.size and not np.isnan(v).all():
            out.update({f"{name}_p50": float(np.nanpercentile(v, 50)), f"{name}_p99": float(np.nanpercentile(v, 99))})
    return out


# --- loading the exported file ----------------------------------------------------------------------

def load_onnx_policy(path: str | Path):
    """The runtime's own loader, runtime.policy.Policy.load: the contract is read from the file and
    checked, and a file without one is refused (PolicyError naming what is missing)."""
    from runtime.policy import Policy

    return Policy.load(path)


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(path: str | Path, data: dict[str, Any]) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(data, indent=2, default=_json_default) + "\n", encoding="utf-8")


def format_summary(m: dict[str, Any]) -> str:
    def f(x: Any, fmt: str) -> str:
        return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)

    return (f"episodes {m['episodes']}  success {f(m['success_rate'], '.3f')}  "
            f"collision {f(m['collision_rate'], '.3f')}  timeout {f(m['timeout_rate'], '.3f')}  "
            f"steps-to-goal {f(m['mean_steps_to_goal'], '.1f')}  path-ratio {f(m['mean_path_ratio'], '.3f')}"
            + (f"  data age p50/p99 {m['data_age_ms_p50']:.1f}/{m['data_age_ms_p99']:.1f} ms "
               f"({m['data_age_rev_p50']:.3f}/{m['data_age_rev_p99']:.3f} rev)" if "data_age_ms_p50" in m else ""))
