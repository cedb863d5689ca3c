"""The kitchen's results command: planners scored on held-out problems, beside the paper's Table 1.

    python -m chdlite.kitchen_results --out results/kitchen-default.json
    python -m chdlite.kitchen_results --settings easy-single --planners transformer --episodes 50
    python -m chdlite.kitchen_results --planners diffuser bhd chd --out results/kitchen-diffusion.json

Seeds: a setting's demonstrations are problems ``default_rng(k)``, k < n_demos (at most
:data:`TRAIN_SEEDS`); validation problems start at :data:`VAL_SEED` and test problems at
:data:`TEST_SEED`, so no test problem was trained on or tuned on. Every planner of a setting is
scored on the same test problems (paired). The guidance scale of BHD (lambda_g, its HL
classifier) and of CHD (lambda_g = lambda_x, the coupled segment classifier) is chosen from
:data:`GUIDANCE_GRID` by the mean completed sub-tasks on ``--val-episodes`` validation problems
(ties go to the smaller scale). A choice at the grid's top says the best scale may lie beyond it,
so the grid then grows by a factor of ten, at most :data:`GRID_EXTENSIONS` times, until the choice
is inside it; the row records the validation score of every scale it tried. Beside the planners the file holds two references on
those problems: the scripted demonstrator (how long the demonstrations are) and the optimal plan
(A*, the normaliser of the steps per sub-task, Fig. 5).

The file is rewritten after every (setting, planner) pair, and a rerun with the same arguments
keeps the pairs already there (``--resume``).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np
import torch

from chdlite.cache import atomic_write, cache_dir, plain
from chdlite.configs import resolve_budget
from chdlite.envs import kitchen_domain as kd
from chdlite.envs.kitchen import SETTINGS, TASKS, Problem, sample_problem
from chdlite.envs.kitchen_demos import demonstrate
from chdlite.envs.kitchen_optimal import optimal_plan
from chdlite.kitchen_eval import execute, normalized_cumulative_steps
from chdlite.paper import KITCHEN_RESULTS
from chdlite.records import git_state, machine_info, paired_difference, write_json_atomic
from chdlite.workers import forked_map

TRAIN_SEEDS = 100_000          # demonstrations use problem seeds below this
VAL_SEED = 500_000
TEST_SEED = 1_000_000
# "chd" is the paper's CHD (its LL reads the noisy subgoal pair, ll_subgoal_input="cond");
# "chd-hlx0" the book's variant (chapter 5): BHD's LL fed the HL's clean estimate, coupled the same way;
# "-sc": the planner with Analog Bits' self-conditioning on every chain (an option, not the default)
VARIANTS = {"chd-hlx0": {"ll_subgoal_input": "hl_x0"}, "diffuser-sc": {"self_condition": True},
            "bhd-sc": {"self_condition": True}, "chd-sc": {"self_condition": True}}
PLANNERS = ("transformer", "diffuser", "bhd", "chd", "chd-hlx0", "diffuser-sc", "bhd-sc", "chd-sc")
GUIDANCE_GRID = (0.0, 0.1, 1.0, 10.0)
GRID_EXTENSIONS = 2            # a top choice adds 100, then 1000 (a choice at 1000 is recorded as such)
SCHEMA = 1


def setting_names() -> List[str]:
    return [f"{d}-{t}" for t in TASKS for d in SETTINGS]


def test_problems(task: str, episodes: int, seed: int = TEST_SEED) -> List[Problem]:
    """The problems of ``episodes`` test episodes: problem k from ``default_rng(seed + k)``."""
    return [sample_problem(np.random.default_rng(seed + k), task) for k in range(episodes)]


def training_problems(task: str, n_demos: int, data_seed: int = 0) -> set:
    """The distinct problems a planner's demonstrations were made from. A Single problem has few
    free choices (about a thousand initial states), so many test problems repeat a training one:
    the file reports the share and the score on the unseen ones."""
    return {sample_problem(np.random.default_rng(data_seed + k), task) for k in range(n_demos)}


def cached_optimal_plan(problem: Problem) -> List[tuple]:
    """:func:`optimal_plan`, cached on disk by the problem (the search is the slow part of scoring)."""
    key = "-".join(map(str, problem.initial)) + "_" + "-".join(map(str, problem.goal))
    path = cache_dir() / "kitchen-optimal" / f"{key}.json"
    if path.exists():
        return [tuple(a) for a in json.loads(path.read_text())]
    plan = optimal_plan(problem)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as f:
        json.dump(plan, f)
    return plan


def score(problems: Sequence[Problem], plans: Sequence[np.ndarray], difficulty: str, optimal) -> dict:
    """Per-episode scores of ``plans`` (token arrays) and their summary."""
    runs = [execute(p, a, difficulty) for p, a in zip(problems, plans)]
    completed = np.array([r.completed for r in runs], dtype=float)
    norm = np.array([normalized_cumulative_steps(r.finished, o.finished) for r, o in zip(runs, optimal)])
    with np.errstate(all="ignore"):
        steps_curve = [None if np.isnan(norm[:, j]).all() else float(np.nanmean(norm[:, j])) for j in range(10)]
    n = len(runs)
    return {
        "completed": completed.tolist(),
        "mean": float(completed.mean()), "std": float(completed.std(ddof=1)) if n > 1 else None,
        "se": float(completed.std(ddof=1) / math.sqrt(n)) if n > 1 else None,
        "all_ten": float((completed == 10).mean()),
        "infeasible_rate": float(np.mean([r.infeasible is not None for r in runs])),
        "infeasible_reasons": _top([r.infeasible for r in runs if r.infeasible is not None]),
        "repetition_rate": float(np.mean([r.repetition is not None for r in runs])),
        "executed_mean": float(np.mean([r.executed for r in runs])),
        "normalized_cumulative_steps": steps_curve,
        "episodes_reaching_j": [int(np.isfinite(norm[:, j]).sum()) for j in range(10)],
    }


def _top(reasons, k: int = 5) -> list:
    return [[why, n] for why, n in Counter(reasons).most_common(k)]


def optimal_executions(problems: Sequence[Problem], difficulty: str) -> list:
    """The (cached) A* plan of each problem, executed: the references of Fig. 5's normalisation.
    The searches run in :func:`~chdlite.workers.forked_map`'s processes."""
    plans = forked_map(lambda k: cached_optimal_plan(problems[k]), len(problems))
    return [execute(p, np.array([kd.action_tokens(*a) for a in plan]), difficulty) for p, plan in zip(problems, plans)]


