"""The results command: Diffuser, BHD and CHD on the same seeded episodes, as one JSON file.

    python -m chdlite.results --budget default --mazes umaze medium --tasks maze2d --episodes 100 --seed 0 --out results/default.json
    python -m chdlite.results --budget full --mazes umaze medium large --tasks maze2d multi2d --episodes 150 --out results/full.json
    python -m chdlite.results --mazes umaze --tasks maze2d --chd-options lambda_g=0.5 t_max=none --ablations

For every (maze, task) the command trains or loads each method's config from the cache
(``chdlite.train(configs.get(f"{method}-{maze}", budget=budget))``, one model per maze serves
both tasks), evaluates every method with :func:`chdlite.evaluate` on the SAME episodes (the
same ``seed``, ``episodes`` and ``task``, so episode k has the same start, goal, env reset and
planner seed for every method), checks that pairing, and reports the per-episode paired
differences CHD - BHD and CHD - Diffuser (and, with ``--ablations``, CHD - each ablation) of
the return, the D4RL-normalised score and success, each with its mean and standard error
se = std(d, ddof=1) / sqrt(n) over the episodes. Pairing removes the between-episode
variance (a start next to the goal is easy for every method), so these se are usually much
smaller than the se of the difference of two unpaired means.

The options are listed in :mod:`chdlite.results_command`, which parses them.

The JSON (``schema`` 1) holds the command, budget, seed, episodes, git commit and dirty flag,
start / finish times, the machine, one entry per (maze, task, method) in ``runs`` (config,
stored training time, evaluation time, ``Scores.summary()``, per-episode returns, success,
start and goal cells) and the paired differences in ``paired``. It is written atomically
after every finished (maze, task) with ``"complete": false`` and once more at the end with
``"complete": true``, so an interrupted run keeps what it finished. In Python::

    from chdlite import results
    res = results.load("results/default.json")   # validates the file (chdlite.results_file)
    print(results.table(res))                     # scores per maze / task / method, paired differences

For tests and chapters, :func:`run` takes the planners from a callable
``load_planner(method, maze)``, so cheap stand-ins (anything with ``plan(obs, goal_xy, seed)``
returning a :class:`chdlite.Plan`, and ``with_options(**fields)`` where CHD options or
ablations are asked for) can replace the trained models.
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import time
from typing import Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from chdlite.records import jsonable, paired_difference, write_json_atomic
# the file's schema and what reads it back live in results_file; re-exported, so that
# `results.load` / `results.table` keep working for the chapters and scripts that use them
from chdlite.results_file import (RESUME_FIELDS, SCHEMA, ResultsError, check_isolation, config_drift,  # noqa: F401
                                  join, load, resumable, table)

METHODS = ("diffuser", "bhd", "chd")
MAZES = ("umaze", "medium", "large")
TASKS = ("maze2d", "multi2d")
METRICS = ("return", "d4rl_score", "success")
ABLATIONS: Dict[str, dict] = {
    "chd[classifier=none]": {"classifier": "none"},
    "chd[classifier=hl]": {"classifier": "hl"},
    "chd[classifier=trajectory]": {"classifier": "trajectory"},
    "chd[lambda_g=0]": {"lambda_g": 0.0},
    "chd[schedule_mode=sync]": {"schedule_mode": "sync"},
}
"""CHD's ablations (name -> ``with_options`` fields), applied on top of ``--chd-options``."""


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).astimezone().isoformat(timespec="seconds")


