"""The pymunk maze against gymnasium-robotics PointMaze (MuJoCo): same starts, same expert."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("mujoco")

from chdlite.envs.twin import episode_cells, expert_returns, twin_check  # noqa: E402

EPISODES = 40  # about 10 s for all three mazes on one core


@pytest.mark.parametrize("maze", ["umaze", "medium", "large"])
def test_expert_returns_agree_within_five_percent(maze):
    r = twin_check(maze, episodes=EPISODES, seed=0)
    print(f"{maze}: pymunk {r['pymunk']:.1f}  pointmaze {r['pointmaze']:.1f}  rel {r['rel_diff']:.4f}")
    assert r["rel_diff"] < 0.05, r
    # the episodes mean something: the expert reaches the goal in most of them
    assert np.mean(r["pointmaze_returns"] > 0) > 0.8


def test_twin_episode_cells_and_argument_checks():
    cells = episode_cells("umaze", 5, 0)
    assert cells == episode_cells("umaze", 5, 0) and all(g == (1, 1) and s != g for s, g in cells)
    with pytest.raises(ValueError, match="backend"):
        expert_returns("umaze", backend="box2d", episodes=1)
    with pytest.raises(ValueError, match="unknown maze"):
        expert_returns("hard", episodes=1)
