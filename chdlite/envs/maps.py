"""The D4RL Maze2D maps and a small helper for cells, coordinates and shortest paths.

Grids are the lists gymnasium-robotics uses (``gymnasium_robotics.envs.maze.maps``): ``1`` is a
wall, ``0`` is free; rows are ``i`` (top to bottom), columns ``j``. A free cell may instead carry
one of PointMaze's markers: ``"g"`` (a goal may be drawn here), ``"r"`` (a start may be drawn
here) or ``"c"`` (both). As in PointMaze, goals are drawn among the ``"g"``/``"c"`` cells when
there are any and among all free cells otherwise, and starts likewise among ``"r"``/``"c"``; a
map with exactly one goal cell has it as its fixed Maze2D goal.

Coordinates follow PointMaze (``maze_size_scaling = 1``): the centre of cell ``(i, j)`` in a
grid of ``H`` rows and ``W`` columns is

    x = (j + 0.5) - W / 2,        y = H / 2 - (i + 0.5).

D4RL's Maze2D uses another frame, ``(x_d, y_d) = (H/2 - 0.5 - y, x + W/2 - 0.5)``, in which the
centre of cell ``(i, j)`` is simply ``(i, j)``.
"""
from __future__ import annotations

from collections import deque
from typing import Optional, Sequence, Tuple, Union

import numpy as np

Cell = Tuple[int, int]

U_MAZE = [
    [1, 1, 1, 1, 1],
    [1, 0, 0, 0, 1],
    [1, 1, 1, 0, 1],
    [1, 0, 0, 0, 1],
    [1, 1, 1, 1, 1],
]

MEDIUM_MAZE = [
    [1, 1, 1, 1, 1, 1, 1, 1],
    [1, 0, 0, 1, 1, 0, 0, 1],
    [1, 0, 0, 1, 0, 0, 0, 1],
    [1, 1, 0, 0, 0, 1, 1, 1],
    [1, 0, 0, 1, 0, 0, 0, 1],
    [1, 0, 1, 0, 0, 1, 0, 1],
    [1, 0, 0, 0, 1, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 1, 1],
]