def check_pairing(scores: Dict[str, object]) -> None:
    """Raise ValueError unless every method's Scores hold the same episodes: equal length, seed,
    task, start cells and goal cells (episode by episode)."""
    names = list(scores)
    if not names:
        return
    ref_name = names[0]
    ref = scores[ref_name]
    r_start, r_goal = np.asarray(ref.start_cells), np.asarray(ref.goal_cells)
    for name in names[1:]:
        s = scores[name]
        if len(s.returns) != len(ref.returns):
            raise ValueError(f"episodes are not paired: {name!r} has {len(s.returns)} episodes, "
                             f"{ref_name!r} has {len(ref.returns)}")
        for attr in ("seed", "task", "env_id"):
            if getattr(s, attr, None) != getattr(ref, attr, None):
                raise ValueError(f"episodes are not paired: {name!r} has {attr} {getattr(s, attr, None)!r}, "
                                 f"{ref_name!r} has {getattr(ref, attr, None)!r}")
        for what, mine, theirs in (("start", s.start_cells, r_start), ("goal", s.goal_cells, r_goal)):
            mine = np.asarray(mine)
            if mine.shape != theirs.shape:
                raise ValueError(f"episodes are not paired: {name!r} {what} cells have shape "
                                 f"{list(mine.shape)}, {ref_name!r} {list(theirs.shape)}")
            bad = np.flatnonzero(np.any(mine.reshape(len(mine), -1) != theirs.reshape(len(theirs), -1), axis=1))
            if bad.size:
                k = int(bad[0])
                raise ValueError(f"episodes are not paired: episode {k} {what}s at cell "
                                 f"{mine[k].tolist()} for {name!r} but {theirs[k].tolist()} for {ref_name!r} "
                                 f"({bad.size} episode(s) differ)")


def _metric_values(scores, metric: str):
    if metric == "return":
        return np.asarray(scores.returns, dtype=np.float64)
    if metric == "success":
        return np.asarray(scores.success, dtype=np.float64)
    if metric == "d4rl_score":
        norm = getattr(scores, "normalized", None)
        return None if norm is None else norm("d4rl")
    raise ValueError(f"unknown metric {metric!r}; choose one of {METRICS}")


def comparisons(names: Sequence[str]) -> List[Tuple[str, str]]:
    """The (a, b) pairs reported as a - b: CHD - BHD, CHD - Diffuser, CHD - each ablation."""
    out = [("chd", b) for b in ("bhd", "diffuser") if "chd" in names and b in names]
    out += [("chd", n) for n in names if n in ABLATIONS and "chd" in names]
    return out


def paired_entries(maze: str, task: str, scores: Dict[str, object]) -> List[dict]:
    """The ``paired`` entries of one (maze, task) after :func:`check_pairing`."""
    check_pairing(scores)
    out = []
    for a, b in comparisons(list(scores)):
        for metric in METRICS:
            va, vb = _metric_values(scores[a], metric), _metric_values(scores[b], metric)
            if va is None or vb is None:
                continue
            out.append({"maze": maze, "task": task, "a": a, "b": b, "metric": metric,
                        **paired_difference(va, vb)})
    return out


# ----------------------------------------------------------------------------- planners
def stored_train_seconds(planner) -> Tuple[Optional[float], Optional[bool]]:
    """(training seconds recorded in the planner's checkpoint(s), all loaded from the cache).

    A Diffuser has one checkpoint; BHD / CHD add their HL, LL and the classifier they use (the
    HL is shared, so BHD's and CHD's totals both count it). A planner may instead expose a
    ``train_seconds`` attribute. (None, None) where nothing is known."""
    v = getattr(planner, "train_seconds", None)
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(v), None
    parts = []
    ck = getattr(planner, "checkpoint", None)
    if isinstance(ck, dict):
        parts = [ck]
    payloads = getattr(planner, "payloads", None)
    if isinstance(payloads, dict) and payloads:
        cfg = getattr(planner, "cfg", None)
        mode = getattr(cfg, "classifier", None)
        keys = ["hl", "ll"] + ([f"classifier-{mode}"] if mode not in (None, "none") else [])
        parts = [payloads[k] for k in keys if payloads.get(k) is not None]
    secs = [p.get("extra", {}).get("train_seconds") for p in parts]
    if not parts or not all(isinstance(s, (int, float)) for s in secs):
        return None, None
    cached = [p.get("from_cache") for p in parts]
    return float(sum(secs)), (all(cached) if all(isinstance(c, bool) for c in cached) else None)


def _config_of(planner):
    cfg = getattr(planner, "cfg", None)
    return jsonable(dataclasses.asdict(cfg)) if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type) else None


def trained_planners(budget: str, progress: bool = True) -> Callable[[str, str], object]:
    """``load_planner(method, maze)``: ``chdlite.train`` of the registered config
    ``f"{method}-{maze}"`` at ``budget`` (trains or loads the cache), memoised per (method, maze)
    so the tasks of one maze share a planner."""
    import chdlite
    from chdlite import configs

    memo: Dict[Tuple[str, str], object] = {}

    def load(method: str, maze: str):
        if (method, maze) not in memo:
            memo[method, maze] = chdlite.train(configs.get(f"{method}-{maze}", budget=budget), progress=progress)
        return memo[method, maze]

    return load


