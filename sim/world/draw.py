"""Drawing a world on a matplotlib axis (the sim extra's matplotlib): one picture of a world for every plot
that shows one (training's trajectory plots, the demo, the HIL closed loop, docs/worlds/*.png)."""

from __future__ import annotations

import numpy as np

from sim.world.world import World

__all__ = ["draw_world"]


def draw_world(ax, world: World, t_s: float = 0.0) -> None:
    """Draw a world on a matplotlib axis: the room, its walls, boxes and cylinders, each mover where it is at
    t_s with its path dashed (matplotlib, the sim extra)."""
    import matplotlib.patches as mpatches

    hw, hh = world.width_m / 2, world.height_m / 2
    ax.add_patch(mpatches.Rectangle((-hw, -hh), world.width_m, world.height_m, fill=False, lw=1.5))
    for c in world.cylinders:
        ax.add_patch(mpatches.Circle((c.x, c.y), c.radius, color="0.4"))
    for b in world.boxes:
        ax.add_patch(mpatches.Polygon(b.corners(), closed=True, color="0.55"))
    for w in world.walls:
        ax.add_patch(mpatches.Polygon(w.as_box().corners(), closed=True, color="0.15"))
    for m in world.movers:
        pts = np.array(list(m.path) + ([m.path[0]] if m.loop else []))
        ax.plot(pts[:, 0], pts[:, 1], "--", color="tab:purple", lw=0.8)
        x, y = m.position_at(t_s)
        ax.add_patch(mpatches.Circle((x, y), m.radius, color="tab:purple", alpha=0.6))
    ax.set_xlim(-hw - 0.1, hw + 0.1)
    ax.set_ylim(-hh - 0.1, hh + 0.1)
    ax.set_aspect("equal")
