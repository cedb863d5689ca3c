"""D4RL's waypoint expert on the pymunk maze."""
from __future__ import annotations

import math

import numpy as np
import pytest

from chdlite.envs import EPISODE_STEPS, MAPS, PymunkMazeEnv, WaypointExpert, get_layout


def _run(maze, start, goal, seed, steps):
    env = PymunkMazeEnv(maze)
    obs, _ = env.reset(seed=seed, options={"reset_cell": start, "goal_cell": goal})
    expert = WaypointExpert(env.layout, np.random.default_rng(seed))
    expert.set_goal(goal)
    first = None
    for t in range(steps):
        obs, r, *_ = env.step(expert.act(obs["observation"]))
        if r and first is None:
            first = t + 1
    return obs["observation"], first, expert


@pytest.mark.parametrize("maze", list(MAPS))
def test_expert_reaches_the_goal_from_the_farthest_cells(maze):
    lay = get_layout(maze)
    dist = lay.distances_from(lay.goal_cell)
    far = [c for c in lay.free_cells if dist[c] == dist.max()]
    for k, start in enumerate(far[:2]):
        o, first, _ = _run(maze, start, lay.goal_cell, seed=k, steps=EPISODE_STEPS[maze])
        assert first is not None, f"expert never got within 0.5 of the goal from {start}"
        goal = lay.cell_to_xy(lay.goal_cell)
        assert np.linalg.norm(o[:2] - goal) < 0.1 and np.linalg.norm(o[2:]) < 0.2  # settled there
        # a direct path at up to 5 units/s, with slow-downs at turns: it cannot be too fast
        assert first >= (dist[start] - 1) / 5 / 0.01


def test_expert_reaches_random_goals_on_the_large_maze():
    lay = get_layout("large")
    rng = np.random.default_rng(3)
    for k in range(4):
        s, g = (lay.free_cells[i] for i in rng.choice(len(lay.free_cells), 2, replace=False))
        o, first, _ = _run("large", s, g, seed=k, steps=800)
        assert first is not None, f"no arrival from {s} to {g}"


def test_waypoints_follow_d4rl_jitter():
    lay = get_layout("medium")
    expert = WaypointExpert(lay, np.random.default_rng(0))
    start, goal = (1, 1), lay.goal_cell
    expert.set_goal(goal)
    expert.act(np.r_[lay.cell_to_xy(start), 0.0, 0.0])
    wps = expert.waypoints
    cells = lay.shortest_path(start, goal)[1:]
    assert len(wps) == len(cells)
    np.testing.assert_array_equal(wps[-1], lay.cell_to_xy(goal))  # the goal itself, no jitter
    offset = lay.d4rl_from_xy(wps[:-1]) - np.array(cells[:-1])
    assert np.all(offset <= 0) and np.all(offset >= -0.2)  # cell centre minus U[0, 0.2]
    assert offset.std() > 0.02


def test_expert_is_deterministic_given_its_rng_and_actions_are_clipped():
    a = _run("umaze", (3, 1), (1, 1), seed=5, steps=100)[0]
    b = _run("umaze", (3, 1), (1, 1), seed=5, steps=100)[0]
    np.testing.assert_array_equal(a, b)
    lay = get_layout("umaze")
    expert = WaypointExpert(lay, np.random.default_rng(0))
    expert.set_goal((1, 1))
    act = expert.act(np.r_[lay.cell_to_xy((3, 1)), 0.0, 0.0])
    assert np.all(np.abs(act) <= 1) and np.abs(act).max() == 1.0  # far away: saturated


def test_expert_input_checks():
    lay = get_layout("umaze")
    with pytest.raises(ValueError, match="Generator"):
        WaypointExpert(lay, 0)
    expert = WaypointExpert(lay, np.random.default_rng(0))
    with pytest.raises(RuntimeError, match="set_goal"):
        expert.act(np.zeros(4))
    with pytest.raises(ValueError, match="wall"):
        expert.set_goal((2, 2))
    expert.set_goal((1, 1))
    with pytest.raises(ValueError, match="shape"):
        expert.act(np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        expert.act(np.array([math.nan, 0, 0, 0]))
