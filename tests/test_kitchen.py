"""The toy kitchen: its rules, codec, environment, demonstrations and optimal reference."""
import gymnasium as gym
import matplotlib
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import chdlite.envs  # noqa: F401  (registers the ids)
from chdlite.bits import from_bits, to_bits
from chdlite.envs import kitchen as K
from chdlite.envs import kitchen_demos as D
from chdlite.envs import kitchen_optimal as O
from chdlite.envs import kitchen_domain as kd

matplotlib.use("Agg")


def _random_states(n, seed=0, steps=60):
    """States reached by random feasible actions from random problems."""
    rng = np.random.default_rng(seed)
    actions = kd.grounded_actions()
    out = []
    for _ in range(n):
        p = K.sample_problem(rng, ("single", "multi")[int(rng.integers(2))])
        s, mask = np.array(p.initial), 0
        for _ in range(int(rng.integers(steps))):
            m, t = actions[int(rng.integers(len(actions)))]
            s2, why = kd.apply(s, m, t)
            if why is None:
                s = s2
                mask |= int(np.dot(K.subtask_holds(s, p.goal), 1 << np.arange(10)))
        out.append((p, s, mask))
    return out


# ---------------------------------------------------------------- vocabulary and codec
def test_vocabulary_lists_every_word_once_and_fits_eight_bits():
    words = set(kd.MOTIONS) | set(kd.ROW_NAMES) | {v for vals in kd.ROWS.values() for v in vals}
    assert words | set(kd.SPECIAL) == set(kd.VOCAB)
    assert len(set(kd.VOCAB)) == len(kd.VOCAB) <= 256
    for motion, (targets, _, _) in kd.SCHEMAS.items():
        assert motion in kd.TOKEN_ID and all(t in kd.TOKEN_ID for t in targets)


def test_text_tokens_bits_round_trip():
    for _, s, _ in _random_states(30, seed=1):
        assert np.array_equal(kd.parse_state(kd.state_text(s)), s)
        tokens = kd.state_tokens(s)
        bits = to_bits(tokens)
        assert bits.shape == (kd.N_ROWS, 2, 8) and set(np.unique(bits)) <= {-1.0, 1.0}
        assert np.array_equal(kd.tokens_to_state(from_bits(bits)), s)
    ids = torch.arange(256)
    assert torch.equal(from_bits(to_bits(ids)), ids)
    assert torch.equal(from_bits(to_bits(ids) * 0.3 + 0.01 * torch.sign(to_bits(ids))), ids)


def test_bad_states_and_tokens_are_named():
    s = np.array(K.sample_problem(np.random.default_rng(0)).initial)
    with pytest.raises(ValueError, match="'Spoon' is not a token"):
        kd.parse_state(kd.state_text(s).replace("Salt", "Spoon", 1))
    with pytest.raises(ValueError, match="not 'Object Value'"):
        kd.parse_state(kd.state_text(s).replace("Pot Cabinet", "Pot", 1).replace("Pot Counter", "Pot", 1)
                       .replace("Pot Table", "Pot", 1))
    with pytest.raises(ValueError, match="is not a value of Chicken"):
        kd.parse_state("Chicken Stove\n" + "\n".join(kd.state_text(s).splitlines()[1:]))
    with pytest.raises(ValueError, match="shape"):
        kd.check_state(s[:5])
    with pytest.raises(ValueError, match="value index 9"):
        bad = s.copy()
        bad[0] = 9
        kd.check_state(bad)
    two = s.copy()
    two[kd.ROW_INDEX["Salt"]] = kd.ROWS["Salt"].index("Hand")
    two[kd.ROW_INDEX["Pepper"]] = kd.ROWS["Pepper"].index("Hand")
    with pytest.raises(ValueError, match="Salt and Pepper are all in the one hand"):
        kd.check_state(two)
    with pytest.raises(ValueError, match="does not fit in 8 bits"):
        to_bits(np.array([256]))
    with pytest.raises(ValueError, match="8 bits"):
        from_bits(np.zeros((3, 7)))


