"""A pymunk twin of D4RL Maze2D / gymnasium-robotics PointMaze.

The MuJoCo model behind both is a sphere of radius 0.1 (mass 4.18879) on two slide joints with
damping 1, driven by motors with gear 100, integrated with dt = 0.01 and no gravity. Here the
same point mass is a pymunk circle with infinite moment, pushed each step by the force

    F = gear * action - damping * velocity,

with the maze walls as static unit boxes (one per wall cell). pymunk clears ``body.force``
after every step, so the force is set anew before each one.

Two differences from MuJoCo, both small (``chdlite.envs.twin`` compares the expert's returns in
both worlds; chapter 2 shows the comparison):

* pymunk moves a body with its velocity from before the step's force is applied (MuJoCo's
  Euler uses the velocity after), so the position lags by at most a * dt^2 = 0.0024 per step.
* pymunk only sees a contact once shapes overlap, so near a wall a step is split into
  substeps (see ``_advance``) and the ball never sinks more than 0.002 into a wall; MuJoCo's
  soft contact allows about the same.
"""
from __future__ import annotations

import math
from typing import Optional

import gymnasium as gym
import numpy as np
import pymunk
from gymnasium import spaces

from chdlite.envs.maps import MazeLayout, get_layout

DT = 0.01
MASS = 4.18879  # sphere of radius 0.1 at density 1000, as MuJoCo computes it
RADIUS = 0.1
GEAR = 100.0
DAMPING = 1.0
VEL_LIMIT = 5.0
PHYSICS_VERSION = 2  # part of every cache key built on rollouts of this env; bump on changes
# (2: reset starts from a fresh ball, so an episode no longer depends on the one before it)
GOAL_THRESHOLD = 0.5  # D4RL's sparse reward radius (PointMaze uses 0.45)
TASKS = ("maze2d", "multi2d")
_SKIN = 0.002  # most a substep may move the ball towards a wall (its possible overlap)
_SET_STATE_TOLERANCE = 0.005
_MAX_SUBSTEPS = 32  # 5 * sqrt(2) * 0.01 / 0.002 = 18 would do; a margin for large forces
_WALLS, _BALL = 0b01, 0b10  # pymunk collision categories
RESET_OPTIONS = ("reset_cell", "goal_cell")  # the reset options every maze env of the book accepts