class DiffusionOnTokens:
    """A kitchen Diffuser / BHD / CHD behind the interface :func:`run` scores: ``plan_batch``
    (problem k planned with seed k), ``n_demos`` / ``data_seed`` and a ``payload`` with the
    training time of its components."""

    def __init__(self, planner):
        self.planner, self.cfg = planner, planner.cfg
        self.n_demos, self.data_seed = self.cfg.data.n_demos, self.cfg.data.seed
        parts = getattr(planner, "payloads", None) or {"net": planner.checkpoint}
        seconds = [p["extra"].get("train_seconds") for p in parts.values() if p is not None]
        self.payload = {"extra": {"train_seconds": None if None in seconds else float(sum(seconds))}}

    def with_options(self, **kw) -> "DiffusionOnTokens":
        return DiffusionOnTokens(self.planner.with_options(**kw))

    def plan_batch(self, problems: Sequence[Problem]) -> List[np.ndarray]:
        # problem k is planned with seed k wherever it runs, so forked processes change nothing
        return forked_map(lambda k: self.planner.plan(problems[k].initial, problems[k].goal, seed=k).actions,
                          len(problems))


def guidance_options(name: str, scale: float) -> dict:
    """The sampling fields one guidance scale sets: BHD's lambda_g, CHD's lambda_g = lambda_x."""
    return {"lambda_g": scale} if name.split("-")[0] == "bhd" else {"lambda_g": scale, "lambda_x": scale}


GUIDED = tuple(p for p in PLANNERS if p.split("-")[0] in ("bhd", "chd"))   # the planners with a guidance scale


def best_scale(scores: dict) -> float:
    """The scale with the best validation score; ties go to the smaller scale."""
    return max(scores, key=lambda sc: (scores[sc], -sc))


def grid_to_try(scores: dict, grid: Sequence[float] = GUIDANCE_GRID, extensions: int = GRID_EXTENSIONS):
    """The next scale to score given the ones scored so far, or None when the choice is settled:
    the grid in order, then ten times the top while the best so far is the top (the rule of
    the module docstring)."""
    for scale in grid:
        if scale not in scores:
            return scale
    top = max(scores)
    if best_scale(scores) == top and top > 0 and len(scores) < len(grid) + extensions:
        return top * 10
    return None


