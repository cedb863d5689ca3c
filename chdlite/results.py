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

Options:
    --budget default|full       (default: $CHDLITE_BUDGET, else "default")
    --mazes umaze medium large  --tasks maze2d multi2d  --methods diffuser bhd chd
    --episodes N (>= 1, default 100)  --seed S (default 0)  --out PATH (default results/<budget>.json)
    --chd-options key=value ... sampling fields for CHD (``HierConfig.SAMPLING_FIELDS``, applied
                                with ``with_options``; ``none`` means None for t_max / intra_op_threads)
    --ablations                 also CHD with classifier none / hl / trajectory, lambda_g=0 and
                                schedule_mode=sync (each ``with_options`` on top of --chd-options;
                                the ablation classifiers are trained once if not cached)
    --no-reference              skip the self-measured normalisation (random / expert rollouts)
    --threads N                 torch.set_num_threads(N) before anything runs (planning; models not
                                cached yet train with ``$CHDLITE_TRAIN_THREADS``, see
                                ``chdlite.training.train_threads``)
    --no-progress               no progress bars
    --resume                    keep the (maze, task) jobs that --out already holds from the same
                                command, if no registered config changed since (``resumable``)
    --isolation JSON ...        summarise finished isolation runs (``chdlite.isolation.summary``:
                                rows, coherence, chosen settings, validation and test seeds) into
                                the file's ``isolation``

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

import argparse
import dataclasses
import datetime as _dt
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from chdlite.records import git_state, jsonable, machine_info, paired_difference, write_json_atomic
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
    results.setdefault("torch_threads", _torch_threads())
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


def _torch_threads() -> int:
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




# ----------------------------------------------------------------------------- the command
def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {v}")
    return v


def _parse_value(field, text: str):
    """A --chd-options value, typed after the HierConfig field's annotation."""
    ann = str(field.type)
    low = text.strip().lower()
    if "Optional" in ann and low in ("none", "null"):
        return None
    if "bool" in ann:
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expects true/false, got {text!r}")
    if "int" in ann:
        return int(text)
    if "float" in ann:
        return float(text)
    return text


def parse_chd_options(items: Sequence[str], budget: str = "default") -> dict:
    """``["key=value", ...]`` -> typed CHD sampling fields, validated by building the config."""
    from chdlite import configs
    from chdlite.hier_configs import HierConfig

    fields = {f.name: f for f in dataclasses.fields(HierConfig)}
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--chd-options takes key=value, got {item!r}")
        if key not in HierConfig.SAMPLING_FIELDS:
            raise ValueError(f"--chd-options: {key!r} is not a CHD sampling field; choose from "
                             f"{', '.join(HierConfig.SAMPLING_FIELDS)}")
        try:
            out[key] = _parse_value(fields[key], value)
        except ValueError as e:
            raise ValueError(f"--chd-options {key}: {e}") from None
    try:
        configs.get("chd-umaze", budget=budget, **out)     # HierConfig.__post_init__ checks the values
    except (ValueError, TypeError) as e:
        raise ValueError(f"--chd-options: {e}") from None
    return out


