"""gymnasium-robotics PointMaze (MuJoCo), the maintained successor of D4RL Maze2D, behind the
interface of the pymunk twin, so that every chdlite planner and evaluation runs on it unchanged.

``PointMazeD4RL`` wraps ``PointMaze_<Maze>-v3`` and makes it score like D4RL Maze2D:

* the goal is the exact centre of the goal cell (PointMaze adds ±0.25 noise to it);
* the reward is D4RL's sparse one, 1 when the ball is within 0.5 of that centre (PointMaze: 0.45
  of its noisy goal), and ``info["success"]`` is the same test;
* the start position gets U(±0.1) noise (PointMaze: ±0.25) and the start velocity N(0, 0.1)
  (PointMaze: none), as D4RL's reset does;
* the episode never terminates (``continuing_task`` with the goal kept); the registered ids add
  D4RL's time limits (300 / 600 / 800 steps);
* ``task="multi2d"`` draws the goal cell per reset from the free cells, as the twin does.

It has the attributes the evaluation reads from a twin (``layout``, ``task``, ``goal``,
``goal_cell``, ``reset_cell``, ``fixed_goal_cell``) and the twin's reset options
(``reset_cell``, ``goal_cell``). Registered as ``chdlite/PointMaze-{UMaze,Medium,Large}-v0``.
"""
from __future__ import annotations

import math
import os
import tempfile
from typing import Optional

import gymnasium as gym
import numpy as np

from chdlite.envs.maps import EPISODE_STEPS, MazeLayout, get_layout
from chdlite.envs.maze import GOAL_THRESHOLD, TASKS, draw_reset_cells, nonnegative_float

POINTMAZE_IDS = {"umaze": "PointMaze_UMaze-v3", "medium": "PointMaze_Medium-v3", "large": "PointMaze_Large-v3"}
ENV_IDS = {"umaze": "chdlite/PointMaze-UMaze-v0", "medium": "chdlite/PointMaze-Medium-v0",
           "large": "chdlite/PointMaze-Large-v0"}


POINTMAZE_RULES = {"goal_noise": 0.25, "success_radius": 0.45, "position_noise_range": 0.25, "velocity_noise": 0.0}
"""gymnasium-robotics PointMaze's own task rules, to measure what the scoring rules alone change."""


