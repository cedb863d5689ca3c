"""The demonstrations written as a Minari dataset and read back (chdlite.minari_export)."""
import numpy as np
import pytest

from chdlite import data as data_lib
from chdlite import minari_export as mx


@pytest.fixture(scope="module")
def demos():
    return data_lib.generate_demonstrations("umaze", n_steps=1500, seed=3, progress=False)


def test_round_trip_is_exact(demos, tmp_path):
    ds = mx.to_minari(demos, tmp_path)
    assert ds.total_steps == len(demos) - 1 and ds.total_episodes == demos.n_goals
    back = mx.from_minari(ds.spec.dataset_id, tmp_path, meta=demos.meta)
    for k in ("observations", "actions", "goals", "new_goal"):
        np.testing.assert_array_equal(getattr(back, k), getattr(demos, k)[:-1])
    assert back.meta == demos.meta


def test_episodes_follow_the_goals_and_d4rl_reward(demos):
    bufs = mx.episode_buffers(demos)
    starts = np.flatnonzero(demos.new_goal[:-1])
    assert [b.id for b in bufs] == list(range(len(starts)))
    for b, a in zip(bufs, starts):
        o = b.observations
        n = len(b.actions)
        assert o["observation"].shape == (n + 1, 4) and len(b.rewards) == n
        np.testing.assert_array_equal(o["observation"][0], demos.observations[a])
        np.testing.assert_array_equal(o["desired_goal"], np.repeat(demos.goals[a:a + 1], n + 1, 0))
        d = np.linalg.norm(o["observation"][1:, :2] - o["desired_goal"][1:], axis=1)
        np.testing.assert_array_equal(np.asarray(b.rewards) == 1.0, d <= 0.5)
        assert b.truncations[-1] and not any(b.truncations[:-1]) and not any(b.terminations)
    # the expert settles at its goals, so episodes that end on arrival earn reward at their end
    assert sum(b.rewards[-1] for b in bufs) >= demos.meta["arrivals"] - 1


def test_bad_input_is_refused(demos, tmp_path):
    mx.to_minari(demos, tmp_path)
    with pytest.raises(FileExistsError, match="exists already"):
        mx.to_minari(demos, tmp_path)
    other = data_lib.Demonstrations(demos.observations, demos.actions, demos.goals, demos.new_goal, {"maze": "nowhere"})
    with pytest.raises(ValueError, match="nowhere"):
        mx.to_minari(other, tmp_path)
    one = data_lib.Demonstrations(demos.observations[:1], demos.actions[:1], demos.goals[:1], demos.new_goal[:1], demos.meta)
    with pytest.raises(ValueError, match="one step"):
        mx.episode_bounds(one)
