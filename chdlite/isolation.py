"""What each part of CHD's coupling buys, measured in isolation, with both LLs.

    python -m chdlite.isolation --mazes umaze medium --episodes 200 --val-episodes 30
    python -m chdlite.isolation --mazes large --lls hl_x0 --out a.json    # the LLs side by side,
    python -m chdlite.isolation --mazes large --lls faithful --out b.json # one thread each, then
    python -m chdlite.isolation --merge a.json b.json --out results/isolation-default-large.json
    python -m chdlite.isolation --mazes umaze medium --lls hl_x0 --model-seed 1   # another training run:
                                                  # results/isolation-seed1-default-umaze-medium.json

CHD differs from BHD in three places at once: the sampler (both levels denoised together,
the LL reading the HL's current subgoals), the classifier (Eq. 13's coupled segment classifier
instead of BHD's HL classifier) and the LL -> HL feedback (its gradient moving the subgoals,
Eq. 11). For each maze and each LL, the paper's noisy-pair LL (``"faithful"``: ``cond`` with
classifier-free guidance and the mismatched-pair segment classifier, the faithful mechanisms of
``chdlite.mechanisms`` that came closest to BHD) and the book's ``"hl_x0"`` (with the default
segment classifier), the rows are

================================  =============================================================
row                               what it is
================================  =============================================================
``diffuser``                      the flat planner (unguided, the registered config)
``bhd``                           BHD, HL classifier scale lambda_g chosen on validation
``chd[none]``                     CHD's sampler, no classifier
``chd[hl]``                       CHD's sampler with BHD's HL classifier at BHD's chosen scale
``chd[lambda_g=0]``               CHD with the coupled classifier guiding the LL only
``chd``                           CHD, guidance settings chosen on validation
================================  =============================================================

and the effects are paired D4RL differences on the same test episodes:

* schedule: chd[hl] - bhd (same classifier, only the sampler differs);
* LL -> HL feedback: chd - chd[hl] and chd - chd[lambda_g=0];
* LL guidance: chd[lambda_g=0] - chd[none];
* total: chd - bhd and chd - diffuser.

Selection: BHD's lambda_g and CHD's settings (:data:`CHD_GRID`, which holds the authors' public
settings; for the faithful LL crossed with the classifier-free guidance weights) are chosen on
validation episodes (seeds from ``val_seed``) by mean D4RL score; the ablations inherit the
chosen settings and only switch their part off; the test episodes (seeds from ``seed``) never
enter a choice. ``model_seed`` retrains every planner of the table (the flat one included) with
another training seed on the same demonstrations and repeats the whole procedure, selection
included, so that the effects can be read against the spread between training runs
(:func:`across_training_runs`). Every test plan is measured for coherence
(:mod:`chdlite.coherence`) and the BHD plans that cross a wall or put a subgoal in one are
paired with CHD's plan of the same episode (:func:`chdlite.coherence.repair_cases`).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Dict, Optional, Sequence

import numpy as np
import torch

import chdlite
from chdlite import coherence
from chdlite.envs.maps import get_layout
from chdlite.evaluation import evaluate
from chdlite.mechanisms import AUTHORS, VAL_SEED, add_split_arguments, check_seed_split, d4rl_scores, mean_se
from chdlite.records import REPO_ROOT, git_state, jsonable, machine_info, paired_difference, write_json_atomic

SCHEMA = 1
BHD_GRID = ({"lambda_g": 0.1}, {"lambda_g": 1.0})
CHD_GRID = ({}, AUTHORS, {"lambda_x": 10.0, "t_max": None})    # {} = the config's defaults
LLS: Dict[str, dict] = {
    # the paper's noisy-pair LL with classifier-free guidance, and a segment classifier that has also
    # seen mismatched pairs, scored with App. D.4's reward (chdlite.mechanisms: the faithful rows that
    # came closest to BHD)
    "faithful": {"model": {"ll_subgoal_input": "cond", "ll_cond_dropout": 0.2, "segment_reward": "subgoal",
                           "cls_goal_input": False, "cls_mismatch": 0.5},
                 "weights": (8.0, 16.0, 32.0)},
    "hl_x0": {"model": {"ll_subgoal_input": "hl_x0"}, "weights": (1.0,)},
}
EFFECTS = (("schedule", "chd[hl]", "bhd"), ("feedback", "chd", "chd[hl]"), ("feedback (lambda_g)", "chd", "chd[lambda_g=0]"),
           ("LL guidance", "chd[lambda_g=0]", "chd[none]"), ("total", "chd", "bhd"), ("total vs flat", "chd", "diffuser"))


def chd_grid(ll: str) -> tuple:
    """CHD's validation grid for the LL ``ll`` of :data:`LLS`: its classifier-free guidance weights
    times :data:`CHD_GRID` (a weight of 1, no guidance, is left out of the setting)."""
    if ll not in LLS:
        raise ValueError(f"unknown LL {ll!r}; choose among {list(LLS)}")
    weights = [{"ll_guidance_weight": w} if w != 1.0 else {} for w in LLS[ll]["weights"]]
    return tuple({**w, **g} for w in weights for g in CHD_GRID)


def _evaluate(planner, env_id, episodes, seed, progress=False):
    return evaluate(planner, env_id, episodes=episodes, seed=seed, reference=False, progress=progress)


def choose(planner, grid, env_id, val_episodes: int, val_seed: int, scores=None) -> tuple:
    """(the grid setting with the best mean validation D4RL score, ties to the first; the
    validation record [{setting, d4rl_mean, success}]). ``scores(setting)``, if given, returns the
    validation scores of a setting instead of evaluating it here (a caller that has already
    evaluated some settings on the same episodes passes its memo)."""
    val = []
    for setting in grid:
        s = scores(setting) if scores is not None else \
            _evaluate(planner.with_options(**setting), env_id, val_episodes, val_seed)
        val.append({"setting": setting, "d4rl_mean": float(d4rl_scores(s).mean()), "success": float(s.success.mean())})
    best = max(range(len(val)), key=lambda k: (val[k]["d4rl_mean"], -k))
    return grid[best], val


def _row(name, scores, layout, setting, extra=None):
    coh = coherence.scores_coherence(scores, layout)
    return {"name": name, "setting": setting, "d4rl": d4rl_scores(scores), "success": scores.success,
            "start_cells": scores.start_cells, "coherence": coh, "coherence_summary": coherence.summarise(coh),
            **(extra or {})}


def run_maze(maze: str, *, episodes: int, val_episodes: int, seed: int = 0, val_seed: int = VAL_SEED,
             budget: str = "default", lls: Sequence[str] = tuple(LLS), overrides: Optional[dict] = None,
             model_seed: Optional[int] = None, progress: bool = False) -> dict:
    """Every row of the module docstring on ``maze``; ``overrides``: model fields for every
    hierarchical config (tests use tiny networks); ``model_seed``: the training seed of every
    planner (None: the registered one)."""
    layout = get_layout(maze)
    over = dict(overrides or {})
    if model_seed is not None:
        if "seed" in over:
            raise ValueError("give the training seed once: as model_seed or in overrides, not both")
        over["seed"] = int(model_seed)
    env_id = chdlite.configs.get(f"bhd-{maze}", budget, **over).env_id
    out = {"maze": maze, "rows": {}, "selection": {}, "effects": {}, "repair": {}}

    flat_over = {k: v for k, v in over.items() if k in ("train_steps", "seed")}
    flat = chdlite.train(chdlite.configs.get(f"diffuser-{maze}", budget, **flat_over), progress=progress)
    common = {"diffuser": _row("diffuser", _evaluate(flat, env_id, episodes, seed, progress), layout, {})}

    bhd = chdlite.train(chdlite.configs.get(f"bhd-{maze}", budget, **over), progress=progress)
    bhd_setting, bhd_val = choose(bhd, BHD_GRID, env_id, val_episodes, val_seed)
    out["selection"]["bhd"] = {"grid": list(BHD_GRID), "validation": bhd_val, "chosen": bhd_setting}
    common["bhd"] = _row("bhd", _evaluate(bhd.with_options(**bhd_setting), env_id, episodes, seed, progress),
                         layout, bhd_setting)
    for ll in lls:
        spec = LLS[ll]
        cfg = chdlite.configs.get(f"chd-{maze}", budget, **{**over, **spec["model"]})
        t0 = time.perf_counter()
        base = chdlite.train(dataclasses.replace(cfg, classifier="segment"), progress=progress)
        train_s = time.perf_counter() - t0
        grid = chd_grid(ll)
        chosen, val = choose(base, grid, env_id, val_episodes, val_seed)
        cfg_w = {"ll_guidance_weight": chosen["ll_guidance_weight"]} if "ll_guidance_weight" in chosen else {}
        out["selection"][f"chd/{ll}"] = {"grid": list(grid), "validation": val, "chosen": chosen,
                                         "train_or_load_seconds": train_s}
        rows = dict(common)
        variants = {"chd": chosen, "chd[none]": {**cfg_w, "classifier": "none"},
                    "chd[hl]": {**cfg_w, "classifier": "hl", **bhd_setting},
                    "chd[lambda_g=0]": {**chosen, "lambda_g": 0.0}}
        for name, setting in variants.items():
            s = _evaluate(base.with_options(**setting), env_id, episodes, seed, progress)
            rows[name] = _row(name, s, layout, setting)
        for name, r in rows.items():
            assert np.array_equal(r["start_cells"], rows["bhd"]["start_cells"])     # the same test episodes
        out["rows"][ll] = rows
        out["effects"][ll] = [{"effect": e, "a": a, "b": b, "metric": "d4rl",
                               **paired_difference(rows[a]["d4rl"], rows[b]["d4rl"])} for e, a, b in EFFECTS]
        out["repair"][ll] = coherence.repair_cases(rows["bhd"]["coherence"], rows["chd"]["coherence"])
    return out


def run(mazes: Sequence[str], *, episodes: int = 200, val_episodes: int = 30, seed: int = 0,
        val_seed: int = VAL_SEED, budget: str = "default", lls: Sequence[str] = tuple(LLS),
        overrides: Optional[dict] = None, model_seed: Optional[int] = None, out: Optional[Path] = None,
        command: str = "", progress: bool = True) -> dict:
    """:func:`run_maze` on every maze, written to ``out`` after each maze."""
    check_seed_split(seed, episodes, val_seed, val_episodes)
    unknown = set(lls) - set(LLS)
    if unknown or not lls:
        raise ValueError(f"unknown LLs {sorted(unknown)}; choose among {list(LLS)}")
    commit, dirty = git_state()
    res = {"schema": SCHEMA, "complete": False, "command": command, "budget": budget, "commit": commit,
           "dirty": dirty, "machine": machine_info(), "torch_threads": torch.get_num_threads(), "seed": seed,
           "episodes": episodes, "val_seed": val_seed, "val_episodes": val_episodes, "model_seed": model_seed,
           "lls": list(lls),
           "llspec": LLS, "selection_rule": "the grid setting with the best mean D4RL score on the validation episodes",
           "mazes": []}
    t0 = time.perf_counter()
    for maze in mazes:
        res["mazes"].append(run_maze(maze, episodes=episodes, val_episodes=val_episodes, seed=seed,
                                     val_seed=val_seed, budget=budget, lls=lls, overrides=overrides,
                                     model_seed=model_seed, progress=progress))
        res["wall_seconds"] = time.perf_counter() - t0
        if out is not None:
            write_json_atomic(out, jsonable(res))
    res["complete"] = True
    if out is not None:
        write_json_atomic(out, jsonable(res))
    return res


COMMON_ROWS = ("diffuser", "bhd")      # the rows every LL's table shares (run once per maze)
SPLIT_FIELDS = ("schema", "budget", "seed", "episodes", "val_seed", "val_episodes", "model_seed", "commit", "dirty")


def merge(parts: Sequence[dict]) -> dict:
    """One results dict from runs that split the LLs (``--lls hl_x0`` and ``--lls faithful``, run
    side by side): they must agree in every field of :data:`SPLIT_FIELDS`, be complete, hold
    disjoint LLs, and, where they share a maze, have the same selection and per-episode scores for
    the rows both ran (:data:`COMMON_ROWS`), which checks that the runs were paired."""
    if len(parts) < 2:
        raise ValueError(f"merge needs at least two results, got {len(parts)}")
    first = parts[0]
    for k, p in enumerate(parts):
        if not p.get("complete"):
            raise ValueError(f"part {k} is not complete (a run was interrupted)")
        diff = [f for f in SPLIT_FIELDS if p.get(f) != first.get(f)]
        if diff:
            raise ValueError(f"part {k} differs from part 0 in {diff}: not the same split of one run")
    lls = [ll for p in parts for ll in p["lls"]]
    if len(set(lls)) != len(lls):
        raise ValueError(f"the parts repeat an LL: {lls}")
    out = {**{k: v for k, v in first.items() if k != "mazes"}, "lls": lls,
           "command": [p["command"] for p in parts], "wall_seconds": [p.get("wall_seconds") for p in parts],
           "llspec": {ll: p["llspec"][ll] for p in parts for ll in p["lls"]}, "mazes": []}
    for name in dict.fromkeys(m["maze"] for p in parts for m in p["mazes"]):     # in order, once each
        mine = [m for p in parts for m in p["mazes"] if m["maze"] == name]
        merged = {"maze": name, "rows": {}, "selection": {}, "effects": {}, "repair": {}}
        for m in mine:
            for ll, rows in m["rows"].items():
                ref = next(iter(merged["rows"].values()), None)
                for row in COMMON_ROWS:
                    if ref is not None and (ref[row]["d4rl"] != rows[row]["d4rl"] or
                                            ref[row]["setting"] != rows[row]["setting"]):
                        raise ValueError(f"{name}: the {row!r} row differs between the parts: not paired")
                merged["rows"][ll] = rows
                merged["effects"][ll] = m["effects"][ll]
                merged["repair"][ll] = m["repair"][ll]
            for key, sel in m["selection"].items():
                if key in merged["selection"] and merged["selection"][key] != sel:
                    raise ValueError(f"{name}: the {key!r} selection differs between the parts")
                merged["selection"][key] = sel
        out["mazes"].append(merged)
    return out


def summary(results) -> dict:
    """The isolation results without their per-episode lists, for ``python -m chdlite.results
    --isolation``: per maze and LL each row's setting, success rate, D4RL mean and s.e. and
    coherence summary; the paired effects; the selection (grid, validation scores, choice); the
    repair counts; the seeds and the provenance of the run."""
    if isinstance(results, (str, Path)):
        results = json.loads(Path(results).read_text(encoding="utf-8"))
    if not results.get("complete"):
        raise ValueError("the isolation results are not complete (the run was interrupted)")

    def row(r):
        d = np.asarray(r["d4rl"], dtype=np.float64)
        return {"setting": r["setting"], "success": float(np.mean(r["success"])), "d4rl_mean": float(d.mean()),
                "d4rl_se": float(d.std(ddof=1) / np.sqrt(d.size)), "n": int(d.size),
                "coherence": r["coherence_summary"]}

    mazes = []
    for m in results["mazes"]:
        mazes.append({"maze": m["maze"], "selection": m["selection"], "effects": m["effects"],
                      "rows": {ll: {name: row(r) for name, r in rows.items()} for ll, rows in m["rows"].items()},
                      "repair": {ll: {k: (len(v) if isinstance(v, list) else v) for k, v in rp.items()}
                                 for ll, rp in m["repair"].items()}})
    keep = ("command", "budget", "commit", "dirty", "seed", "episodes", "val_seed", "val_episodes", "model_seed", "lls",
            "llspec", "selection_rule")
    return {**{k: results.get(k) for k in keep}, "mazes": mazes}


def across_training_runs(parts: Sequence, ll: str = "hl_x0") -> dict:
    """The isolation effects of several training runs side by side (the registered file and the
    ``--model-seed`` ones): per maze that every part holds, ``{"seeds": [...], "effects": {name:
    {"per_seed": [{"mean", "se"}], "mean", "sd", "se"}}, "rows": {row: [D4RL mean per seed]},
    "chosen": [CHD's chosen setting per seed]}``. The across-run ``mean`` is the average of the
    per-run effects and its ``se`` is their standard deviation over sqrt(runs): the training run,
    not the episode, is the unit, so it carries both the episode noise and the spread between runs.
    The parts must be complete, share their test and validation episodes, and hold distinct
    training seeds (a registered file, ``model_seed`` None, counts as the configs' seed)."""
    parts = [json.loads(Path(p).read_text(encoding="utf-8")) if isinstance(p, (str, Path)) else p for p in parts]
    if len(parts) < 2:
        raise ValueError(f"across_training_runs needs at least two runs, got {len(parts)}")
    for k, p in enumerate(parts):
        if not p.get("complete"):
            raise ValueError(f"part {k} is not complete (a run was interrupted)")
        for f in ("budget", "seed", "episodes", "val_seed", "val_episodes"):
            if p.get(f) != parts[0].get(f):
                raise ValueError(f"part {k} differs from part 0 in {f!r}: not the same episodes")
        if ll not in p["lls"]:
            raise ValueError(f"part {k} has no {ll!r} LL (it ran {p['lls']})")
    registered = chdlite.configs.get(f"bhd-{parts[0]['mazes'][0]['maze']}", parts[0]["budget"]).seed
    seeds = [registered if p.get("model_seed") is None else int(p["model_seed"]) for p in parts]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"the parts repeat a training seed: {seeds}")
    out = {}
    for name in dict.fromkeys(m["maze"] for p in parts for m in p["mazes"]):
        mazes = [next((m for m in p["mazes"] if m["maze"] == name), None) for p in parts]
        if any(m is None for m in mazes):
            continue                                   # a maze only some runs hold is not compared
        ref = mazes[0]["rows"][ll]["bhd"]["start_cells"]
        if any(not np.array_equal(m["rows"][ll]["bhd"]["start_cells"], ref) for m in mazes):
            raise ValueError(f"{name}: the runs' test episodes start in different cells: not paired")
        effects = {}
        for e, _, _ in EFFECTS:
            per = [next(x for x in m["effects"][ll] if x["effect"] == e) for m in mazes]
            means = np.array([x["mean"] for x in per])
            sd = float(means.std(ddof=1))
            effects[e] = {"per_seed": [{"mean": x["mean"], "se": x["se"]} for x in per], "mean": float(means.mean()),
                          "sd": sd, "se": sd / np.sqrt(len(means))}
        out[name] = {"seeds": seeds, "effects": effects,
                     "rows": {r: [float(np.mean(m["rows"][ll][r]["d4rl"])) for m in mazes] for r in mazes[0]["rows"][ll]},
                     "chosen": [m["selection"][f"chd/{ll}"]["chosen"] for m in mazes]}
    return out


def table(results) -> str:
    """Per maze and LL: each row's success, D4RL (mean ± s.e.), planned path length, share of
    plans crossing a wall, tracked wall contacts and steps to the goal (medians); then the
    paired effects and the repair rate."""
    if isinstance(results, (str, Path)):
        results = json.loads(Path(results).read_text(encoding="utf-8"))
    ms = results.get("model_seed")
    lines = [f"{'' if ms is None else f'training seed {ms}: '}"
             f"{results['episodes']} paired test episodes (seeds {results['seed']}..), settings chosen on "
             f"{results['val_episodes']} validation episodes (seeds {results['val_seed']}..); commit "
             f"{str(results.get('commit'))[:10]}{' (dirty)' if results.get('dirty') else ''}"
             f"{'' if results.get('complete') else '  [PARTIAL]'}"]
    for m in results["mazes"]:
        for ll, rows in m["rows"].items():
            lines += ["", f"## {m['maze']}, LL: {ll}",
                      f"{'row':18s} {'success':>8s} {'D4RL':>14s} {'path':>6s} {'crosses':>8s} {'contacts':>9s} "
                      f"{'steps':>6s}  setting"]
            for name, r in rows.items():
                c = r["coherence_summary"]
                med = lambda k: c[k]["median"] if c.get(k) and c[k]["median"] is not None else float("nan")
                lines.append(f"{name:18s} {100 * np.mean(r['success']):7.0f}% {mean_se(r['d4rl']):>14s} "
                             f"{med('path_length'):6.1f} {100 * c['crosses_wall']['rate']:7.0f}% "
                             f"{med('tracked_wall_contacts'):9.1f} {med('tracked_steps_to_goal'):6.0f}  {r['setting']}")
            for e in m["effects"][ll]:
                lines.append(f"  {e['effect']:20s} {e['a']:>16s} - {e['b']:<16s} {e['mean']:+6.1f} ± {e['se']:4.1f}")
            rp = m["repair"][ll]
            rate = "n/a" if rp["repair_rate"] is None else f"{100 * rp['repair_rate']:.0f} %"
            brk = "n/a" if rp["break_rate"] is None else f"{100 * rp['break_rate']:.0f} %"
            lines.append(f"  incoherent BHD plans: {len(rp['cases'])}; CHD coherent on {len(rp['repaired'])} of them "
                         f"({rate}); CHD incoherent where BHD was not: {len(rp['broken'])} ({brk})")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_split_arguments(ap, episodes=200)
    ap.add_argument("--lls", nargs="+", default=list(LLS), choices=list(LLS))
    ap.add_argument("--model-seed", type=int, default=None,
                    help="retrain every planner with this training seed (default: the registered one)")
    ap.add_argument("--out", default=None,
                    help="default: results/isolation-[seed<k>-]<budget>-<mazes>.json")
    ap.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                    help="write one file from runs that split --lls (needs --out); runs nothing")
    a = ap.parse_args(argv)
    if a.merge is not None:
        if a.out is None:
            ap.error("--merge needs --out")
        res = merge([json.loads(Path(f).read_text(encoding="utf-8")) for f in a.merge])
        write_json_atomic(Path(a.out), res)
        print(table(res))
        print(f"\nwrote {a.out}")
        return 0
    if a.episodes < 2 or a.val_episodes < 1:
        ap.error("--episodes must be >= 2 and --val-episodes >= 1")
    torch.set_num_threads(a.threads)
    # another training run's file keeps out of the registered one's glob (isolation-<budget>-*.json)
    prefix = "isolation-" if a.model_seed is None else f"isolation-seed{a.model_seed}-"
    out = Path(a.out) if a.out else REPO_ROOT / "results" / f"{prefix}{a.budget}-{'-'.join(a.mazes)}.json"
    res = run(a.mazes, episodes=a.episodes, val_episodes=a.val_episodes, seed=a.seed, val_seed=a.val_seed,
              budget=a.budget, lls=a.lls, model_seed=a.model_seed, out=out, command="python -m chdlite.isolation " + " ".join(sys.argv[1:]))
    print(table(res))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