def build_parser() -> argparse.ArgumentParser:
    from chdlite.configs import BUDGETS

    p = argparse.ArgumentParser(prog="python -m chdlite.results",
                                description="Diffuser vs BHD vs CHD on the same seeded episodes, "
                                            "with per-episode paired differences, as a JSON file.")
    p.add_argument("--budget", choices=BUDGETS, default=None,
                   help="config budget (default: $CHDLITE_BUDGET, else 'default')")
    p.add_argument("--mazes", nargs="+", choices=MAZES, default=list(MAZES), metavar="MAZE",
                   help=f"mazes to run, from {', '.join(MAZES)} (default: all)")
    p.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS), metavar="TASK",
                   help="maze2d (fixed goal) and/or multi2d (random goals) (default: both)")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS), metavar="METHOD",
                   help=f"methods, from {', '.join(METHODS)} (default: all)")
    p.add_argument("--world", choices=("pymunk", "pointmaze"), default="pymunk",
                   help="score in the pymunk twin (default) or in gymnasium-robotics' MuJoCo PointMaze")
    p.add_argument("--episodes", type=_positive_int, default=100, help="episodes per (maze, task), >= 1")
    p.add_argument("--seed", type=int, default=0, help="episode k uses seed + k (default 0)")
    p.add_argument("--out", default=None, help="JSON path (default results/<budget>.json)")
    p.add_argument("--chd-options", nargs="+", default=[], metavar="KEY=VALUE",
                   help="CHD sampling fields via with_options, e.g. lambda_g=0.5 t_max=none")
    p.add_argument("--ablations", action="store_true",
                   help="also evaluate CHD with classifier none/hl/trajectory, lambda_g=0, schedule_mode=sync")
    p.add_argument("--no-reference", action="store_true",
                   help="skip the self-measured normalisation (random and expert rollouts)")
    p.add_argument("--threads", type=_positive_int, default=None, help="torch.set_num_threads(N)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--resume", action="store_true",
                   help="keep the (maze, task) jobs --out already holds from the same command (configs unchanged)")
    p.add_argument("--join", nargs="+", default=None, metavar="JSON",
                   help="join results files of one experiment over disjoint jobs into --out, and stop")
    p.add_argument("--isolation", nargs="+", default=[], metavar="JSON",
                   help="isolation results (python -m chdlite.isolation) to summarise into the file")
    return p


def _unique(xs):
    return list(dict.fromkeys(xs))


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    """Parse and validate the command line (errors exit through ``argparse`` with a message)."""
    from chdlite.configs import resolve_budget

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.budget = resolve_budget(args.budget)
    except ValueError as e:
        parser.error(str(e))
    args.mazes, args.tasks, args.methods = _unique(args.mazes), _unique(args.tasks), _unique(args.methods)
    if (args.chd_options or args.ablations) and "chd" not in args.methods:
        parser.error("--chd-options and --ablations need chd among --methods")
    try:
        args.chd_options = parse_chd_options(args.chd_options, args.budget)
    except ValueError as e:
        parser.error(str(e))
    args.out = Path(args.out if args.out is not None else f"results/{args.budget}.json")
    if args.out.is_dir():
        parser.error(f"--out {args.out} is a directory; give a file path such as {args.out / 'results.json'}")
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=args.out.parent, prefix=args.out.name + ".", suffix=".tmp")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        parser.error(f"--out {args.out}: cannot create or write its folder {args.out.parent} ({e.strerror or e})")
    return args


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    if args.join:
        write_json_atomic(args.out, jsonable(join(args.join)))
        print(table(load(args.out)))
        print(f"\nwrote {args.out}")
        return 0
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    from chdlite.training import train_threads

    commit, dirty = git_state()
    meta = {"command": ["python", "-m", "chdlite.results", *argv], "budget": args.budget,
            "commit": commit, "dirty": dirty, "torch_threads": _torch_threads(),
            "train_threads": train_threads(), "machine": machine_info()}
    jobs = [(m, t) for m in args.mazes for t in args.tasks]
    progress = not args.no_progress
    from chdlite import isolation as isolation_lib

    summaries = [isolation_lib.summary(Path(f)) for f in args.isolation]
    check_isolation(summaries, args.budget, args.seed, args.episodes)
    want = {"budget": args.budget, "seed": args.seed, "episodes": args.episodes, "methods": args.methods,
            "world": args.world,
            "ablations": list(ABLATIONS) if args.ablations else [], "chd_options": args.chd_options,
            "reference": not args.no_reference}
    prior = resumable(args.out, want) if args.resume else None
    results = run(jobs, trained_planners(args.budget, progress=progress), episodes=args.episodes,
                  seed=args.seed, methods=args.methods, chd_options=args.chd_options,
                  ablations=args.ablations, reference=not args.no_reference, out=args.out, meta=meta,
                  progress=progress, prior=prior, isolation=summaries, world=args.world)
    print(table(results))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
