"""The kitchen's Transformer baseline and its results command, on tiny settings."""

import numpy as np
import pytest
import torch

from chdlite import kitchen_results as R
from chdlite.envs import kitchen as K
from chdlite.envs import kitchen_domain as kd
from chdlite.envs.kitchen_demos import demonstrate
from chdlite.planners import transformer as T

TINY = T.TransformerConfig(n_demos=12, d_model=32, n_layers=1, n_heads=2, batch_size=4, train_steps=20,
                           lr_warmup=0)


def test_training_sequences_supervise_only_the_actions_and_eos():
    ids, mask = T.training_sequences(TINY)
    assert ids.shape == (12, TINY.max_len)
    targets = ids[:, 1:][mask[:, :-1]]
    motions_targets = set(kd.TOKEN_ID[w] for w in kd.MOTIONS) | {kd.TOKEN_ID[w] for m in kd.SCHEMAS.values()
                                                                 for w in m[0]} | {T.EOS}
    assert set(targets.tolist()) <= motions_targets
    assert (ids[:, :T.PROMPT] == torch.as_tensor(T.prompt_tokens(K.sample_problem(np.random.default_rng(0))))).all(1)[0]
    # every supervised sequence ends with exactly one [EOS] target
    assert ((ids[:, 1:] == T.EOS) & mask[:, :-1]).sum(1).eq(1).all()


def test_transformer_trains_caches_and_plans_within_the_cap(tmp_path, monkeypatch):
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path))
    first = T.TransformerPlanner.train(TINY, progress=False)
    again = T.TransformerPlanner.train(TINY, progress=False)
    assert not first.payload["from_cache"] and again.payload["from_cache"]
    problems = R.test_problems("single", 3)
    plans = again.plan_batch(problems)
    cap = K.SETTINGS["easy"]["episode_steps"]
    assert len(plans) == 3 and all(p.ndim == 2 and p.shape[1] == 2 and len(p) <= cap for p in plans)
    assert np.array_equal(again.plan(problems[0]), plans[0])
    with pytest.raises(ValueError, match="list of kitchen Problems"):
        again.plan_batch([])


def test_config_refuses_bad_settings():
    with pytest.raises(ValueError, match="difficulty"):
        T.TransformerConfig(difficulty="extreme")
    with pytest.raises(ValueError, match="divisible"):
        T.TransformerConfig(d_model=30, n_heads=4)


def test_score_of_references_and_seed_ranges():
    problems = R.test_problems("multi", 4)
    assert R.TRAIN_SEEDS <= R.VAL_SEED < R.TEST_SEED
    optimal = R.optimal_executions(problems, "easy")
    assert all(o.completed == 10 for o in optimal)
    demos = [demonstrate(p, "easy", np.random.default_rng(k)) for k, p in enumerate(problems)]
    s = R.score(problems, [d.actions for d in demos], "easy", optimal)
    assert s["mean"] == 10 and s["all_ten"] == 1.0 and s["infeasible_rate"] == 0
    assert s["normalized_cumulative_steps"][-1] >= 1.0       # nothing finishes all ten faster than A*
    cut = R.score(problems, [d.actions[:5] for d in demos], "easy", optimal)
    assert cut["mean"] < 10 and cut["episodes_reaching_j"][-1] == 0


def test_single_problems_repeat_often_multi_rarely():
    seen_single = R.training_problems("single", 500)
    seen_multi = R.training_problems("multi", 500)
    tests = lambda task: R.test_problems(task, 60)
    assert np.mean([p in seen_single for p in tests("single")]) > 0.2
    assert np.mean([p in seen_multi for p in tests("multi")]) < 0.05


def test_merge_joins_disjoint_settings_and_refuses_mismatches(tmp_path):
    import json
    base = {"schema": R.SCHEMA, "budget": "default", "episodes": 5, "test_seed": R.TEST_SEED, "commit": "abc",
            "dirty": False, "command": ["python -m chdlite.kitchen_results", "--settings", "x"]}
    row = lambda *c: {"completed": list(c)}
    a = dict(base, settings={"hard-single": {"optimal_length": [5, 6], "planners": {"bhd": row(1, 2)}}})
    b = dict(base, settings={"easy-single": {"optimal_length": [4, 4], "planners": {"bhd": row(3, 3)}}})
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(a))
    pb.write_text(json.dumps(b))
    merged = R.merge([pa, pb])
    assert list(merged["settings"]) == ["easy-single", "hard-single"] and len(merged["command"]) == 2
    pb.write_text(json.dumps(dict(b, budget="full")))
    with pytest.raises(ValueError, match="differ in 'budget'"):
        R.merge([pa, pb])
    pb.write_text(json.dumps(a))
    with pytest.raises(ValueError, match="more than one file"):
        R.merge([pa, pb])
    # the same setting with other planners on the same problems joins, even from another commit
    c = dict(base, commit="def", settings={"hard-single": {"optimal_length": [5, 6], "planners": {"chd": row(2, 4)}}})
    pb.write_text(json.dumps(c))
    merged = R.merge([pa, pb])
    hard = merged["settings"]["hard-single"]
    assert set(hard["planners"]) == {"bhd", "chd"} and merged["commits"] == ["abc", "def"]
    assert hard["planners"]["chd"]["commit"] == "def" and hard["paired"]["bhd - chd"]["mean"] == -1.5
    # a merged file merges again: its commits, commands and row commits carry over
    pm, pd = tmp_path / "merged.json", tmp_path / "d.json"
    pm.write_text(json.dumps(merged))
    pd.write_text(json.dumps(dict(base, commit="ghi", settings={"easy-multi": {"optimal_length": [3, 3],
                                                                             "planners": {"bhd": row(0, 1)}}})))
    again = R.merge([pm, pd])
    assert again["commits"] == ["abc", "def", "ghi"] and len(again["command"]) == 3
    assert again["settings"]["hard-single"]["planners"]["chd"]["commit"] == "def"
    assert again["settings"]["easy-multi"]["planners"]["bhd"]["commit"] == "ghi"
    c["settings"]["hard-single"]["optimal_length"] = [5, 7]
    pb.write_text(json.dumps(c))
    with pytest.raises(ValueError, match="other test problems"):
        R.merge([pa, pb])