class PymunkMazeEnv(gym.Env):
    """Point mass in a D4RL maze, simulated with pymunk.

    Observation (Dict, all float64):
        ``observation``   [4]  (x, y, vx, vy) in PointMaze coordinates,
        ``achieved_goal`` [2]  (x, y),
        ``desired_goal``  [2]  goal (x, y), the centre of the goal cell.
    Action: Box(-1, 1, (2,), float32), the motor command; the force is ``100 * action``.
    Reward: D4RL's sparse reward, 1.0 when ``|pos - goal| <= 0.5`` else 0.0.
    ``info``: ``success`` (bool, the same test) and ``distance`` (float) to the goal.
    Episodes never terminate; ``gymnasium.make`` on the registered ids adds the time limit
    (300 / 600 / 800 steps).

    Actions outside [-1, 1], of the wrong shape or not finite raise ``ValueError`` instead of
    being clipped as MuJoCo's ``ctrlrange`` would: a controller that emits out-of-range actions
    usually has a bug worth seeing. Clip to ``env.action_space`` yourself if that is intended.

    Velocity components are clipped to [-5, 5] after every physics step, as D4RL and PointMaze
    do (they clip before the next step; clipping after keeps the observed velocity in range and
    gives the same dynamics).

    Args:
        maze_map: "umaze" / "medium" / "large", a grid (0/1, with PointMaze's optional
            "g"/"r"/"c" markers, :mod:`chdlite.envs.maps`), or a :class:`MazeLayout`.
        task: "maze2d" (goal = the fixed goal cell) or "multi2d" (a goal drawn from the layout's
            ``goal_cells`` at every reset).
        position_noise_range: start position noise, uniform in +-range on x and y (D4RL: 0.1).
        velocity_noise: standard deviation of the Gaussian start velocity (D4RL: 0.1).
        render_mode: ``None`` or "rgb_array" (a small numpy raster, 32 pixels per cell).
        goal_cell: the fixed maze2d goal for a custom grid without a single "g" cell (the named
            maps use D4RL's).

    ``reset(seed=None, options=None)`` accepts the options ``reset_cell`` and ``goal_cell``
    ((row, column) pairs or ``None``). The start cell is drawn uniformly from the layout's
    ``reset_cells`` unless given (it may be the goal cell, as in D4RL); the goal is per task unless given; the goal
    is the exact cell centre (no noise, like D4RL's fixed target).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(self, maze_map="umaze", task: str = "maze2d", position_noise_range: float = 0.1,
                 velocity_noise: float = 0.1, render_mode: Optional[str] = None,
                 goal_cell=None):
        self.layout: MazeLayout = get_layout(maze_map)
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; valid tasks are {list(TASKS)}")
        self.task = task
        self.position_noise_range = nonnegative_float(position_noise_range, "position_noise_range")
        if self.position_noise_range >= 0.5 - RADIUS:
            raise ValueError(f"position_noise_range must be below {0.5 - RADIUS} so a start can "
                             f"never touch a wall, got {self.position_noise_range}")
        self.velocity_noise = nonnegative_float(velocity_noise, "velocity_noise")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unsupported render_mode {render_mode!r}; use None or 'rgb_array'")
        self.render_mode = render_mode
        if goal_cell is not None:
            self._fixed_goal = self.layout.check_cell(goal_cell, "goal_cell")
        else:
            self._fixed_goal = self.layout.goal_cell
        if task == "maze2d" and self._fixed_goal is None:
            raise ValueError("task 'maze2d' on a custom grid needs goal_cell=(row, column); "
                             "or use task='multi2d'")

        self.observation_space = spaces.Dict({
            "observation": spaces.Box(-np.inf, np.inf, (4,), np.float64),
            "achieved_goal": spaces.Box(-np.inf, np.inf, (2,), np.float64),
            "desired_goal": spaces.Box(-np.inf, np.inf, (2,), np.float64),
        })
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

        self._build_space()
        self.goal_cell = self._fixed_goal if self._fixed_goal is not None else self.layout.free_cells[0]
        self.goal = self.layout.cell_to_xy(self.goal_cell)
        self._gx, self._gy = float(self.goal[0]), float(self.goal[1])
        self.reset_cell = None
        self._needs_reset = True
        self._raster = None

    # ------------------------------------------------------------- physics
    def _build_space(self) -> None:
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.iterations = 10
        # pymunk's default slop (0.1) would let the ball sink 0.1 into a wall: our unit is a
        # maze cell, not a pixel.
        space.collision_slop = 1e-4
        # Pin the solver so a future pymunk default cannot change the dynamics silently.
        if hasattr(pymunk, "SolverMode"):
            space.solver_mode = pymunk.SolverMode.BASELINE
        lay = self.layout
        for i, j in np.argwhere(lay.grid == 1):
            cx, cy = lay.cell_to_xy((int(i), int(j)))
            box = pymunk.Poly(space.static_body, [(cx - 0.5, cy - 0.5), (cx + 0.5, cy - 0.5),
                                                  (cx + 0.5, cy + 0.5), (cx - 0.5, cy + 0.5)])
            box.friction = 0.0
            box.elasticity = 0.0
            box.filter = pymunk.ShapeFilter(categories=_WALLS)
            space.add(box)
        self._wall_filter = pymunk.ShapeFilter(mask=_WALLS)
        self._space = space
        self._add_ball()
        self._build_field()

    def _add_ball(self) -> None:
        body = pymunk.Body(MASS, math.inf)
        ball = pymunk.Circle(body, RADIUS)
        ball.friction = 0.0
        ball.elasticity = 0.0
        ball.filter = pymunk.ShapeFilter(categories=_BALL, mask=_WALLS)
        self._space.add(body, ball)
        self._body, self._stepped = body, False

    def _build_field(self, res: float = 0.05) -> None:
        """Distance from each node of a ``res``-spaced lattice to the nearest wall box.

        Clearance is 1-Lipschitz, so the nearest node's value minus half the node diagonal is
        a lower bound at any point; stored as a flat list for fast scalar lookups."""
        lay = self.layout
        xs = np.arange(0.0, lay.width + 1e-9, res) - lay.width / 2.0
        ys = np.arange(0.0, lay.height + 1e-9, res) - lay.height / 2.0
        px, py = np.meshgrid(xs, ys)  # [rows, cols]
        best = np.full(px.shape, np.inf)
        for i, j in np.argwhere(lay.grid == 1):
            cx, cy = lay.cell_to_xy((int(i), int(j)))
            dx = np.maximum(np.abs(px - cx) - 0.5, 0.0)
            dy = np.maximum(np.abs(py - cy) - 0.5, 0.0)
            best = np.minimum(best, np.hypot(dx, dy))
        self._field = best.ravel().tolist()
        self._field_cols = px.shape[1]
        self._field_x0, self._field_y0 = float(xs[0]), float(ys[0])
        self._field_inv = 1.0 / res
        self._field_slack = res * math.sqrt(0.5) + 1e-9

    def set_state(self, state) -> None:
        """Teleport the ball to ``state`` [4] = (x, y, vx, vy), e.g. to roll a model forward
        from an observation. The ball may overlap a wall by at most 0.005 (what contacts leave)
        and the velocity must be within +-5."""
        s = np.asarray(state, dtype=np.float64)
        if s.shape != (4,) or not np.all(np.isfinite(s)):
            raise ValueError(f"state must be a finite array of shape [4] (x, y, vx, vy), got {state!r}")
        if np.any(np.abs(s[2:]) > VEL_LIMIT):
            raise ValueError(f"state velocity {s[2:].tolist()} exceeds the limit +-{VEL_LIMIT}")
        cell = self.layout.xy_to_cell(s[:2])
        if not self.layout.is_free(cell):
            raise ValueError(f"state position {s[:2].tolist()} is inside wall cell {cell}")
        # Within a free cell, the ball can still overlap a neighbouring wall (or a corner);
        # the contact solver's own overlap (< _SKIN) is tolerated so any observation is valid.
        if self.wall_clearance(s[:2]) < RADIUS - _SET_STATE_TOLERANCE:
            raise ValueError(f"state position {s[:2].tolist()} puts the ball (radius {RADIUS}) "
                             f"inside a wall")
        self._put(s[0], s[1], s[2], s[3])
        self._needs_reset = False

    def wall_clearance(self, xy) -> float:
        """Distance from point ``xy`` [2] to the nearest wall box surface (0 inside a wall)."""
        p = np.asarray(xy, dtype=np.float64)
        lay = self.layout
        i0, j0 = lay.xy_to_cell(p)
        best = math.inf
        for i in range(max(0, i0 - 1), min(lay.height, i0 + 2)):
            for j in range(max(0, j0 - 1), min(lay.width, j0 + 2)):
                if lay.grid[i, j] == 1:
                    cx, cy = lay.cell_to_xy((i, j))
                    dx = max(abs(p[0] - cx) - 0.5, 0.0)
                    dy = max(abs(p[1] - cy) - 0.5, 0.0)
                    best = min(best, math.hypot(dx, dy))
        return best

    def _put(self, x, y, vx, vy) -> None:
        body = self._body
        body.position = (float(x), float(y))
        body.velocity = (float(vx), float(vy))
        body.force = (0.0, 0.0)
        self._space.reindex_shapes_for_body(body)

    def _advance(self, fx_motor: float, fy_motor: float):
        """One 0.01 s step under the motor force; returns (x, y, vx, vy), velocity clipped.

        A pymunk step first moves bodies with their current velocity, then finds contacts and
        solves the new velocity, so a ball arriving at 5 units/s would sink up to 0.05 into a
        wall before the solver reacts (MuJoCo's soft contact holds it to about 0.002). When a
        wall is within reach and the ball would move more than ``_SKIN`` into it, the step is
        split into substeps that each move at most ``_SKIN`` towards it. In free space it stays
        one step.
        """
        body = self._body
        self._stepped = True
        vx, vy = body.velocity
        fx = fx_motor - DAMPING * vx
        fy = fy_motor - DAMPING * vy
        # Velocity at the end of the step if nothing is hit; substeps move with velocities
        # between the current one and this one.
        nvx = vx + fx * (DT / MASS)
        nvy = vy + fy * (DT / MASS)
        reach = max(math.hypot(vx, vy), math.hypot(nvx, nvy)) * DT
        n = 1
        x, y = body.position
        # Cheap lower bound on the wall clearance from a precomputed field; only near walls
        # ask pymunk which walls are within reach.
        node = int((y - self._field_y0) * self._field_inv + 0.5) * self._field_cols + \
            int((x - self._field_x0) * self._field_inv + 0.5)
        if self._field[node] - self._field_slack <= RADIUS + reach + _SKIN:
            for hit in self._space.point_query((x, y), RADIUS + reach + _SKIN, self._wall_filter):
                gx, gy = hit.gradient  # unit normal from the wall surface towards the ball
                travel = -min(vx * gx + vy * gy, nvx * gx + nvy * gy) * DT
                if travel > (hit.distance - RADIUS) + _SKIN:
                    n = max(n, min(_MAX_SUBSTEPS, math.ceil(travel / _SKIN)))
        space = self._space
        if n == 1:
            body.force = (fx, fy)
            space.step(DT)
        else:
            h = DT / n
            for _ in range(n):
                body.force = (fx, fy)  # pymunk zeroes the force after every step
                space.step(h)
        vx, vy = body.velocity
        if vx > VEL_LIMIT or vx < -VEL_LIMIT or vy > VEL_LIMIT or vy < -VEL_LIMIT:
            vx = min(max(vx, -VEL_LIMIT), VEL_LIMIT)
            vy = min(max(vy, -VEL_LIMIT), VEL_LIMIT)
            body.velocity = (vx, vy)
        x, y = body.position
        return x, y, vx, vy

    # ---------------------------------------------------------------- gym API
    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        rng = self.np_random
        lay = self.layout
        self.goal_cell, self.reset_cell = draw_reset_cells(lay, self.task, self._fixed_goal, options, rng)
        self.goal = lay.cell_to_xy(self.goal_cell)
        self._gx, self._gy = float(self.goal[0]), float(self.goal[1])
        start = lay.cell_to_xy(self.reset_cell)
        r = self.position_noise_range
        start = start + rng.uniform(-r, r, size=2)
        vel = rng.normal(0.0, self.velocity_noise, size=2) if self.velocity_noise > 0 else np.zeros(2)
        vel = np.clip(vel, -VEL_LIMIT, VEL_LIMIT)  # only matters for absurd noise levels
        if self._stepped:
            # a fresh ball: a used one carries solver state that reset cannot set (the bias
            # velocity of its last wall contact, cached contacts), and an episode would then
            # depend, in the last bits, on how the previous one ended. Now episode k is the same
            # whatever ran before it (evaluate may play episodes in any order, in any process).
            self._space.remove(self._body, *self._body.shapes)
            self._add_ball()
        self._put(start[0], start[1], vel[0], vel[1])
        self._needs_reset = False
        x, y, vx, vy = float(start[0]), float(start[1]), float(vel[0]), float(vel[1])
        dist = math.hypot(x - self._gx, y - self._gy)
        return self._obs(x, y, vx, vy), {"success": dist <= GOAL_THRESHOLD, "distance": dist}

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        a0, a1 = _check_action(action)
        x, y, vx, vy = self._advance(GEAR * a0, GEAR * a1)
        dist = math.hypot(x - self._gx, y - self._gy)
        success = dist <= GOAL_THRESHOLD
        return (self._obs(x, y, vx, vy), 1.0 if success else 0.0, False, False,
                {"success": success, "distance": dist})

    def _obs(self, x, y, vx, vy) -> dict:
        return {"observation": np.array((x, y, vx, vy)),
                "achieved_goal": np.array((x, y)),
                "desired_goal": np.array((self._gx, self._gy))}

    @property
    def fixed_goal_cell(self):
        """The maze2d goal cell (D4RL's for the named maps), ``None`` for a custom multi2d grid."""
        return self._fixed_goal

    @property
    def state(self) -> np.ndarray:
        """Current (x, y, vx, vy), shape [4] float64 (a copy)."""
        (x, y), (vx, vy) = self._body.position, self._body.velocity
        return np.array((x, y, vx, vy))

    # ---------------------------------------------------------------- render
    def render(self):
        if self.render_mode is None:
            return None
        ppc = 32  # pixels per cell
        lay = self.layout
        if self._raster is None:
            img = np.where(np.kron(lay.grid, np.ones((ppc, ppc), dtype=np.int8))[..., None] == 1,
                           np.array([60, 64, 80], np.uint8), np.array([236, 236, 228], np.uint8))
            # Pixel centres in maze coordinates, for drawing discs by distance.
            cols = (np.arange(lay.width * ppc) + 0.5) / ppc - lay.width / 2.0
            rows = lay.height / 2.0 - (np.arange(lay.height * ppc) + 0.5) / ppc
            self._raster = (img.astype(np.uint8), cols[None, :], rows[:, None])
        img, px, py = self._raster
        out = img.copy()
        x, y = self._body.position
        for (cx, cy), rad, colour in (((self._gx, self._gy), GOAL_THRESHOLD, (240, 170, 160)),
                                      ((self._gx, self._gy), 0.08, (200, 40, 40)),
                                      ((x, y), RADIUS, (30, 90, 220))):
            out[(px - cx) ** 2 + (py - cy) ** 2 <= rad ** 2] = colour
        return out

    def close(self):
        pass


def draw_reset_cells(layout: MazeLayout, task: str, fixed_goal, options: Optional[dict], rng):
    """(goal_cell, reset_cell) of one reset, shared by the book's maze envs: the ``options``' cells
    where given (checked), else the fixed goal (maze2d) or one drawn from ``layout.goal_cells``
    (multi2d), and a start drawn from ``layout.reset_cells``. Unknown options are refused."""
    options = {} if options is None else options
    if not isinstance(options, dict):
        raise ValueError(f"options must be a dict or None, got {type(options).__name__}")
    unknown = sorted(set(options) - set(RESET_OPTIONS), key=str)
    if unknown:
        raise ValueError(f"unknown reset option(s) {unknown}; valid keys are {list(RESET_OPTIONS)}")
    if options.get("goal_cell") is not None:
        goal = layout.check_cell(options["goal_cell"], "goal_cell")
    elif task == "maze2d":
        goal = fixed_goal
    else:
        goal = layout.goal_cells[int(rng.integers(len(layout.goal_cells)))]
    if options.get("reset_cell") is not None:
        start = layout.check_cell(options["reset_cell"], "reset_cell")
    else:
        start = layout.reset_cells[int(rng.integers(len(layout.reset_cells)))]
    return goal, start


def _check_action(action):
    """(a0, a1) as floats, or ValueError: no silent clipping or reshaping."""
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"action must be a numeric array of shape (2,), got {action!r}") from None
    if a.shape != (2,):
        raise ValueError(f"action must have shape (2,), got shape {a.shape}: {action!r}")
    a0 = float(a[0])
    a1 = float(a[1])
    # NaN fails every comparison, so this one test also catches NaN and inf.
    if not (-1.0 <= a0 <= 1.0 and -1.0 <= a1 <= 1.0):
        if not (math.isfinite(a0) and math.isfinite(a1)):
            raise ValueError(f"action must be finite, got {[a0, a1]}")
        raise ValueError(f"action {[a0, a1]} is outside the action space [-1, 1]; the env does "
                         f"not clip: clip it yourself, e.g. np.clip(action, -1, 1)")
    return a0, a1


def nonnegative_float(v, name: str) -> float:
    """``v`` as a finite float >= 0, or a ValueError naming ``name`` (shared by the env and the
    demonstration generator)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(f) or f < 0:
        raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
    return f
