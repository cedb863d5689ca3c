"""Drawing mazes, plans and executed paths in PointMaze (x, y) coordinates."""
from __future__ import annotations

import numpy as np
from matplotlib.patches import Rectangle

from chdlite.envs.maps import MazeLayout, get_layout

WALL_COLOUR = "#3c4050"
FLOOR_COLOUR = "#f4f3ee"


def _layout(obj) -> MazeLayout:
    if isinstance(obj, MazeLayout):
        return obj
    lay = getattr(getattr(obj, "unwrapped", obj), "layout", None)
    if isinstance(lay, MazeLayout):
        return lay
    return get_layout(obj)  # a maze name or a grid; raises a clear error otherwise


def _xy(arr, what: str, min_cols: int = 2) -> np.ndarray:
    states = getattr(arr, "states", arr)  # a Plan draws its states
    a = np.asarray(states, dtype=np.float64)
    if a.ndim == 1 and min_cols <= a.shape[0] <= 4:
        a = a[None]
    if a.ndim != 2 or a.shape[1] < min_cols:
        raise ValueError(f"{what} must have shape [N, >=2] (x, y first), got {list(a.shape)}")
    return a[:, :2]


def draw_maze(ax, layout_or_env, start=None, goal=None, plan=None, subgoals=None, path=None,
              title=None):
    """Draw the maze on ``ax`` and optionally a start, a goal, a plan, subgoals and a path.

    Args:
        ax: a matplotlib Axes.
        layout_or_env: a :class:`MazeLayout`, an env (its ``unwrapped.layout``), a maze name or grid.
        start, goal: [2] (or [4]) points; drawn as a circle and a star.
        plan: a :class:`~chdlite.planners.base.Plan` or an [H, >=2] array; a line coloured by time.
        subgoals: [K, >=2] array (or a Plan's subgoals); drawn as stars.
        path: [T, >=2] executed (x, y); a dashed line.
        title: axes title.
    Returns:
        ``ax``.
    """
    lay = _layout(layout_or_env)
    h, w = lay.height, lay.width
    ax.add_patch(Rectangle((-w / 2, -h / 2), w, h, facecolor=FLOOR_COLOUR, edgecolor="none", zorder=0))
    for i, j in np.argwhere(lay.grid == 1):
        cx, cy = lay.cell_to_xy((int(i), int(j)))
        ax.add_patch(Rectangle((cx - 0.5, cy - 0.5), 1, 1, facecolor=WALL_COLOUR, edgecolor=WALL_COLOUR,
                               linewidth=0.5, zorder=1))
    if subgoals is None and plan is not None and getattr(plan, "subgoals", None) is not None:
        subgoals = plan.subgoals
    if path is not None:
        p = _xy(path, "path")
        ax.plot(p[:, 0], p[:, 1], "--", color="#e07b39", linewidth=1.5, zorder=3, label="executed")
    if plan is not None:
        p = _xy(plan, "plan")
        ax.plot(p[:, 0], p[:, 1], "-", color="#4a6fa5", linewidth=1.0, alpha=0.6, zorder=2)
        ax.scatter(p[:, 0], p[:, 1], c=np.linspace(0, 1, len(p)), cmap="viridis", s=6, zorder=4,
                   label="plan")
    if subgoals is not None:
        sg = _xy(subgoals, "subgoals")
        ax.scatter(sg[:, 0], sg[:, 1], marker="*", s=90, color="#f2c14e", edgecolor="black",
                   linewidth=0.6, zorder=5, label="subgoals")
    if start is not None:
        s = _xy(start, "start")[0]
        ax.scatter([s[0]], [s[1]], marker="o", s=70, color="#2a9d8f", edgecolor="black", zorder=6,
                   label="start")
    if goal is not None:
        g = _xy(goal, "goal")[0]
        ax.scatter([g[0]], [g[1]], marker="*", s=220, color="#d62828", edgecolor="black", zorder=6,
                   label="goal")
    ax.set_xlim(-w / 2, w / 2)
    ax.set_ylim(-h / 2, h / 2)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if title is not None:
        ax.set_title(title)
    return ax
