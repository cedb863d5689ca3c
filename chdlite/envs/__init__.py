"""The book's environments: a pymunk twin of D4RL Maze2D (its maps, the waypoint expert) and the
toy symbolic kitchen (:mod:`chdlite.envs.kitchen`).

Importing this package registers the Gymnasium ids

    chdlite/PymunkMaze-UMaze-v0   (300 steps)
    chdlite/PymunkMaze-Medium-v0  (600 steps)
    chdlite/PymunkMaze-Large-v0   (800 steps)

    chdlite/PointMaze-UMaze-v0    (gymnasium-robotics' MuJoCo PointMaze scored as D4RL Maze2D,
    chdlite/PointMaze-Medium-v0    chdlite.envs.pointmaze; same step limits)
    chdlite/PointMaze-Large-v0

    chdlite/Kitchen-Easy-v0       (100 actions)
    chdlite/Kitchen-Medium-v0     (120 actions)
    chdlite/Kitchen-Hard-v0       (140 actions)

``gymnasium.make(id, task="multi2d")`` switches a maze to random goals, and
``gymnasium.make(id, task="multi")`` a kitchen to random terminal states.
"""
from __future__ import annotations

import gymnasium

from chdlite.envs.expert import WaypointExpert
from chdlite.envs.maps import (ENV_IDS, EPISODE_STEPS, GOAL_CELLS, MAPS, MAZE_NAMES, MazeLayout,
                               get_layout)
from chdlite.envs.maze import GOAL_THRESHOLD, PymunkMazeEnv
from chdlite.envs import kitchen as _kitchen
from chdlite.envs import pointmaze as _pointmaze


def _register() -> None:
    for maze, env_id in ENV_IDS.items():
        # Re-importing (e.g. importlib.reload in a notebook) must not register twice.
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(id=env_id, entry_point="chdlite.envs.maze:PymunkMazeEnv",
                           max_episode_steps=EPISODE_STEPS[maze], kwargs={"maze_map": maze})


_register()
_kitchen._register()
_pointmaze.register()

__all__ = ["ENV_IDS", "EPISODE_STEPS", "GOAL_CELLS", "GOAL_THRESHOLD", "MAPS", "MAZE_NAMES",
           "MazeLayout", "PymunkMazeEnv", "WaypointExpert", "get_layout"]
