"""Demonstrations (chdlite.data): the D4RL recipe, the checked file format, the cache; the
normaliser and the windows cut from them (chdlite.windows)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from chdlite import cache
from chdlite.data import (ARRIVAL_DISTANCE, ARRIVAL_SPEED, FORMAT_VERSION, DatasetError,
                          Demonstrations, demonstrations, generate_demonstrations,
                          load_demonstrations, save_demonstrations)
from chdlite.windows import Normalizer, stack_window, windows
from chdlite.envs import get_layout


@pytest.fixture(scope="module")
def demos():
    return generate_demonstrations("umaze", n_steps=4000, seed=3, progress=False)


@pytest.fixture
def tmp_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


# ---------------------------------------------------------------- generation
def test_stream_shapes_and_recipe(demos):
    n = 4000
    assert demos.observations.shape == (n, 4) and demos.observations.dtype == np.float32
    assert demos.actions.shape == (n, 2) and demos.actions.dtype == np.float32
    assert demos.goals.shape == (n, 2) and demos.new_goal.shape == (n,) and demos.new_goal.dtype == bool
    assert np.all(np.abs(demos.actions) <= 1.0)
    # noise 0.5 then clip: many actions saturate, but not all
    sat = np.mean(np.abs(demos.actions) == 1.0)
    assert 0.2 < sat < 0.95
    # one continuous stream: no step jumps further than the velocity clip allows
    step = np.linalg.norm(np.diff(demos.observations[:, :2], axis=0), axis=1)
    assert step.max() <= 5 * np.sqrt(2) * 0.01 + 1e-5
    # goals are cell centres, constant between goal changes, and change where marked
    lay = get_layout("umaze")
    centres = {tuple(np.round(lay.cell_to_xy(c), 5)) for c in lay.free_cells}
    assert {tuple(np.round(g, 5)) for g in demos.goals} <= centres
    changed = np.r_[True, np.any(demos.goals[1:] != demos.goals[:-1], axis=1)]
    np.testing.assert_array_equal(changed, demos.new_goal)
    assert demos.n_goals >= 10 and demos.meta["timeouts"] == 0
    assert demos.meta["maze"] == "umaze" and demos.meta["format_version"] == FORMAT_VERSION


def test_arrivals_happen_at_the_goal(demos):
    # each goal change (no timeouts here) starts from a state that arrived at the old goal
    idx = np.flatnonzero(demos.new_goal)[1:]
    d = np.linalg.norm(demos.observations[idx, :2] - demos.goals[idx - 1], axis=1)
    speed = np.linalg.norm(demos.observations[idx, 2:], axis=1)
    assert np.all(d < ARRIVAL_DISTANCE + 1e-5) and np.all(speed < ARRIVAL_SPEED + 1e-5)


def test_generation_is_seeded(demos):
    again = generate_demonstrations("umaze", n_steps=4000, seed=3, progress=False)
    np.testing.assert_array_equal(again.observations, demos.observations)
    other = generate_demonstrations("umaze", n_steps=500, seed=4, progress=False)
    assert not np.array_equal(other.observations, demos.observations[:500])


def test_segment_step_limit():
    d = generate_demonstrations("large", n_steps=600, seed=0, max_segment_steps=50, progress=False)
    starts = np.flatnonzero(d.new_goal)
    assert np.diff(np.r_[starts, 600]).max() <= 50 and d.meta["timeouts"] > 0


def test_dwelling_holds_each_reached_goal_then_moves_on(demos):
    D = 60
    d = generate_demonstrations("umaze", n_steps=4000, seed=3, progress=False, dwell_steps=D)
    assert d.meta["dwell_steps"] == D and "dwell_steps" not in demos.meta
    # the stream starts as the D4RL one and departs from it at the first arrival
    first = np.flatnonzero(demos.new_goal)[1]
    np.testing.assert_array_equal(d.observations[:first], demos.observations[:first])
    assert not np.array_equal(d.observations, demos.observations)
    # each goal: driving until the arrival test first passes, then at most D more steps on it
    starts = np.r_[np.flatnonzero(d.new_goal), 4000]
    holds = []
    for a, b in zip(starts[:-2], starts[1:-1]):         # every goal but the last (it may be cut)
        o, g = d.observations[a + 1:b + 1], d.goals[a]
        arrived = ((np.linalg.norm(o[:, :2] - g, axis=1) < ARRIVAL_DISTANCE)
                   & (np.linalg.norm(o[:, 2:], axis=1) < ARRIVAL_SPEED))
        assert arrived.any()                             # no timeouts on the U-maze
        arrival = a + 1 + int(np.argmax(arrived))       # index of the first state that passed it
        holds.append(b - arrival)                       # d: the new goal comes d steps later
        # while it waits, the agent stays in the goal's cell
        assert np.abs(d.observations[arrival:b, :2] - g).max() < 0.5
    assert min(holds) >= 0 and max(holds) <= D and np.mean(holds) > D / 4   # d ~ U{0..D}, mean D/2
    assert d.meta["arrivals"] in (len(starts) - 2, len(starts) - 1)          # the last goal may be cut


def test_no_dwelling_is_the_d4rl_stream(demos):
    again = generate_demonstrations("umaze", n_steps=4000, seed=3, progress=False, dwell_steps=0)
    np.testing.assert_array_equal(again.observations, demos.observations)
    assert again.meta == demos.meta


def test_dwelling_after_a_share_of_the_arrivals(demos):
    """dwell_prob p < 1: after some arrivals the expert waits (the new goal comes later than the
    arrival), after the others the goal changes at once; p = 1 is the dwell_steps stream itself."""
    D = 60
    full = generate_demonstrations("umaze", n_steps=4000, seed=3, progress=False, dwell_steps=D)
    one = generate_demonstrations("umaze", n_steps=4000, seed=3, progress=False, dwell_steps=D, dwell_prob=1.0)
    np.testing.assert_array_equal(one.observations, full.observations)
    assert one.meta == full.meta and "dwell_prob" not in full.meta
    half = generate_demonstrations("umaze", n_steps=4000, seed=3, progress=False, dwell_steps=D, dwell_prob=0.5)
    assert half.meta["dwell_prob"] == 0.5
    starts = np.r_[np.flatnonzero(half.new_goal), 4000]
    late = []                        # steps between the first state that passed the test and the new goal
    for a, b in zip(starts[:-2], starts[1:-1]):
        o, g = half.observations[a + 1:b + 1], half.goals[a]
        arrived = ((np.linalg.norm(o[:, :2] - g, axis=1) < ARRIVAL_DISTANCE)
                   & (np.linalg.norm(o[:, 2:], axis=1) < ARRIVAL_SPEED))
        late.append(b - (a + 1 + int(np.argmax(arrived))))
    late = np.array(late)
    assert late.max() <= D
    # a goal left at once has its new goal on the step after the arrival (0 here); d = 0 is also
    # a wait's draw, 1 in D + 1 of them, so the share at 0 is about 1 - p
    assert 0.3 < np.mean(late == 0) < 0.7 and (late > 0).sum() >= 5
    waits = generate_demonstrations("umaze", n_steps=4000, seed=3, progress=False, dwell_steps=D)
    from chdlite.data import waiting_steps
    assert 0 < waiting_steps(half).mean() < waiting_steps(waits).mean()


@pytest.mark.parametrize("kwargs, message", [
    ({"dwell_steps": 10, "dwell_prob": 0.0}, "dwell_prob"), ({"dwell_steps": 10, "dwell_prob": 1.5}, "dwell_prob"),
    ({"dwell_steps": 10, "dwell_prob": "half"}, "dwell_prob"), ({"dwell_steps": 10, "dwell_prob": True}, "dwell_prob"),
    ({"dwell_prob": 0.5}, "needs dwell_steps"),
    ({"n_steps": 0}, "n_steps"), ({"n_steps": 2.5}, "n_steps"), ({"action_noise": -1}, "action_noise"),
    ({"maze": "nope"}, "unknown maze"), ({"max_segment_steps": 0}, "max_segment_steps"),
    ({"dwell_steps": -1}, "dwell_steps"), ({"dwell_steps": 1.5}, "dwell_steps"), ({"dwell_steps": True}, "dwell_steps"),
])
def test_generation_argument_checks(kwargs, message):
    args = dict(maze="umaze", n_steps=10, progress=False)
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        generate_demonstrations(**args)


# ---------------------------------------------------------------- file format
def test_save_load_round_trip(demos, tmp_path):
    path = save_demonstrations(tmp_path / "d.npz", demos)
    back = load_demonstrations(path)
    for k in ("observations", "actions", "goals", "new_goal"):
        np.testing.assert_array_equal(getattr(back, k), getattr(demos, k))
    assert back.meta == demos.meta
    assert not list(tmp_path.glob("*.tmp"))  # the temporary file was renamed away


def test_truncated_file(demos, tmp_path):
    path = save_demonstrations(tmp_path / "d.npz", demos)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DatasetError, match="d.npz.*(unreadable|truncated)"):
        load_demonstrations(path)


def test_corrupted_bytes(demos, tmp_path):
    path = save_demonstrations(tmp_path / "d.npz", demos)
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 3] ^= 0xFF  # inside the observations array
    path.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="d.npz"):
        load_demonstrations(path)


def _rewrite(path, **changes):
    with np.load(path, allow_pickle=False) as z:
        fields = {k: z[k] for k in z.files}
    fields.update(changes)
    fields = {k: v for k, v in fields.items() if v is not None}
    with open(path, "wb") as f:
        np.savez(f, **fields)


def test_checksum_mismatch(demos, tmp_path):
    path = save_demonstrations(tmp_path / "d.npz", demos)
    obs = demos.observations.copy()
    obs[10, 0] += 0.25
    _rewrite(path, observations=obs)
    with pytest.raises(DatasetError, match="d.npz: checksum mismatch"):
        load_demonstrations(path)


def test_wrong_version_and_missing_field(demos, tmp_path):
    path = save_demonstrations(tmp_path / "d.npz", demos)
    _rewrite(path, format_version=np.array(FORMAT_VERSION + 1))
    with pytest.raises(DatasetError, match=f"d.npz: format version {FORMAT_VERSION + 1}"):
        load_demonstrations(path)
    path = save_demonstrations(tmp_path / "e.npz", demos)
    _rewrite(path, goals=None)
    with pytest.raises(DatasetError, match=r"e.npz: missing field\(s\) \['goals'\]"):
        load_demonstrations(path)
    assert issubclass(DatasetError, ValueError)


def test_not_a_zip_and_missing_file(tmp_path):
    path = tmp_path / "junk.npz"
    path.write_bytes(b"not a zip at all")
    with pytest.raises(DatasetError, match="junk.npz"):
        load_demonstrations(path)
    with pytest.raises(FileNotFoundError, match="nothere.npz"):
        load_demonstrations(tmp_path / "nothere.npz")
    with pytest.raises(ValueError, match=".npz"):
        save_demonstrations(tmp_path / "d.txt", generate_demonstrations("umaze", 5, progress=False))


def test_demonstrations_validate_their_arrays():
    n = 3
    good = dict(observations=np.zeros((n, 4), np.float32), actions=np.zeros((n, 2), np.float32),
                goals=np.zeros((n, 2), np.float32), new_goal=np.ones(n, bool))
    Demonstrations(**good)
    with pytest.raises(ValueError, match="actions must have shape"):
        Demonstrations(**dict(good, actions=np.zeros((n, 3), np.float32)))
    with pytest.raises(ValueError, match="float32"):
        Demonstrations(**dict(good, goals=np.zeros((n, 2))))
    with pytest.raises(ValueError, match="NaN"):
        Demonstrations(**dict(good, observations=np.full((n, 4), np.nan, np.float32)))


# ---------------------------------------------------------------- cache
def test_cached_demonstrations(tmp_cache):
    a = demonstrations("umaze", n_steps=300, seed=1, action_noise=0.5, progress=False)
    files = list((tmp_cache / "data").glob("umaze-*.npz"))
    assert len(files) == 1 and len(files[0].stem.split("-")[1]) == 16
    mtime = files[0].stat().st_mtime_ns
    b = demonstrations("umaze", n_steps=300, seed=1, action_noise=0.5, progress=False)
    np.testing.assert_array_equal(a.observations, b.observations)
    assert files[0].stat().st_mtime_ns == mtime  # read, not rewritten
    demonstrations("umaze", n_steps=300, seed=2, action_noise=0.5, progress=False)
    assert len(list((tmp_cache / "data").glob("umaze-*.npz"))) == 2
    files[0].write_bytes(files[0].read_bytes()[:100])  # a damaged cache entry is reported, not redone
    with pytest.raises(DatasetError, match=files[0].name):
        demonstrations("umaze", n_steps=300, seed=1, action_noise=0.5, progress=False)


def test_cache_dir_and_config_hash(tmp_path, monkeypatch):
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path / "c"))
    assert cache.cache_dir() == tmp_path / "c" and (tmp_path / "c").is_dir()
    monkeypatch.setenv("CHDLITE_CACHE", "")
    with pytest.raises(ValueError, match="CHDLITE_CACHE"):
        cache.cache_dir()
    h = cache.config_hash({"a": 1, "b": [1, 2]})
    assert len(h) == 16 and h == cache.config_hash({"b": (1, 2), "a": 1.0})
    assert h != cache.config_hash({"a": 2, "b": [1, 2]})
    with pytest.raises(TypeError, match="cannot hash"):
        cache.config_hash({"a": object()})


# ---------------------------------------------------------------- normaliser
def test_normalizer_round_trip_numpy_and_torch(demos):
    x = stack_window(demos, windows(demos, 16, stride=50), 16).reshape(-1, 6)
    norm = Normalizer().fit(x)
    y = norm.normalize(x)
    assert y.dtype == np.float32
    assert y.min() == pytest.approx(-1, abs=1e-6) and y.max() == pytest.approx(1, abs=1e-6)
    np.testing.assert_allclose(norm.unnormalize(y), x, atol=1e-5)
    t = torch.from_numpy(x).double()
    yt = norm.normalize(t)
    assert isinstance(yt, torch.Tensor) and yt.dtype == torch.float64
    torch.testing.assert_close(norm.unnormalize(yt), t)
    again = Normalizer.from_state_dict(norm.state_dict())
    np.testing.assert_array_equal(again.normalize(x), y)
    # values outside the fitted range are not clipped
    assert norm.normalize(norm.maxs * 2 + 1)[0] > 1


def test_normalizer_errors():
    with pytest.raises(ValueError, match=r"dimension\(s\) \[1\]"):
        Normalizer().fit(np.array([[0.0, 3.0], [1.0, 3.0]]))
    norm = Normalizer().fit(np.array([[0.0, 1.0], [1.0, 3.0]]))
    with pytest.raises(ValueError, match="last dimension of 2"):
        norm.normalize(np.zeros((4, 3)))
    with pytest.raises(RuntimeError, match="not fitted"):
        Normalizer().normalize(np.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        Normalizer().fit(np.array([[0.0, np.nan], [1.0, 2.0]]))
    with pytest.raises(ValueError, match="'mins' and 'maxs'"):
        Normalizer.from_state_dict({"mins": [0.0]})


# ---------------------------------------------------------------- windows
def test_windows_and_stack(demos):
    starts = windows(demos, 32, stride=7)
    assert starts[0] == 0 and np.all(np.diff(starts) == 7) and starts[-1] <= len(demos) - 32
    assert len(windows(demos, len(demos))) == 1
    w = stack_window(demos, starts[[0, 5]], 32)
    assert w.shape == (2, 32, 6) and w.dtype == np.float32
    s = starts[5]
    np.testing.assert_array_equal(w[1, :, :4], demos.observations[s:s + 32])
    np.testing.assert_array_equal(w[1, :, 4:], demos.actions[s:s + 32])
    with pytest.raises(ValueError, match="out of range"):
        stack_window(demos, np.array([len(demos) - 31]), 32)
    with pytest.raises(ValueError, match="integer"):
        stack_window(demos, np.array([0.5]), 32)
    with pytest.raises(ValueError, match="longer than"):
        windows(demos, len(demos) + 1)
    with pytest.raises(ValueError, match="stride"):
        windows(demos, 4, stride=0)


def test_dwelling_demonstrations_have_their_own_file_and_keys(tmp_cache):
    """dwell_steps > 0 is its own cached stream and changes every model key; at 0 it stays out of
    the keys, so the models trained before the option keep their names."""
    import dataclasses

    import chdlite
    from chdlite.training import config_hash, config_to_dict

    d = demonstrations("umaze", n_steps=1500, seed=1, dwell_steps=40, progress=False)
    plain = demonstrations("umaze", n_steps=1500, seed=1, progress=False)
    assert d.meta["dwell_steps"] == 40 and "dwell_steps" not in plain.meta
    assert len(list((tmp_cache / "data").glob("*.npz"))) == 2
    np.testing.assert_array_equal(demonstrations("umaze", n_steps=1500, seed=1, dwell_steps=40).observations,
                                  d.observations)
    hier = chdlite.configs.get("bhd-umaze")
    assert "dwell_steps" not in config_to_dict(hier.key("hl"))["data"]
    waits = dataclasses.replace(hier, data=dataclasses.replace(hier.data, dwell_steps=40))
    assert all(config_hash(config_to_dict(hier.key(c))) != config_hash(config_to_dict(waits.key(c)))
               for c in ("hl", "ll"))
    for bad in (-1, 2.0, True):
        with pytest.raises(ValueError, match="dwell_steps"):
            chdlite.configs.DataConfig(dwell_steps=bad)
    # a share of the arrivals: its own file and keys; at 1 the dwell_steps stream's
    share = demonstrations("umaze", n_steps=1500, seed=1, dwell_steps=40, dwell_prob=0.5, progress=False)
    assert share.meta["dwell_prob"] == 0.5 and len(list((tmp_cache / "data").glob("*.npz"))) == 3
    np.testing.assert_array_equal(demonstrations("umaze", n_steps=1500, seed=1, dwell_steps=40, dwell_prob=1.0,
                                                 progress=False).observations, d.observations)
    assert "dwell_prob" not in config_to_dict(waits.key("hl"))["data"]
    mixed = dataclasses.replace(hier, data=dataclasses.replace(hier.data, dwell_steps=40, dwell_prob=0.5))
    assert config_to_dict(mixed.key("hl"))["data"]["dwell_prob"] == 0.5
    assert config_hash(config_to_dict(mixed.key("ll"))) != config_hash(config_to_dict(waits.key("ll")))
    for bad in ({"dwell_prob": 0.5}, {"dwell_steps": 40, "dwell_prob": 0}, {"dwell_steps": 40, "dwell_prob": 2},
                {"dwell_steps": 40, "dwell_prob": False}):
        with pytest.raises(ValueError, match="dwell_prob"):
            chdlite.configs.DataConfig(**bad)


def test_waits_at_goal_on_a_hand_made_stream():
    from chdlite.windows import waits_at_goal
    # x runs 0, 1, ..., 9 then stays at 9: with the goal at (9, 0) and 4-step windows, the windows
    # ending near it start at 6.. and have waited 0, 1, 2, ... steps
    x = np.r_[np.arange(10.0), np.full(5, 9.0)]
    obs = np.zeros((15, 4), np.float32)
    obs[:, 0] = x
    d = Demonstrations(obs, np.zeros((15, 2), np.float32), np.zeros((15, 2), np.float32),
                       np.r_[True, np.zeros(14, bool)], meta={})
    s, xy, wait = waits_at_goal(d, 4, (9.0, 0.0), radius=0.5)
    np.testing.assert_array_equal(s, np.arange(6, 12))
    np.testing.assert_array_equal(xy[:, 0], x[6:12])
    np.testing.assert_array_equal(wait, [0, 1, 2, 3, 3, 3])
    assert waits_at_goal(d, 4, (30.0, 0.0))[0].size == 0
    for bad in ({"goal_xy": (1.0,)}, {"goal_xy": (np.nan, 0.0)}, {"radius": 0}, {"radius": True}):
        with pytest.raises(ValueError, match="goal_xy|radius"):
            waits_at_goal(d, 4, **{"goal_xy": (9.0, 0.0), **bad})


def test_waiting_steps_are_the_holds(demos):
    from chdlite.data import waiting_steps
    assert not waiting_steps(demos).any()                 # D4RL's stream: a goal changes on arrival
    d = generate_demonstrations("umaze", n_steps=4000, seed=3, progress=False, dwell_steps=60)
    w = waiting_steps(d)
    starts = np.r_[np.flatnonzero(d.new_goal), 4000]
    for a, b in zip(starts[:-2], starts[1:-1]):
        o, g = d.observations[a + 1:b + 1], d.goals[a]
        arrived = ((np.linalg.norm(o[:, :2] - g, axis=1) < ARRIVAL_DISTANCE)
                   & (np.linalg.norm(o[:, 2:], axis=1) < ARRIVAL_SPEED))
        first = a + int(np.argmax(arrived))               # the step whose result passed the test
        assert not w[a:first + 1].any() and w[first + 1:b].all()
    assert 0 < w.mean() < 1


def test_demonstrations_for_a_config_is_the_same_stream(tmp_cache):
    import chdlite
    from chdlite.data import demonstrations_for

    dc = chdlite.configs.DataConfig(maze="umaze", n_steps=800, seed=2, dwell_steps=30)
    np.testing.assert_array_equal(demonstrations_for(dc, progress=False).observations,
                                  demonstrations("umaze", n_steps=800, seed=2, dwell_steps=30,
                                                 progress=False).observations)
    with pytest.raises(ValueError, match="DataConfig"):
        demonstrations_for({"maze": "umaze"})