def _variants(base_chd, chd_options: dict, ablations: bool, progress: bool):
    """[(name, planner, options)] for CHD: the configured planner, then its ablations."""
    chd = base_chd.with_options(progress=progress, **chd_options) if chd_options else base_chd
    out = [("chd", chd, dict(chd_options))]
    if ablations:
        for name, opts in ABLATIONS.items():
            out.append((name, chd.with_options(progress=progress, **opts), {**chd_options, **opts}))
    return out


# ----------------------------------------------------------------------------- the run
def run(jobs: Iterable[Tuple[str, str]], load_planner: Callable[[str, str], object], *, episodes: int,
        seed: int = 0, methods: Sequence[str] = METHODS, chd_options: Optional[dict] = None,
        ablations: bool = False, reference: bool = True, out=None, meta: Optional[dict] = None,
        progress: bool = True, evaluate_fn: Optional[Callable] = None, prior: Optional[dict] = None,
        isolation: Sequence[dict] = (), world: str = "pymunk") -> dict:
    """Evaluate ``methods`` on every (maze, task) of ``jobs`` on the same seeded episodes, in
    ``world`` (:data:`chdlite.worlds.WORLDS`: the pymunk twin or MuJoCo PointMaze).

    Args:
        jobs: (maze, task) pairs, maze in :data:`MAZES`, task in :data:`TASKS`.
        load_planner: ``load_planner(method, maze) -> planner`` (see :func:`trained_planners`).
        episodes, seed: passed to :func:`chdlite.evaluate` for every method alike.
        methods: a subset of :data:`METHODS`.
        chd_options: CHD sampling fields applied with ``with_options``.
        ablations: also evaluate :data:`ABLATIONS` (needs "chd" in ``methods``).
        reference: compute the self-measured normalisation (``Scores.ref_random`` / ``ref_expert``).
        out: where to write the JSON (after each (maze, task) and at the end); None: nowhere.
        meta: extra top-level fields (command, budget, ...) written into the results.
        evaluate_fn: defaults to :func:`chdlite.evaluation.evaluate`.
        prior: results of an earlier run of the same command (``--resume``, checked by
            :func:`resumable`): its (maze, task) jobs are kept, not run again, and ``resumed``
            records the commit and command that made them.
        isolation: summaries of isolation runs (:func:`chdlite.isolation.summary`), stored under
            ``isolation`` (``--isolation``).

    Each ``runs`` entry also holds ``options`` (the CHD fields applied), ``from_cache``,
    ``train_seconds`` (see :func:`stored_train_seconds`) and ``load_seconds`` (wall time of
    ``load_planner`` plus any ``with_options`` in this run: near 0 for a cached model, the whole
    training otherwise, and for CHD with ``ablations`` any ablation classifier trained).

    Returns the results dict (the JSON's content). If anything raises, the partial results
    are written with ``"complete": false`` and ``"error"`` before the exception propagates.
    """
    from tqdm import tqdm

    from chdlite.evaluation import evaluate, reference_returns
    from chdlite.worlds import env_id as world_env_id

    evaluate_fn = evaluate if evaluate_fn is None else evaluate_fn
    jobs = [tuple(j) for j in jobs]
    _check_run_args(jobs, episodes, seed, methods, chd_options or {}, ablations)
    chd_options = dict(chd_options or {})
    t_start = time.perf_counter()
    results = {"schema": SCHEMA, "complete": False, **(meta or {}),
               "seed": int(seed), "episodes": int(episodes), "methods": list(methods),
               "jobs": [list(j) for j in jobs], "world": world, "chd_options": jsonable(chd_options),
               "ablations": list(ABLATIONS) if ablations else [], "reference": bool(reference),
               "started": _now(), "finished": None, "wall_seconds": None, "runs": [], "paired": []}
    results.setdefault("torch_threads", torch_threads_now())
    if isolation:
        results["isolation"] = list(isolation)
    kept = set()
    if prior is not None:
        kept = {(r["maze"], r["task"]) for r in prior["runs"]} & set(jobs)
        results["resumed"] = {"commit": prior.get("commit"), "dirty": prior.get("dirty"),
                              "command": prior.get("command"), "jobs": [list(j) for j in jobs if j in kept]}
        for j in jobs:
            if j in kept:
                results["runs"] += [dict(r, commit=r.get("commit", prior.get("commit")))
                                    for r in prior["runs"] if (r["maze"], r["task"]) == j]
                results["paired"] += [p for p in prior["paired"] if (p["maze"], p["task"]) == j]

    def save():
        results["wall_seconds"] = time.perf_counter() - t_start
        if out is not None:
            write_json_atomic(out, jsonable(results))

    bar = tqdm(jobs, desc="results", disable=not progress, dynamic_ncols=True)
    try:
        for maze, task in bar:
            if (maze, task) in kept:
                continue
            env_id = world_env_id(maze, world)
            if reference:   # once per (maze, task), so no method's eval_seconds includes it
                bar.set_postfix_str(f"{maze}/{task}: reference")
                reference_returns(env_id, episodes, seed, task=task, progress=progress)
            scores, runs = {}, []
            for method in methods:
                bar.set_postfix_str(f"{maze}/{task}: load {method}")
                t0 = time.perf_counter()
                planner = load_planner(method, maze)
                variants = (_variants(planner, chd_options, ablations, progress) if method == "chd"
                            else [(method, planner, {})])
                load_seconds = time.perf_counter() - t0
                for name, p, opts in variants:
                    bar.set_postfix_str(f"{maze}/{task}: evaluate {name}")
                    t0 = time.perf_counter()
                    s = evaluate_fn(p, env_id, episodes=episodes, seed=seed, task=task,
                                    reference=reference, progress=progress)
                    eval_seconds = time.perf_counter() - t0
                    train_seconds, from_cache = stored_train_seconds(p)
                    scores[name] = s
                    runs.append({"maze": maze, "task": task, "env_id": s.env_id, "method": name,
                                 "commit": results.get("commit"),
                                 "options": opts, "config": _config_of(p), "train_seconds": train_seconds,
                                 "from_cache": from_cache, "load_seconds": load_seconds,
                                 "eval_seconds": eval_seconds, "summary": jsonable(s.summary()),
                                 "returns": jsonable(np.asarray(s.returns, dtype=np.float64)),
                                 "success": jsonable(np.asarray(s.success, dtype=bool)),
                                 "start_cells": jsonable(np.asarray(s.start_cells)),
                                 "goal_cells": jsonable(np.asarray(s.goal_cells))})
            paired = paired_entries(maze, task, scores)
            results["runs"] += runs
            results["paired"] += paired
            save()
    except BaseException as e:
        results["error"] = f"{type(e).__name__}: {e}"
        save()
        raise
    finally:
        bar.close()
    results["complete"] = True
    results["finished"] = _now()
    save()
    return results


