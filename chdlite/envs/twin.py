"""Check the pymunk twin against gymnasium-robotics PointMaze (MuJoCo) with the same expert.

Both simulators get the same start and goal cells per episode and an expert with the same
seeded waypoint jitter; the D4RL reward (distance <= 0.5 to the goal-cell centre) is computed
here for both, since PointMaze's own reward uses 0.45 and a noisy goal. Start positions get
U(+-0.1) noise in both (each simulator draws its own); the start velocity is zero in both,
because PointMaze has no velocity noise.
"""
from __future__ import annotations

import math

import numpy as np

from chdlite.envs.expert import WaypointExpert
from chdlite.envs.maps import EPISODE_STEPS, MAZE_NAMES, get_layout
from chdlite.envs.maze import GOAL_THRESHOLD, PymunkMazeEnv
from chdlite.envs.pointmaze import POINTMAZE_IDS, remove_model_file

BACKENDS = ("pymunk", "pointmaze")


def episode_cells(maze: str, episodes: int, seed: int) -> list:
    """The (start_cell, goal_cell) of each twin episode: the fixed D4RL goal and a start drawn
    uniformly among the other free cells by ``default_rng(seed)``."""
    lay = get_layout(maze)
    rng = np.random.default_rng(seed)
    others = [c for c in lay.free_cells if c != lay.goal_cell]
    return [(others[int(rng.integers(len(others)))], lay.goal_cell) for _ in range(episodes)]


def _make(maze: str, backend: str):
    if backend == "pymunk":
        return PymunkMazeEnv(maze, task="maze2d", position_noise_range=0.1, velocity_noise=0.0)
    import gymnasium as gym
    import gymnasium_robotics  # noqa: F401  (registers PointMaze)

    gym.register_envs(gymnasium_robotics)
    env = gym.make(POINTMAZE_IDS[maze], continuing_task=True, reset_target=False).unwrapped
    remove_model_file(env)
    env.position_noise_range = 0.1  # D4RL's start noise instead of PointMaze's 0.25
    return env


def expert_returns(maze: str, backend: str = "pymunk", episodes: int = 20, seed: int = 0) -> np.ndarray:
    """Per-episode D4RL returns [episodes] of a fresh expert per episode on one simulator.

    Episode k uses reset seed ``seed + k`` and expert jitter ``default_rng(seed + k)``, with
    the cells from :func:`episode_cells`; episodes last the maze's D4RL length."""
    if maze not in MAZE_NAMES:
        raise ValueError(f"unknown maze {maze!r}; valid names are {list(MAZE_NAMES)}")
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid backends are {list(BACKENDS)}")
    if int(episodes) < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    env = _make(maze, backend)
    lay = get_layout(maze)
    steps = EPISODE_STEPS[maze]
    out = np.zeros(int(episodes))
    try:
        for k, (start, goal) in enumerate(episode_cells(maze, int(episodes), seed)):
            obs, _ = env.reset(seed=seed + k, options={"reset_cell": np.array(start),
                                                      "goal_cell": np.array(goal)})
            gx, gy = lay.cell_to_xy(goal)
            expert = WaypointExpert(lay, np.random.default_rng(seed + k))
            expert.set_goal(goal)
            total = 0.0
            for _ in range(steps):
                obs, *_ = env.step(expert.act(obs["observation"]))
                x, y = obs["observation"][:2]
                total += 1.0 if math.hypot(x - gx, y - gy) <= GOAL_THRESHOLD else 0.0
            out[k] = total
    finally:
        env.close()
    return out


def twin_check(maze: str, episodes: int = 20, seed: int = 0) -> dict:
    """Mean expert returns on both simulators and their relative difference.

    Returns a dict with ``pymunk`` and ``pointmaze`` (means), ``rel_diff`` =
    |pymunk - pointmaze| / pointmaze, ``paired_se`` (standard error of the per-episode
    difference) and the per-episode arrays under ``pymunk_returns`` / ``pointmaze_returns``."""
    a = expert_returns(maze, "pymunk", episodes, seed)
    b = expert_returns(maze, "pointmaze", episodes, seed)
    diff = a - b
    return {"maze": maze, "episodes": int(episodes), "seed": int(seed),
            "pymunk": float(a.mean()), "pointmaze": float(b.mean()),
            "rel_diff": float(abs(a.mean() - b.mean()) / b.mean()),
            "paired_se": float(diff.std(ddof=1) / math.sqrt(len(diff))) if len(diff) > 1 else float("nan"),
            "pymunk_returns": a, "pointmaze_returns": b}
