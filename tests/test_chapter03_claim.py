"""The claim chapter 03 prints: at the default budget the flat Diffuser clearly works.

Uses the cached model that chapter 03 trains (``python3 run.py test`` runs the notebooks first);
on a cold cache it trains the same config here, which takes a few minutes.
"""
import pytest

import chdlite

EPISODES = 50


@pytest.mark.slow
def test_default_diffuser_reaches_the_umaze_goal():
    cfg = chdlite.configs.get("diffuser-umaze", budget="default")
    planner = chdlite.train(cfg, progress=False)
    scores = chdlite.evaluate(planner, cfg.env_id, episodes=EPISODES, seed=0, reference=False, progress=False)
    s = scores.summary()
    assert s["episodes"] == EPISODES
    assert (scores.start_cells != scores.goal_cells).any(axis=1).all(), "a start cell equals the goal cell"
    assert s["success_rate"] >= 0.80, scores.table()
    # the farthest cells are where an untrained planner fails; they must not be carried by near starts
    assert s["success_farthest"] is not None and s["success_farthest"] >= 0.5, scores.table()