# ---------------------------------------------------------------- rules
def test_infeasible_actions_leave_the_state_and_say_why():
    p = K.sample_problem(np.random.default_rng(2))
    s = np.array(p.initial)
    cases = [("Place", "Table", "the hand is empty"), ("Close", "Fridge", "already closed"),
             ("Scoop", "Bowl", "not in the pot"), ("Fly", "Table", "not a motion"),
             ("Pick", "Fridge", "Pick cannot take 'Fridge'")]
    for m, t, why in cases:
        s2, reason = kd.apply(s, m, t)
        assert np.array_equal(s2, s) and why in reason
    s2, _ = kd.apply(s, "Pick", "Kettle")
    assert kd.apply(s2, "Open", "Fridge")[1] == "the hand already holds the Kettle"


def test_order_matters_closed_doors_one_hand_one_item_per_burner():
    rng = np.random.default_rng(0)
    while True:
        p = K.sample_problem(rng)
        if kd.value(p.initial, "Kettle") == "Stove" and kd.value(p.initial, "Pot") == "Cabinet":
            break
    s = np.array(p.initial)
    assert "closed Cabinet" in kd.apply(s, "Pick", "Pot")[1]
    s, _ = kd.apply(s, "Open", "Cabinet")
    s, _ = kd.apply(s, "Pick", "Pot")
    assert kd.apply(s, "Place", "Stove")[1] == "the Stove is taken by the Kettle"
    # a raw chicken in a full pot on a lit stove does not cook: washing comes first
    t = dict(zip(kd.ROW_NAMES, (kd.ROWS[r][0] for r in kd.ROW_NAMES)))
    t.update(Chicken="InPot", Pot="Stove", Lid="OnPot", PotWater="Full", Kettle="Counter", StoveKnob="Off")
    raw = np.array([kd.ROWS[r].index(t[r]) for r in kd.ROW_NAMES])
    cooked, _ = kd.apply(raw, "TurnOn", "StoveKnob")
    assert kd.value(cooked, "ChickenState") == "Raw"
    raw[kd.ROW_INDEX["ChickenState"]] = kd.ROWS["ChickenState"].index("Washed")
    cooked, _ = kd.apply(raw, "TurnOn", "StoveKnob")
    assert kd.value(cooked, "ChickenState") == "Cooked"


def test_random_actions_never_break_the_invariants_or_raise():
    rng = np.random.default_rng(3)
    env = gym.make(K.ENV_IDS["hard"], task="multi")
    infeasible = 0
    for ep in range(6):
        env.reset(seed=ep)
        for _ in range(140):
            a = rng.integers(0, 256, size=2) if rng.random() < 0.3 else \
                kd.action_tokens(*kd.grounded_actions()[int(rng.integers(24))])
            obs, r, term, trunc, info = env.step(a)
            kd.tokens_to_state(obs["observation"])           # raises on a broken invariant
            infeasible += info["infeasible"] is not None
            if term or trunc:
                break
    assert infeasible > 0


# ---------------------------------------------------------------- environment
@pytest.mark.parametrize("difficulty", list(K.SETTINGS))
@pytest.mark.parametrize("task", K.TASKS)
def test_check_env_passes(difficulty, task):
    env = gym.make(K.ENV_IDS[difficulty], task=task)
    check_env(env.unwrapped)
    assert env.spec.max_episode_steps == K.SETTINGS[difficulty]["episode_steps"]


def test_env_refuses_bad_input():
    env = gym.make(K.ENV_IDS["easy"]).unwrapped
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([4, 12]))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="2 integer codes"):
        env.step(np.array([4, 12, 3]))
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"goal": 1})
    with pytest.raises(ValueError, match="difficulty"):
        K.KitchenEnv("extreme")
    with pytest.raises(ValueError, match="task"):
        K.sample_problem(np.random.default_rng(0), "double")


def test_single_fixes_the_terminal_places_multi_draws_them():
    single = {K.sample_problem(np.random.default_rng(k), "single").goal for k in range(40)}
    multi = {K.sample_problem(np.random.default_rng(k), "multi").goal for k in range(40)}
    assert len(single) == 1 and len(multi) > 10
    kettle_on_stove = [kd.value(K.sample_problem(np.random.default_rng(k)).initial, "Kettle") == "Stove"
                       for k in range(200)]
    assert 0.35 < np.mean(kettle_on_stove) < 0.65


