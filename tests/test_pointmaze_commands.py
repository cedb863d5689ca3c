"""The commands behind chapter 8: the guided flat Diffuser (chdlite.flat_value) and its tuning (chdlite.diffuser_recipe), the Fig. 11 gallery, the transfer gap."""
import json

import numpy as np
import pytest
import torch

import chdlite
from chdlite import windows as windows_lib
from chdlite import rewards
from chdlite import diffuser_recipe as dr
from chdlite import flat_value as fv
from chdlite.diffusion import GaussianDiffusion
from chdlite.domain import MAZE
from chdlite.guidance import ValueGuide
from chdlite.planners import diffuser as diffuser_lib

TINY = dict(horizon=16, n_diffusion_steps=4, dim=8, train_steps=5, snapshot_every=0, data=dict(n_steps=3000))
TINY_VALUE = fv.FlatValueConfig(dim=8, dim_mults=(1, 2), batch_size=4, train_steps=5)
OBS, GOAL = np.array([1.0, -1.0, 0.0, 0.0]), np.array([-1.0, 1.0])


@pytest.fixture(scope="module")
def tiny(isolated_cache):
    cfg = chdlite.configs.get("diffuser-umaze", **TINY)
    planner = diffuser_lib.train(cfg, progress=False)
    return cfg, planner, fv.train_value(cfg, TINY_VALUE, progress=False)


def test_value_targets_are_the_clean_windows_steps_to_goal(tiny):
    cfg, planner, _ = tiny
    windows = diffuser_lib.MazeWindows(cfg)
    d = GaussianDiffusion.for_config(cfg)
    g = torch.Generator().manual_seed(0)
    x_t, t, target = fv.noisy_value_inputs(cfg, TINY_VALUE, d, windows, 32, g)
    # the same draw again, to recover the windows the batch used
    idx = torch.randint(0, len(windows.starts), (32,), generator=torch.Generator().manual_seed(0)).numpy()
    rows = windows_lib.stack_window(windows.demos, windows.starts[idx], cfg.horizon)
    want = -rewards.steps_to_goal(rows) / (cfg.horizon - 1)
    np.testing.assert_allclose(target.numpy(), want, rtol=1e-6)
    assert x_t.shape == (32, cfg.horizon, MAZE.row_dim) and t.min() >= 0 and t.max() <= cfg.n_diffusion_steps
    # start and goal stay clean, as the sampler inpaints them
    x0 = torch.as_tensor(windows.normalizer.normalize(rows), dtype=torch.float32)
    st = MAZE.row_states
    torch.testing.assert_close(x_t[:, 0, st], x0[:, 0, st])
    torch.testing.assert_close(x_t[:, -1, st], x0[:, -1, st])
    # a window that is at its goal from the start earns 0; one that arrives last earns -1
    assert target.max() <= 0 and target.min() >= -1


def test_guided_plan_moves_the_mean_but_never_the_endpoints(tiny):
    cfg, planner, value = tiny
    guided = fv.GuidedDiffuser(planner, value, fv.FlatGuidance(scale=10.0, t_max=None))
    a, b = planner.plan(OBS, GOAL, seed=3), guided.plan(OBS, GOAL, seed=3)
    assert np.abs(a.states - b.states).max() > 1e-4
    for p in (a, b):
        np.testing.assert_allclose(p.states[0], OBS, atol=1e-5)
        np.testing.assert_allclose(p.states[-1], [*GOAL, 0.0, 0.0], atol=1e-5)
    # lambda = 0 is the registered, unguided planner exactly
    np.testing.assert_array_equal(guided.with_options(scale=0.0).plan(OBS, GOAL, seed=3).states, a.states)


def test_guidance_climbs_the_value(tiny):
    """One guided mean step raises J_phi at the guided level (the gradient points uphill)."""
    _, planner, value = tiny
    f = fv.log_p(value, planner.horizon)
    g = fv.GuidedDiffuser(planner, value, fv.FlatGuidance(scale=1e-3, t_max=None)).guide()
    x = torch.randn(2, planner.horizon, MAZE.row_dim, generator=torch.Generator().manual_seed(1))
    t = torch.full((2,), 2)
    moved = g(x, torch.ones_like(x), t)
    with torch.no_grad():
        assert bool((f(moved, t) > f(x, t)).all())


def test_bad_inputs_are_refused(tiny):
    cfg, planner, value = tiny
    with pytest.raises(ValueError, match="lambda"):
        fv.FlatGuidance(scale=-1.0)
    with pytest.raises(ValueError, match="without a condition"):
        planner.plan(OBS, GOAL, guide=ValueGuide(lambda x, t: x.sum((1, 2)), condition=lambda x: x))
    other = chdlite.configs.get("diffuser-umaze", **{**TINY, "horizon": 24})
    with pytest.raises(ValueError, match="horizon"):
        fv.GuidedDiffuser(diffuser_lib.train(other, progress=False), value)
    kitchen = chdlite.configs.get("diffuser-kitchen-easy-single")
    with pytest.raises(ValueError, match="kitchen"):
        fv.train_value(kitchen, TINY_VALUE, progress=False)


