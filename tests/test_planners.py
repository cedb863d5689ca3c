"""Planners: deterministic plans, shapes and input checks on tiny configs; the chapter-03 claim."""
import numpy as np
import pytest

import chdlite
from chdlite.planners import diffuser, jdm

TINY = dict(train_steps=6, n_diffusion_steps=4, horizon=16, dim=8, dim_mults=(1, 2), batch_size=4,
            snapshot_every=0, data=dict(n_steps=3000))


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    path = tmp_path_factory.mktemp("cache")
    mp.setenv("CHDLITE_CACHE", str(path))
    yield path
    mp.undo()


def test_same_seed_same_training_and_same_plan(cache):
    cfg = chdlite.configs.get("diffuser-umaze", **TINY)
    a = diffuser.train(cfg, retrain=True, progress=False)
    b = diffuser.train(cfg, retrain=True, progress=False)
    assert a.history["loss"] == b.history["loss"]
    obs, goal = np.array([1.0, 1.0, 0.0, 0.0]), np.array([-1.0, 1.0])
    p1, p2 = a.plan(obs, goal, seed=3), b.plan(obs, goal, seed=3)
    np.testing.assert_array_equal(p1.states, p2.states)
    assert not np.array_equal(p1.states, a.plan(obs, goal, seed=4).states)
    assert p1.states.shape == (16, 4) and p1.actions.shape == (16, 2) and p1.subgoals is None
    # the inpainted endpoints are exact in env coordinates
    np.testing.assert_allclose(p1.states[0], obs, atol=1e-5)
    np.testing.assert_allclose(p1.states[-1], [-1.0, 1.0, 0.0, 0.0], atol=1e-5)


def test_cache_reuses_the_trained_model(cache):
    cfg = chdlite.configs.get("diffuser-umaze", **TINY)
    chdlite.train(cfg, progress=False)
    again = chdlite.train(cfg, progress=False)
    assert again.checkpoint["from_cache"]


def test_plan_rejects_bad_inputs(cache):
    planner = chdlite.train(chdlite.configs.get("diffuser-umaze", **TINY), progress=False)
    with pytest.raises(ValueError, match="obs"):
        planner.plan(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="goal_xy"):
        planner.plan(np.zeros(4), np.array([np.nan, 0.0]))


def test_jdm_plans_subgoals_and_trajectory(cache):
    cfg = chdlite.configs.get("jdm-umaze", **TINY, n_subgoals=3)
    planner = chdlite.train(cfg, progress=False)
    obs, goal = np.array([1.0, 1.0, 0.0, 0.0]), np.array([-1.0, 1.0])
    p = planner.plan(obs, goal, seed=0)
    assert p.states.shape == (16, 4) and p.subgoals.shape == (3, 4)
    np.testing.assert_allclose(p.subgoals[0], obs, atol=1e-5)
    np.testing.assert_allclose(p.subgoals[-1], [-1.0, 1.0, 0.0, 0.0], atol=1e-5)
    np.testing.assert_array_equal(p.states, planner.plan(obs, goal, seed=0).states)


def test_unknown_config_and_budget_are_clear_errors():
    with pytest.raises(KeyError, match="known"):
        chdlite.configs.get("diffuser-maze9")
    with pytest.raises(ValueError, match="budget"):
        chdlite.configs.get("diffuser-umaze", budget="huge")
    with pytest.raises(TypeError, match="no field"):
        chdlite.configs.get("diffuser-umaze", hoizon=64)
