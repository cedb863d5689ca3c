"""Coherence measures on hand-made U-maze plans and trajectories (no training, numpy only)."""
from __future__ import annotations

import numpy as np
import pytest

from chdlite import coherence
import torch

from chdlite.coherence import (episode_coherence, plan_coherence, points_in_walls, segment_crosses_wall,
                               segments_cross_walls, summarise)
from chdlite.envs.maps import get_layout
from chdlite.envs.maze import RADIUS, PymunkMazeEnv
from chdlite.planners.base import Plan

torch.set_num_threads(1)

U = get_layout("umaze")
BOTTOM_LEFT, BOTTOM_RIGHT, TOP_RIGHT, TOP_LEFT = (-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)


def polyline(corners, spacing=0.03):
    """Points along the polyline through ``corners``, about ``spacing`` apart, corners included."""
    pts = [np.asarray(corners[0], float)]
    for a, b in zip(corners[:-1], corners[1:]):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing)))
        pts += [a + (b - a) * k / n for k in range(1, n + 1)]
    return np.array(pts)


def make_plan(xy, subgoals=None, info=None):
    xy = np.asarray(xy, float)
    states = np.c_[xy, np.zeros((len(xy), 2))]
    return Plan(states=states, actions=np.zeros((len(xy), 2)), subgoals=subgoals, info=info or {})


AROUND = polyline([BOTTOM_LEFT, BOTTOM_RIGHT, TOP_RIGHT, TOP_LEFT])


# --------------------------------------------------------------- points / segments
def test_points_in_walls_cells_and_edges():
    xy = np.array([U.cell_to_xy(c) for c in [(3, 1), (1, 1), (2, 2), (2, 1), (0, 0)]])
    assert points_in_walls(U, xy).tolist() == [False, False, True, True, True]
    # Outside the map is a wall; the outer edge belongs to the map (a border wall cell).
    assert points_in_walls(U, [[3.0, 0.0], [0.0, -2.6], [2.5, 0.0], [-2.5, 2.5]]).all()
    # Cell boundaries: x = -0.5 is the left edge of the free cell (3, 2)... and of wall (2, 2) at y > -0.5.
    assert points_in_walls(U, [[-0.5, -1.0], [-0.5, -0.4]]).tolist() == [False, True]


def test_segment_crosses_wall():
    assert segment_crosses_wall(U, BOTTOM_LEFT, TOP_LEFT)                # through wall cell (2, 1)
    assert not segment_crosses_wall(U, BOTTOM_LEFT, BOTTOM_RIGHT)        # along the bottom corridor
    assert not segment_crosses_wall(U, BOTTOM_RIGHT, TOP_RIGHT)          # up the right arm
    assert segment_crosses_wall(U, BOTTOM_LEFT, TOP_RIGHT)               # diagonal over the middle wall
    # Vectorised form: one answer per consecutive pair.
    pairs = segments_cross_walls(U, [BOTTOM_LEFT, BOTTOM_RIGHT, TOP_RIGHT, TOP_LEFT, BOTTOM_LEFT])
    assert pairs.tolist() == [False, False, False, True]
    assert segments_cross_walls(U, [BOTTOM_LEFT]).shape == (0,)


# --------------------------------------------------------------- plans
def test_coherent_plan_around_the_u():
    m = plan_coherence(make_plan(AROUND), U)
    assert m["n_states_in_walls"] == 0 and m["states_in_walls"] == 0.0
    assert m["crosses_wall"] is False
    assert m["path_length"] == pytest.approx(6.0, abs=1e-9)   # 2 + 2 + 2 along the corridors
    assert m["largest_jump"] == pytest.approx(0.03, abs=1e-3)
    # Flat plans have no hierarchical measures.
    assert m["subgoals_in_walls"] is None and m["junction_gap"] is None and m["subgoal_gap"] is None


def test_plan_through_the_wall_is_caught_dense_and_as_a_jump():
    dense = plan_coherence(make_plan(polyline([BOTTOM_LEFT, TOP_LEFT])), U)
    assert dense["crosses_wall"] is True
    assert dense["states_in_walls"] > 0 and dense["n_states_in_walls"] > 0
    assert dense["path_length"] == pytest.approx(2.0)
    # The wall cell (2, 1) spans y in [-0.5, 0.5]: half of the 2-unit line from y = -1 to 1.
    assert dense["states_in_walls"] == pytest.approx(0.5, abs=0.03)
    jump = plan_coherence(make_plan([BOTTOM_LEFT, TOP_LEFT]), U)
    assert jump["n_states_in_walls"] == 0 and jump["crosses_wall"] is True
    assert jump["largest_jump"] == pytest.approx(2.0)