def torch_threads_now() -> int:
    """torch's intra-op thread count now, as the results file records it."""
    import torch

    return torch.get_num_threads()


def _check_run_args(jobs, episodes, seed, methods, chd_options, ablations):
    if isinstance(episodes, (bool, np.bool_)) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    for maze, task in jobs:
        if maze not in MAZES:
            raise ValueError(f"unknown maze {maze!r}; choose from {', '.join(MAZES)}")
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; choose from {', '.join(TASKS)}")
    if not jobs:
        raise ValueError("no (maze, task) jobs to run")
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise ValueError(f"unknown method(s) {bad}; choose from {', '.join(METHODS)}" if bad
                         else "no methods to run")
    if len(set(methods)) != len(methods):
        raise ValueError(f"methods repeat: {list(methods)}")
    if (chd_options or ablations) and "chd" not in methods:
        raise ValueError("CHD options and ablations need 'chd' among the methods")
    from chdlite.hier_configs import HierConfig

    bad = sorted(set(chd_options) - set(HierConfig.SAMPLING_FIELDS))
    if bad:
        raise ValueError(f"unknown CHD option(s) {bad}; sampling fields are "
                         f"{', '.join(HierConfig.SAMPLING_FIELDS)}")


if __name__ == "__main__":
    import sys

    from chdlite.results_command import main

    sys.exit(main())