def rule_scales(scores: dict, grid: Sequence[float] = GUIDANCE_GRID, extensions: int = GRID_EXTENSIONS) -> list:
    """The scales :func:`grid_to_try` asks for, replayed on recorded validation ``scores``; a
    scale it asks for that the record lacks ends the list, so comparing it with the record's
    scales shows both a missing and an extra one."""
    tried = {}
    while (scale := grid_to_try(tried, grid, extensions)) is not None:
        if scale not in scores:
            return [*tried, scale]
        tried[scale] = scores[scale]
    return list(tried)


def grid_edge_pairs(results: dict) -> List[tuple]:
    """The (setting, planner) pairs of a results file whose validated scale is the top of the
    grid it searched (its ``guidance_grid`` grown ``grid_extensions`` times): the best scale may
    lie beyond it, so these are the pairs to validate again on a wider grid."""
    grid, ext = tuple(results["guidance_grid"]), results.get("grid_extensions", 0)
    out = []
    for name, entry in results["settings"].items():
        for planner, row in entry["planners"].items():
            if "guidance" not in row:
                continue
            val = {float(k): v for k, v in row["validation_completed"].items()}
            if grid_to_try(val, grid, ext) is None and best_scale(val) == max(val) and max(val) > 0:
                out.append((name, planner))
    return out


def choose_guidance(name: str, planner: DiffusionOnTokens, difficulty: str, task: str, episodes: int):
    """(the planner at the validated scale: the best mean completed sub-tasks on ``episodes``
    validation problems over :data:`GUIDANCE_GRID`, grown by :func:`grid_to_try`; {scale: that mean})."""
    problems = test_problems(task, episodes, seed=VAL_SEED)
    scores = {}
    while (scale := grid_to_try(scores)) is not None:
        plans = planner.with_options(**guidance_options(name, scale)).plan_batch(problems)
        scores[scale] = float(np.mean([execute(p, a, difficulty).completed for p, a in zip(problems, plans)]))
    return planner.with_options(**guidance_options(name, best_scale(scores))), scores


def train_planner(name: str, difficulty: str, task: str, budget: str, progress: bool):
    if name == "transformer":
        from chdlite.planners.transformer import TransformerConfig, TransformerPlanner
        cfg = TransformerConfig.for_budget(difficulty, task, budget)
        if cfg.n_demos > TRAIN_SEEDS:
            raise ValueError(f"{cfg.n_demos} demonstrations would reach the validation seeds")
        return TransformerPlanner.train(cfg, progress=progress)
    if name in PLANNERS:
        import chdlite
        from chdlite import configs
        cfg = configs.get(f"{name.split('-')[0]}-kitchen-{difficulty}-{task}", budget, **VARIANTS.get(name, {}))
        if cfg.data.seed + cfg.data.n_demos > TRAIN_SEEDS:
            raise ValueError(f"{cfg.data.n_demos} demonstrations would reach the validation seeds")
        return DiffusionOnTokens(chdlite.train(cfg, progress=progress))
    raise ValueError(f"unknown kitchen planner {name!r}; choose from {PLANNERS}")


