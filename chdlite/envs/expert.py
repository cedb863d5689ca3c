"""D4RL's waypoint controller for the point mass, the expert behind the Maze2D data."""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

from chdlite.envs.maps import MazeLayout, get_layout

P_GAIN = 10.0
D_GAIN = 1.0
JITTER = 0.2
WAYPOINT_THRESHOLD = 0.1


class WaypointExpert:
    """PD controller that follows a BFS path of cell centres to a goal cell.

    On the first :meth:`act` after :meth:`set_goal` it plans once (as D4RL does; it never
    replans): the cells of a shortest path from the current cell to the goal cell, without the
    current cell. Each waypoint is its cell centre minus U[0, 0.2] per coordinate in D4RL's
    frame (where cell (i, j) sits at (i, j)), drawn from ``rng``; the last one is the exact goal
    centre. The action is

        clip(10 * (waypoint - pos) - 1 * vel, -1, 1)

    and the expert moves on to the next waypoint once within ``WAYPOINT_THRESHOLD`` = 0.1 of
    the current one (D4RL's ``solve_thresh``). D4RL also asks for a small per-step displacement
    (< 0.1 per step), which can never fail below its velocity clip (|v| <= 5*sqrt(2) moves
    0.071 per step), so it is left out. Within 0.1 of the goal the expert targets the goal.

    Args:
        layout: a :class:`MazeLayout` (or a maze name / grid).
        rng: ``numpy.random.Generator`` for the waypoint jitter.
    """

    def __init__(self, layout, rng: np.random.Generator, jitter: float = JITTER):
        self.layout: MazeLayout = get_layout(layout)
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator (np.random.default_rng(seed)), "
                             f"got {type(rng).__name__}")
        if not (0.0 <= float(jitter) < 0.5 - 0.1):
            raise ValueError(f"jitter must be in [0, 0.4) so waypoints keep the ball off the walls, "
                             f"got {jitter}")
        self.rng = rng
        self.jitter = float(jitter)
        self.goal_cell: Optional[tuple] = None
        self.goal_xy: Optional[np.ndarray] = None
        self.waypoints: Optional[np.ndarray] = None  # [K, 2] once planned
        self.index = 0

    def set_goal(self, goal_cell) -> None:
        """Aim at ``goal_cell`` (row, column); the path is planned at the next :meth:`act`."""
        self.goal_cell = self.layout.check_cell(goal_cell, "goal_cell")
        self.goal_xy = self.layout.cell_to_xy(self.goal_cell)
        self._gx, self._gy = float(self.goal_xy[0]), float(self.goal_xy[1])
        self.waypoints = None
        self.index = 0

    def _plan(self, x: float, y: float) -> None:
        start = self.layout.xy_to_cell((x, y))
        cells = self.layout.shortest_path(start, self.goal_cell)[1:-1]
        pts = [self.goal_xy]
        if cells:
            d4rl = np.asarray(cells, dtype=np.float64) - self.rng.uniform(0.0, self.jitter, (len(cells), 2))
            pts = list(self.layout.xy_from_d4rl(d4rl)) + pts
        self.waypoints = np.asarray(pts, dtype=np.float64)
        self._wp = [(float(p[0]), float(p[1])) for p in self.waypoints]
        self.index = 0

    def act(self, obs) -> np.ndarray:
        """Action [2] float64 in [-1, 1] for the observation ``obs`` [4] = (x, y, vx, vy)."""
        if self.goal_cell is None:
            raise RuntimeError("call set_goal(goal_cell) before act()")
        o = np.asarray(obs, dtype=np.float64)
        if o.shape != (4,):
            raise ValueError(f"obs must have shape [4] (x, y, vx, vy), got shape {o.shape}")
        x, y, vx, vy = float(o[0]), float(o[1]), float(o[2]), float(o[3])
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(vx) and math.isfinite(vy)):
            raise ValueError(f"obs must be finite, got {[x, y, vx, vy]}")
        if self.waypoints is None:
            self._plan(x, y)
        if math.hypot(x - self._gx, y - self._gy) < WAYPOINT_THRESHOLD:
            wx, wy = self._gx, self._gy
        else:
            wx, wy = self._wp[self.index]
            if (math.hypot(x - wx, y - wy) < WAYPOINT_THRESHOLD
                    and self.index < len(self._wp) - 1):
                # D4RL acts on the old waypoint this step and moves on from the next one.
                self.index += 1
        ax = P_GAIN * (wx - x) - D_GAIN * vx
        ay = P_GAIN * (wy - y) - D_GAIN * vy
        return np.array((min(max(ax, -1.0), 1.0), min(max(ay, -1.0), 1.0)))

    @property
    def at_goal(self) -> bool:
        """True once the last waypoint (the goal itself) is the current target."""
        return self.waypoints is not None and self.index == len(self._wp) - 1
