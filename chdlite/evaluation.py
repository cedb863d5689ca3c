"""Diffuser-style Maze2D evaluation: many seeded episodes (:mod:`chdlite.rollouts`: plan once,
track the plan, sum D4RL's sparse reward) on the same setups for every method, and their scores.

Scores are reported three ways: the raw return, D4RL's normalised score (its published
random / expert constants, made in MuJoCo with a stale controller), and a self-measured
normalised score (a random policy and a fresh expert per episode on the very same seeded
starts and goals in this simulator). Success from the far start cells is reported apart,
because starts next to the goal succeed almost whatever the plan.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import List, Optional, Sequence

import gymnasium as gym
import numpy as np

from chdlite.cache import atomic_write, cache_dir, config_hash
from chdlite.envs.maps import MazeLayout
from chdlite.envs.maze import PHYSICS_VERSION
from chdlite.rollouts import (EpisodeResult, episode_limit, episode_setups, expert_policy, random_policy, rollout,
                              rollout_policy, unwrap_maze)
from chdlite.workers import forked_map

D4RL_REF = {"umaze": (23.85, 161.86), "medium": (13.13, 277.39), "large": (6.7, 273.99)}
"""D4RL's (random, expert) returns for Maze2D; normalised score = 100 (R - min) / (max - min)."""


def d4rl_normalized(returns, maze: str) -> np.ndarray:
    """D4RL-normalised scores [N] of per-episode returns on a named maze: 100 (R - min) / (max - min)."""
    if maze not in D4RL_REF:
        raise ValueError(f"D4RL has reference returns for {list(D4RL_REF)}, not {maze!r}")
    lo, hi = D4RL_REF[maze]
    return 100.0 * (np.asarray(returns, dtype=np.float64) - lo) / (hi - lo)


REFERENCE_VERSION = 1  # bump when the reference policies change, to invalidate cached numbers


def _make(env_id: str, task, env_kwargs: Optional[dict] = None):
    kwargs = dict(env_kwargs or {}, **({} if task is None else {"task": task}))
    env = gym.make(env_id, **kwargs)
    unwrap_maze(env)
    return env


def _check_args(episodes, seed):
    if isinstance(episodes, (bool, np.bool_)) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer, got {seed!r}")


def _setups_for(env, episodes, seed, exclude_goal_cell, start_cells):
    u = unwrap_maze(env)
    return episode_setups(u.layout, u.task, episodes, seed, exclude_goal_cell, start_cells, u.fixed_goal_cell)


def reference_returns(env_id: str, episodes: int = 50, seed: int = 0, task: Optional[str] = None,
                      exclude_goal_cell: bool = True, start_cells=None, progress: bool = True) -> dict:
    """Per-episode returns of the random policy and of a fresh expert on the seeded setups
    :func:`evaluate` uses, ``{"random": [N], "expert": [N]}`` float arrays.

    Cached as JSON in ``<cache_dir>/reference/``; a damaged cache file raises ValueError
    naming it (delete it to recompute)."""
    _check_args(episodes, seed)
    env = _make(env_id, task)
    u = unwrap_maze(env)
    setups = _setups_for(env, episodes, seed, exclude_goal_cell, start_cells)
    key = {"env_id": env_id, "grid": u.layout.grid.tolist(), "task": u.task, "setups": setups,
           "limit": episode_limit(env, None), "physics": PHYSICS_VERSION, "version": REFERENCE_VERSION}
    path = cache_dir() / "reference" / f"{u.layout.name}-{config_hash(key)}.json"
    if path.exists():
        try:
            data = json.loads(path.read_text())
            out = {k: np.asarray(data[k], dtype=np.float64) for k in ("random", "expert")}
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{path}: damaged reference cache ({e}); delete it to recompute") from e
        if any(v.shape != (episodes,) for v in out.values()):
            raise ValueError(f"{path}: holds {len(out['random'])} episodes, expected {episodes}; "
                             f"delete it to recompute")
        env.close()
        return out
    def both(k):
        s, start, goal = setups[k]
        return (rollout_policy(random_policy(s), env, s, start, goal).episode_return,
                rollout_policy(expert_policy(u.layout, goal, s), env, s, start, goal).episode_return)

    # episodes are independent (each resets the env with its own seed): forked children may share them
    pairs = forked_map(both, len(setups), desc="reference", progress=progress)
    rand, expert = np.array([p[0] for p in pairs], np.float64), np.array([p[1] for p in pairs], np.float64)
    env.close()
    with atomic_write(path) as f:
        json.dump({"key": key, "random": rand.tolist(), "expert": expert.tolist()}, f)
    return {"random": rand, "expert": expert}