def test_merge_with_replace_swaps_a_rerun_row_and_records_it(tmp_path):
    import json
    base = {"schema": R.SCHEMA, "budget": "default", "episodes": 2, "test_seed": R.TEST_SEED, "dirty": False,
            "command": ["python -m chdlite.kitchen_results"]}
    row = lambda *c: {"completed": list(c)}
    old = dict(base, commit="abc", settings={"hard-single": {"optimal_length": [5, 6],
                                                             "planners": {"bhd": row(1, 2), "chd": row(0, 0)}}})
    new = dict(base, commit="def", grid_extensions=2,
               settings={"hard-single": {"optimal_length": [5, 6], "planners": {"bhd": row(3, 3)}}})
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(old))
    pb.write_text(json.dumps(new))
    with pytest.raises(ValueError, match="more than one file"):
        R.merge([pa, pb])                                     # without replace a repeat is refused
    merged = R.merge([pa, pb], replace=True)
    hard = merged["settings"]["hard-single"]
    assert hard["planners"]["bhd"]["completed"] == [3, 3] and hard["planners"]["bhd"]["commit"] == "def"
    assert hard["planners"]["chd"]["commit"] == "abc" and hard["paired"]["bhd - chd"]["mean"] == 3.0
    assert merged["replaced"] == [["hard-single", "bhd", "abc"]] and merged["grid_extensions"] == 2


def test_the_guidance_grid_grows_only_while_the_choice_is_at_its_top():
    grid = R.GUIDANCE_GRID
    tried = {}
    assert R.grid_to_try(tried) == grid[0]
    inside = {0.0: 1.0, 0.1: 2.0, 1.0: 1.5, 10.0: 0.5}          # best inside the grid: settled
    assert R.grid_to_try(inside) is None
    top = {0.0: 1.0, 0.1: 1.0, 1.0: 1.5, 10.0: 2.0}             # best at the top: try ten times more
    assert R.grid_to_try(top) == 100.0
    assert R.grid_to_try({**top, 100.0: 2.0}) is None            # a tie goes to the smaller scale: settled
    assert R.grid_to_try({**top, 100.0: 3.0}) == 1000.0
    assert R.grid_to_try({**top, 100.0: 3.0, 1000.0: 4.0}) is None   # at most GRID_EXTENSIONS times
    assert R.best_scale({**top, 100.0: 2.0}) == 10.0


def test_the_references_and_a_diffusion_planners_plans_are_the_same_in_forked_processes(tmp_path, monkeypatch):
    """optimal_executions and DiffusionOnTokens.plan_batch spread their problems over
    chdlite.workers.forked_map: with two processes they must give what one gives."""
    import chdlite
    from chdlite import configs
    from chdlite.workers import EVAL_PROCESSES_ENV
    from conftest import TINY_KITCHEN

    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path))
    problems = R.test_problems("single", 3)
    planner = R.DiffusionOnTokens(chdlite.train(configs.get("chd-kitchen-easy-single", **TINY_KITCHEN), progress=False))
    out = {}
    for n in ("1", "2"):
        monkeypatch.setenv(EVAL_PROCESSES_ENV, n)
        for f in (tmp_path / "kitchen-optimal").glob("*.json"):
            f.unlink()                             # the searches themselves run in the children
        out[n] = (R.optimal_executions(problems, "easy"), planner.plan_batch(problems))
    (ref1, plans1), (ref2, plans2) = out["1"], out["2"]
    assert [r.finished.tolist() for r in ref1] == [r.finished.tolist() for r in ref2]
    assert all(r.completed == 10 for r in ref2)
    assert len(plans2) == 3 and all(np.array_equal(a, b) for a, b in zip(plans1, plans2))
