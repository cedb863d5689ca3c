"""Planners: deterministic plans, shapes and input checks on tiny configs; the chapter-03 claim."""
import numpy as np
import pytest
import torch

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


def test_repaint_resampling_is_off_by_default_and_deterministic(isolated_cache):
    import dataclasses
    import chdlite
    tiny = dict(train_steps=4, cls_train_steps=4, n_diffusion_steps=3, n_subgoals=3, h=8, hl_dim=8,
                hl_dim_mults=(1, 2), ll_dim=8, ll_dim_mults=(1, 2), cls_dim=8, cls_dim_mults=(1, 2), cls_hidden=16,
                batch_size=4, ll_batch_size=4, cls_batch_size=4, data=dict(n_steps=3000), snapshot_every=0,
                ll_subgoal_input="cond+inpaint", parallel="serial")
    p = chdlite.train(chdlite.configs.get("chd-umaze", **tiny), progress=False)
    obs, goal = np.array([-1.0, -1.0, 0.0, 0.0]), np.array([-1.0, 1.0])
    base = p.plan(obs, goal, seed=1)
    again = p.with_options(ll_resample=1).plan(obs, goal, seed=1)
    np.testing.assert_array_equal(base.states, again.states)
    r1, r2 = (p.with_options(ll_resample=3).plan(obs, goal, seed=1) for _ in range(2))
    np.testing.assert_array_equal(r1.states, r2.states)                      # its extra draws are seeded
    assert not np.allclose(r1.states, base.states)
    assert r1.info["ll_calls"] == 3 * base.info["ll_calls"]
    sync = p.with_options(ll_resample=2, schedule_mode="sync").plan(obs, goal, seed=1)
    assert sync.info["ll_calls"] == 2 * p.cfg.n_diffusion_steps
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="ll_resample"):
            dataclasses.replace(p.cfg, ll_resample=bad)


def test_hl_noise_scale_scales_only_the_hl_draws_and_zero_makes_the_subgoals_seed_free(isolated_cache):
    import dataclasses
    import chdlite
    from chdlite import temperature
    tiny = dict(train_steps=4, cls_train_steps=4, n_diffusion_steps=3, n_subgoals=3, h=8, hl_dim=8,
                hl_dim_mults=(1, 2), ll_dim=8, ll_dim_mults=(1, 2), cls_dim=8, cls_dim_mults=(1, 2), cls_hidden=16,
                batch_size=4, ll_batch_size=4, cls_batch_size=4, data=dict(n_steps=3000), snapshot_every=0,
                classifier="none")
    p = chdlite.train(chdlite.configs.get("bhd-umaze", **tiny), progress=False)
    assert p.cfg.hl_noise_scale == 1.0                              # the paper's DDPM by default
    z, z_half = p.noise(5), p.with_options(hl_noise_scale=0.5).noise(5)
    torch.testing.assert_close(z_half.g_T, 0.5 * z.g_T)
    torch.testing.assert_close(z_half.z_g, 0.5 * z.z_g)
    torch.testing.assert_close(z_half.x_T, z.x_T)                   # the LL's draws are never scaled
    torch.testing.assert_close(z_half.z_x, z.z_x)
    obs, goal = np.array([-1.0, -1.0, 0.0, 0.0]), np.array([-1.0, 1.0])
    np.testing.assert_array_equal(p.plan(obs, goal, seed=2).states,
                                  p.with_options(hl_noise_scale=1.0).plan(obs, goal, seed=2).states)
    cold = p.with_options(hl_noise_scale=0.0)
    a, b = cold.plan(obs, goal, seed=2), cold.plan(obs, goal, seed=3)
    np.testing.assert_array_equal(a.subgoals, b.subgoals)           # alpha = 0: no HL noise at all
    assert not np.array_equal(a.states, b.states)                   # the LL still draws its own
    warm_a, warm_b = p.plan(obs, goal, seed=2), p.plan(obs, goal, seed=3)
    assert not np.array_equal(warm_a.subgoals, warm_b.subgoals)
    for bad in (-0.1, 1.5, float("nan"), True, "0.5"):
        with pytest.raises(ValueError, match="hl_noise_scale"):
            dataclasses.replace(p.cfg, hl_noise_scale=bad)
    # the experiment's grid: alpha-major, the baseline alpha always in it
    g = temperature.grid((1.0, 0.5), ({"lambda_g": 0.1}, {"lambda_g": 1.0}))
    assert g == ({"hl_noise_scale": 1.0, "lambda_g": 0.1}, {"hl_noise_scale": 1.0, "lambda_g": 1.0},
                 {"hl_noise_scale": 0.5, "lambda_g": 0.1}, {"hl_noise_scale": 0.5, "lambda_g": 1.0})
    with pytest.raises(ValueError, match="must include 1.0"):
        temperature.grid((0.5, 0.25))
    with pytest.raises(ValueError, match="distinct"):
        temperature.grid((1.0, 1.0))
    with pytest.raises(ValueError, match="kind must be"):
        temperature.planner_and_grid("umaze", kind="jdm")
    with pytest.raises(ValueError, match="kind must be"):
        temperature.record_name("umaze", kind="jdm")
    with pytest.raises(ValueError, match="the grid's axis"):
        temperature.run("umaze", val_episodes=1, test_episodes=1, fixed={"hl_noise_scale": 0.5})
    assert temperature.record_name("large") == "temperature-default-large.json"
    # a recipe candidate's BHD in place of the registered one: only the fields its row names change
    name = "HL: width 64, lr 3e-3, batch 256, 12000 steps; 400k demonstration steps"
    cand, reg = temperature.bhd_config("large", recipe=name), temperature.bhd_config("large")
    assert cand.data.n_steps == 400_000 and reg.data.n_steps == 200_000
    assert dataclasses.replace(cand, data=reg.data) == reg
    with pytest.raises(ValueError, match="unknown recipe"):
        temperature.bhd_config("large", recipe="no such candidate")
    with pytest.raises(ValueError, match="recipe names a BHD candidate"):
        temperature.planner_and_grid("large", kind="chd", recipe=name)
    assert temperature.record_name("medium", kind="chd", ll="hl_x0") == "temperature-chd-hl_x0-default-medium.json"