# ---------------------------------------------------------------- scores
def _mean_std_se(x: np.ndarray) -> tuple:
    x = np.asarray(x, dtype=np.float64)
    std = float(x.std(ddof=1)) if x.size > 1 else float("nan")
    return float(x.mean()), std, std / math.sqrt(x.size) if x.size > 1 else float("nan")


@dataclass
class Scores:
    """Results of :func:`evaluate`; per-episode arrays have length N = episodes.

    Attributes:
        env_id, maze, task: what was evaluated.
        returns: [N] float, success: [N] bool, first_success: [N] int (-1 = never).
        start_cells, goal_cells: [N, 2] int.
        distances: [N] int, BFS distance in cells from start to goal.
        farthest: [N] bool, start at the maximum BFS distance from that goal.
        top_third: [N] bool, start among the third of free cells farthest from that goal.
        ref_random, ref_expert: [N] reference returns on the same setups (None if skipped).
        episodes: the :class:`EpisodeResult` list (plans and paths).
    """

    env_id: str
    maze: str
    task: str
    seed: int
    returns: np.ndarray
    success: np.ndarray
    first_success: np.ndarray
    start_cells: np.ndarray
    goal_cells: np.ndarray
    distances: np.ndarray
    farthest: np.ndarray
    top_third: np.ndarray
    ref_random: Optional[np.ndarray] = None
    ref_expert: Optional[np.ndarray] = None
    episodes: List[EpisodeResult] = field(default_factory=list, repr=False)

    def normalized(self, which: str = "d4rl") -> Optional[np.ndarray]:
        """Per-episode normalised scores [N] (x100): ``"d4rl"`` with D4RL's constants (None for
        custom mazes) or ``"self"`` with the mean random / expert returns measured here."""
        if which == "d4rl":
            return d4rl_normalized(self.returns, self.maze) if self.maze in D4RL_REF else None
        if which == "self":
            if self.ref_random is None:
                return None
            lo, hi = float(self.ref_random.mean()), float(self.ref_expert.mean())
            if hi <= lo:
                raise ValueError(f"self-measured expert return {hi} is not above the random {lo}; "
                                 f"cannot normalise")
            return 100.0 * (self.returns - lo) / (hi - lo)
        raise ValueError(f"which must be 'd4rl' or 'self', got {which!r}")

    def summary(self) -> dict:
        """Means, standard deviations and standard errors (se = std / sqrt(N))."""
        n = len(self.returns)
        ret = _mean_std_se(self.returns)
        sr = float(self.success.mean())
        out = {"env_id": self.env_id, "task": self.task, "episodes": n,
               "return_mean": ret[0], "return_std": ret[1], "return_se": ret[2],
               "success_rate": sr, "success_se": math.sqrt(sr * (1 - sr) / n)}
        for which in ("d4rl", "self"):
            s = self.normalized(which)
            m = _mean_std_se(s) if s is not None else (None, None, None)
            out.update({f"{which}_score_mean": m[0], f"{which}_score_std": m[1], f"{which}_score_se": m[2]})
        for name, mask in (("farthest", self.farthest), ("top_third", self.top_third)):
            out[f"success_{name}"] = float(self.success[mask].mean()) if mask.any() else None
            out[f"n_{name}"] = int(mask.sum())
        out["ref_random_mean"] = None if self.ref_random is None else float(self.ref_random.mean())
        out["ref_expert_mean"] = None if self.ref_expert is None else float(self.ref_expert.mean())
        return out

    def table(self) -> str:
        s = self.summary()

        def pm(prefix):
            if s[f"{prefix}_mean"] is None:
                return "n/a"
            return f"{s[f'{prefix}_mean']:7.1f}  (std {s[f'{prefix}_std']:.1f}, se {s[f'{prefix}_se']:.1f})"

        def rate(name):
            v = s[f"success_{name}"]
            return f"{100 * v:5.1f} %  (n={s[f'n_{name}']})" if v is not None else "  n/a   (n=0)"

        lines = [f"{self.env_id}  task={self.task}  episodes={s['episodes']}  seed={self.seed}",
                 f"  return              {pm('return')}",
                 f"  D4RL score          {pm('d4rl_score')}",
                 f"  self-normalised     {pm('self_score')}"
                 + ("" if s["ref_random_mean"] is None else
                    f"   [random {s['ref_random_mean']:.1f}, expert {s['ref_expert_mean']:.1f}]"),
                 f"  success             {100 * s['success_rate']:5.1f} %  (se {100 * s['success_se']:.1f})",
                 f"  success, farthest   {rate('farthest')}",
                 f"  success, far third  {rate('top_third')}"]
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.table()


