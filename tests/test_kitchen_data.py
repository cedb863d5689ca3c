"""The kitchen's training arrays and the execution / scoring of kitchen plans."""
import numpy as np
import pytest

from chdlite import kitchen_data as KD
from chdlite import kitchen_eval as E
from chdlite.bits import from_bits
from chdlite.envs import kitchen as K
from chdlite.envs import kitchen_demos as D
from chdlite.envs import kitchen_optimal as O
from chdlite.envs import kitchen_domain as kd


@pytest.fixture(scope="module")
def data():
    return KD.kitchen_dataset("medium", "multi", 40, seed=11)


def test_layout_shapes_follow_table_5(data):
    n, h, H = 40, K.SETTINGS["medium"]["ll_horizon"], K.SETTINGS["medium"]["flat_horizon"]
    assert data.hl_bits().shape == (n, 11, 224)
    assert data.ll_bits().shape == (n * 10, h, 16)
    assert data.pair_bits().shape == (n * 10, 448)
    assert data.flat_bits().shape == (n, H, 16)
    assert (data.lengths.sum(1) == [len(d) for d in data.demos]).all()


def test_segments_join_into_the_demonstration_and_reach_their_subgoals(data):
    for k, d in enumerate(data.demos):
        hl = from_bits(data.hl_bits()[k].reshape(11, 14, 2, 8))
        assert np.array_equal(kd.tokens_to_state(hl[0]), d.states[0])
        assert np.array_equal(kd.tokens_to_state(hl[-1]), d.problem.goal)
        joined = np.concatenate([data.ll_tokens[k, i, :data.lengths[k, i]] for i in range(10)])
        assert np.array_equal(joined, d.actions)
        pad = data.ll_tokens[k][np.arange(data.h)[None, :] >= data.lengths[k][:, None]]
        assert (pad == kd.PAD_ID).all()
        for i in range(10):                      # each segment, executed from its start, ends at its subgoal
            s = kd.tokens_to_state(data.hl_tokens[k, i])
            for a in data.ll_tokens[k, i, :data.lengths[k, i]]:
                s, why = kd.apply(s, *kd.decode_action(a))
                assert why is None
            assert np.array_equal(s, kd.tokens_to_state(data.hl_tokens[k, i + 1]))


def test_pad_actions_refuses_a_plan_longer_than_its_horizon():
    with pytest.raises(ValueError, match="more than its horizon 3"):
        KD.pad_actions(np.zeros((4, 2), dtype=int), 3, "segment")