def hierarchical_plan(subgoal_xy, h=21):
    """A plan made of straight segments between subgoals, h states each, with segment_frames."""
    sub = np.asarray(subgoal_xy, float)
    segs = np.stack([np.linspace(a, b, h) for a, b in zip(sub[:-1], sub[1:])])      # [N, h, 2]
    xy = np.concatenate([segs[0]] + [s[1:] for s in segs[1:]])                     # joined, [L, 2]
    frames = np.zeros((3, len(segs), h, 6))
    frames[-1, :, :, :2] = segs
    index = np.arange(len(sub)) * (h - 1)
    subgoals = np.c_[sub, np.zeros((len(sub), 2))]
    return make_plan(xy, subgoals, {"subgoal_index": index, "segment_frames": frames}), frames


def test_hierarchical_measures():
    plan, frames = hierarchical_plan([BOTTOM_LEFT, BOTTOM_RIGHT, TOP_RIGHT, TOP_LEFT])
    m = plan_coherence(plan, U)
    assert m["subgoals_in_walls"] == 0 and m["crosses_wall"] is False
    assert m["junction_gap"] == pytest.approx(0.0) and m["subgoal_gap"] == pytest.approx(0.0)
    # Move segment 1's start off segment 0's end: the gap is the junction gap.
    frames[-1, 1, 0, :2] += [0.3, 0.4]
    assert plan_coherence(plan, U)["junction_gap"] == pytest.approx(0.5)
    # A subgoal that the states do not pass through.
    plan.subgoals[2, :2] += [0.0, 0.2]
    assert plan_coherence(plan, U)["subgoal_gap"] == pytest.approx(0.2)
    # Without frames there is no junction gap; without an index no subgoal gap.
    bare = make_plan(plan.states[:, :2], plan.subgoals)
    assert plan_coherence(bare, U)["junction_gap"] is None and plan_coherence(bare, U)["subgoal_gap"] is None


def test_subgoal_in_the_middle_wall_counts_but_endpoints_do_not():
    plan, _ = hierarchical_plan([BOTTOM_LEFT, (0.0, 0.0), TOP_LEFT])
    m = plan_coherence(plan, U)
    assert m["subgoals_in_walls"] == 1 and m["crosses_wall"] is True and m["n_states_in_walls"] > 0
    # Start / goal in walls are not counted: the conditioning fixes them, the planner did not choose.
    plan2, _ = hierarchical_plan([(0.0, 0.0), BOTTOM_RIGHT, TOP_RIGHT, (0.0, 0.0)])
    assert plan_coherence(plan2, U)["subgoals_in_walls"] == 0
    two, _ = hierarchical_plan([BOTTOM_LEFT, BOTTOM_RIGHT])
    assert plan_coherence(two, U)["subgoals_in_walls"] == 0 and plan_coherence(two, U)["junction_gap"] == 0.0


# --------------------------------------------------------------- episodes
def test_episode_contacts_along_a_wall_and_none_in_free_space():
    # The bottom corridor's floor is y = -1.5: a ball centred at y = -1.4 touches it.
    along = np.c_[np.linspace(-1.2, 1.2, 50), np.full(50, -1.5 + RADIUS), np.zeros((50, 2))]
    e = episode_coherence(along, U, TOP_LEFT)
    assert e["wall_contacts"] == 50 and e["min_clearance"] == pytest.approx(RADIUS)
    assert e["steps_to_goal"] is None
    middle = np.c_[np.linspace(-1.2, 1.2, 50), np.full(50, -1.0), np.zeros((50, 2))]
    assert episode_coherence(middle, U, TOP_LEFT)["wall_contacts"] == 0
    # Agrees with the env's own clearance, row by row.
    env = PymunkMazeEnv("umaze")
    mixed = np.c_[np.linspace(-1.2, 1.2, 40), np.linspace(-1.4, -0.6, 40)]
    want = sum(env.wall_clearance(p) <= RADIUS + 1e-3 for p in mixed)
    assert 0 < want < 40 and episode_coherence(mixed, U, TOP_LEFT)["wall_contacts"] == want


def test_steps_to_goal_and_path_xy_input():
    xy = polyline([BOTTOM_LEFT, BOTTOM_RIGHT, TOP_RIGHT, TOP_LEFT], spacing=0.1)   # 61 rows
    e = episode_coherence(xy, U, TOP_LEFT)                  # [S, 2] works, like EpisodeResult.path
    dist = np.linalg.norm(xy - np.array(TOP_LEFT), axis=1)
    assert e["steps_to_goal"] == int(np.flatnonzero(dist <= 0.5)[0]) == 55
    assert e["path_length"] == pytest.approx(6.0)
    assert episode_coherence(xy, U, TOP_LEFT, threshold=0.05)["steps_to_goal"] == 60
    assert episode_coherence(xy, U, BOTTOM_LEFT)["steps_to_goal"] == 0