def run(settings: Sequence[str], planners: Sequence[str], episodes: int, budget: str, out: Optional[Path],
        resume: bool = True, progress: bool = True, val_episodes: int = 20) -> dict:
    results = {"schema": SCHEMA, "kind": "kitchen", "command": ["python -m chdlite.kitchen_results"] + sys.argv[1:],
               "budget": budget, "episodes": episodes, "val_episodes": val_episodes, "guidance_grid": GUIDANCE_GRID,
               "grid_extensions": GRID_EXTENSIONS,
               "test_seed": TEST_SEED, "val_seed": VAL_SEED,
               "train_seeds": f"0..n_demos-1 (< {TRAIN_SEEDS})", "torch_threads": torch.get_num_threads(),
               "machine": machine_info(), "settings": {}}
    results["commit"], results["dirty"] = git_state()
    if resume and out is not None and out.exists():
        old = json.loads(out.read_text())
        if old.get("budget") == budget and old.get("episodes") == episodes and old.get("schema") == SCHEMA:
            results["settings"] = old.get("settings", {})
    for name in settings:
        difficulty, task = name.split("-")
        entry = results["settings"].setdefault(name, {"difficulty": difficulty, "task": task, "planners": {}})
        problems = test_problems(task, episodes)
        optimal = optimal_executions(problems, difficulty)
        entry["optimal_length"] = [int(o.executed) for o in optimal]
        demos = [demonstrate(p, difficulty, np.random.default_rng(TEST_SEED + k)) for k, p in enumerate(problems)]
        entry["demonstrator"] = score(problems, [d.actions for d in demos], difficulty, optimal)
        entry["paper"] = KITCHEN_RESULTS[task][difficulty]
        for planner_name in planners:
            if planner_name in entry["planners"]:
                continue
            t0 = time.perf_counter()
            planner = train_planner(planner_name, difficulty, task, budget, progress)
            trained = time.perf_counter() - t0
            chosen = {}
            if planner_name in GUIDED:
                planner, val = choose_guidance(planner_name, planner, difficulty, task, val_episodes)
                chosen = {"guidance": guidance_options(planner_name, planner.cfg.lambda_g),
                          "validation_completed": {str(k): v for k, v in val.items()}}
            t0 = time.perf_counter()
            plans = planner.plan_batch(problems)
            row = score(problems, plans, difficulty, optimal)
            row.update(chosen)
            seen = training_problems(task, planner.n_demos, planner.data_seed)
            flags = np.array([p in seen for p in problems])
            done = np.array(row["completed"])
            row.update(seen_in_training=flags.tolist(), seen_share=float(flags.mean()),
                       mean_unseen=float(done[~flags].mean()) if (~flags).any() else None,
                       config=plain(planner.cfg, strict=False), plan_seconds_total=time.perf_counter() - t0,
                       train_seconds=planner.payload.get("extra", {}).get("train_seconds"),
                       load_or_train_seconds=trained, from_cache=bool(planner.payload.get("from_cache")))
            entry["planners"][planner_name] = row
            _pairs(entry)
            if out is not None:
                write_json_atomic(out, results)
            if progress:
                print(f"{name:14s} {planner_name:12s} completed {row['mean']:.2f} ± {row['se']:.2f}  "
                      f"infeasible {row['infeasible_rate']:.0%}  repetition {row['repetition_rate']:.0%}  "
                      f"seen in training {row['seen_share']:.0%}", flush=True)
    if out is not None:
        write_json_atomic(out, results)
    return results


def _pairs(entry: dict) -> None:
    names = sorted(entry["planners"])
    entry["paired"] = {f"{a} - {b}": paired_difference(entry["planners"][a]["completed"], entry["planners"][b]["completed"])
                       for i, a in enumerate(names) for b in names[i + 1:]}


ORDERING = (("chd", "bhd"), ("bhd", "diffuser"), ("chd", "diffuser"), ("chd", "transformer"), ("chd-hlx0", "bhd"),
            ("chd-hlx0", "chd"), ("diffuser-sc", "diffuser"), ("bhd-sc", "bhd"), ("chd-sc", "chd"))


def joined_rows(*files: dict, setting: str) -> dict:
    """One setting's planner rows from several results files (e.g. the Transformer's and the
    diffusion planners'), after checking that they scored the same test problems."""
    rows, lengths = {}, None
    for res in files:
        entry = res["settings"][setting]
        if lengths is not None and entry["optimal_length"] != lengths:
            raise ValueError(f"{setting}: the files scored different test problems; they cannot be paired")
        lengths = entry["optimal_length"]
        for name, row in entry["planners"].items():
            if name in rows:
                raise ValueError(f"{setting}: planner {name!r} is in more than one file")
            rows[name] = row
    return rows


def ordering(*files: dict, pairs=ORDERING) -> dict:
    """{setting: {"a - b": paired difference of completed sub-tasks (mean, se, n), with
    ``resolved`` = "a" / "b" / None (the mean beyond two standard errors, or not)}} over the
    settings every file holds: the paper's ordering CHD > BHD > Diffuser, tested on our numbers."""
    common = [n for n in setting_names() if all(n in f["settings"] for f in files)]
    out = {}
    for name in common:
        rows = joined_rows(*files, setting=name)
        out[name] = {}
        for a, b in pairs:
            if a in rows and b in rows:
                d = paired_difference(rows[a]["completed"], rows[b]["completed"])
                d["resolved"] = a if d["mean"] > 2 * d["se"] else b if d["mean"] < -2 * d["se"] else None
                out[name][f"{a} - {b}"] = d
    return out


