"""Selection rules over a best-of-N record (chdlite.candidates), on hand-made records."""
import numpy as np
import pytest

from chdlite import candidates


def _cand(success, d4rl, **scores):
    base = {s: 0.0 for s in candidates.SCORES}
    return {"success": success, "d4rl": d4rl, "first_success": 10 if success else -1, **base, **scores}


def _record():
    # episode 0: candidate 0 fails, candidate 1 succeeds and has the higher HL value, candidate 2
    # succeeds with the fewest wall states; episode 1: only candidate 0 succeeds, and every score
    # but "map" prefers candidate 2
    return {"n": 3, "episodes": [
        {"candidates": [_cand(False, 10.0, hl_value=-5.0, map=-0.3),
                        _cand(True, 80.0, hl_value=-1.0, map=-0.2),
                        _cand(True, 90.0, hl_value=-3.0, map=-0.0)]},
        {"candidates": [_cand(True, 70.0, hl_value=-4.0, ll_loss=-0.2, map=-0.0),
                        _cand(False, 5.0, hl_value=-4.0, ll_loss=-0.2, map=-0.1),
                        _cand(False, 20.0, hl_value=-2.0, ll_loss=-0.1, map=-0.4)]}]}


def test_first_is_candidate_zero_and_any_finds_a_success():
    r = _record()
    first = candidates.pick(r, "first", 3)
    assert first["index"].tolist() == [0, 0] and first["success"].tolist() == [False, True]
    any_ = candidates.pick(r, "any", 3)
    assert any_["success"].all() and any_["index"].tolist() == [1, 0]


def test_a_score_picks_its_highest_among_the_first_m():
    r = _record()
    assert candidates.pick(r, "hl_value", 3)["index"].tolist() == [1, 2]
    assert candidates.pick(r, "map", 3)["index"].tolist() == [2, 0]
    # among the first two, episode 1's candidates tie on hl_value: the first of equals is kept
    two = candidates.pick(r, "hl_value", 2)
    assert two["index"].tolist() == [1, 0] and np.allclose(two["d4rl"], [80.0, 70.0])
    # with m = 1 every score is the planner's own plan
    for s in candidates.SCORES:
        assert candidates.pick(r, s, 1)["index"].tolist() == [0, 0]


def test_choose_takes_the_map_free_score_with_most_successes_and_never_the_map():
    r = _record()
    # hl_value: 1 of 2, D4RL 50; ll_loss: episode 0 ties (candidate 0, fails), episode 1 candidate 2
    # (fails): 0 of 2; the others tie everywhere and keep candidate 0: 1 of 2, D4RL 40
    assert candidates.choose(r, 3) == "hl_value"
    assert "map" not in candidates.MAP_FREE
    assert candidates.choose(r, 3, scores=("map", "hl_value")) == "map"


def test_bad_arguments_are_refused_by_name():
    r = _record()
    with pytest.raises(ValueError, match="m must be"):
        candidates.pick(r, "first", 4)
    with pytest.raises(ValueError, match="m must be"):
        candidates.pick(r, "first", True)
    with pytest.raises(ValueError, match="score must be"):
        candidates.pick(r, "value", 2)
    with pytest.raises(ValueError, match="n \\(plans per episode\\)"):
        candidates.score_candidates(object(), episodes=1, seed=0, n=0)
    with pytest.raises(ValueError, match="no recipe candidate named"):
        candidates.run("large", "no such recipe", split="val", episodes=1, n=1)
    with pytest.raises(ValueError, match="split must be"):
        candidates.run("large", candidates.recipe.CANDIDATES[0][0], split="train", episodes=1, n=1)


def test_plan_table_is_episodes_by_plans_and_names_a_missing_field():
    r = _record()
    t = candidates.plan_table(r, "success")
    assert t.shape == (2, 3) and t.tolist() == [[False, True, True], [True, False, False]]
    assert candidates.plan_table(r, "d4rl")[1, 2] == 20.0
    with pytest.raises(ValueError, match="no field 'walls'"):
        candidates.plan_table(r, "walls")