def test_episode_result_path_matches_first_success():
    import gymnasium as gym
    from chdlite.envs import ENV_IDS
    from chdlite.rollouts import expert_policy, rollout_policy
    env = gym.make(ENV_IDS["umaze"])
    res = rollout_policy(expert_policy(U, (1, 1), 3), env, 3, reset_cell=(3, 1), goal_cell=(1, 1))
    env.close()
    e = episode_coherence(res.path, U, U.cell_to_xy((1, 1)))
    assert res.success and e["steps_to_goal"] == res.first_success
    raw = PymunkMazeEnv("umaze")
    assert e["wall_contacts"] == sum(raw.wall_clearance(p) <= RADIUS + 1e-3 for p in res.path)


# --------------------------------------------------------------- summary
def test_summarise():
    rows = [plan_coherence(make_plan(AROUND), U), plan_coherence(make_plan([BOTTOM_LEFT, TOP_LEFT]), U)]
    s = summarise(rows)
    assert s["path_length"]["mean"] == pytest.approx(4.0) and s["path_length"]["count"] == 2
    assert s["crosses_wall"]["rate"] == pytest.approx(0.5)
    assert s["junction_gap"] == {"mean": None, "median": None, "count": 0}
    s2 = summarise([{"a": 1.0}, {"a": None}, {"a": 3.0, "b": 2}, {}])
    assert s2["a"] == {"mean": 2.0, "median": 2.0, "count": 2} and s2["b"]["count"] == 1
    assert summarise([]) == {}


# --------------------------------------------------------------- bad input
@pytest.mark.parametrize("call, match", [
    (lambda: points_in_walls(U, np.zeros((3, 3))), "xy must have shape"),
    (lambda: points_in_walls(U, [[np.nan, 0.0]]), "NaN or inf"),
    (lambda: segment_crosses_wall(U, (0, 0, 0), (1, 1)), "shape \\[2\\]"),
    (lambda: segments_cross_walls(U, [BOTTOM_LEFT, TOP_LEFT], step=0), "step must be"),
    (lambda: plan_coherence(np.zeros((5, 4)), U), "chdlite Plan"),
    (lambda: plan_coherence(make_plan([[np.inf, 0.0], [0.0, 0.0]]), U), "plan.states contains NaN"),
    (lambda: plan_coherence(make_plan(AROUND[:3], np.zeros((2, 4)), {"subgoal_index": [0, 7]}), U),
     "subgoal_index"),
    (lambda: plan_coherence(make_plan(AROUND[:3], None, {"segment_frames": np.zeros((2, 3, 6))}), U),
     "segment_frames"),
    (lambda: plan_coherence(make_plan(AROUND[:3], np.zeros((3, 4)), {"segment_frames": np.zeros((1, 3, 2, 6))}), U),
     "segments"),
    (lambda: episode_coherence(np.zeros((5, 3)), U, TOP_LEFT), "states must have shape"),
    (lambda: episode_coherence(np.zeros((0, 4)), U, TOP_LEFT), "empty"),
    (lambda: episode_coherence(AROUND, U, (np.nan, 0.0)), "goal_xy"),
    (lambda: episode_coherence(AROUND, U, TOP_LEFT, threshold=-1.0), "threshold"),
    (lambda: summarise({"a": 1}), "list of dicts"),
    (lambda: summarise([{"a": "x"}]), "'a'"),
    (lambda: summarise([{"a": float("nan")}]), "NaN"),
])
def test_bad_input_raises(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_repair_cases_pair_episodes_and_count_both_directions():
    ok = {"crosses_wall": False, "subgoals_in_walls": 0}
    wall = {"crosses_wall": True, "subgoals_in_walls": 0}
    sub = {"crosses_wall": False, "subgoals_in_walls": 2}
    r = coherence.repair_cases([wall, sub, ok, ok, wall], [ok, sub, wall, ok, ok])
    assert r["cases"] == [0, 1, 4] and r["repaired"] == [0, 4] and r["repair_rate"] == 2 / 3
    assert r["broken"] == [2] and r["break_rate"] == 1 / 2
    assert coherence.repair_cases([ok], [wall])["repair_rate"] is None
    with pytest.raises(ValueError, match="pairs episodes"):
        coherence.repair_cases([ok], [ok, ok])
