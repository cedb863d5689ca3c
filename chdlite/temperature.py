"""BHD or CHD with a colder HL: the subgoal chain's noise scaled by alpha (Appendices A2.15, A2.16).

Decision Diffuser's public code (Ajay et al., 2023) draws every Gaussian of its reverse process,
the first x_T included, at half the standard deviation: alpha = 0.5, "low-temperature sampling",
which gives up some of the samples' diversity for samples nearer the modes. The Large BHD's
failures are mostly unlucky draws (A2.13: one of eight plans from the same HL works in 98 % of
the test episodes, a single plan in 87 %), so the question here is whether a colder HL makes
the one plan BHD tracks a typical one. ``HierConfig.hl_noise_scale`` is alpha: it scales
tau^g_T and the z of every HL step (``HierPlanner.noise``); alpha = 1 is the paper's DDPM
reverse process, alpha = 0 the chain of posterior means. The LL's noise is never scaled, and
nothing is retrained: alpha is a sampling field.

The procedure is the one A2.4 uses for BHD's classifier scale, with alpha as a second axis:

1. validation episodes (seeds ``VAL_SEED``..): every setting of :func:`grid`, alpha in
   ``alphas`` times the isolation table's own grid of the planner (BHD: lambda_g in
   ``isolation.BHD_GRID``; CHD: ``isolation.chd_grid(ll)``);
2. *chosen*: the setting with the best mean validation D4RL score (``isolation.choose``);
   *baseline*: the same rule over the alpha = 1 settings only (the isolation table's choice);
3. test episodes (seeds ``test_seed``.., the isolation table's, which no choice sees): both,
   paired on the same episodes.

    python -m chdlite.temperature --maze large --val-episodes 100 --test-episodes 200
    python -m chdlite.temperature --maze medium --kind chd --ll hl_x0
    python -m chdlite.temperature --maze large --recipe NAME --out FILE   # a chdlite.recipe candidate's BHD

writes ``results/temperature-<budget>-<maze>.json`` (CHD: ``temperature-chd-<ll>-<budget>-<maze>.json``);
:func:`load` reads it, :func:`table` prints it, :func:`versus` pairs two planners' records (CHD's
against BHD's, Appendix A2.16) on their common test episodes.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

import chdlite
from chdlite import coherence
from chdlite.envs.maps import get_layout
from chdlite.evaluation import evaluate
from chdlite.isolation import BHD_GRID, LLS, chd_grid, choose
from chdlite.mechanisms import VAL_SEED, check_seed_split, d4rl_scores
from chdlite import recipe as recipe_lib
from chdlite.recipe import plans_with_subgoal_in_wall
from chdlite.records import REPO_ROOT, git_state, jsonable, machine_info, paired_difference, write_json_atomic
from chdlite.workers import eval_processes

ALPHAS = (1.0, 0.75, 0.5, 0.25, 0.0)     # 1: the paper's DDPM; 0.5: Decision Diffuser's


def grid(alphas: Sequence[float] = ALPHAS, base_grid=BHD_GRID) -> tuple:
    """Every (alpha, setting of the planner's own grid) as one sampling override: ``{"hl_noise_scale": a, **s}``,
    alpha-major, so a tie in :func:`~chdlite.isolation.choose` goes to the warmer (earlier) alpha."""
    alphas = [float(a) for a in alphas]
    if not alphas or 1.0 not in alphas:
        raise ValueError(f"alphas must include 1.0 (the baseline's setting), got {alphas}")
    if len(set(alphas)) != len(alphas):
        raise ValueError(f"alphas must be distinct, got {alphas}")
    return tuple({"hl_noise_scale": a, **s} for a in alphas for s in base_grid)


KINDS = ("bhd", "chd")


def bhd_config(maze: str, budget: str = "default", recipe: Optional[str] = None):
    """The registered ``bhd-<maze>`` config, or with ``recipe`` the BHD of that row of
    ``recipe.CANDIDATES`` (``recipe.named_config``, which refuses an unknown name)."""
    if recipe is None:
        return chdlite.configs.get(f"bhd-{maze}", budget)
    return recipe_lib.named_config(maze, recipe, budget)


def planner_and_grid(maze: str, kind: str = "bhd", ll: str = "hl_x0", budget: str = "default", progress: bool = False,
                     recipe: Optional[str] = None):
    """(the planner the isolation table scores for ``kind`` on ``maze``, trained if not cached;
    its own validation grid). BHD: ``bhd-<maze>`` and ``BHD_GRID``; CHD: ``chd-<maze>`` with the
    LL ``ll`` of ``isolation.LLS`` and the segment classifier, and ``chd_grid(ll)``. ``recipe``
    (BHD only): the name of a row of ``recipe.CANDIDATES``, whose BHD replaces the registered one
    (``recipe.candidate_config``)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if recipe is not None and kind != "bhd":
        raise ValueError(f"recipe names a BHD candidate of chdlite.recipe; kind {kind!r} has none")
    if kind == "bhd":
        return chdlite.train(bhd_config(maze, budget, recipe), progress=progress), BHD_GRID
    grid_ = chd_grid(ll)                                  # refuses an unknown LL by name
    cfg = chdlite.configs.get(f"chd-{maze}", budget, **LLS[ll]["model"])
    return chdlite.train(dataclasses.replace(cfg, classifier="segment"), progress=progress), grid_


def _summary(scores, layout) -> dict:
    """Per-episode success and D4RL of one evaluation, its start cells, and the share of its
    plans with an inner subgoal inside a wall (``recipe.plans_with_subgoal_in_wall``)."""
    return {"success": scores.success, "d4rl": d4rl_scores(scores), "start_cells": scores.start_cells,
            "subgoal_in_wall_rate": plans_with_subgoal_in_wall(coherence.scores_coherence(scores, layout))}


def run(maze: str, *, val_episodes: int, test_episodes: int, val_seed: int = VAL_SEED, test_seed: int = 0,
        alphas: Sequence[float] = ALPHAS, kind: str = "bhd", ll: str = "hl_x0", budget: str = "default",
        fixed: Optional[dict] = None, out: Optional[Path] = None, command: str = "",
        progress: bool = False, recipe: Optional[str] = None) -> dict:
    """Steps 1-3 of the module docstring for the isolation table's ``kind`` planner on ``maze``
    (:func:`planner_and_grid`). ``fixed``: sampling fields set for every setting, recorded (e.g.
    ``{"parallel": "serial"}`` keeps CHD's rounds on one core: the same plans up to float
    rounding). The record keeps every validation setting's per-episode scores and both test
    evaluations, with the paired differences chosen - baseline. ``recipe``: a BHD candidate of
    ``chdlite.recipe`` in place of the registered BHD (:func:`planner_and_grid`), recorded."""
    check_seed_split(test_seed, test_episodes, val_seed, val_episodes)
    fixed = dict(fixed or {})
    if "hl_noise_scale" in fixed:
        raise ValueError("hl_noise_scale is the grid's axis; give it in alphas, not in fixed")
    planner, base_grid = planner_and_grid(maze, kind, ll, budget, progress, recipe)
    planner = planner.with_options(**fixed)            # refuses a field that is not a sampling field
    settings = grid(alphas, base_grid)
    cfg = planner.cfg
    layout = get_layout(maze)
    t0 = time.perf_counter()
    commit, dirty = git_state()
    res = {"maze": maze, "budget": budget, "kind": kind, "ll": ll if kind == "chd" else None,
           "config": cfg.name, "recipe": recipe, "fixed": fixed, "commit": commit, "dirty": dirty, "eval_processes": eval_processes(),
           "machine": machine_info(), "command": command, "alphas": [float(a) for a in alphas],
           "grid": list(settings), "val_seed": val_seed, "val_episodes": val_episodes,
           "test_seed": test_seed, "test_episodes": test_episodes, "validation": [], "test": {}}
    memo = {}

    def val(setting):
        key = json.dumps(setting, sort_keys=True)
        if key not in memo:
            memo[key] = evaluate(planner.with_options(**setting), cfg.env_id, episodes=val_episodes,
                                 seed=val_seed, reference=False, progress=progress)
            res["validation"].append({"setting": setting, **_summary(memo[key], layout)})
            if out is not None:
                write_json_atomic(out, jsonable(res))
        return memo[key]

    chosen, _ = choose(planner, settings, cfg.env_id, val_episodes, val_seed, scores=val)
    warm = tuple(s for s in settings if s["hl_noise_scale"] == 1.0)
    baseline, _ = choose(planner, warm, cfg.env_id, val_episodes, val_seed, scores=val)
    tested = {}
    for role, setting in (("baseline", baseline), ("chosen", chosen)):
        key = json.dumps(setting, sort_keys=True)
        if key not in tested:
            tested[key] = _summary(evaluate(planner.with_options(**setting), cfg.env_id, episodes=test_episodes,
                                            seed=test_seed, reference=False, progress=progress), layout)
        res["test"][role] = {"setting": setting, **tested[key]}
    b, c = res["test"]["baseline"], res["test"]["chosen"]
    res["test"]["chosen_minus_baseline"] = {k: paired_difference(c[k], b[k]) for k in ("success", "d4rl")}
    res["seconds"] = time.perf_counter() - t0
    res["complete"] = True
    if out is not None:
        write_json_atomic(out, jsonable(res))
    return res


def repaired_broken(after, before) -> tuple:
    """(episodes ``before`` failed and ``after`` reached the goal, the other way round): the two
    per-episode success lists of one set of episodes."""
    after, before = np.asarray(after, bool), np.asarray(before, bool)
    if after.shape != before.shape:
        raise ValueError(f"paired successes need equal lengths, got {after.shape} and {before.shape}")
    return int(np.sum(after & ~before)), int(np.sum(~after & before))


def versus(a: dict, b: dict) -> dict:
    """Paired differences a - b between two records' test evaluations on the same episodes
    (e.g. CHD's record against BHD's): ``{"chosen": {...}, "baseline": {...}}``, each with the
    success and D4RL differences (``records.paired_difference``), the repaired and broken
    episode counts (b failed and a reached the goal, and the other way round) and both settings.
    Records that did not score the same start cells are refused."""
    if (a["maze"], a["test_seed"], a["test_episodes"]) != (b["maze"], b["test_seed"], b["test_episodes"]):
        raise ValueError(f"the two records scored different test episodes: {a['maze']} seeds {a['test_seed']}.. "
                         f"x{a['test_episodes']} against {b['maze']} seeds {b['test_seed']}.. x{b['test_episodes']}")
    out = {}
    for role in ("chosen", "baseline"):
        ta, tb = a["test"][role], b["test"][role]
        if ta["start_cells"] != tb["start_cells"]:
            raise ValueError(f"the {role} evaluations started from different cells: not the same episodes")
        repaired, broken = repaired_broken(ta["success"], tb["success"])
        out[role] = {"settings": (ta["setting"], tb["setting"]),
                     **{k: paired_difference(ta[k], tb[k]) for k in ("success", "d4rl")},
                     "repaired": repaired, "broken": broken}
    return out


def record_name(maze: str, budget: str = "default", kind: str = "bhd", ll: str = "hl_x0") -> str:
    """``temperature-<budget>-<maze>.json`` for BHD, ``temperature-chd-<ll>-<budget>-<maze>.json`` for CHD."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    return f"temperature-{budget}-{maze}.json" if kind == "bhd" else f"temperature-chd-{ll}-{budget}-{maze}.json"


def load(maze: str, budget: str = "default", folder: Optional[Path] = None, kind: str = "bhd",
         ll: str = "hl_x0") -> Optional[dict]:
    """The committed record of a maze, or None. A record the command did not finish is refused."""
    return load_file((Path(folder) if folder is not None else REPO_ROOT / "results") / record_name(maze, budget, kind, ll))


def load_file(path) -> Optional[dict]:
    """The record at ``path`` (e.g. a ``--recipe`` run's ``--out``), or None where there is none;
    a record the command did not finish is refused."""
    path = Path(path)
    if not path.exists():
        return None
    res = json.loads(path.read_text())
    if not res.get("complete"):
        raise ValueError(f"{path} is a partial run (the command stopped before the test episodes); run it again")
    return res


def validation_table(res) -> dict:
    """{(alpha, the rest of the setting as sorted (field, value) pairs): (success %, mean D4RL,
    subgoal-in-wall %)} of the validation settings; BHD's rest is ``(("lambda_g", x),)``."""
    return {(v["setting"]["hl_noise_scale"],
             tuple(sorted((k, x) for k, x in v["setting"].items() if k != "hl_noise_scale"))):
            (100 * float(np.mean(v["success"])), float(np.mean(v["d4rl"])), 100 * v["subgoal_in_wall_rate"])
            for v in res["validation"]}


def table(res) -> str:
    """The validation grid, the two choices and their test scores with the paired difference."""
    lines = [f"{res['config']} on {res['maze']}: {res['val_episodes']} validation episodes (seeds "
             f"{res['val_seed']}..), {res['test_episodes']} test episodes (seeds {res['test_seed']}..)",
             f"{'alpha':>6} {'success %':>10} {'D4RL':>7} {'subgoal in wall %':>18}  setting"]
    for (a, rest), (s, d, w) in validation_table(res).items():
        lines.append(f"{a:6.2f} {s:10.1f} {d:7.1f} {w:18.1f}  {dict(rest) or 'the config defaults'}")
    for role in ("baseline", "chosen"):
        t = res["test"][role]
        lines.append(f"test {role:8s} {t['setting']}: success {100 * np.mean(t['success']):.1f} %, "
                     f"D4RL {np.mean(t['d4rl']):.1f}, plans with a subgoal in a wall {100 * t['subgoal_in_wall_rate']:.1f} %")
    diff = res["test"]["chosen_minus_baseline"]
    lines.append(f"chosen - baseline (paired): success {100 * diff['success']['mean']:+.1f} ± "
                 f"{100 * diff['success']['se']:.1f} points, D4RL {diff['d4rl']['mean']:+.1f} ± {diff['d4rl']['se']:.1f}")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m chdlite.temperature", description=__doc__.split("\n\n")[0])
    ap.add_argument("--maze", default="large", choices=["umaze", "medium", "large"])
    ap.add_argument("--budget", default="default", choices=["default", "full"])
    ap.add_argument("--val-episodes", type=int, default=100)
    ap.add_argument("--test-episodes", type=int, default=200)
    ap.add_argument("--alphas", type=float, nargs="+", default=list(ALPHAS))
    ap.add_argument("--kind", default="bhd", choices=KINDS)
    ap.add_argument("--ll", default="hl_x0", choices=sorted(LLS), help="CHD's LL (isolation.LLS)")
    ap.add_argument("--serial", action="store_true", help="CHD's rounds on one core (parallel='serial')")
    ap.add_argument("--recipe", default=None, metavar="NAME",
                    help="BHD only: a candidate of chdlite.recipe.CANDIDATES in place of the registered BHD (needs --out)")
    ap.add_argument("--out", default=None, help="default: results/" + record_name("<maze>", "<budget>"))
    ap.add_argument("--progress", action="store_true")
    args = ap.parse_args(argv)
    if args.recipe is not None and args.out is None:
        ap.error("--recipe needs --out: the default file name holds the registered BHD's record")
    out = Path(args.out) if args.out else REPO_ROOT / "results" / record_name(args.maze, args.budget,
                                                                                 args.kind, args.ll)
    res = run(args.maze, val_episodes=args.val_episodes, test_episodes=args.test_episodes, alphas=args.alphas,
              kind=args.kind, ll=args.ll, budget=args.budget, fixed={"parallel": "serial"} if args.serial else None, out=out, command="python -m chdlite.temperature " + shlex.join(sys.argv[1:] if argv is None else argv),
              progress=args.progress, recipe=args.recipe)
    print(table(res))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