LARGE_MAZE = [
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
    [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 1],
    [1, 0, 1, 1, 0, 1, 0, 1, 0, 1, 0, 1],
    [1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1],
    [1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 0, 1],
    [1, 0, 0, 1, 0, 1, 0, 0, 0, 0, 0, 1],
    [1, 1, 0, 1, 0, 1, 0, 1, 0, 1, 1, 1],
    [1, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
]

MAPS = {"umaze": U_MAZE, "medium": MEDIUM_MAZE, "large": LARGE_MAZE}
"""The three D4RL maps by name."""

GOAL_CELLS = {"umaze": (1, 1), "medium": (6, 6), "large": (7, 9)}
"""D4RL's fixed Maze2D goal cell ('G' in its map strings), as (row, column)."""

EPISODE_STEPS = {"umaze": 300, "medium": 600, "large": 800}
"""D4RL / PointMaze episode lengths."""

ENV_IDS = {"umaze": "chdlite/PymunkMaze-UMaze-v0", "medium": "chdlite/PymunkMaze-Medium-v0",
           "large": "chdlite/PymunkMaze-Large-v0"}
"""The Gymnasium id of the pymunk twin of each named maze (registered by ``chdlite.envs``)."""

MAZE_NAMES = tuple(MAPS)

MARKERS = ("g", "r", "c")
"""PointMaze's free-cell markers: goal, reset (start), combined."""


class MazeLayout:
    """A maze grid with the conversions and searches the envs, the expert and the plots need.

    Attributes:
        grid:       [H, W] int8 array (read-only), 1 = wall, 0 = free.
        name:       "umaze" / "medium" / "large" for the D4RL maps, "custom" otherwise.
        goal_cell:  the fixed Maze2D goal: D4RL's for the named maps, the one ``"g"``/``"c"`` cell
                    of a marked grid, else ``None`` (give it with ``goal_cell=``).
        free_cells: list of the free (i, j) cells in row-major order (marked ones included).
        goal_cells: where a goal may be drawn (the ``"g"``/``"c"`` cells, or all free cells).
        reset_cells: where a start may be drawn (the ``"r"``/``"c"`` cells, or all free cells).
    """

    def __init__(self, grid, name: str = "custom", goal_cell: Optional[Sequence[int]] = None):
        self.grid, markers = _validate_grid(grid)
        self.grid.setflags(write=False)
        self.name = str(name)
        self.height, self.width = self.grid.shape
        self.free_cells = [tuple(int(v) for v in c) for c in np.argwhere(self.grid == 0)]
        self._free_set = frozenset(self.free_cells)
        self._dist_cache: dict = {}
        marked = lambda kinds: [c for c in self.free_cells if c in markers and markers[c] in kinds]
        self.goal_cells = marked("gc") or list(self.free_cells)
        self.reset_cells = marked("rc") or list(self.free_cells)
        if goal_cell is not None:
            self.goal_cell = self.check_cell(goal_cell, "goal_cell")
            if marked("gc") and self.goal_cell not in self.goal_cells:
                raise ValueError(f"goal_cell {self.goal_cell} is not one of the grid's goal cells "
                                 f"('g'/'c') {self.goal_cells}")
        else:
            self.goal_cell = self.goal_cells[0] if len(marked("gc")) == 1 else None
        unreachable = [c for c in self.free_cells if self.distances_from(self.free_cells[0])[c] < 0]
        if unreachable:
            raise ValueError(
                f"maze grid is not connected: free cells {unreachable[:5]}"
                f"{' ...' if len(unreachable) > 5 else ''} cannot be reached from "
                f"{self.free_cells[0]}; every free cell must be reachable")

    def __repr__(self) -> str:
        return f"MazeLayout(name={self.name!r}, shape={self.grid.shape}, free={len(self.free_cells)})"

    # ---------------------------------------------------------------- cells
    def in_bounds(self, cell) -> bool:
        i, j = _as_cell(cell, "cell")
        return 0 <= i < self.height and 0 <= j < self.width

    def is_free(self, cell) -> bool:
        """True if ``cell`` (i, j) is inside the map and not a wall (out-of-map cells are not free)."""
        return _as_cell(cell, "cell") in self._free_set

    def check_cell(self, cell, what: str = "cell") -> Cell:
        """Return ``cell`` as an (i, j) tuple of ints, or raise ValueError saying why it is unusable."""
        c = _as_cell(cell, what)
        if not (0 <= c[0] < self.height and 0 <= c[1] < self.width):
            raise ValueError(
                f"{what} {c} is outside the {self.name} map of {self.height} rows x {self.width} "
                f"columns (valid rows 0..{self.height - 1}, columns 0..{self.width - 1})")
        if c not in self._free_set:
            raise ValueError(f"{what} {c} is a wall cell of the {self.name} map; choose one of the "
                             f"free cells {self.free_cells}")
        return c

    def cell_to_xy(self, cell) -> np.ndarray:
        """Centre of cell (i, j) in PointMaze coordinates, shape [2] float64 (no free-cell check)."""
        i, j = _as_cell(cell, "cell")
        return np.array([(j + 0.5) - self.width / 2.0, self.height / 2.0 - (i + 0.5)])

    def xy_to_cell(self, xy) -> Cell:
        """The (i, j) cell that contains the point ``xy`` [2]; raises if it is outside the map."""
        p = _as_xy(xy, "xy")
        i = int(np.floor(self.height / 2.0 - p[1]))
        j = int(np.floor(p[0] + self.width / 2.0))
        if not (0 <= i < self.height and 0 <= j < self.width):
            raise ValueError(f"point {p.tolist()} lies outside the {self.name} map "
                             f"(x in [{-self.width / 2}, {self.width / 2}], "
                             f"y in [{-self.height / 2}, {self.height / 2}])")
        return (i, j)

    # ---------------------------------------------------------- D4RL frame
    def d4rl_from_xy(self, xy) -> np.ndarray:
        """PointMaze [..., 2] -> D4RL [..., 2]: (x_d, y_d) = (H/2 - 0.5 - y, x + W/2 - 0.5)."""
        p = np.asarray(xy, dtype=np.float64)
        if p.shape[-1:] != (2,):
            raise ValueError(f"xy must have a last dimension of 2, got shape {p.shape}")
        return np.stack([self.height / 2.0 - 0.5 - p[..., 1], p[..., 0] + self.width / 2.0 - 0.5], -1)

    def xy_from_d4rl(self, d) -> np.ndarray:
        """D4RL [..., 2] -> PointMaze [..., 2], the inverse of :meth:`d4rl_from_xy`."""
        q = np.asarray(d, dtype=np.float64)
        if q.shape[-1:] != (2,):
            raise ValueError(f"D4RL coordinates must have a last dimension of 2, got shape {q.shape}")
        return np.stack([q[..., 1] - self.width / 2.0 + 0.5, self.height / 2.0 - 0.5 - q[..., 0]], -1)

    # -------------------------------------------------------------- search
    def distances_from(self, cell) -> np.ndarray:
        """BFS distance in cells (4-neighbour moves) from ``cell`` to every cell, shape [H, W]
        int array, -1 for walls and unreachable cells. Cached per cell (read-only result)."""
        c = self.check_cell(cell, "cell")
        if c not in self._dist_cache:
            dist = np.full(self.grid.shape, -1, dtype=np.int64)
            dist[c] = 0
            queue = deque([c])
            while queue:
                i, j = queue.popleft()
                for n in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)):
                    if n in self._free_set and dist[n] < 0:
                        dist[n] = dist[i, j] + 1
                        queue.append(n)
            dist.setflags(write=False)
            self._dist_cache[c] = dist
        return self._dist_cache[c]

    def cell_distance(self, a, b) -> int:
        """Shortest-path length in cells between two free cells."""
        d = int(self.distances_from(b)[self.check_cell(a, "cell")])
        if d < 0:
            raise ValueError(f"cell {tuple(a)} cannot reach cell {tuple(b)}")
        return d

    def farthest_cell(self, cell) -> Cell:
        """The free cell with the longest shortest path to ``cell`` (the first in row-major order
        among ties): the hardest start for a fixed goal."""
        c = self.check_cell(cell, "cell")
        return max((f for f in self.free_cells if f != c), key=lambda f: self.cell_distance(f, c))

    def shortest_path(self, start, goal) -> list:
        """Cells from ``start`` to ``goal`` inclusive along a BFS shortest path, list of (i, j).

        Ties are broken in a fixed neighbour order (up, down, left, right) so the path is
        deterministic."""
        s = self.check_cell(start, "start cell")
        g = self.check_cell(goal, "goal cell")
        dist = self.distances_from(g)
        if dist[s] < 0:
            raise ValueError(f"start cell {s} cannot reach goal cell {g}")
        path = [s]
        while path[-1] != g:
            i, j = path[-1]
            for n in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)):
                if n in self._free_set and dist[n] == dist[i, j] - 1:
                    path.append(n)
                    break
        return path