class PointMazeD4RL(gym.Env):
    """PointMaze scored as D4RL Maze2D (see the module docstring).

    Args:
        maze_map: "umaze" / "medium" / "large" (PointMaze's own maps, the same grids as the twin's),
            or a grid in gymnasium-robotics' ``maze_map`` convention (0/1 and "g"/"r"/"c"), given to
            PointMaze as it is and read by the twin's :class:`~chdlite.envs.maps.MazeLayout`.
        goal_cell: the fixed maze2d goal of a grid without a single "g" cell.
        goal_noise, success_radius: D4RL's 0 and 0.5 by default. PointMaze's own rules are
            ``goal_noise=0.25, success_radius=0.45, position_noise_range=0.25, velocity_noise=0``
            (:data:`POINTMAZE_RULES`): the goal is then the cell centre plus U(±goal_noise) on x
            and y, drawn per reset, and it is what the observation and the planner are given.
        task: "maze2d" (D4RL's fixed goal cell) or "multi2d" (a random free goal cell per reset).
        position_noise_range: start position noise, U(±range) on x and y (D4RL: 0.1).
        velocity_noise: standard deviation of the start velocity (D4RL: 0.1).
    """

    metadata = {"render_modes": []}

    def __init__(self, maze_map="umaze", task: str = "maze2d", position_noise_range: float = 0.1,
                 velocity_noise: float = 0.1, goal_cell=None, goal_noise: float = 0.0,
                 success_radius: float = GOAL_THRESHOLD):
        named = isinstance(maze_map, str)
        if named and maze_map not in POINTMAZE_IDS:
            raise ValueError(f"PointMaze has the maps {list(POINTMAZE_IDS)}, got {maze_map!r} (or pass a grid)")
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; valid tasks are {list(TASKS)}")
        import gymnasium_robotics  # noqa: F401  (registers PointMaze)

        gym.register_envs(gymnasium_robotics)
        self.layout = get_layout(maze_map) if named else MazeLayout(maze_map, goal_cell=goal_cell)
        self.task = task
        if task == "maze2d" and self.layout.goal_cell is None:
            raise ValueError("task 'maze2d' on a grid without a single 'g' cell needs goal_cell=(row, column); "
                             "or use task='multi2d'")
        self.position_noise_range = nonnegative_float(position_noise_range, "position_noise_range")
        self.velocity_noise = nonnegative_float(velocity_noise, "velocity_noise")
        self.goal_noise = nonnegative_float(goal_noise, "goal_noise")
        if self.goal_noise >= 0.5:
            raise ValueError(f"goal_noise must be below 0.5 (half a cell), got {goal_noise}")
        self.success_radius = nonnegative_float(success_radius, "success_radius")
        if self.success_radius == 0:
            raise ValueError("success_radius must be positive")
        extra = {} if named else {"maze_map": [list(r) for r in maze_map]}
        self._inner = gym.make(POINTMAZE_IDS[maze_map] if named else "PointMaze_UMaze-v3", continuing_task=True,
                               reset_target=False, **extra).unwrapped
        remove_model_file(self._inner)
        self._inner.position_noise_range = self.position_noise_range
        self.observation_space = self._inner.observation_space
        self.action_space = self._inner.action_space
        self.goal_cell = self.layout.goal_cell if self.layout.goal_cell is not None else self.layout.goal_cells[0]
        self.goal = self.layout.cell_to_xy(self.goal_cell)
        self.reset_cell = None
        self._needs_reset = True

    @property
    def fixed_goal_cell(self):
        """The maze2d goal cell (D4RL's)."""
        return self.layout.goal_cell

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        lay, rng = self.layout, self.np_random
        self.goal_cell, self.reset_cell = draw_reset_cells(lay, self.task, lay.goal_cell, options, rng)
        self.goal = lay.cell_to_xy(self.goal_cell)
        if self.goal_noise > 0:
            self.goal = self.goal + rng.uniform(-self.goal_noise, self.goal_noise, size=2)
        # the inner env draws the start noise from its own generator, seeded from ours
        inner_seed = int(rng.integers(2 ** 31))
        self._inner.reset(seed=inner_seed, options={"reset_cell": np.array(self.reset_cell),
                                                    "goal_cell": np.array(self.goal_cell)})
        point = self._inner.point_env
        qvel = rng.normal(0.0, self.velocity_noise, size=2) if self.velocity_noise > 0 else np.zeros(2)
        point.set_state(point.data.qpos.copy(), qvel)
        self._needs_reset = False
        obs = self._obs(np.concatenate([point.data.qpos[:2], point.data.qvel[:2]]))
        return obs, self._info(obs)

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,) or not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1.0):
            # the twin refuses such actions too; MuJoCo would clip them silently
            raise ValueError(f"action must be a finite [2] array in [-1, 1], got {action!r}")
        inner_obs, *_ = self._inner.step(a.astype(np.float32))
        obs = self._obs(inner_obs["observation"])
        info = self._info(obs)
        return obs, 1.0 if info["success"] else 0.0, False, False, info

    def _obs(self, state) -> dict:
        state = np.asarray(state, dtype=np.float64)
        return {"observation": state.copy(), "achieved_goal": state[:2].copy(),
                "desired_goal": np.asarray(self.goal, dtype=np.float64).copy()}

    def _info(self, obs) -> dict:
        x, y = obs["achieved_goal"]
        dist = math.hypot(x - float(self.goal[0]), y - float(self.goal[1]))
        return {"success": dist <= self.success_radius, "distance": dist}

    def set_state(self, state) -> None:
        """Teleport the ball to ``state`` [4] = (x, y, vx, vy) in a free cell (after a reset, which
        builds the episode), e.g. to track one plan from the same start in both worlds."""
        if self._needs_reset:
            raise RuntimeError("call reset() before set_state()")
        s = np.asarray(state, dtype=np.float64)
        if s.shape != (4,) or not np.all(np.isfinite(s)):
            raise ValueError(f"state must be a finite array of shape [4] (x, y, vx, vy), got {state!r}")
        cell = self.layout.xy_to_cell(s[:2])
        if not self.layout.is_free(cell):
            raise ValueError(f"state position {s[:2].tolist()} is inside wall cell {cell}")
        self._inner.point_env.set_state(s[:2].copy(), s[2:].copy())

    @property
    def state(self) -> np.ndarray:
        """Current (x, y, vx, vy), shape [4] float64 (a copy)."""
        d = self._inner.point_env.data
        return np.concatenate([d.qpos[:2], d.qvel[:2]]).astype(np.float64)

    def close(self):
        self._inner.close()


def remove_model_file(inner) -> None:
    """Delete the MuJoCo model file of a freshly made gymnasium-robotics maze env (its
    ``unwrapped``). gymnasium-robotics 1.4 (``maze_v4.Maze.make_maze``) writes each new maze to
    its own file in the temp folder and never removes it; MuJoCo has read it by the time
    ``gym.make`` returns, so without this every evaluation leaves files behind."""
    xml = getattr(inner, "tmp_xml_file_path", None)
    if xml and os.path.dirname(os.path.abspath(xml)) == os.path.abspath(tempfile.gettempdir()) \
            and os.path.exists(xml):
        os.remove(xml)


def register() -> None:
    for maze, env_id in ENV_IDS.items():
        if env_id in gym.registry:
            continue
        gym.register(id=env_id, entry_point="chdlite.envs.pointmaze:PointMazeD4RL",
                     max_episode_steps=EPISODE_STEPS[maze], kwargs={"maze_map": maze})