def test_temperature_records_load_by_path_and_partial_runs_are_refused(tmp_path):
    from chdlite import temperature
    import json
    assert temperature.load_file(tmp_path / "none.json") is None
    (tmp_path / "partial.json").write_text(json.dumps({"maze": "large", "validation": []}))
    with pytest.raises(ValueError, match="partial run"):
        temperature.load_file(tmp_path / "partial.json")
    (tmp_path / "done.json").write_text(json.dumps({"maze": "large", "complete": True}))
    assert temperature.load_file(tmp_path / "done.json")["maze"] == "large"
    assert temperature.load("large", folder=tmp_path) is None          # not the default file name


def test_temperature_versus_pairs_two_records_on_the_same_episodes():
    from chdlite import temperature

    def rec(success, d4rl, cells=((0, 0), (1, 1), (2, 2), (3, 3))):
        ev = {"setting": {"hl_noise_scale": 0.5}, "success": success, "d4rl": d4rl, "start_cells": [list(c) for c in cells]}
        return {"maze": "medium", "test_seed": 0, "test_episodes": 4, "test": {"chosen": ev, "baseline": ev}}

    a = rec([True, True, False, True], [100.0, 90.0, 0.0, 80.0])
    b = rec([True, False, True, False], [90.0, 0.0, 70.0, 0.0])
    v = temperature.versus(a, b)
    for role in ("chosen", "baseline"):
        assert v[role]["repaired"] == 2 and v[role]["broken"] == 1     # episodes 1 and 3; episode 2
        assert v[role]["success"]["mean"] == pytest.approx(0.25) and v[role]["success"]["n"] == 4
        assert v[role]["d4rl"]["mean"] == pytest.approx((10 + 90 - 70 + 80) / 4)
    assert temperature.repaired_broken([True, False, True], [False, False, True]) == (1, 0)
    with pytest.raises(ValueError, match="equal lengths"):
        temperature.repaired_broken([True], [True, False])
    with pytest.raises(ValueError, match="different cells"):
        temperature.versus(a, rec(b["test"]["chosen"]["success"], [0.0] * 4, cells=((0, 0), (1, 1), (2, 2), (4, 4))))
    with pytest.raises(ValueError, match="different test episodes"):
        temperature.versus(a, {**b, "test_seed": 7})


def test_chd_grid_is_the_isolation_tables_weights_times_its_guidance_grid():
    from chdlite import isolation
    assert isolation.chd_grid("hl_x0") == isolation.CHD_GRID               # weight 1: no extra field
    faithful = isolation.chd_grid("faithful")
    assert len(faithful) == len(isolation.LLS["faithful"]["weights"]) * len(isolation.CHD_GRID)
    assert faithful[0] == {"ll_guidance_weight": isolation.LLS["faithful"]["weights"][0], **isolation.CHD_GRID[0]}
    with pytest.raises(ValueError, match="unknown LL"):
        isolation.chd_grid("inpaint")
