"""PNG plots: the paper's Figure 4 (reward per episode + moving average), success rate, trajectories.

matplotlib with the non-interactive Agg backend, so plotting works on a headless workstation.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plot_training", "plot_reward", "plot_success", "plot_trajectories", "plot_wallclock_curves",
           "moving_average", "read_csv"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def read_csv(path: str | Path) -> list[dict[str, str]]:
    with Path(path).open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def moving_average(x: Sequence[float], window: int) -> np.ndarray:
    """Trailing mean over up to `window` values (same length as x; the first values average fewer)."""
    a = np.asarray(x, dtype=np.float64)
    if a.size == 0:
        return a
    c = np.cumsum(np.insert(a, 0, 0.0))
    idx = np.arange(1, a.size + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def plot_reward(episodes_csv: str | Path, png: str | Path, window: int = 100) -> None:
    """Accumulated reward of every training episode and its moving average (paper Figure 4)."""
    rows = read_csv(episodes_csv)
    plt = _plt()
    ret = [float(r["return"]) for r in rows]
    ep = np.arange(1, len(ret) + 1)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(ep, ret, lw=0.4, alpha=0.4, color="tab:blue", label="episode return")
    ax.plot(ep, moving_average(ret, window), lw=1.8, color="tab:red", label=f"moving average ({window})")
    ax.set_xlabel("episode")
    ax.set_ylabel("accumulated reward")
    ax.set_title("Accumulated reward per training episode")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def plot_success(out_dir: str | Path, png: str | Path, window: int = 100) -> None:
    """Training success (>= 1 goal per episode, moving average) and greedy evaluation success vs wall-clock."""
    out = Path(out_dir)
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    ep_path = out / "episodes.csv"
    if ep_path.exists():
        rows = read_csv(ep_path)
        succ = [float(r["success"]) for r in rows]
        coll = [float(r["collision"]) for r in rows]
        ep = np.arange(1, len(succ) + 1)
        a1.plot(ep, moving_average(succ, window), label="reached >= 1 goal")
        a1.plot(ep, moving_average(coll, window), label="collided")
    a1.set_xlabel("training episode")
    a1.set_ylabel(f"rate (moving average {window})")
    a1.set_ylim(-0.02, 1.02)
    a1.grid(alpha=0.3)
    a1.legend()
    a1.set_title("Training episodes (epsilon-greedy)")
    ev_path = out / "eval.csv"
    if ev_path.exists():
        rows = read_csv(ev_path)
        for w in sorted({r["world"] for r in rows}):
            rr = [r for r in rows if r["world"] == w]
            t = [float(r["wall_s"]) / 60 for r in rr]
            a2.plot(t, [float(r["success_rate"]) for r in rr], marker="o", ms=3, label=f"success ({w})")
            a2.plot(t, [float(r["collision_rate"]) for r in rr], ls="--", lw=1, label=f"collision ({w})")
    a2.axhline(0.9, color="grey", lw=0.8, ls=":")
    a2.set_xlabel("wall-clock (min)")
    a2.set_ylabel("rate")
    a2.set_ylim(-0.02, 1.02)
    a2.grid(alpha=0.3)
    a2.legend(fontsize=8)
    a2.set_title("Greedy evaluation (one goal, 200 steps)")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def plot_training(out_dir: str | Path) -> list[Path]:
    """reward.png and success.png in a run directory; returns their paths."""
    out = Path(out_dir)
    made = []
    if (out / "episodes.csv").exists() and read_csv(out / "episodes.csv"):
        plot_reward(out / "episodes.csv", out / "reward.png")
        made.append(out / "reward.png")
    plot_success(out, out / "success.png")
    made.append(out / "success.png")
    return made


_COLOURS = {"success": "tab:green", "collision": "tab:red", "timeout": "tab:orange"}


def plot_trajectories(results: Sequence[Any], png: str | Path, title: str = "", max_panels: int = 9) -> None:
    """Recorded trajectories (EpisodeResult with .trajectory) over their worlds.

    One panel per distinct world (the first `max_panels`); colour by outcome; start marked by a dot,
    goal by a star with the goal radius.
    """
    from sim.world.draw import draw_world
    from sim.world.world import load_world

    recorded = [r for r in results if getattr(r, "trajectory", None) is not None]
    plt = _plt()
    names: list[str] = []
    for r in recorded:
        if r.world not in names:
            names.append(r.world)
    names = names[:max_panels] or ["paper"]
    cols = min(3, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows), squeeze=False)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    for ax, name in zip(axes.ravel(), names):
        try:
            draw_world(ax, load_world(name))
        except Exception:  # a world given by a file that moved: draw the paths alone
            ax.set_aspect("equal")
        for r in (r for r in recorded if r.world == name):
            tr = np.asarray(r.trajectory)
            colour = _COLOURS.get(r.outcome, "k")
            ax.plot(tr[:, 0], tr[:, 1], color=colour, lw=1)
            ax.plot(tr[0, 0], tr[0, 1], "o", color=colour, ms=3)
            ax.plot(r.goal[0], r.goal[1], "*", color=colour, ms=8)
        ax.set_title(name, fontsize=9)
    n_ok = sum(r.outcome == "success" for r in results)
    fig.suptitle(f"{title}  ({n_ok}/{len(results)} successes; green success, red collision, "
                 f"orange timeout)", fontsize=10)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def plot_wallclock_curves(runs: dict[str, str | Path], png: str | Path, world: str = "paper",
                          target: float = 0.9) -> None:
    """Greedy success rate vs wall-clock for several runs (e.g. seeds) of one preset, with their median."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    grid = np.linspace(0, 1, 200)
    curves = []
    t_max = 0.0
    for label, d in runs.items():
        rows = [r for r in read_csv(Path(d) / "eval.csv") if r["world"] == world]
        t = np.array([float(r["wall_s"]) / 60 for r in rows])
        s = np.array([float(r["success_rate"]) for r in rows])
        if t.size == 0:
            continue
        ax.plot(t, s, marker="o", ms=2, lw=1, alpha=0.8, label=label)
        curves.append((t, s))
        t_max = max(t_max, float(t[-1]))
    if curves:
        grid = np.linspace(0, t_max, 200)
        stacked = np.array([np.interp(grid, t, np.maximum.accumulate(s), left=0.0, right=s.max())
                            for t, s in curves])
        ax.plot(grid, np.median(stacked, axis=0), color="k", lw=2, label="median of best-so-far")
    ax.axhline(target, color="grey", ls=":", lw=1)
    ax.axvline(15, color="grey", ls="--", lw=0.8)
    ax.axvline(30, color="grey", ls="--", lw=0.8)
    ax.set_xlabel("wall-clock (min)")
    ax.set_ylabel(f"greedy success rate ({world})")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