def _far_masks(layout: MazeLayout, starts, goals):
    far, top = [], []
    for s, g in zip(starts, goals):
        d = layout.distances_from(g)
        others = sorted((int(d[c]) for c in layout.free_cells if c != tuple(g)), reverse=True)
        ds = int(d[tuple(s)])
        far.append(ds == others[0])
        top.append(ds >= others[max(0, math.ceil(len(others) / 3) - 1)])
    return np.array(far, bool), np.array(top, bool)


def evaluate(planner, env_id: str, episodes: int = 50, seed: int = 0, task: Optional[str] = None,
             exclude_goal_cell: bool = True, start_cells: Optional[Sequence] = None,
             reference: bool = True, progress: bool = True, env_kwargs: Optional[dict] = None) -> Scores:
    """Evaluate a planner (anything with ``plan(obs, goal_xy, seed) -> Plan``) on ``env_id``.

    Episode k uses seed ``seed + k`` for its start / goal draw (:func:`episode_setups`), the
    env reset and the planner. ``task`` overrides the registered task ("maze2d" / "multi2d");
    ``start_cells`` restricts the starts; ``reference=False`` skips the self-measured
    normalisation (:func:`reference_returns`, cached on disk); ``env_kwargs`` go to
    ``gymnasium.make`` (e.g. ``chdlite.envs.pointmaze.POINTMAZE_RULES``; not with ``reference``,
    whose cache knows only the id). ``$CHDLITE_EVAL_PROCESSES`` > 1 plays the episodes in that
    many forked processes (:func:`chdlite.workers.forked_map`; the chapters turn it on), so the
    planner must not rely on state that one episode leaves in this process for the next."""
    if env_kwargs and reference:
        raise ValueError("env_kwargs change the env that reference_returns caches by id; pass reference=False")
    _check_args(episodes, seed)
    if not callable(getattr(planner, "plan", None)):
        raise ValueError(f"planner must have a plan(obs, goal_xy, seed) method (the Planner protocol), "
                         f"got {type(planner).__name__}")
    env = _make(env_id, task, env_kwargs)
    u = unwrap_maze(env)
    setups = _setups_for(env, episodes, seed, exclude_goal_cell, start_cells)
    # with $CHDLITE_EVAL_PROCESSES > 1, forked children each play some of the episodes on their
    # copy of env and planner; every episode resets both with its own seed, so the order is free
    results = forked_map(lambda k: rollout(planner, env, *setups[k]), len(setups),
                         desc=f"evaluate {u.layout.name}", progress=progress)
    env.close()
    starts = np.array([r.start_cell for r in results], dtype=np.int64)
    goals = np.array([r.goal_cell for r in results], dtype=np.int64)
    far, top = _far_masks(u.layout, starts, goals)
    ref = reference_returns(env_id, episodes, seed, task, exclude_goal_cell, start_cells, progress) \
        if reference else None
    return Scores(
        env_id=env_id, maze=u.layout.name, task=u.task, seed=int(seed),
        returns=np.array([r.episode_return for r in results]),
        success=np.array([r.success for r in results], bool),
        first_success=np.array([r.first_success for r in results], np.int64),
        start_cells=starts, goal_cells=goals,
        distances=np.array([u.layout.cell_distance(s, g) for s, g in zip(starts, goals)], np.int64),
        farthest=far, top_third=top,
        ref_random=None if ref is None else ref["random"],
        ref_expert=None if ref is None else ref["expert"],
        episodes=results)
