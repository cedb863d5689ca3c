"""Coherence of maze plans and of tracked episodes: walls, jumps, joins and path length.

The paper's Sec. 4.1 reads Fig. 3 as: baseline subgoals are "placed at sub-optimal corners,
leading to redundant steps and collisions", while coupling (CHD) "reduces overall path
length". These pure-numpy measures make that reading countable: plan states or subgoals
inside walls, straight moves that jump across a wall, segments that do not join, path length,
and, once a plan is tracked, wall contacts and the steps needed to reach the goal.

Points use PointMaze coordinates (see :mod:`chdlite.envs.maps`): cell (i, j) has centre
x = j + 0.5 - W/2, y = H/2 - (i + 0.5) and is a 1 x 1 box.
"""
from __future__ import annotations

import math

import numpy as np

from chdlite.envs.maps import MazeLayout
from chdlite.envs.maze import RADIUS
from chdlite.planners.base import Plan


def _points(xy, what: str, cols=(2,)) -> np.ndarray:
    p = np.asarray(xy, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] not in cols:
        raise ValueError(f"{what} must have shape [M, {' or '.join(map(str, cols))}], got {list(p.shape)}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{what} contains NaN or inf")
    return p


def _positive(v, what: str) -> float:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
            or not math.isfinite(v) or v <= 0:
        raise ValueError(f"{what} must be a positive finite number, got {v!r}")
    return float(v)


def points_in_walls(layout: MazeLayout, xy) -> np.ndarray:
    """[M] bool: True where a point of ``xy`` [M, 2] lies outside the map or in a wall cell.

    The point itself is tested (not the ball around it), as the env's "inside wall cell"
    check does; points on the outer edge belong to the map, as in ``MazeDomain.check_position``
    (they then fall in a border cell, which is always a wall)."""
    p = _points(xy, "xy")
    hw, hh = layout.width / 2.0, layout.height / 2.0
    outside = (p[:, 0] < -hw) | (p[:, 0] > hw) | (p[:, 1] < -hh) | (p[:, 1] > hh)
    # Nudge edge points inwards so floor() gives a valid index, as check_position does.
    q = np.clip(p, [-hw, -hh], [hw - 1e-9, hh - 1e-9])
    i = np.clip(np.floor(hh - q[:, 1]).astype(np.int64), 0, layout.height - 1)
    j = np.clip(np.floor(q[:, 0] + hw).astype(np.int64), 0, layout.width - 1)
    return outside | (layout.grid[i, j] == 1)


def segments_cross_walls(layout: MazeLayout, xy, step: float = 0.05) -> np.ndarray:
    """[M - 1] bool: whether the straight move from ``xy[k]`` to ``xy[k + 1]`` touches a wall cell.

    Each move is sampled at points at most ``step`` apart, both endpoints included, so a line
    that clips a wall corner by less than ``step`` can be missed (a sampled test, not exact)."""
    p = _points(xy, "xy")
    step = _positive(step, "step")
    if len(p) < 2:
        return np.zeros(0, dtype=bool)
    d = np.linalg.norm(np.diff(p, axis=0), axis=1)
    n = np.maximum(1, np.ceil(d / step).astype(np.int64))  # intervals per move
    seg = np.repeat(np.arange(len(d)), n + 1)
    # Position k / n_seg of each sample within its move, built without a Python loop.
    k = np.arange(len(seg)) - np.repeat(np.cumsum(n + 1) - (n + 1), n + 1)
    t = (k / n[seg])[:, None]
    samples = p[seg] * (1.0 - t) + p[seg + 1] * t
    hit = points_in_walls(layout, samples)
    return np.bincount(seg[hit], minlength=len(d)) > 0


