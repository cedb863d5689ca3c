"""MuJoCo PointMaze behind the twin's interface (chdlite.envs.pointmaze), the results command's
--world, and the paired world gap (chdlite.worlds): short episodes, no training."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import chdlite  # noqa: F401  (registers the ids)
from chdlite import results as R
from chdlite.envs.maps import get_layout
from chdlite.envs.pointmaze import ENV_IDS
from chdlite.evaluation import evaluate
from chdlite.rollouts import ExpertPlanner, episode_setups
from chdlite.worlds import env_id, world_gap

POINTMAZE = "chdlite/PointMaze-UMaze-v0"


@pytest.fixture(autouse=True)
def tmp_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path / "cache"))


def test_the_registered_env_passes_gymnasiums_checker_and_keeps_d4rls_time_limit():
    env = gym.make(POINTMAZE)
    assert env.spec.max_episode_steps == 300
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_making_the_env_leaves_no_model_file_in_the_temp_folder(tmp_path, monkeypatch):
    # gymnasium-robotics writes each maze's MuJoCo model into the temp folder; the env removes it
    import tempfile
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    env = gym.make(ENV_IDS["large"])
    env.reset(seed=0)
    env.step(env.action_space.sample())
    assert not list(tmp_path.glob("*.xml"))
    env.close()
    from chdlite.envs import twin                     # the twin's raw PointMaze, made for its expert check
    twin.expert_returns("umaze", backend="pointmaze", episodes=1)
    assert not list(tmp_path.glob("*.xml"))


def test_reset_puts_the_ball_near_the_cell_centre_and_the_goal_exactly_at_its_centre():
    env = gym.make(POINTMAZE).unwrapped
    lay = get_layout("umaze")
    obs, info = env.reset(seed=4, options={"reset_cell": (3, 1)})
    assert np.array_equal(obs["desired_goal"], lay.cell_to_xy(lay.goal_cell))     # no goal noise
    assert np.all(np.abs(obs["observation"][:2] - lay.cell_to_xy((3, 1))) <= 0.1 + 1e-9)
    assert np.any(obs["observation"][2:] != 0.0)                                   # D4RL's start velocity
    again, _ = env.reset(seed=4, options={"reset_cell": (3, 1)})
    assert np.array_equal(again["observation"], obs["observation"])                # seeded
    _, r, terminated, truncated, info = env.step(np.zeros(2))
    assert r == float(info["success"]) and not terminated and not truncated
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"start": (3, 1)})
    with pytest.raises(ValueError, match=r"in \[-1, 1\]"):
        env.step(np.array([1.5, 0.0]))
    env.close()


def test_multi2d_draws_a_seeded_goal_away_from_the_start():
    lay = get_layout("medium")
    a = episode_setups(lay, "multi2d", 20, seed=7)
    assert a == episode_setups(lay, "multi2d", 20, seed=7)
    assert all(start != goal for _, start, goal in a)
    assert len({goal for _, _, goal in a}) > 5                                     # the goal moves
    env = gym.make("chdlite/PointMaze-Medium-v0", task="multi2d").unwrapped
    goals = set()
    for k in range(6):
        obs, _ = env.reset(seed=k)
        goals.add(env.goal_cell)
        assert np.array_equal(obs["desired_goal"], lay.cell_to_xy(env.goal_cell))
    assert len(goals) > 1
    env.close()


def test_the_expert_reaches_the_goal_in_both_worlds_on_the_same_episodes():
    lay = get_layout("umaze")
    scores = {w: evaluate(ExpertPlanner(lay), env_id("umaze", w), episodes=2, seed=3, reference=False,
                          progress=False) for w in ("pymunk", "pointmaze")}
    assert np.array_equal(scores["pymunk"].start_cells, scores["pointmaze"].start_cells)
    assert scores["pointmaze"].success.all() and scores["pymunk"].success.all()
    # the same plan tracked in the two simulators: the returns differ by a few steps, not more
    assert np.all(np.abs(scores["pointmaze"].returns - scores["pymunk"].returns) < 30)


def test_results_world_option_and_the_paired_gap():
    load = lambda method, maze: ExpertPlanner(get_layout(maze))
    kw = dict(episodes=2, seed=0, methods=("bhd",), reference=False, progress=False)
    twin = R.run([("umaze", "maze2d")], load, **kw)
    real = R.run([("umaze", "maze2d")], load, world="pointmaze", **kw)
    assert twin["world"] == "pymunk" and real["world"] == "pointmaze"
    assert real["runs"][0]["env_id"] == POINTMAZE
    (row,) = world_gap(twin, real)
    d = row["success"]["pointmaze - pymunk"]
    assert d["n"] == 2 and d["mean"] == pytest.approx(row["success"]["pointmaze"] - row["success"]["pymunk"])
    assert set(row) >= {"d4rl_score", "success"}
    with pytest.raises(ValueError, match="pymunk file and a pointmaze file"):
        world_gap(real, twin)
    other = R.run([("umaze", "maze2d")], load, world="pointmaze", **dict(kw, seed=5))
    with pytest.raises(ValueError, match="different episodes"):
        world_gap(twin, other)
    with pytest.raises(ValueError, match="unknown world"):
        env_id("umaze", "mujoco")


def test_a_map_written_for_pointmaze_runs_in_both_worlds_unchanged():
    from chdlite.envs.maze import PymunkMazeEnv
    from chdlite.envs.pointmaze import PointMazeD4RL

    grid = [[1, 1, 1, 1, 1, 1], [1, "r", 0, 0, "g", 1], [1, 1, 1, 1, 1, 1]]
    for env in (PymunkMazeEnv(grid), PointMazeD4RL(grid)):
        obs, _ = env.reset(seed=0)
        assert env.goal_cell == (1, 4) and env.reset_cell == (1, 1)
        assert np.array_equal(obs["desired_goal"], env.layout.cell_to_xy((1, 4)))
        assert np.all(np.abs(obs["observation"][:2] - env.layout.cell_to_xy((1, 1))) <= 0.1 + 1e-9)
        env.close()


def test_set_state_places_the_ball_and_refuses_walls():
    env = gym.make(POINTMAZE).unwrapped
    with pytest.raises(RuntimeError, match="reset"):
        env.set_state(np.zeros(4))
    env.reset(seed=0)
    env.set_state([-1.0, -1.0, 0.5, 0.0])
    assert np.allclose(env.state, [-1.0, -1.0, 0.5, 0.0])
    with pytest.raises(ValueError, match="wall cell"):
        env.set_state([0.0, 0.0, 0.0, 0.0])          # the U-maze's middle wall
    with pytest.raises(ValueError, match="shape"):
        env.set_state([0.0, 0.0])
    env.close()


def test_pointmazes_own_rules_move_the_goal_and_shrink_the_radius():
    from chdlite.envs.pointmaze import POINTMAZE_RULES, PointMazeD4RL
    from chdlite.worlds import rules_gap

    env = PointMazeD4RL("umaze", **POINTMAZE_RULES)
    lay = env.layout
    obs, _ = env.reset(seed=2)
    offset = obs["desired_goal"] - lay.cell_to_xy(lay.goal_cell)
    assert np.all(np.abs(offset) <= 0.25) and np.any(offset != 0)
    assert env.success_radius == 0.45
    with pytest.raises(ValueError, match="goal_noise"):
        PointMazeD4RL("umaze", goal_noise=0.6)
    with pytest.raises(ValueError, match="reference=False"):
        evaluate(ExpertPlanner(lay), POINTMAZE, episodes=1, env_kwargs=POINTMAZE_RULES)
    gap = rules_gap(ExpertPlanner(lay), "umaze", episodes=2, seed=0)
    d = gap["success"]["pointmaze - d4rl"]
    assert d["n"] == 2 and gap["success"]["d4rl_rules"] == 1.0


def test_demonstrations_made_in_pointmaze(tmp_path, monkeypatch):
    """DataConfig(world="pointmaze") drives the same expert in MuJoCo: its own cache file and keys,
    the twin's keys unchanged, a named maze only."""
    import dataclasses

    import chdlite
    from chdlite import data as data_lib
    from chdlite.training import config_hash, config_to_dict

    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path))
    d = data_lib.demonstrations("umaze", n_steps=2000, seed=1, world="pointmaze", progress=False)
    assert d.meta["world"] == "pointmaze" and d.meta["arrivals"] > 5
    twin = data_lib.demonstrations("umaze", n_steps=2000, seed=1, progress=False)
    assert "world" not in twin.meta and not np.array_equal(d.observations, twin.observations)
    assert len(list((tmp_path / "data").glob("*.npz"))) == 2
    np.testing.assert_array_equal(data_lib.demonstrations("umaze", n_steps=2000, seed=1, world="pointmaze").observations,
                                  d.observations)
    # the twin's default stays out of every key; PointMaze's data changes them
    cfg = chdlite.configs.get("diffuser-umaze")
    assert "world" not in config_to_dict(cfg)["data"]
    pm = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, world="pointmaze"))
    assert config_hash(config_to_dict(pm)) != config_hash(config_to_dict(cfg))
    hier = chdlite.configs.get("bhd-umaze")
    hpm = dataclasses.replace(hier, data=dataclasses.replace(hier.data, world="pointmaze"))
    assert all(config_hash(config_to_dict(hier.key(c))) != config_hash(config_to_dict(hpm.key(c))) for c in ("hl", "ll"))
    with pytest.raises(ValueError, match="world"):
        chdlite.configs.DataConfig(world="mujoco")
    with pytest.raises(ValueError, match="named maze"):
        data_lib.generate_demonstrations([[1, 1, 1, 1], [1, 0, 0, 1], [1, 1, 1, 1]], n_steps=10, world="pointmaze")
