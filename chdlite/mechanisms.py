"""Which LL lets CHD follow its subgoals: the paper's noisy-pair LL and the mechanisms tried on it.

    python -m chdlite.mechanisms --mazes umaze medium --episodes 100 --val-episodes 30

The paper's LL reads the HL's *noisy* subgoals, eps_theta_x(g_{t-1,i}, tau^x_{t,i}, t) (Eqs. 5-7,
App. D.1), and the HL ignores tau^x. A row of :data:`ROWS` is one way to train and sample that LL
(or, for reference, BHD and the book's ``"hl_x0"`` variant); *faithful* rows keep the paper's
structure. For every row and maze, each setting of its small grid (a guidance scale or a
classifier-free guidance weight) is evaluated on validation episodes, the best mean D4RL score is
chosen, and only the chosen setting is evaluated on the test episodes, which every row shares
(paired). Each test plan is also measured for coherence (:mod:`chdlite.coherence`). The command
writes ``results/mechanisms-<budget>.json``; :func:`table` prints it.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Dict, Optional, Sequence

import numpy as np
import torch

import chdlite
from chdlite import coherence
from chdlite.envs.maps import get_layout
from chdlite.evaluation import evaluate
from chdlite.records import REPO_ROOT, git_state, jsonable, machine_info, paired_difference, write_json_atomic

SCHEMA = 1
VAL_SEED = 100_000          # validation episodes are seeds VAL_SEED.. ; test episodes seed.. (default 0)


@dataclasses.dataclass(frozen=True)
class Row:
    """One way to plan: the registered config ``kind-<maze>`` with ``model`` fields replaced
    (a model of its own where they change a cache key), ``fixed`` sampling fields, and a
    ``grid`` of sampling settings chosen between on validation episodes."""

    name: str
    kind: str
    faithful: bool
    model: dict
    fixed: dict
    grid: tuple


_EVERY_LEVEL = {"classifier": "segment", "t_max": None}
_GOAL = {"segment_reward": "goal", "cls_goal_input": True}             # the earlier default: steps before the goal
# the authors' public guidance settings: HL scale 1.0, LL scale 0.1, 2 guide steps, t_stopgrad 2, no cut-off
AUTHORS = {"lambda_g": 1.0, "lambda_x": 0.1, "n_guide_steps": 2, "t_stopgrad": 2, "t_max": None}
_D4 = {"segment_reward": "subgoal", "cls_goal_input": False}          # Eq. 13's inputs, App. D.4's reward
_GRID = ({"lambda_x": 1.0, "lambda_g": 1.0}, {"lambda_x": 10.0, "lambda_g": 0.0},
         {"lambda_x": 10.0, "lambda_g": 1.0}, AUTHORS)
CFG_WEIGHTS = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)  # classifier-free guidance weights w tried on validation
ROWS = (
    Row("BHD (HL classifier)", "bhd", False, {}, {}, ({"lambda_g": 0.1}, {"lambda_g": 1.0})),
    Row("hl_x0, no classifier", "chd", False, {"ll_subgoal_input": "hl_x0"}, {"classifier": "none"}, ({},)),
    Row("hl_x0, segment classifier", "chd", False, {"ll_subgoal_input": "hl_x0", **_GOAL}, {}, ({},)),
    Row("cond, no classifier", "chd", True, {"ll_subgoal_input": "cond"}, {"classifier": "none"}, ({},)),
    Row("cond, segment classifier at every level", "chd", True, {"ll_subgoal_input": "cond", **_GOAL}, _EVERY_LEVEL,
        ({"lambda_x": 1.0, "lambda_g": 1.0}, {"lambda_x": 10.0, "lambda_g": 0.0}, {"lambda_x": 10.0, "lambda_g": 1.0})),
    Row("cond+inpaint, no classifier", "chd", True, {"ll_subgoal_input": "cond+inpaint"}, {"classifier": "none"},
        ({},)),
    Row("cond+inpaint, segment classifier at every level", "chd", True,
        {"ll_subgoal_input": "cond+inpaint", **_GOAL},
        _EVERY_LEVEL,
        ({"lambda_x": 1.0, "lambda_g": 1.0}, {"lambda_x": 10.0, "lambda_g": 0.0}, {"lambda_x": 10.0, "lambda_g": 1.0})),
    Row("cond + classifier-free guidance", "chd", True, {"ll_subgoal_input": "cond", "ll_cond_dropout": 0.2},
        {"classifier": "none"}, tuple({"ll_guidance_weight": w} for w in CFG_WEIGHTS)),
    Row("cond+inpaint + classifier-free guidance", "chd", True,
        {"ll_subgoal_input": "cond+inpaint", "ll_cond_dropout": 0.2}, {"classifier": "none"},
        tuple({"ll_guidance_weight": w} for w in CFG_WEIGHTS)),
    Row("hl_x0, segment classifier, App. D.4 reward", "chd", False, {"ll_subgoal_input": "hl_x0", **_D4}, {},
        ({}, AUTHORS)),
    Row("cond, segment classifier at every level, App. D.4 reward", "chd", True,
        {"ll_subgoal_input": "cond", **_D4}, _EVERY_LEVEL, _GRID),
    Row("cond, mismatched-pair classifier at every level", "chd", True,
        {"ll_subgoal_input": "cond", **_D4, "cls_mismatch": 0.5}, _EVERY_LEVEL, _GRID),
    Row("cond + classifier-free guidance + mismatched-pair classifier", "chd", True,
        {"ll_subgoal_input": "cond", "ll_cond_dropout": 0.2, **_D4, "cls_mismatch": 0.5}, _EVERY_LEVEL,
        tuple({"ll_guidance_weight": w, **lam} for w in (8.0, 16.0, 32.0)
              for lam in ({"lambda_x": 1.0, "lambda_g": 1.0}, AUTHORS))),
    Row("cond+inpaint + RePaint resampling", "chd", True, {"ll_subgoal_input": "cond+inpaint"},
        {"classifier": "none"}, ({"ll_resample": 2}, {"ll_resample": 4})),
)


def d4rl_scores(scores) -> np.ndarray:
    """Per-episode D4RL-normalised scores of a :class:`Scores` (its returns where no reference)."""
    d = scores.normalized("d4rl")
    return scores.returns if d is None else d


def check_seed_split(seed: int, episodes: int, val_seed: int, val_episodes: int) -> None:
    """Refuse validation seeds that overlap the test seeds (episode k uses seed + k)."""
    if val_seed < seed + episodes and seed < val_seed + val_episodes:
        raise ValueError(f"validation seeds {val_seed}..{val_seed + val_episodes - 1} overlap the test seeds "
                         f"{seed}..{seed + episodes - 1}: settings must be chosen on episodes the table never uses")


def run_row(row: Row, maze: str, *, episodes: int, val_episodes: int, seed: int = 0, val_seed: int = VAL_SEED,
            budget: str = "default", overrides: Optional[dict] = None, progress: bool = False) -> dict:
    """Train (or load) the row's models on ``maze``, choose its setting on ``val_episodes``
    validation episodes (seeds ``val_seed``..), evaluate the choice on ``episodes`` test episodes
    (seeds ``seed``..). ``overrides``: model fields for every row (tests use tiny networks)."""
    cfg = chdlite.configs.get(f"{row.kind}-{maze}", budget, **{**(overrides or {}), **row.model})
    t0 = time.perf_counter()
    base = chdlite.train(dataclasses.replace(cfg, **row.fixed), progress=progress)
    train_s = time.perf_counter() - t0
    val = []
    for setting in row.grid:
        planner = base.with_options(**setting)
        s = evaluate(planner, cfg.env_id, episodes=val_episodes, seed=val_seed, reference=False, progress=False)
        val.append({"setting": setting, "d4rl_mean": float(d4rl_scores(s).mean()), "success": float(s.success.mean())})
    best = max(range(len(val)), key=lambda k: (val[k]["d4rl_mean"], -k))    # ties: the first in grid order
    chosen = row.grid[best]
    t1 = time.perf_counter()
    test = evaluate(base.with_options(**chosen), cfg.env_id, episodes=episodes, seed=seed, reference=False,
                    progress=progress)
    layout = get_layout(maze)
    coh = coherence.scores_coherence(test, layout)
    return {"maze": maze, "name": row.name, "kind": row.kind, "faithful": row.faithful, "model": row.model,
            "fixed": row.fixed, "grid": list(row.grid), "validation": val, "chosen": chosen,
            "config": dataclasses.replace(cfg, **{**row.fixed, **chosen}),
            "train_or_load_seconds": train_s, "test_seconds": time.perf_counter() - t1,
            "d4rl": d4rl_scores(test), "success": test.success, "start_cells": test.start_cells,
            "coherence": coh, "coherence_summary": coherence.summarise(coh)}


def run(mazes: Sequence[str], *, episodes: int = 100, val_episodes: int = 30, seed: int = 0,
        val_seed: int = VAL_SEED, budget: str = "default", rows: Optional[Sequence[str]] = None,
        overrides: Optional[dict] = None, out: Optional[Path] = None, command: str = "",
        progress: bool = True) -> dict:
    """Every row (or those named in ``rows``) on every maze; written to ``out`` after each row."""
    check_seed_split(seed, episodes, val_seed, val_episodes)
    chosen_rows = [r for r in ROWS if rows is None or r.name in rows]
    unknown = set(rows or ()) - {r.name for r in ROWS}
    if unknown:
        raise ValueError(f"unknown rows {sorted(unknown)}; choose among {[r.name for r in ROWS]}")
    commit, dirty = git_state()
    res = {"schema": SCHEMA, "complete": False, "command": command, "budget": budget, "commit": commit,
           "dirty": dirty, "machine": machine_info(), "torch_threads": torch.get_num_threads(),
           "seed": seed, "episodes": episodes, "val_seed": val_seed, "val_episodes": val_episodes,
           "selection": "the grid setting with the best mean D4RL score on the validation episodes",
           "rows": [], "paired": []}
    t0 = time.perf_counter()
    for maze in mazes:
        done: Dict[str, dict] = {}
        for row in chosen_rows:
            r = run_row(row, maze, episodes=episodes, val_episodes=val_episodes, seed=seed, val_seed=val_seed,
                        budget=budget, overrides=overrides, progress=progress)
            done[row.name] = r
            res["rows"].append(r)
            ref = done.get(ROWS[0].name)
            if ref is not None and row is not ROWS[0]:
                assert np.array_equal(ref["start_cells"], r["start_cells"])     # the same test episodes
                res["paired"].append({"maze": maze, "a": row.name, "b": ref["name"], "metric": "d4rl",
                                      **paired_difference(r["d4rl"], ref["d4rl"])})
            res["wall_seconds"] = time.perf_counter() - t0
            if out is not None:
                write_json_atomic(out, jsonable(res))
    res["complete"] = True
    if out is not None:
        write_json_atomic(out, jsonable(res))
    return res


def mean_se(x) -> str:
    """"mean ± s.e." of a sample (the mean alone for one value)."""
    x = np.asarray(x, dtype=np.float64)
    return f"{x.mean():6.1f} ± {x.std(ddof=1) / np.sqrt(x.size):4.1f}" if x.size > 1 else f"{x.mean():6.1f}"


def table(results) -> str:
    """The mechanism table: per maze and row, success, D4RL (mean ± s.e.), median junction gap,
    median largest jump, share of plans that cross a wall, the chosen setting, and the paired
    D4RL difference to BHD."""
    if isinstance(results, (str, Path)):
        results = json.loads(Path(results).read_text(encoding="utf-8"))
    paired = {(p["maze"], p["a"]): p for p in results["paired"]}
    head = (f"{'row':48s} {'faithful':>8s} {'success':>8s} {'D4RL':>14s} {'junction':>9s} {'jump':>6s} "
            f"{'crosses':>8s} {'- BHD (paired)':>16s}  chosen")
    lines = [f"{results['episodes']} test episodes (seeds {results['seed']}..), settings chosen on "
             f"{results['val_episodes']} validation episodes (seeds {results['val_seed']}..); "
             f"commit {str(results.get('commit'))[:10]}{' (dirty)' if results.get('dirty') else ''}"
             f"{'' if results.get('complete') else '  [PARTIAL]'}"]
    for maze in dict.fromkeys(r["maze"] for r in results["rows"]):
        lines += ["", f"## {maze}", head]
        for r in (r for r in results["rows"] if r["maze"] == maze):
            c = r["coherence_summary"]
            med = lambda k: c[k]["median"] if c.get(k) and c[k]["median"] is not None else float("nan")
            p = paired.get((maze, r["name"]))
            diff = f"{p['mean']:+6.1f} ± {p['se']:4.1f}" if p and p["se"] is not None else ""
            lines.append(f"{r['name']:48s} {'yes' if r['faithful'] else 'no':>8s} "
                         f"{100 * np.mean(r['success']):7.0f}% {mean_se(r['d4rl']):>14s} {med('junction_gap'):9.2f} "
                         f"{med('largest_jump'):6.2f} {100 * c['crosses_wall']['rate']:7.0f}% {diff:>16s}  "
                         f"{r['chosen']}")
    return "\n".join(lines)


def add_split_arguments(ap: argparse.ArgumentParser, episodes: int) -> None:
    """The options every validation/test comparison takes: mazes, test and validation episodes
    and their first seeds, budget, planning threads."""
    ap.add_argument("--mazes", nargs="+", default=["umaze", "medium"], choices=["umaze", "medium", "large"])
    ap.add_argument("--episodes", type=int, default=episodes, help="paired test episodes per row")
    ap.add_argument("--val-episodes", type=int, default=30, help="validation episodes per grid setting")
    ap.add_argument("--seed", type=int, default=0, help="test episode k uses seed + k")
    ap.add_argument("--val-seed", type=int, default=VAL_SEED, help="validation episode k uses val_seed + k")
    ap.add_argument("--budget", default="default", choices=["default", "full"])
    ap.add_argument("--threads", type=int, default=1, help="torch threads for planning")


def main(argv: Optional[Sequence[str]] = None) -> int:
    import sys

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_split_arguments(ap, episodes=100)
    ap.add_argument("--rows", nargs="+", default=None, help="row names (default: all)")
    ap.add_argument("--out", default=None, help="default: results/mechanisms-<budget>[-<mazes>].json")
    a = ap.parse_args(argv)
    if a.episodes < 2 or a.val_episodes < 1:
        ap.error("--episodes must be >= 2 and --val-episodes >= 1")
    torch.set_num_threads(a.threads)
    suffix = "" if a.mazes == ["umaze", "medium"] else "-" + "-".join(a.mazes)
    out = Path(a.out) if a.out else REPO_ROOT / "results" / f"mechanisms-{a.budget}{suffix}.json"
    res = run(a.mazes, episodes=a.episodes, val_episodes=a.val_episodes, seed=a.seed, val_seed=a.val_seed,
              budget=a.budget, rows=a.rows, out=out, command="python -m chdlite.mechanisms " + " ".join(sys.argv[1:]))
    print(table(res))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