def test_execute_scores_demonstrations_optimal_plans_and_stops_where_it_must(data):
    d = data.demos[0]
    ex = E.execute(d.problem, data.flat_tokens[0], "medium")
    assert ex.completed == 10 and ex.executed == len(d) and ex.infeasible is None
    assert np.array_equal(ex.finished, d.finished)
    # a plan cut short finishes fewer sub-tasks; an infeasible action stops execution there
    half = E.execute(d.problem, d.actions[: len(d) // 2], "medium")
    assert 0 < half.completed < 10
    bad = np.concatenate([d.actions[:3], [kd.action_tokens("Scoop", "Bowl")], d.actions[3:]])
    stopped = E.execute(d.problem, bad, "medium")
    assert stopped.executed == 3 and "not in the pot" in stopped.infeasible
    with pytest.raises(ValueError, match="shape"):
        E.execute(d.problem, d.actions[:, :1], "medium")


def test_episode_cap_and_repetition_traps():
    p = K.sample_problem(np.random.default_rng(0))
    loop = np.array([kd.action_tokens("Open", "Fridge"), kd.action_tokens("Close", "Fridge")] * 80)
    ex = E.execute(p, loop, "easy")
    assert ex.executed == K.SETTINGS["easy"]["episode_steps"] and ex.completed == 0
    assert ex.repetition == (("Open", "Fridge"), ("Close", "Fridge"))
    assert E.repetition_trap([("Pick", "Salt"), ("Place", "Table")] * 2) is None


def test_normalized_cumulative_steps():
    p = K.sample_problem(np.random.default_rng(1))
    plan = O.optimal_plan(p)
    opt = E.execute(p, np.array([kd.action_tokens(*a) for a in plan]), "easy")
    assert np.allclose(E.normalized_cumulative_steps(opt.finished, opt.finished), 1.0)
    partial = opt.finished.copy()
    partial[:3] = -1
    out = E.normalized_cumulative_steps(partial, opt.finished)
    assert np.isnan(out[7:]).all() and np.isfinite(out[:7]).all()


def test_kitchen_domain_bits_and_the_segment_reward(data):
    import torch
    from chdlite.domain import KitchenDomain
    dom = KitchenDomain("medium")
    s0, sg = dom.endpoints(data.demos[0].problem.initial, data.demos[0].problem.goal)
    assert s0.shape == sg.shape == (1, 224) and dom.constant_state_bits.sum() == 112
    assert torch.equal(s0[0, dom.constant_state_bits], sg[0, dom.constant_state_bits])   # object names agree
    assert np.array_equal(dom.decode_states(sg)[0], kd.state_tokens(np.array(data.demos[0].problem.goal)))
    bits_ll = torch.as_tensor(data.ll_bits()[:10])
    assert np.array_equal(dom.decode_actions(bits_ll), data.ll_tokens[0])
    # a demonstration's segment earns minus its length; a wrong subgoal or an infeasible action the worst
    for i in range(10):
        r = dom.segment_reward(data.hl_tokens[0, i], data.hl_tokens[0, i + 1], data.ll_tokens[0, i])
        assert r == -data.lengths[0, i]
    worst = -(dom.h + 1)
    assert dom.segment_reward(data.hl_tokens[0, 0], data.hl_tokens[0, 2], data.ll_tokens[0, 0]) == worst
    bad = data.ll_tokens[0, 0].copy()
    bad[0] = kd.action_tokens("Scoop", "Bowl")
    assert dom.segment_reward(data.hl_tokens[0, 0], data.hl_tokens[0, 1], bad) == worst
    broken = data.hl_tokens[0, 1].copy()
    broken[kd.ROW_INDEX["Salt"], 1] = kd.TOKEN_ID["Stove"]                 # not a value of Salt
    assert dom.segment_reward(data.hl_tokens[0, 0], broken, data.ll_tokens[0, 0]) == worst
    with pytest.raises(ValueError, match="the initial state cannot be planned from"):
        dom.endpoints((1, 2), data.demos[0].problem.goal)
    with pytest.raises(ValueError, match="16 values"):
        dom.decode_actions(torch.zeros(3, 8))
    with pytest.raises(ValueError, match="difficulty"):
        KitchenDomain("extreme")


# -- the demonstrations' disk cache -------------------------------------------------------------
def test_demonstrations_are_cached_on_disk_and_read_back_exactly(tmp_path, monkeypatch):
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path))
    first = KD.cached_demonstrations("easy", "single", 5, 3)
    files = list((tmp_path / "data").glob("kitchen-easy-single-*.npz"))
    assert len(files) == 1

    def must_not_script(*args):
        raise AssertionError("the cached file should have been read")

    monkeypatch.setattr(KD, "demonstrations", must_not_script)
    again = KD.cached_demonstrations("easy", "single", 5, 3)
    fresh = D.demonstrations("easy", "single", 5, 3)
    for a, b, c in zip(first, again, fresh):
        assert a.problem == b.problem == c.problem
        for name in ("actions", "states", "finished"):
            assert np.array_equal(getattr(b, name), getattr(c, name)), name
            assert getattr(b, name).dtype == getattr(c, name).dtype, name
    with pytest.raises(ValueError, match="do not hold 6 demonstrations"):
        KD._load_demonstrations(files[0], 6)
    files[0].write_bytes(b"not an npz file")
    with pytest.raises(ValueError, match="delete it to regenerate"):
        KD.cached_demonstrations("easy", "single", 5, 3)
    with pytest.raises(ValueError, match="positive integer"):
        KD.cached_demonstrations("easy", "single", 0, 3)


def test_the_demonstration_files_name_their_arguments(tmp_path, monkeypatch):
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path))
    KD.cached_demonstrations("easy", "single", 3, 0)
    KD.cached_demonstrations("easy", "single", 3, 1)
    KD.cached_demonstrations("easy", "single", 4, 0)
    assert len(list((tmp_path / "data").glob("kitchen-easy-single-*.npz"))) == 3