def test_validation_chooses_the_best_setting_and_test_pairs_with_the_worlds_file(tiny, monkeypatch, tmp_path):
    cands = (("tiny", TINY), ("tiny, longer", {**TINY, "train_steps": 8}))
    grid = ({"scale": 0.0}, {"scale": 1.0})
    sel = dr.validate("umaze", val_episodes=2, val_seed=100_000, candidates=cands, guidance=grid, value=TINY_VALUE)
    assert len(sel["validation"]) == 4
    best = max(r["d4rl_mean"] for r in sel["validation"])
    assert sel["chosen"]["d4rl_mean"] == best
    # a worlds file whose diffuser row scored the same two episodes is paired; one that did not is refused
    chosen = sel["chosen"]
    runs = dr.test("umaze", chosen, episodes=2, worlds_=("pymunk",), value=TINY_VALUE)
    fake = {"runs": [{"maze": "umaze", "task": r["task"], "method": "diffuser", "returns": [0.0, 0.0],
                      "success": [False, False], "start_cells": r["start_cells"].tolist(),
                      "goal_cells": r["goal_cells"].tolist()} for r in runs]}
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "worlds-default-pymunk.json").write_text(json.dumps(fake))
    monkeypatch.setattr(dr, "REPO_ROOT", tmp_path)
    paired = dr.test("umaze", chosen, episodes=2, worlds_=("pymunk",), value=TINY_VALUE)
    for r in paired:
        d = chdlite.evaluation.d4rl_normalized(r["returns"], "umaze") - chdlite.evaluation.d4rl_normalized([0, 0], "umaze")
        assert r["paired"]["diffuser"]["d4rl"]["mean"] == pytest.approx(d.mean())
    fake["runs"][0]["start_cells"] = [[0, 0], [0, 0]]
    (tmp_path / "results" / "worlds-default-pymunk.json").write_text(json.dumps(fake))
    with pytest.raises(ValueError, match="other episodes"):
        dr.test("umaze", chosen, episodes=2, worlds_=("pymunk",), value=TINY_VALUE)


def test_seed_split_and_join_are_checked():
    with pytest.raises(ValueError, match="overlap"):
        dr.run(["umaze"], episodes=10, val_episodes=5, seed=0, val_seed=5)
    part = {"budget": "default", "episodes": 2, "seed": 0, "val_episodes": 2, "val_seed": 9, "value": {},
            "guidance_grid": [], "commit": "x", "dirty": False, "command": "c", "mazes": {"umaze": {}}}
    assert set(dr.join([part, {**part, "mazes": {"medium": {}}}])["mazes"]) == {"umaze", "medium"}
    with pytest.raises(ValueError, match="more than one"):
        dr.join([part, part])
    with pytest.raises(ValueError, match="differ"):
        dr.join([part, {**part, "seed": 1, "mazes": {"large": {}}}])


def test_gallery_plans_from_the_papers_cells(tiny, monkeypatch):
    """The gallery tracks each method's plan from each listed start cell and stores what it drew."""
    from chdlite import gallery
    cfg = chdlite.configs.get("diffuser-large", **TINY)
    planner = diffuser_lib.train(cfg, progress=False)
    monkeypatch.setattr(gallery, "PAPER_CASES", {"far apart": ((1, 4),), "near": ((7, 10),)})
    res = gallery.run("large", "pymunk", methods=("diffuser",), planners={"diffuser": planner})
    assert set(res["episodes"]) == {"diffuser 1,4", "diffuser 7,10"}
    e = res["episodes"]["diffuser 1,4"]
    start = chdlite.envs.maps.get_layout("large").cell_to_xy((1, 4))
    assert np.abs(np.asarray(e["plan"][0]) - start).max() < 0.5 and len(e["plan"]) == cfg.horizon
    assert e["success"] == (e["first_success"] > 0)
    monkeypatch.setattr(gallery, "PAPER_CASES", {"bad": ((0, 0),)})
    with pytest.raises(ValueError, match="wall|free"):
        gallery.run("large", "pymunk", methods=("diffuser",), planners={"diffuser": planner})


def test_transfer_trains_on_pointmaze_demonstrations(isolated_cache, monkeypatch, tmp_path):
    from chdlite import transfer
    monkeypatch.setattr(transfer, "REPO_ROOT", tmp_path)      # no committed worlds file: nothing to pair
    res = transfer.run(["umaze"], episodes=2, methods=("diffuser",), overrides=TINY)
    (r,) = res["runs"]
    assert r["config"]["data"]["world"] == "pointmaze" and r["paired_vs_twin_trained"] is None
    assert len(r["returns"]) == 2 and r["from_cache"] is False
    assert "diffuser" in transfer.table(res)
