"""One episode in a maze: the tracking controller, the reference policies, the rollout of a
policy or of a planner's plan, and the seeded (start, goal) setups of an evaluation.

Diffuser's Maze2D protocol: plan once at t = 0, track the plan with a proportional-derivative
controller for the whole episode, sum D4RL's sparse reward. :mod:`chdlite.evaluation` runs many
such episodes on the same setups for every method and scores them.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from chdlite.envs.expert import WaypointExpert
from chdlite.envs.maps import MazeLayout
from chdlite.envs.maze import PymunkMazeEnv
from chdlite.envs.pointmaze import PointMazeD4RL
from chdlite.planners.base import Plan

Policy = Callable[[np.ndarray, int], np.ndarray]
"""A closed-loop policy: ``policy(obs_vec [4], t) -> action [2]`` in [-1, 1]."""


# ---------------------------------------------------------------- controllers
def track_action(plan_states, t: int, obs_vec) -> np.ndarray:
    """Diffuser's Maze2D tracking controller, action [2] in [-1, 1].

    The waypoint is ``plan_states[t + 1]`` while ``t < H - 1``, afterwards the last plan state
    with its velocity set to 0 (hold the end point). The action
    ``(wp_pos - pos) + (wp_vel - vel)`` is clipped to [-1, 1] explicitly.

    Args:
        plan_states: [H, 4] (x, y, vx, vy) plan, H >= 1.
        t: the current step, >= 0.
        obs_vec: [4] current (x, y, vx, vy).
    """
    p = np.asarray(plan_states, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 4 or p.shape[0] < 1:
        raise ValueError(f"plan_states must have shape [H, 4] with H >= 1, got {list(p.shape)}")
    o = np.asarray(obs_vec, dtype=np.float64)
    if o.shape != (4,) or not np.all(np.isfinite(o)):
        raise ValueError(f"obs_vec must be a finite array of shape [4], got {obs_vec!r}")
    if isinstance(t, (bool, np.bool_)) or not isinstance(t, (int, np.integer)) or t < 0:
        raise ValueError(f"t must be a non-negative integer step, got {t!r}")
    k = min(t + 1, p.shape[0] - 1)
    if t < p.shape[0] - 1:
        a = (p[k, :2] - o[:2]) + (p[k, 2:] - o[2:])
    else:
        a = (p[k, :2] - o[:2]) - o[2:]
    if not np.all(np.isfinite(a)):
        raise ValueError(f"plan state {k} is not finite: {p[k].tolist()}")
    return np.clip(a, -1.0, 1.0)


def random_policy(seed: int) -> Policy:
    """Uniform random actions in [-1, 1] from ``default_rng(seed)`` (D4RL's reference minimum)."""
    rng = np.random.default_rng(seed)
    return lambda obs, t: rng.uniform(-1.0, 1.0, size=2)


def expert_policy(layout: MazeLayout, goal_cell, seed: int) -> Policy:
    """A fresh :class:`WaypointExpert` (jitter from ``default_rng(seed)``) acting closed-loop."""
    expert = WaypointExpert(layout, np.random.default_rng(seed))
    expert.set_goal(goal_cell)
    return lambda obs, t: expert.act(obs)


class ExpertPlanner:
    """A Planner whose plan is the noiseless expert's own rollout in a private copy of the maze.

    ``plan`` teleports a private :class:`PymunkMazeEnv` to the observation, runs a fresh expert
    (jitter seeded by ``seed``) for ``horizon`` steps towards the goal cell, and returns the
    visited states [horizon, 4] and actions [horizon, 2] as a :class:`Plan`. An upper
    reference for planners, and a test double."""

    def __init__(self, layout, horizon: int = 300):
        self.env = PymunkMazeEnv(layout, task="multi2d")
        self.layout = self.env.layout
        if isinstance(horizon, (bool, np.bool_)) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        self.horizon = int(horizon)

    def plan(self, obs, goal_xy, seed: int = 0) -> Plan:
        goal_cell = self.layout.xy_to_cell(goal_xy)
        self.env.set_state(obs)
        policy = expert_policy(self.layout, self.layout.check_cell(goal_cell, "goal"), seed)
        states = np.empty((self.horizon, 4))
        actions = np.empty((self.horizon, 2))
        s = np.asarray(obs, dtype=np.float64)
        for t in range(self.horizon):
            states[t] = s
            actions[t] = policy(s, t)
            s = self.env.step(actions[t])[0]["observation"]
        return Plan(states, actions)


# ---------------------------------------------------------------- episodes
@dataclass
class EpisodeResult:
    """One evaluation episode.

    Attributes:
        seed: the episode's seed (reset, planner and policy).
        start_cell, goal_cell: (row, column).
        episode_return: sum of the D4RL reward over the episode.
        success: whether the agent was ever within 0.5 of the goal.
        first_success: the 1-based step at which it first was, or -1.
        steps: steps taken.
        plan: the planner's :class:`Plan` (``None`` for closed-loop policies).
        path: [steps + 1, 2] executed (x, y), the start included.
    """

    seed: int
    start_cell: tuple
    goal_cell: tuple
    episode_return: float
    success: bool
    first_success: int
    steps: int
    plan: Optional[Plan] = None
    path: Optional[np.ndarray] = None


def episode_limit(env, max_steps) -> int:
    """The steps an episode may take: ``max_steps`` if given, else the env's registered limit."""
    if max_steps is not None:
        if (isinstance(max_steps, (bool, np.bool_)) or not isinstance(max_steps, (int, np.integer))
                or max_steps < 1):
            raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
        return int(max_steps)
    spec = getattr(env, "spec", None)
    if spec is None or spec.max_episode_steps is None:
        raise ValueError("env has no registered time limit; make it with gymnasium.make(...) or pass "
                         "max_steps")
    return int(spec.max_episode_steps)


def unwrap_maze(env) -> PymunkMazeEnv:
    """The maze under any Gymnasium wrappers (the pymunk twin or PointMaze behind D4RL's reward)."""
    u = getattr(env, "unwrapped", env)
    if not isinstance(u, (PymunkMazeEnv, PointMazeD4RL)):
        raise ValueError(f"rollouts run on chdlite's PymunkMazeEnv or PointMazeD4RL, got {type(u).__name__}")
    return u


def rollout_policy(policy: Policy, env, seed: int, reset_cell=None, goal_cell=None,
                   max_steps: Optional[int] = None, plan: Optional[Plan] = None) -> EpisodeResult:
    """Run ``policy(obs_vec, t)`` for one episode (until the time limit or ``max_steps``)."""
    u = unwrap_maze(env)
    limit = episode_limit(env, max_steps)
    obs, _ = env.reset(seed=int(seed), options={"reset_cell": reset_cell, "goal_cell": goal_cell})
    s = obs["observation"]
    path = np.empty((limit + 1, 2))
    path[0] = s[:2]
    total, first, t = 0.0, -1, 0
    while t < limit:
        obs, r, terminated, truncated, info = env.step(policy(s, t))
        s = obs["observation"]
        t += 1
        path[t] = s[:2]
        total += r
        if info["success"] and first < 0:
            first = t
        if terminated or truncated:
            break
    return EpisodeResult(int(seed), tuple(u.reset_cell), tuple(u.goal_cell), float(total), first >= 0,
                         first, t, plan, path[: t + 1])


def rollout(planner, env, seed: int, reset_cell=None, goal_cell=None,
            max_steps: Optional[int] = None) -> EpisodeResult:
    """Plan once at t = 0 with ``planner.plan(obs_vec, goal_xy, seed=seed)`` and track that plan
    (:func:`track_action`) for the whole episode."""
    if not callable(getattr(planner, "plan", None)):
        raise ValueError(f"planner must have a plan(obs, goal_xy, seed) method (the Planner protocol), "
                         f"got {type(planner).__name__}")
    u = unwrap_maze(env)
    holder = {}

    def policy(s, t):
        if t == 0:
            p = planner.plan(np.array(s), np.array(u.goal), seed=int(seed))
            if not isinstance(p, Plan):
                raise ValueError(f"planner.plan must return a chdlite Plan, got {type(p).__name__}")
            if not np.all(np.isfinite(p.states)):
                raise ValueError("planner returned a plan with NaN or inf states")
            holder["plan"] = p
        return track_action(holder["plan"].states, t, s)

    res = rollout_policy(policy, env, seed, reset_cell, goal_cell, max_steps)
    res.plan = holder.get("plan")
    return res


# ---------------------------------------------------------------- setups
def episode_setups(layout: MazeLayout, task: str, episodes: int, seed: int,
                   exclude_goal_cell: bool = True, start_cells=None, fixed_goal=None) -> list:
    """``[(seed_k, start_cell, goal_cell)]`` for k < episodes, from ``default_rng(seed + k)``.

    The goal is ``fixed_goal`` for maze2d and uniform over ``layout.goal_cells`` for multi2d (all
    free cells unless the grid marks some); the start is uniform over ``start_cells`` (default:
    ``layout.reset_cells``), without the goal cell when
    ``exclude_goal_cell`` (D4RL itself allows a start in the goal cell)."""
    pool = layout.reset_cells if start_cells is None else \
        [layout.check_cell(c, "start cell") for c in start_cells]
    if not pool:
        raise ValueError("start_cells is empty")
    out = []
    for k in range(episodes):
        rng = np.random.default_rng(seed + k)
        if task == "maze2d":
            goal = fixed_goal
        else:
            goal = layout.goal_cells[int(rng.integers(len(layout.goal_cells)))]
        cand = [c for c in pool if c != goal] if exclude_goal_cell else list(pool)
        if not cand:
            raise ValueError(f"no start cell left for goal {goal} once the goal cell is excluded; "
                             f"give other start_cells or exclude_goal_cell=False")
        out.append((seed + k, cand[int(rng.integers(len(cand)))], goal))
    return out