def table(results: dict) -> str:
    lines = [f"{'setting':14s} {'planner':12s} {'completed':>14s} {'paper':>12s} {'infeasible':>10s} {'repetition':>10s}"]
    for name, e in results["settings"].items():
        for p, row in e["planners"].items():
            paper = e["paper"].get(p)
            lines.append(f"{name:14s} {p:12s} {row['mean']:6.2f} ± {row['se']:.2f}  "
                         f"{'' if paper is None else f'{paper[0]:.2f} ± {paper[1]}':>12s} "
                         f"{row['infeasible_rate']:10.0%} {row['repetition_rate']:10.0%}")
        d = e["demonstrator"]
        lines.append(f"{name:14s} {'(demos)':12s} {d['mean']:6.2f}  repetition {d['repetition_rate']:.0%}")
    return "\n".join(lines)


def merge(paths: Sequence[Path], replace: bool = False) -> dict:
    """Join result files run side by side: disjoint settings, or the same setting with disjoint
    planners scored on the same test problems (same schema, budget, episodes and test seed). Files
    of different commits may be joined; each planner row then keeps its own ``commit`` and the
    file lists them all in ``commits``. With ``replace``, a later file's row takes the place of an
    earlier file's row of the same setting and planner (a rerun), and ``replaced`` lists each
    (setting, planner, commit of the row it replaced)."""
    parts = [json.loads(Path(p).read_text()) for p in paths]
    first = parts[0]
    for key in ("schema", "budget", "episodes", "test_seed"):
        values = {json.dumps(p.get(key)) for p in parts}
        if len(values) > 1:
            raise ValueError(f"cannot merge: the files differ in {key!r} ({sorted(values)})")
    # a file made by an earlier merge lists its commits and commands already
    commits = sorted({c for p in parts for c in p.get("commits", [p["commit"]])})
    commands = [c for p in parts for c in (p["command"] if "commits" in p else [" ".join(p["command"])])]
    out = dict(first, command=commands, settings={}, dirty=any(p.get("dirty") for p in parts), commits=commits,
               grid_extensions=max(p.get("grid_extensions", 0) for p in parts))
    replaced = list(first.get("replaced", []))
    for p in parts:
        for name, entry in p["settings"].items():
            if len(commits) > 1:
                for row in entry["planners"].values():
                    row.setdefault("commit", p["commit"])
            if name not in out["settings"]:
                out["settings"][name] = entry
                continue
            have = out["settings"][name]
            if have["optimal_length"] != entry["optimal_length"]:
                raise ValueError(f"cannot merge: setting {name} was scored on other test problems in another file")
            both = set(have["planners"]) & set(entry["planners"])
            if both and not replace:
                raise ValueError(f"cannot merge: setting {name} has planner(s) {sorted(both)} in more than one file")
            replaced += [[name, b, have["planners"][b].get("commit", first["commit"])] for b in sorted(both)]
            have["planners"].update(entry["planners"])
            _pairs(have)
    out["settings"] = {n: out["settings"][n] for n in setting_names() if n in out["settings"]}
    if replaced:
        out["replaced"] = replaced
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m chdlite.kitchen_results", description=__doc__.splitlines()[0])
    ap.add_argument("--settings", nargs="+", default=setting_names(), choices=setting_names())
    ap.add_argument("--planners", nargs="+", default=list(PLANNERS[:5]), choices=list(PLANNERS),
                    help="default: the five of the table (the -sc self-conditioned ones are an ablation)")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--val-episodes", type=int, default=20, help="validation problems per guidance scale")
    ap.add_argument("--budget", default=None)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--no-resume", action="store_true")
    ap.add_argument("--merge", nargs="+", type=Path, default=None,
                    help="join these result files (of disjoint settings) into --out and stop")
    ap.add_argument("--replace", action="store_true",
                    help="with --merge: a later file's (setting, planner) row replaces an earlier one's (a rerun)")
    args = ap.parse_args(argv)
    if args.merge:
        if args.out is None:
            ap.error("--merge needs --out")
        write_json_atomic(args.out, merge(args.merge, replace=args.replace))
        print(table(json.loads(args.out.read_text())))
        return 0
    if args.episodes < 2:
        ap.error("--episodes must be at least 2 (standard errors need two)")
    res = run(args.settings, args.planners, args.episodes, resolve_budget(args.budget), args.out,
              resume=not args.no_resume, val_episodes=args.val_episodes)
    print(table(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
