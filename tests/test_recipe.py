"""The recipe search (chdlite.recipe) on a tiny candidate: validation seeds only, costs recorded."""
import json

import numpy as np
import pytest

from chdlite import recipe
from conftest import TINY_HIER as TINY
from chdlite.mechanisms import VAL_SEED


def test_recipe_records_validation_scores_and_training_costs(isolated_cache, tmp_path):
    out = tmp_path / "recipe.json"
    res = recipe.run("umaze", (("tiny", TINY),), val_episodes=2, out=out, test_episodes=2)
    c, expert = res["candidates"]
    # the expert row: the same LL between subgoals from the expert's rollout, which never enter a wall
    assert expert["expert_subgoals"] and not c["expert_subgoals"] and set(expert["train_seconds"]) == {"ll"}
    assert expert["subgoal_in_wall_rate"] == 0.0 and len(expert["success"]) == 2
    assert res["val_seed"] == VAL_SEED and len(c["success"]) == 2 and len(c["d4rl"]) == 2
    assert set(c["train_seconds"]) >= {"hl", "ll"} and all(v >= 0 for v in c["train_seconds"].values())
    assert 0.0 <= c["subgoal_in_wall_rate"] <= 1.0 and np.isfinite(c["states_in_walls"])
    # the unguided evaluation of the same candidate, on the same validation episodes
    assert len(c["success_unguided"]) == 2 and expert["success_unguided"] is None
    assert json.loads(out.read_text())["candidates"][0]["name"] == "tiny"
    assert "tiny" in recipe.table(out) and "held-out test" in recipe.table(out)
    # the held-out test: lambda_g chosen on the validation seeds, scored on the test seeds 0..
    t = c["test"]
    assert "test" not in expert and t["chosen"] in t["grid"] and len(t["validation"]) == len(t["grid"])
    assert t["seed"] == 0 and len(t["success"]) == len(t["d4rl"]) == len(t["start_cells"]) == 2
    with pytest.raises(ValueError, match="overlap"):
        recipe.run("umaze", (("tiny", TINY),), val_episodes=2, test_episodes=2, test_seed=VAL_SEED - 1)


def test_the_grid_with_the_classifier_off_shares_its_validation_evaluations_with_the_columns(
        isolated_cache, monkeypatch):
    calls = []
    real = recipe.evaluate
    monkeypatch.setattr(recipe, "evaluate", lambda p, *a, **k: calls.append(recipe._guidance(p)) or real(p, *a, **k))
    res = recipe.run("umaze", (("tiny", TINY),), val_episodes=2, test_episodes=2, expert_row=False,
                     grid="with-unguided")
    c = res["candidates"][0]
    t = c["test"]
    assert res["grid"] == "with-unguided" and t["grid"][0] == {"classifier": "none"} and len(t["validation"]) == 3
    # the unguided column is the grid's first point, the config's scale (1.0) its last: evaluated once each
    assert t["validation"][0]["success"] == float(np.mean(c["success_unguided"]))
    assert t["validation"][2]["d4rl_mean"] == pytest.approx(float(np.mean(c["d4rl"])))
    # three validation settings and the test of the chosen one: four evaluations in all
    assert len(calls) == 4 and len(set(calls[:3])) == 3
    with pytest.raises(ValueError, match="grid must be one of"):
        recipe.run("umaze", (("tiny", TINY),), val_episodes=2, grid="wide")


def test_large_hl_recipe_changes_only_the_hl_and_the_search_starts_from_the_shared_recipe():
    import chdlite
    from chdlite.hier_configs import HL_RECIPES
    registered = chdlite.configs.get("bhd-large", "default")
    start = chdlite.configs.get("bhd-large", "default", **recipe.starting_point("large"))
    for k, v in HL_RECIPES["large"].items():
        assert getattr(registered, k) == v
    assert registered.key("hl") != start.key("hl")
    assert registered.key("ll") == start.key("ll")
    assert registered.key("classifier", "hl") == start.key("classifier", "hl")
    # the starting point is the recipe the other mazes use: their HL keys differ only by the maze
    medium = chdlite.configs.get("bhd-medium", "default").key("hl")
    assert {k: v for k, v in start.key("hl").items() if k not in ("data", "n_subgoals")} == \
           {k: v for k, v in medium.items() if k not in ("data", "n_subgoals")}
    assert recipe.starting_point("medium") == {} and recipe.starting_point("large", "full") == {}


