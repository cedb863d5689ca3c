"""The pymunk maze: maps, coordinates, reset options, reward, limits, walls, input checks."""
from __future__ import annotations

import importlib
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import chdlite.envs as envs
from chdlite.envs import ENV_IDS, EPISODE_STEPS, GOAL_CELLS, MAPS, MazeLayout, PymunkMazeEnv, get_layout
from chdlite.envs.maze import RADIUS, VEL_LIMIT

MAZES = list(MAPS)


# ---------------------------------------------------------------- maps
def test_maps_match_gymnasium_robotics():
    maps = pytest.importorskip("gymnasium_robotics.envs.maze.maps")
    assert MAPS["umaze"] == maps.U_MAZE
    assert MAPS["medium"] == maps.MEDIUM_MAZE
    assert MAPS["large"] == maps.LARGE_MAZE
    assert [np.shape(MAPS[m]) for m in MAZES] == [(5, 5), (8, 8), (9, 12)]


@pytest.mark.parametrize("maze", MAZES)
def test_cell_xy_round_trip_and_d4rl_frame(maze):
    lay = get_layout(maze)
    assert lay.goal_cell == GOAL_CELLS[maze] and lay.is_free(lay.goal_cell)
    rng = np.random.default_rng(0)
    for cell in lay.free_cells:
        xy = lay.cell_to_xy(cell)
        assert lay.xy_to_cell(xy) == cell
        # any point strictly inside the cell maps back to it
        assert lay.xy_to_cell(xy + rng.uniform(-0.49, 0.49, 2)) == cell
        # in D4RL's frame a cell centre sits at (row, column)
        np.testing.assert_allclose(lay.d4rl_from_xy(xy), cell, atol=1e-12)
    pts = rng.uniform(-3, 3, (7, 2))
    np.testing.assert_allclose(lay.xy_from_d4rl(lay.d4rl_from_xy(pts)), pts, atol=1e-12)


def test_pointmaze_cell_convention():
    lay = get_layout("large")  # H = 9, W = 12
    np.testing.assert_allclose(lay.cell_to_xy((0, 0)), [0.5 - 6, 4.5 - 0.5])
    np.testing.assert_allclose(lay.cell_to_xy((7, 9)), [9.5 - 6, 4.5 - 7.5])


def test_shortest_path_is_a_bfs_path():
    lay = get_layout("umaze")
    path = lay.shortest_path((3, 1), (1, 1))
    assert path == [(3, 1), (3, 2), (3, 3), (2, 3), (1, 3), (1, 2), (1, 1)]
    assert lay.cell_distance((3, 1), (1, 1)) == 6
    lay = get_layout("large")
    for s in lay.free_cells[::5]:
        p = lay.shortest_path(s, lay.goal_cell)
        assert len(p) - 1 == lay.cell_distance(s, lay.goal_cell)
        assert all(abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 for a, b in zip(p, p[1:]))