def segment_crosses_wall(layout: MazeLayout, a, b, step: float = 0.05) -> bool:
    """Whether the straight line from ``a`` [2] to ``b`` [2] passes through a wall cell (sampled
    at most ``step`` apart, endpoints included; see :func:`segments_cross_walls`)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != (2,) or b.shape != (2,):
        raise ValueError(f"a and b must have shape [2], got {list(a.shape)} and {list(b.shape)}")
    return bool(segments_cross_walls(layout, np.stack([a, b]), step)[0])


def plan_coherence(plan: Plan, layout: MazeLayout, step: float = 0.05) -> dict:
    """Coherence measures of one plan (Sec. 4.1, Fig. 3: walls, corners, path length).

    ============================  ======  ==================================================
    Symbol                        Shape   Description
    ============================  ======  ==================================================
    ``plan.states``               [L, 4]  (x, y, vx, vy), env units; only x, y are used
    ``plan.subgoals``             [K, 4]  hierarchical subgoals (row 0 start, K-1 goal) or None
    ``info["subgoal_index"]``     [K]     indices of the subgoals in ``plan.states``
    ``info["segments"]``          [N, h, >=2]  the final unjoined segments, N = K-1 (BHD, CHD)
    ``info["segment_frames"]``    [T+1, N, h, >=2]  their denoising chain (read when
                                          ``segments`` is absent)
    ``path_length``               float   sum of consecutive xy distances
    ``largest_jump``              float   largest consecutive xy distance
    ``states_in_walls``           float   fraction of states in a wall cell or off the map
    ``n_states_in_walls``         int     their count
    ``crosses_wall``              bool    a consecutive pair's straight line meets a wall cell
    ``subgoals_in_walls``         int     inner subgoals (rows 1..K-2) in walls; None if flat
    ``junction_gap``              float   max xy gap, end of segment i to start of segment i+1,
                                          of the final segments; None without them
    ``subgoal_gap``               float   max xy distance of subgoal k to states[index[k]];
                                          None if flat or without ``subgoal_index``
    ============================  ======  ==================================================

    ``step`` is the sampling step of the wall-crossing test (:func:`segments_cross_walls`)."""
    if not isinstance(plan, Plan):
        raise ValueError(f"plan must be a chdlite Plan, got {type(plan).__name__}")
    xy = _points(plan.states[:, :2], "plan.states")
    if len(xy) == 0:
        raise ValueError("plan.states is empty")
    jumps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    inside = points_in_walls(layout, xy)
    out = {"path_length": float(jumps.sum()), "largest_jump": float(jumps.max(initial=0.0)),
           "states_in_walls": float(inside.mean()), "n_states_in_walls": int(inside.sum()),
           "crosses_wall": bool(segments_cross_walls(layout, xy, step).any()),
           "subgoals_in_walls": None, "junction_gap": None, "subgoal_gap": None}
    info = plan.info if isinstance(plan.info, dict) else {}
    sub = None
    if plan.subgoals is not None:
        sub = _points(plan.subgoals[:, :2], "plan.subgoals")
        # Start and goal are fixed by the conditioning; only the inner subgoals are chosen.
        out["subgoals_in_walls"] = int(points_in_walls(layout, sub[1:-1]).sum()) if len(sub) > 2 else 0
        if info.get("subgoal_index") is not None:
            idx = np.asarray(info["subgoal_index"])
            if idx.shape != (len(sub),) or idx.dtype.kind not in "iu" or idx.min() < 0 or idx.max() >= len(xy):
                raise ValueError(f"info['subgoal_index'] must hold {len(sub)} integer indices in "
                                 f"[0, {len(xy) - 1}], got {idx.tolist()}")
            out["subgoal_gap"] = float(np.linalg.norm(sub - xy[idx], axis=1).max())
    final = info.get("segments")
    if final is not None or info.get("segment_frames") is not None:
        frames = np.asarray(info["segment_frames"] if final is None else np.asarray(final)[None], dtype=np.float64)
        if frames.ndim != 4 or frames.shape[3] < 2 or frames.shape[2] < 1:
            raise ValueError(f"info['segment_frames'] must have shape [T+1, N, h, >=2], got {list(frames.shape)}")
        if sub is not None and frames.shape[1] != len(sub) - 1:
            raise ValueError(f"info['segment_frames'] has {frames.shape[1]} segments, but {len(sub)} "
                             f"subgoals need {len(sub) - 1}")
        last = frames[-1, :, :, :2]
        if not np.all(np.isfinite(last)):
            raise ValueError("info['segment_frames'][-1] contains NaN or inf")
        gaps = np.linalg.norm(last[1:, 0] - last[:-1, -1], axis=1)
        out["junction_gap"] = float(gaps.max(initial=0.0))  # one segment has no junction
    return out


def episode_coherence(states, layout: MazeLayout, goal_xy, threshold: float = 0.5,
                      tol: float = 1e-3) -> dict:
    """Wall contacts and time to goal of a tracked trajectory (Sec. 4.1: "collisions",
    "redundant steps").

    The clearance is computed here from the grid, as the distance from the ball centre to the
    nearest unit wall box (the same boxes and formula as ``PymunkMazeEnv.wall_clearance``, 0 in
    a wall cell or off the map); a row is a contact when it is ``<= RADIUS + tol``. Pass
    ``EpisodeResult.path`` ([steps + 1, 2], start included) from :mod:`chdlite.evaluation`
    directly: it holds the tracked positions, which is all this needs, so ``steps_to_goal``
    then equals ``EpisodeResult.first_success`` (with None for -1).

    =====================  ===========  =================================================
    Symbol                 Shape        Description
    =====================  ===========  =================================================
    ``states``             [S, 4 or 2]  tracked (x, y[, vx, vy]); row t = after t steps
    ``goal_xy``            [2]          goal position
    ``wall_contacts``      int          rows whose ball touches a wall
    ``min_clearance``      float        smallest centre-to-wall distance (contact if <= 0.1)
    ``steps_to_goal``      int          first row within ``threshold`` of the goal, or None
    ``path_length``        float        sum of consecutive xy distances
    =====================  ===========  =================================================
    """
    xy = _points(states, "states", cols=(2, 4))[:, :2]
    if len(xy) == 0:
        raise ValueError("states is empty")
    goal = np.asarray(goal_xy, dtype=np.float64)
    if goal.shape != (2,) or not np.all(np.isfinite(goal)):
        raise ValueError(f"goal_xy must be a finite array of shape [2], got {goal_xy!r}")
    threshold, tol = _positive(threshold, "threshold"), _positive(tol, "tol")
    walls = np.argwhere(layout.grid == 1)
    centres = np.stack([walls[:, 1] + 0.5 - layout.width / 2.0, layout.height / 2.0 - (walls[:, 0] + 0.5)], 1)
    # Distance to an axis-aligned unit box: clip the offset past each half-side at zero.
    off = np.maximum(np.abs(xy[:, None, :] - centres[None]) - 0.5, 0.0)  # [S, n_walls, 2]
    clearance = np.hypot(off[..., 0], off[..., 1]).min(axis=1)
    clearance[points_in_walls(layout, xy)] = 0.0
    near = np.flatnonzero(np.linalg.norm(xy - goal, axis=1) <= threshold)
    return {"wall_contacts": int((clearance <= RADIUS + tol).sum()),
            "min_clearance": float(clearance.min()),
            "steps_to_goal": int(near[0]) if near.size else None,
            "path_length": float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())}


def summarise(rows) -> dict:
    """``{key: {"mean", "median", "count"[, "rate"]}}`` over a list of measure dicts.

    ``count`` is the number of non-None values (a key missing from a row counts as None);
    mean / median are None when it is 0. Booleans are averaged as 0 / 1 and also reported as
    ``rate``, the fraction True."""
    if not isinstance(rows, (list, tuple)) or not all(isinstance(r, dict) for r in rows):
        raise ValueError("rows must be a list of dicts (e.g. plan_coherence outputs)")
    keys = list(dict.fromkeys(k for r in rows for k in r))
    out = {}
    for key in keys:
        vals = [r.get(key) for r in rows if r.get(key) is not None]
        is_bool = bool(vals) and all(isinstance(v, (bool, np.bool_)) for v in vals)
        if any(isinstance(v, (str, bytes)) or not np.isscalar(v) for v in vals):
            raise ValueError(f"summarise: values of {key!r} must be numbers, booleans or None")
        a = np.asarray(vals, dtype=np.float64)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"summarise: values of {key!r} contain NaN or inf")
        entry = {"mean": float(a.mean()) if a.size else None,
                 "median": float(np.median(a)) if a.size else None, "count": int(a.size)}
        if is_bool:
            entry["rate"] = entry["mean"]
        out[key] = entry
    return out


def incoherent(row: dict) -> bool:
    """A plan the paper's reading of Fig. 3 calls incoherent: it crosses a wall cell, or one of
    its inner subgoals lies in a wall (``row`` is a :func:`plan_coherence` dict)."""
    return bool(row["crosses_wall"]) or bool(row.get("subgoals_in_walls") or 0)


def repair_cases(reference_rows, rows) -> dict:
    """Paired episodes where the reference planner's plan is :func:`incoherent` (the cases the
    paper says coupling fixes), and how another planner's plans of the SAME episodes fare.

    Returns {"cases": [episode indices], "repaired": [those where ``rows`` is coherent],
    "repair_rate" (None without cases), "broken": [indices where the reference is coherent and
    ``rows`` is not], "break_rate" (over the reference's coherent episodes, None without any)}."""
    if len(reference_rows) != len(rows):
        raise ValueError(f"repair_cases pairs episodes: got {len(reference_rows)} reference rows and {len(rows)} rows")
    bad_ref = [incoherent(r) for r in reference_rows]
    bad = [incoherent(r) for r in rows]
    cases = [k for k, b in enumerate(bad_ref) if b]
    fine = [k for k, b in enumerate(bad_ref) if not b]
    repaired = [k for k in cases if not bad[k]]
    broken = [k for k in fine if bad[k]]
    return {"cases": cases, "repaired": repaired, "repair_rate": len(repaired) / len(cases) if cases else None,
            "broken": broken, "break_rate": len(broken) / len(fine) if fine else None}


def scores_coherence(scores, layout: MazeLayout) -> list:
    """One dict per episode of an evaluation (:class:`chdlite.evaluation.Scores`): its plan's
    :func:`plan_coherence` and, prefixed ``tracked_``, its tracked path's
    :func:`episode_coherence`."""
    out = []
    for ep in scores.episodes:
        row = plan_coherence(ep.plan, layout)
        row.update({f"tracked_{k}": v for k, v in episode_coherence(
            ep.path, layout, layout.cell_to_xy(ep.goal_cell)).items()})
        out.append(row)
    return out