def test_a_subgoal_that_ignores_the_kettle_is_not_a_state():
    rng = np.random.default_rng(0)
    p = next(q for q in (K.sample_problem(rng) for _ in range(50)) if kd.value(q.initial, "Kettle") == "Stove")
    subgoal = np.array(p.initial)
    subgoal[kd.ROW_INDEX["Pot"]] = kd.ROWS["Pot"].index("Stove")
    with pytest.raises(ValueError, match="share the Stove"):
        kd.check_state(subgoal)


# ---------------------------------------------------------------- demonstrations and reference
@pytest.mark.parametrize("difficulty", list(K.SETTINGS))
def test_demonstrations_replay_and_match_the_papers_lengths(difficulty):
    cap = K.SETTINGS[difficulty]["ll_horizon"]
    for task in K.TASKS:
        demos = D.demonstrations(difficulty, task, 150, seed=1000)
        lengths = np.array([len(d) for d in demos])
        assert abs(lengths.mean() - K.SETTINGS[difficulty]["demo_length"]) < 5, lengths.mean()
        for d in demos[:40]:
            states = D.replay(d)
            assert np.array_equal(states, d.states) and np.array_equal(states[-1], d.problem.goal)
            assert (d.finished > 0).all() and max(b - a for a, b in d.segment_bounds()) <= cap
            env = gym.make(K.ENV_IDS[difficulty], task=task)
            env.reset(options={"problem": d.problem})
            total = sum(env.step(a)[1] for a in d.actions)
            assert total == 10


def test_demonstrations_are_seeded_and_differ():
    a, b = D.demonstrations("easy", "multi", 3, seed=5), D.demonstrations("easy", "multi", 3, seed=5)
    assert all(np.array_equal(x.actions, y.actions) for x, y in zip(a, b))
    assert len({len(x) for x in D.demonstrations("easy", "multi", 10, seed=5)}) > 1


def test_optimal_plan_finishes_everything_and_is_never_longer_than_a_demonstration():
    for k in range(3):
        rng = np.random.default_rng(k)
        p = K.sample_problem(rng, ("single", "multi")[k % 2])
        plan = O.optimal_plan(p)
        env = gym.make(K.ENV_IDS["easy"]).unwrapped
        env.reset(options={"problem": p})
        rewards = [env.step(kd.action_tokens(*a))[1] for a in plan]
        assert sum(rewards) == 10 and rewards[-1] > 0
        assert O.lower_bound(p.initial, 0, p.goal) <= len(plan)
        for difficulty in K.SETTINGS:
            assert len(plan) <= len(D.demonstrate(p, difficulty, np.random.default_rng(k)))


def test_lower_bound_is_consistent():
    """h(s) <= 1 + h(s') for every feasible action, and 0 once all ten are done: A* stays optimal."""
    bits = 1 << np.arange(10)
    for p, s, mask in _random_states(150, seed=7):
        h = O.lower_bound(s, mask, p.goal)
        for a in kd.grounded_actions():
            s2, why = kd.apply(s, *a)
            if why is None:
                m2 = mask | int(np.dot(K.subtask_holds(s2, p.goal), bits))
                assert h <= 1 + O.lower_bound(s2, m2, p.goal), (kd.state_text(s), a)
    assert O.lower_bound(np.array(K.sample_problem(np.random.default_rng(0)).goal), 1023,
                         K.sample_problem(np.random.default_rng(0)).goal) == 0


def test_draw_kitchen_shows_every_object():
    import matplotlib.pyplot as plt
    from chdlite.plotting import draw_kitchen
    p = K.sample_problem(np.random.default_rng(4))
    fig, ax = plt.subplots()
    draw_kitchen(ax, p.initial, finished=np.zeros(10, bool))
    texts = {t.get_text() for t in ax.texts}
    assert set(kd.MOVABLE) <= texts
    plt.close(fig)