@pytest.mark.parametrize("grid, message", [
    ([[1, 1, 1], [1, 0, 1, 1], [1, 1, 1]], "not rectangular"),
    ([[1, 1, 1, 1], [1, 0, 2, 1], [1, 1, 1, 1]], "0 (free) or 1"),
    ([[1, 1, 1, 1], [1, 0, "x", 1], [1, 1, 1, 1]], "markers"),
    ([[1, 1, 1, 1], [1, 0, 0, 1], [1, 1, "g", 1]], "surrounded by walls"),
    ([[1, 1, 1, 1], [0, 0, 0, 1], [1, 1, 1, 1]], "surrounded by walls"),
    ([[1, 1, 1], [1, 0, 1], [1, 1, 1]], "at least 2 free cells"),
    ([[1, 1, 1, 1, 1], [1, 0, 1, 0, 1], [1, 1, 1, 1, 1]], "not connected"),
    ([[1, 1, 1, 1], [1, 0.0, 0, 1], [1, 1, 1, 1]], "0 (free) or 1"),
])
def test_bad_grids_are_refused(grid, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        get_layout(grid)


def test_unknown_maze_name_lists_valid_ones():
    with pytest.raises(ValueError, match=r"unknown maze name 'hard'.*umaze.*medium.*large"):
        get_layout("hard")
    with pytest.raises(ValueError, match="unknown maze name"):
        PymunkMazeEnv("hard")


def test_pointmaze_markers_choose_the_goals_and_starts():
    # the U-maze as gymnasium-robotics would write it with D4RL's goal marked
    grid = [[1, 1, 1, 1, 1], [1, "g", 0, 0, 1], [1, 1, 1, 0, 1], [1, "r", "r", 0, 1], [1, 1, 1, 1, 1]]
    lay = get_layout(grid)
    assert lay.goal_cell == (1, 1) and lay.goal_cells == [(1, 1)]
    assert lay.reset_cells == [(3, 1), (3, 2)] and len(lay.free_cells) == 7
    assert np.array_equal(lay.grid, get_layout("umaze").grid)
    env = PymunkMazeEnv(grid)                            # no goal_cell= needed
    starts = set()
    for k in range(12):
        env.reset(seed=k)
        assert env.goal_cell == (1, 1)
        starts.add(env.reset_cell)
    assert starts == {(3, 1), (3, 2)}
    # several goal cells: multi2d draws among them; maze2d needs the fixed one named
    two = [[1, 1, 1, 1, 1], [1, "c", 0, "g", 1], [1, 1, 1, 1, 1]]
    assert get_layout(two).goal_cell is None and get_layout(two).reset_cells == [(1, 1)]
    env = PymunkMazeEnv(two, task="multi2d")
    assert {(env.reset(seed=k), env.goal_cell)[1] for k in range(12)} == {(1, 1), (1, 3)}
    with pytest.raises(ValueError, match="goal_cell"):
        PymunkMazeEnv(two)
    with pytest.raises(ValueError, match="not one of the grid's goal cells"):
        MazeLayout(two, goal_cell=(1, 2))


def test_custom_grid_env():
    grid = [[1, 1, 1, 1], [1, 0, 0, 1], [1, 1, 1, 1]]
    with pytest.raises(ValueError, match="goal_cell"):
        PymunkMazeEnv(grid)
    env = PymunkMazeEnv(grid, goal_cell=(1, 2))
    obs, _ = env.reset(seed=0, options={"reset_cell": (1, 1)})
    np.testing.assert_allclose(obs["desired_goal"], env.layout.cell_to_xy((1, 2)))


# ---------------------------------------------------------------- reset
def test_reset_options_and_noise():
    env = PymunkMazeEnv("medium")
    lay = env.layout
    for seed in range(5):
        obs, info = env.reset(seed=seed, options={"reset_cell": (4, 5), "goal_cell": np.array([1, 1])})
        o = obs["observation"]
        assert env.reset_cell == (4, 5) and env.goal_cell == (1, 1)
        assert np.all(np.abs(o[:2] - lay.cell_to_xy((4, 5))) <= 0.1)
        np.testing.assert_array_equal(obs["desired_goal"], lay.cell_to_xy((1, 1)))
        np.testing.assert_array_equal(obs["achieved_goal"], o[:2])
        assert info["distance"] == pytest.approx(np.linalg.norm(o[:2] - lay.cell_to_xy((1, 1))))
    # D4RL's start velocity noise N(0, 0.1): present, small
    vels = np.array([env.reset(seed=s)[0]["observation"][2:] for s in range(200)])
    assert 0.07 < vels.std() < 0.13


def test_reset_defaults_per_task_and_determinism():
    env = PymunkMazeEnv("large")
    starts = {env.reset(seed=s)[0]["observation"][:2].round(6).tobytes() for s in range(20)}
    assert len(starts) == 20
    for s in range(10):
        env.reset(seed=s)
        assert env.goal_cell == GOAL_CELLS["large"]
    multi = PymunkMazeEnv("large", task="multi2d")
    goals = set()
    for s in range(30):
        multi.reset(seed=s)
        goals.add(multi.goal_cell)
        assert multi.layout.is_free(multi.goal_cell) and multi.layout.is_free(multi.reset_cell)
    assert len(goals) > 5
    a, _ = multi.reset(seed=7)
    b, _ = multi.reset(seed=7)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_an_episode_does_not_depend_on_how_the_previous_one_ended():
    """evaluate may play episodes in any order (forked processes): a reset must leave nothing of
    the last episode, such as the solver state of a ball pressed into a wall."""
    def episode(env, seed):
        env.reset(seed=seed, options={"reset_cell": (3, 2), "goal_cell": (1, 1)})
        path = []
        for t in range(150):                   # towards the wall on the left, then up along it
            path.append(env.step(np.array([-1.0, 0.3 if t > 60 else 0.0]))[0]["observation"])
        return np.array(path)

    used = PymunkMazeEnv("umaze")
    used.reset(seed=0, options={"reset_cell": (1, 3), "goal_cell": (1, 1)})
    for _ in range(80):                        # the last episode ends pressed into a wall
        used.step(np.array([0.0, 1.0]))
    np.testing.assert_array_equal(episode(used, 5), episode(PymunkMazeEnv("umaze"), 5))


@pytest.mark.parametrize("options, message", [
    ({"reset_cell": (0, 0)}, "reset_cell \\(0, 0\\) is a wall"),
    ({"goal_cell": (2, 1)}, "goal_cell \\(2, 1\\) is a wall"),
    ({"reset_cell": (9, 1)}, "outside"),
    ({"goal_cell": (-1, 1)}, "outside"),
    ({"reset_cell": (1.5, 1)}, "two integers"),
    ({"start_cell": (1, 1)}, "unknown reset option"),
])
def test_bad_reset_options(options, message):
    env = PymunkMazeEnv("umaze")
    with pytest.raises(ValueError, match=message):
        env.reset(seed=0, options=options)


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="unknown task"):
        PymunkMazeEnv("umaze", task="kitchen")
    with pytest.raises(ValueError, match="position_noise_range"):
        PymunkMazeEnv("umaze", position_noise_range=-0.1)
    with pytest.raises(ValueError, match="render_mode"):
        PymunkMazeEnv("umaze", render_mode="human")