def get_layout(name_or_grid: Union[str, Sequence[Sequence[int]], np.ndarray, MazeLayout]) -> MazeLayout:
    """A :class:`MazeLayout` from "umaze" / "medium" / "large", a 0/1 grid, or a layout (returned as is)."""
    if isinstance(name_or_grid, MazeLayout):
        return name_or_grid
    if isinstance(name_or_grid, str):
        key = name_or_grid.lower()
        if key not in MAPS:
            raise ValueError(f"unknown maze name {name_or_grid!r}; valid names are {list(MAZE_NAMES)} "
                             f"(or pass a 0/1 grid)")
        return MazeLayout(MAPS[key], name=key, goal_cell=GOAL_CELLS[key])
    return MazeLayout(name_or_grid)


def _validate_grid(grid) -> Tuple[np.ndarray, dict]:
    """(the [H, W] 0/1 int8 grid, {cell: marker}) of a grid, or a ValueError naming what is wrong."""
    if isinstance(grid, np.ndarray):
        rows = grid.tolist() if grid.ndim == 2 else None
        if rows is None:
            raise ValueError(f"maze grid must be 2-D, got an array of shape {grid.shape}")
    else:
        try:
            rows = [list(r) for r in grid]
        except TypeError:
            raise ValueError(f"maze grid must be a list of rows (lists of 0/1), got {type(grid).__name__}")
    if len(rows) < 3:
        raise ValueError(f"maze grid needs at least 3 rows (walls around free cells), got {len(rows)}")
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise ValueError(f"maze grid is not rectangular: row lengths {[len(r) for r in rows]}")
    markers = {}
    for i, r in enumerate(rows):
        for j, v in enumerate(r):
            if isinstance(v, str) and v in MARKERS:
                markers[(i, j)] = v
                rows[i][j] = 0
            # bool is an int subclass; floats and other strings are refused
            elif isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v not in (0, 1):
                raise ValueError(f"maze grid entries must be the integers 0 (free) or 1 (wall), or one of "
                                 f"PointMaze's free-cell markers {list(MARKERS)}; entry ({i}, {j}) is {v!r}")
    arr = np.array(rows, dtype=np.int8)
    if arr.shape[1] < 3:
        raise ValueError(f"maze grid needs at least 3 columns (walls around free cells), got {arr.shape[1]}")
    h, w = arr.shape
    bad = [(i, j) for i in range(h) for j in range(w)
           if (i in (0, h - 1) or j in (0, w - 1)) and arr[i, j] != 1]
    if bad:
        raise ValueError(f"maze grid must be surrounded by walls (1); border cells {bad[:5]}"
                         f"{' ...' if len(bad) > 5 else ''} are free")
    if int((arr == 0).sum()) < 2:
        raise ValueError(f"maze grid needs at least 2 free cells, got {int((arr == 0).sum())}")
    return arr, markers


def _as_cell(cell, what: str) -> Cell:
    arr = np.asarray(cell)
    if arr.shape != (2,):
        raise ValueError(f"{what} must be a pair (row, column), got {cell!r}")
    if arr.dtype.kind not in "iu":
        if arr.dtype.kind == "f" and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
            pass  # 1.0 is a fine row index; 1.5 is not
        else:
            raise ValueError(f"{what} must hold two integers (row, column), got {cell!r}")
    return (int(arr[0]), int(arr[1]))


def _as_xy(xy, what: str) -> np.ndarray:
    p = np.asarray(xy, dtype=np.float64)
    if p.shape != (2,):
        raise ValueError(f"{what} must have shape [2], got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{what} must be finite, got {p.tolist()}")
    return p