def test_every_candidate_is_a_distinct_large_config_whose_hl_builds():
    from chdlite.planners.hierarchy import build_hl
    names = [n for n, _ in recipe.CANDIDATES]
    assert len(set(names)) == len(names)
    hl_keys = set()
    for name, model in recipe.CANDIDATES:
        cfg = recipe.candidate_config("large", model)
        for k, v in model.items():            # each field the candidate names reaches the config
            fields = v.items() if k == "data" else [(k, v)]
            owner = cfg.data if k == "data" else cfg
            assert all(getattr(owner, f) == x for f, x in fields), (name, k)
        assert build_hl(cfg).horizon == cfg.n_subgoals
        hl_keys.add(json.dumps(cfg.key("hl"), sort_keys=True, default=str))
    # each candidate changes something the HL's cache key holds, so each trains its own HL
    assert len(hl_keys) == len(names)


def test_load_appends_partial_runs_with_their_own_commit_and_refuses_mismatched_parts(tmp_path):
    base = {"maze": "large", "budget": "default", "val_seed": VAL_SEED, "val_episodes": 30, "commit": "aaa",
            "machine": {"cpu_count": 2}, "dirty": False, "command": "main",
            "candidates": [{"name": "a", "model": {}}]}
    (tmp_path / "recipe-default-large.json").write_text(json.dumps(base))
    assert recipe.load("large", folder=tmp_path)["candidates"][0]["commit"] == "aaa"
    part = {**base, "commit": "bbb", "command": "part", "candidates": [{"name": "b", "model": {"x": 1}}]}
    (tmp_path / "recipe-default-large-b.json").write_text(json.dumps(part))
    res = recipe.load("large", folder=tmp_path)
    assert [(c["name"], c["commit"]) for c in res["candidates"]] == [("a", "aaa"), ("b", "bbb")]
    assert res["parts"][0]["file"] == "recipe-default-large-b.json"
    assert recipe.load("medium", folder=tmp_path) is None
    (tmp_path / "recipe-default-large-c.json").write_text(json.dumps({**part, "val_episodes": 10}))
    with pytest.raises(ValueError, match="val_episodes"):
        recipe.load("large", folder=tmp_path)
    (tmp_path / "recipe-default-large-c.json").write_text(json.dumps(part))       # "b" again
    with pytest.raises(ValueError, match="already in the table"):
        recipe.load("large", folder=tmp_path)


def test_only_needs_its_own_out_file_and_a_known_candidate(capsys, tmp_path):
    for argv, message in ((["--only", "shared CPU recipe"], "own --out"),
                          (["--only", "no such recipe", "--out", str(tmp_path / "x.json")], "no candidate named")):
        with pytest.raises(SystemExit):
            recipe.main(argv)
        assert message in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()


def test_failures_by_distance_counts_each_episode_once_and_groups_by_maze_distance():
    # U-maze, goal (1, 1): (1, 2) is 1 move away, (1, 3) 2, (3, 1) 6
    cells = [[1, 2], [1, 3], [1, 3], [3, 1]]
    runs = [{"success": [True, False, True, False], "start_cells": cells},
            {"success": [True, False, False, False], "start_cells": cells}]
    rows = recipe.failures_by_distance(runs, "umaze")
    by = {r["distance"]: r for r in rows}
    assert sorted(by) == [1, 2, 6]
    assert by[1]["failure"] == 0.0 and by[1]["episodes"] == 1
    # episode 2 failed in both runs (1.0), episode 3 in one of two (0.5): mean 0.75 over 2 episodes
    assert by[2]["failure"] == 0.75 and by[2]["cells"] == [(1, 3)]
    assert np.isclose(by[2]["failure_se"], np.std([1.0, 0.5], ddof=1) / np.sqrt(2))
    assert by[6]["failure"] == 1.0
    # shares of all failures: 1.5 of 2.5 start 2 moves away, 1 of 2.5 six moves away
    assert np.isclose(by[2]["share"], 0.6) and np.isclose(by[6]["share"], 0.4)
    assert np.isclose(sum(r["share"] for r in rows), 1.0)
    assert recipe.start_distances(cells, "umaze").tolist() == [1, 2, 2, 6]


def test_failures_by_distance_refuses_runs_on_other_episodes():
    a = {"success": [True, False], "start_cells": [[1, 2], [1, 3]]}
    b = {"success": [True, False], "start_cells": [[1, 3], [1, 2]]}
    with pytest.raises(ValueError, match="other episodes"):
        recipe.failures_by_distance([a, b], "umaze")
    with pytest.raises(ValueError, match="at least one run"):
        recipe.failures_by_distance([], "umaze")


def test_expert_steps_grow_with_the_distance_to_the_goal():
    steps = recipe.expert_steps("umaze", [(1, 2), (3, 1)], seeds=(0,))
    assert set(steps) == {(1, 2), (3, 1)}
    assert 0 < steps[(1, 2)] < steps[(3, 1)]
    with pytest.raises(ValueError, match="start cell"):
        recipe.expert_steps("umaze", [(0, 0)])      # a wall