# ---------------------------------------------------------------- step
def test_reward_and_success_at_the_d4rl_threshold():
    env = PymunkMazeEnv("umaze")
    env.reset(seed=0, options={"goal_cell": (1, 2)})
    g = env.layout.cell_to_xy((1, 2))
    for d, want in ((0.49, 1.0), (0.499, 1.0), (0.501, 0.0), (0.6, 0.0)):
        env.set_state([g[0] + d, g[1], 0.0, 0.0])  # zero velocity, zero action: no motion
        obs, r, term, trunc, info = env.step(np.zeros(2, np.float32))
        assert r == want and info["success"] == bool(want)
        assert info["distance"] == pytest.approx(d)
        assert term is False and trunc is False


@pytest.mark.parametrize("maze", MAZES)
def test_registered_time_limits(maze):
    env = gym.make(ENV_IDS[maze])
    want = {"umaze": 300, "medium": 600, "large": 800}[maze]
    assert env.spec.max_episode_steps == EPISODE_STEPS[maze] == want
    env.reset(seed=0)
    for t in range(1, EPISODE_STEPS[maze] + 1):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        assert term is False
        assert trunc == (t == EPISODE_STEPS[maze])
    assert gym.make(ENV_IDS[maze], task="multi2d").unwrapped.task == "multi2d"


def test_registration_survives_reimport():
    importlib.reload(envs)
    for env_id in ENV_IDS.values():
        assert env_id in gym.registry


def test_velocity_is_clipped_to_five():
    env = PymunkMazeEnv("umaze", velocity_noise=0.0, position_noise_range=0.0)
    env.reset(seed=0, options={"reset_cell": (1, 1)})
    speeds = []
    for _ in range(60):  # full thrust along the top corridor
        o, *_ = env.step(np.array([1.0, 0.0]))
        speeds.append(o["observation"][2])
    assert max(speeds) == pytest.approx(VEL_LIMIT) and max(np.abs(speeds)) <= VEL_LIMIT
    # with the motor's terminal speed of 100 the clip must have engaged before the wall
    assert sum(s == VEL_LIMIT for s in speeds) >= 2


@pytest.mark.parametrize("maze", MAZES)
def test_walls_hold_under_full_thrust(maze):
    env = PymunkMazeEnv(maze)
    lay = env.layout
    rng = np.random.default_rng(1)
    worst = np.inf
    for ep in range(2):
        env.reset(seed=ep)
        for k in range(1500):
            if k % 40 == 0:  # a new full-thrust direction now and then: hits, slides, corners
                a = rng.uniform(-1, 1, 2)
                a = a / np.abs(a).max()
            o, *_ = env.step(a)
            xy = o["observation"][:2]
            assert lay.is_free(lay.xy_to_cell(xy)), f"ball centre entered a wall at {xy}"
            worst = min(worst, env.wall_clearance(xy))
    assert worst >= RADIUS - 0.0025, f"ball sank {RADIUS - worst:.4f} into a wall"
    assert worst < RADIUS + 0.01  # it did touch walls, so the test means something


@pytest.mark.parametrize("maze", MAZES)
def test_check_env_passes(maze):
    env = gym.make(ENV_IDS[maze])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium warns about the unbounded Box limits
        check_env(env.unwrapped)
        check_env(env)


@pytest.mark.parametrize("action, message", [
    (np.zeros(3), r"shape \(2,\)"),
    (np.zeros((1, 2)), r"shape \(2,\)"),
    (np.array([np.nan, 0.0]), "finite"),
    (np.array([0.0, np.inf]), "finite"),
    (np.array([1.5, 0.0]), "clip it yourself"),
    (np.array([0.0, -1.0001]), "outside the action space"),
    ("up", "numeric"),
])
def test_bad_actions_raise(action, message):
    env = PymunkMazeEnv("umaze")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_step_before_reset_and_set_state_checks():
    env = PymunkMazeEnv("umaze")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="wall"):
        env.set_state([0.0, 0.0, 0.0, 0.0])  # centre of wall cell (2, 2)
    with pytest.raises(ValueError, match="inside a wall"):
        env.set_state([-1.0, 1.42, 0.0, 0.0])  # free cell (1, 1), 0.08 from the wall above
    with pytest.raises(ValueError, match="velocity"):
        env.set_state([-1.0, 1.0, 6.0, 0.0])


def test_rgb_render():
    env = PymunkMazeEnv("umaze", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (5 * 32, 5 * 32, 3) and img.dtype == np.uint8
    assert PymunkMazeEnv("umaze").render() is None


def test_farthest_cell_is_the_hardest_start():
    assert get_layout("umaze").farthest_cell((1, 1)) == (3, 1)
    for maze in ("medium", "large"):
        lay = get_layout(maze)
        far = lay.farthest_cell(lay.goal_cell)
        assert far != lay.goal_cell
        assert lay.cell_distance(far, lay.goal_cell) == max(lay.cell_distance(c, lay.goal_cell)
                                                            for c in lay.free_cells)
