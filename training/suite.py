"""`lidarpilot evaluate --suite indoor`: every world family, the same seeded episodes for every controller.

Episode i of a family is the one-goal episode `env.reset(seed=seed + i)` in the world `FAMILY:(SUITE_WORLD_SEED_BASE +
seed + i)` (`paper`: the paper room itself), so a model and each baseline meet the same world, start and goal, and
their episodes pair up. The world seeds start at 2**40 (training.env.EVAL_ARENA_SEED_BASE), above every seed
training draws (< 2**32): the suite's worlds are unseen by construction. For `random` these are exactly the
arenas of `lidarpilot evaluate --world random`.

Per family and controller: success, collision (static: walls, furniture), collision with a mover, timeout, mean
steps to the goal and mean path ratio (driven length over the shortest path the grid path search finds at the
robot's radius, sim/world/reachability.py, where the world module has it; else over the straight line), both over
successes. The model runs with the runtime shield where asked (`--shield`, as the robot runs it); the baselines
run as they are. The paired comparison: McNemar's exact test on success over the same episodes (the discordant
pairs: one controller succeeded where the other did not), per family and over the suite (docs/training.md,
"Indoor suite").
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

from runtime.config import SupervisorSettings
from runtime.contract import PolicyContract
from sim.world.world import WorldError, load_world
from training.env import EVAL_ARENA_SEED_BASE
from training.evaluate import EVAL_START_CLEARANCE_M, EpisodeResult, evaluate_policy, summarise
from training.presets import PaperPreset

__all__ = ["SUITES", "SUITE_WORLD_SEED_BASE", "FAMILY_START_CLEARANCE_M", "FAMILY_MAX_EPISODE_STEPS", "Paired",
           "check_families", "suite_command", "run_family", "run_suite", "family_metrics", "comparisons",
           "mcnemar_exact", "paired_success", "format_suite", "world_spec"]

INDOOR_FAMILIES = ("rooms", "corridor", "clutter", "maze", "crowd")
"""The procedural families of issue 14 (sim/world, `NAME:SEED` through load_world; docs/worlds.md)."""
SUITES: dict[str, tuple[str, ...]] = {"indoor": ("paper", "random", *INDOOR_FAMILIES)}
"""A suite's families, in table order: the paper room and the random arenas first (the "no worse than today"
rows), then the indoor families."""
SUITE_WORLD_SEED_BASE = EVAL_ARENA_SEED_BASE
"""Episode seed s runs in the world FAMILY:(this + s): the arenas `evaluate --world random` uses, never trained on."""
FAMILY_START_CLEARANCE_M = 0.35
"""Starts in the indoor families are at least this far from every surface (the training default: the robot's
0.177 m plus margin). `evaluate`'s 0.5 m (EVAL_START_CLEARANCE_M, kept for paper and random) would leave no
start in a 0.7 m maze passage or a 1.0 m corridor."""
FAMILY_MAX_EPISODE_STEPS = 400
"""Decisions an indoor-family episode may take (50 s at 8 Hz): a goal up to 6 m away behind walls can be a 10 m
drive at 0.3 m/s, beyond the paper's 200 (kept for paper and random, so their rows compare with today's)."""


def world_spec(family: str, episode_seed: int) -> str:
    """The world of one episode: 'paper' for the paper room, else FAMILY:(SUITE_WORLD_SEED_BASE + episode_seed)."""
    return "paper" if family == "paper" else f"{family}:{SUITE_WORLD_SEED_BASE + int(episode_seed)}"


def check_families(families: Sequence[str]) -> list[str]:
    """The families, each checked by building its first world; ValueError (one line) for one that is not known."""
    known = SUITES["indoor"]
    out = []
    for f in families:
        f = f.strip()
        try:
            load_world(world_spec(f, 0))
        except (WorldError, ValueError) as e:
            raise ValueError(f"--families: {f!r} is not a world family this install has ({e}); the indoor suite's "
                             f"families: {', '.join(known)}") from None
        out.append(f)
    if not out:
        raise ValueError("--families: no family given")
    return out


def _shortest_path_m(world: Any, start: Sequence[float], goal: Sequence[float], radius_m: float) -> float | None:
    """The grid path search's shortest start-goal path at the robot's radius (None: the search is not there)."""
    try:
        from sim.world import reachability
    except ImportError:
        return None
    find = getattr(reachability, "shortest_path_m", None)
    if find is None:
        return None
    length = find(world, (start[0], start[1]), (goal[0], goal[1]), radius_m)
    return None if length is None or not math.isfinite(length) else float(length)


def run_family(policy: Any, family: str, preset: PaperPreset, episodes: int, seed: int, *,
               shield: SupervisorSettings | None = None, contract: PolicyContract | None = None,
               robot_radius_m: float = 0.177) -> list[EpisodeResult]:
    """`episodes` episodes of one family (episode i: seed + i, its own world), each with `shortest_path_m`."""
    if family not in ("paper", "random"):
        preset = dataclasses.replace(preset, start_clearance_m=FAMILY_START_CLEARANCE_M,
                                     max_episode_steps=max(preset.max_episode_steps, FAMILY_MAX_EPISODE_STEPS))
    else:
        preset = dataclasses.replace(preset, start_clearance_m=EVAL_START_CLEARANCE_M)
    results = []
    for i in range(episodes):
        s = seed + i
        spec = world_spec(family, s)
        (r,) = evaluate_policy(policy, spec, preset, 1, s, shield=shield, contract=contract)
        r.world = family if family == "paper" else spec
        r.shortest_path_m = _shortest_path_m(load_world(spec), r.start, r.goal, robot_radius_m)  # type: ignore[attr-defined]
        results.append(r)
    return results


def family_metrics(results: list[EpisodeResult]) -> dict[str, Any]:
    """summarise's metrics, the path ratio over the grid's shortest path where known (`path_ratio_basis`)."""
    m = summarise(results)
    succ = [r for r in results if r.outcome == "success"]
    shortest = [getattr(r, "shortest_path_m", None) for r in succ]
    if not succ:
        m["path_ratio_basis"] = None  # no success, no ratio
    elif all(s for s in shortest):
        m["mean_path_ratio"] = sum(r.path_length_m / s for r, s in zip(succ, shortest)) / len(succ)
        m["path_ratio_basis"] = "grid shortest path"
    else:
        m["path_ratio_basis"] = "straight line"
    m["collision_mover_rate"] = sum(r.outcome == "collision_mover" for r in results) / len(results)
    m["collision_static_rate"] = sum(r.outcome == "collision" for r in results) / len(results)
    return m


def run_suite(controllers: dict[str, Any], families: Sequence[str], preset: PaperPreset, episodes: int, seed: int,
              *, shield_for: dict[str, SupervisorSettings | None] | None = None,
              contract: PolicyContract | None = None, progress=None) -> dict[str, dict[str, list[EpisodeResult]]]:
    """results[controller][family]: every controller on the same episodes of every family."""
    shield_for = shield_for or {}
    out: dict[str, dict[str, list[EpisodeResult]]] = {}
    for name, policy in controllers.items():
        out[name] = {}
        for family in families:
            out[name][family] = run_family(policy, family, preset, episodes, seed, shield=shield_for.get(name),
                                           contract=contract)
            if progress is not None:
                progress(name, family, family_metrics(out[name][family]))
    return out


# --- the paired comparison --------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Paired:
    """Two controllers on the same episodes: successes of each, the discordant pairs, McNemar's exact p."""

    episodes: int
    success_a: int
    success_b: int
    only_a: int
    """Episodes A succeeded in and B did not."""
    only_b: int
    p_value: float
    """Two-sided exact McNemar (binomial on the discordant pairs, p = 1/2): how likely a split at least this
    uneven is if the two controllers succeed equally often."""

    @property
    def difference(self) -> float:
        """A's success rate minus B's."""
        return (self.success_a - self.success_b) / self.episodes if self.episodes else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "difference": self.difference}


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts: 2 * P(X <= min) for X ~ Bin(only_a + only_b,
    1/2), capped at 1 (1 with no discordant pair)."""
    if only_a < 0 or only_b < 0:
        raise ValueError(f"discordant counts must be >= 0, got {only_a}, {only_b}")
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def paired_success(a: Sequence[EpisodeResult], b: Sequence[EpisodeResult]) -> Paired:
    """McNemar over episodes that pair up by seed and world (ValueError where they do not)."""
    if len(a) != len(b):
        raise ValueError(f"the two runs have {len(a)} and {len(b)} episodes: they do not pair up")
    for x, y in zip(a, b):
        if (x.seed, x.world) != (y.seed, y.world):
            raise ValueError(f"episode {x.seed} in {x.world} pairs with episode {y.seed} in {y.world}")
    sa = [r.outcome == "success" for r in a]
    sb = [r.outcome == "success" for r in b]
    only_a = sum(x and not y for x, y in zip(sa, sb))
    only_b = sum(y and not x for x, y in zip(sa, sb))
    return Paired(len(a), sum(sa), sum(sb), only_a, only_b, mcnemar_exact(only_a, only_b))


def comparisons(results: dict[str, dict[str, list[EpisodeResult]]], first: str) -> dict[str, dict[str, Paired]]:
    """`first` against every other controller: per family and over the whole suite ('suite')."""
    out: dict[str, dict[str, Paired]] = {}
    for other in results:
        if other == first:
            continue
        per = {f: paired_success(results[first][f], results[other][f]) for f in results[first]}
        per["suite"] = paired_success([r for f in results[first] for r in results[first][f]],
                                      [r for f in results[other] for r in results[other][f]])
        out[other] = per
    return out


# --- the table ---------------------------------------------------------------------------------------------------

def _f(x: Any, fmt: str) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def format_suite(metrics: dict[str, dict[str, dict[str, Any]]], paired: dict[str, dict[str, Paired]], first: str,
                 episodes: int) -> str:
    """One table (family x controller), then the paired comparison of `first` against each other controller."""
    lines = [f"indoor suite, {episodes} episodes a family (the same seeds for every controller)",
             f"{'family':<10} {'controller':<22} {'success':>7} {'coll':>6} {'mover':>6} {'timeout':>7} "
             f"{'steps':>6} {'path':>6}"]
    families = list(next(iter(metrics.values())))
    for f in families:
        for name in metrics:
            m = metrics[name][f]
            lines.append(f"{f:<10} {name:<22} {_f(m['success_rate'], '.3f'):>7} "
                         f"{_f(m['collision_static_rate'], '.3f'):>6} "
                         f"{_f(m['collision_mover_rate'], '.3f'):>6} {_f(m['timeout_rate'], '.3f'):>7} "
                         f"{_f(m['mean_steps_to_goal'], '.1f'):>6} {_f(m['mean_path_ratio'], '.3f'):>6}")
    bases = sorted({m["path_ratio_basis"] for per in metrics.values() for m in per.values()} - {None}) or ["n/a"]
    lines.append(f"path: driven length / {' or '.join(bases)} (successes); coll: static, mover: a mover's")
    for other, per in paired.items():
        lines.append(f"paired success, {first} vs {other} (McNemar exact; only-{first} / only-{other} episodes):")
        lines.append("  " + "  ".join(f"{f} {p.difference:+.3f} ({p.only_a}/{p.only_b}, p={p.p_value:.3g})"
                                      for f, p in per.items()))
    return "\n".join(lines)


# --- the command -------------------------------------------------------------------------------------------------

def suite_command(args: Any, ap: Any) -> int:
    """`lidarpilot evaluate --suite NAME` (training/cli.py parses): bad input is a one-line error, exit 2."""
    import sys

    from runtime.policy import PolicyError
    from training.baselines import make_baseline
    from training.env import contract_from_preset
    from training.evaluate import load_onnx_policy, preset_for_contract, write_json
    from training.presets import get_preset

    if not args.model and not args.baseline:
        ap.error("--suite needs --model FILE.onnx and/or --baseline NAME")
    try:
        families = check_families(args.families.split(",") if args.families else SUITES[args.suite])
    except ValueError as e:
        ap.error(str(e))
    controllers: dict[str, Any] = {}
    shield_for: dict[str, SupervisorSettings | None] = {}
    if args.model:
        try:
            model = load_onnx_policy(args.model)
        except PolicyError as e:
            print(f"lidarpilot evaluate: {e}", file=sys.stderr)
            return 2
        contract = model.contract
        name = "model" + (" + shield" if args.shield else "")
        controllers[name] = model
        shield_for[name] = SupervisorSettings() if args.shield else None
    else:
        try:
            contract = contract_from_preset(get_preset(args.preset))
        except ValueError as e:
            ap.error(f"--preset: {e}")
    for b in dict.fromkeys(args.baseline):  # each once, in the order given
        controllers[b] = make_baseline(b, contract)
    preset = preset_for_contract(contract, PaperPreset())

    def progress(name: str, family: str, m: dict[str, Any]) -> None:
        print(f"  {name} on {family}: success {m['success_rate']:.3f}", file=sys.stderr, flush=True)

    results = run_suite(controllers, families, preset, args.episodes, args.seed, shield_for=shield_for,
                        contract=contract, progress=progress)
    metrics = {name: {f: family_metrics(rs) for f, rs in per.items()} for name, per in results.items()}
    first = next(iter(controllers))
    paired = comparisons(results, first)
    print(format_suite(metrics, paired, first, args.episodes))
    if args.json:
        write_json(args.json, {
            "suite": args.suite, "families": families, "episodes": args.episodes, "seed": args.seed,
            "world_seed_base": SUITE_WORLD_SEED_BASE, "model": args.model, "shield": bool(args.shield),
            "actions": contract.actions.to_dict(), "metrics": metrics,
            "paired": {other: {f: p.to_dict() for f, p in per.items()} for other, per in paired.items()},
            "first": first,
            "per_episode": {name: {f: [{**r.to_dict(), "shortest_path_m": getattr(r, "shortest_path_m", None)}
                                       for r in rs] for f, rs in per.items()} for name, per in results.items()},
        })
    return 0
