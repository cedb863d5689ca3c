"""The two worlds a maze planner is scored in, and how far their scores agree.

* ``"pymunk"``: the book's twin (:mod:`chdlite.envs.maze`), where the demonstrations are made;
* ``"pointmaze"``: gymnasium-robotics' MuJoCo PointMaze scored as D4RL Maze2D
  (:mod:`chdlite.envs.pointmaze`), the maintained successor of the paper's benchmark.

``python -m chdlite.results --world pointmaze`` scores the registered planners in the second
world; :func:`world_gap` pairs two such files episode by episode (the episodes' start and goal
cells depend only on the maze, the task and the seed, so both files hold the same ones).
"""
from __future__ import annotations

from typing import Dict

import numpy as np

from chdlite.envs.maps import ENV_IDS as PYMUNK_IDS
from chdlite.envs.pointmaze import ENV_IDS as POINTMAZE_IDS

WORLDS: Dict[str, Dict[str, str]] = {"pymunk": dict(PYMUNK_IDS), "pointmaze": dict(POINTMAZE_IDS)}


def env_id(maze: str, world: str = "pymunk") -> str:
    """The registered Gymnasium id of ``maze`` in ``world``."""
    if world not in WORLDS:
        raise ValueError(f"unknown world {world!r}; choose one of {list(WORLDS)}")
    if maze not in WORLDS[world]:
        raise ValueError(f"unknown maze {maze!r}; choose one of {list(WORLDS[world])}")
    return WORLDS[world][maze]


def world_gap(twin: dict, real: dict) -> list:
    """Per (maze, task, method) present in both results files (``python -m chdlite.results``, the
    first with ``--world pymunk``, the second with ``--world pointmaze``): success and D4RL score
    in each world and their paired difference real - twin (mean, se, n), after checking that the
    two runs scored the same episodes."""
    from chdlite.evaluation import d4rl_normalized
    from chdlite.records import paired_difference

    worlds = (twin.get("world", "pymunk"), real.get("world", "pymunk"))
    if worlds != ("pymunk", "pointmaze"):
        raise ValueError(f"world_gap wants a pymunk file and a pointmaze file, got worlds {worlds}")
    index = {(r["maze"], r["task"], r["method"]): r for r in real["runs"]}
    out = []
    for a in twin["runs"]:
        b = index.get((a["maze"], a["task"], a["method"]))
        if b is None:
            continue
        if a["start_cells"] != b["start_cells"] or a["goal_cells"] != b["goal_cells"]:
            raise ValueError(f"{a['maze']}/{a['task']}/{a['method']}: the files scored different episodes "
                             "(seed or episodes differ); they cannot be paired")
        row = {"maze": a["maze"], "task": a["task"], "method": a["method"], "n": len(a["success"])}
        score = lambda r: d4rl_normalized(r, a["maze"])
        for metric, va, vb in (("success", np.asarray(a["success"], dtype=np.float64),
                                np.asarray(b["success"], dtype=np.float64)),
                               ("d4rl_score", score(a["returns"]), score(b["returns"]))):
            row[metric] = {"pymunk": float(va.mean()), "pointmaze": float(vb.mean()),
                           "pointmaze - pymunk": paired_difference(vb, va)}
        out.append(row)
    return out


def committed_runs(budget: str, world: str, root=None) -> dict:
    """The runs of ``results/worlds-<budget>-<world>.json`` (the registered planners, 150
    episodes per maze and task) keyed by (maze, task, method); {} where the file is missing."""
    import json
    from pathlib import Path

    from chdlite.records import REPO_ROOT

    path = Path(root or REPO_ROOT) / "results" / f"worlds-{budget}-{world}.json"
    if not path.exists():
        return {}
    return {(r["maze"], r["task"], r["method"]): r for r in json.loads(path.read_text(encoding="utf-8"))["runs"]}


def score_summary(scores) -> dict:
    """The D4RL score (mean, std, se) and success rate of a :class:`~chdlite.evaluation.Scores`,
    under the keys the chapter-8 command files use (``Scores.summary`` computes them)."""
    s = scores.summary()
    return {"d4rl_mean": s["d4rl_score_mean"], "d4rl_std": s["d4rl_score_std"], "d4rl_se": s["d4rl_score_se"],
            "success_rate": s["success_rate"]}


def paired_with_runs(scores, maze: str, task: str, runs: dict, methods=("diffuser", "bhd", "chd")) -> dict:
    """{method: {"d4rl", "success"}}: the paired differences (``scores`` - the run) against each
    run of :func:`committed_runs` that scored the same episodes; a run of another length is
    skipped, one of the same length on other start or goal cells is refused."""
    from chdlite.evaluation import d4rl_normalized
    from chdlite.records import paired_difference

    d = d4rl_normalized(scores.returns, maze)
    out = {}
    for method in methods:
        r = runs.get((maze, task, method))
        if r is None or len(r["returns"]) != len(d):
            continue
        if r["start_cells"] != np.asarray(scores.start_cells).tolist() or \
                r["goal_cells"] != np.asarray(scores.goal_cells).tolist():
            raise ValueError(f"{maze}/{task}: the committed {method} run scored other episodes; they cannot be paired")
        out[method] = {"d4rl": paired_difference(d, d4rl_normalized(r["returns"], maze)),
                       "success": paired_difference(scores.success.astype(float),
                                                    np.asarray(r["success"], dtype=float))}
    return out


def rules_gap(planner, maze: str, episodes: int = 150, seed: int = 0, task: str = "maze2d",
              progress: bool = False) -> dict:
    """What PointMaze's own task rules (``chdlite.envs.pointmaze.POINTMAZE_RULES``: a noisy goal,
    a 0.45 radius, other start noise) change against D4RL's, for one planner in MuJoCo on the same
    start and goal cells: each rule set's success and D4RL score, and the paired difference
    own - D4RL (mean, se, n)."""
    from chdlite.envs.pointmaze import POINTMAZE_RULES
    from chdlite.evaluation import evaluate
    from chdlite.records import paired_difference

    kw = dict(episodes=episodes, seed=seed, task=task, reference=False, progress=progress)
    scores = {"d4rl": evaluate(planner, env_id(maze, "pointmaze"), **kw),
              "pointmaze": evaluate(planner, env_id(maze, "pointmaze"), env_kwargs=POINTMAZE_RULES, **kw)}
    if not np.array_equal(scores["d4rl"].start_cells, scores["pointmaze"].start_cells):
        raise RuntimeError("the two rule sets drew different start cells; the comparison would not be paired")
    out = {"maze": maze, "task": task, "episodes": episodes, "seed": seed, "rules": dict(POINTMAZE_RULES)}
    for metric, get in (("success", lambda s: s.success.astype(float)), ("d4rl_score", lambda s: s.normalized("d4rl"))):
        a, b = get(scores["pointmaze"]), get(scores["d4rl"])
        out[metric] = {"d4rl_rules": float(b.mean()), "pointmaze_rules": float(a.mean()),
                       "pointmaze - d4rl": paired_difference(a, b)}
    return out


def main(argv=None) -> int:
    """``python -m chdlite.worlds --rules``: :func:`rules_gap` for the registered planners, as JSON."""
    import argparse
    import sys
    from pathlib import Path

    from chdlite.configs import resolve_budget
    from chdlite.records import git_state, machine_info, write_json_atomic
    from chdlite.results import trained_planners

    ap = argparse.ArgumentParser(prog="python -m chdlite.worlds", description=main.__doc__)
    ap.add_argument("--rules", action="store_true", required=True, help="compare PointMaze's rules with D4RL's")
    ap.add_argument("--mazes", nargs="+", default=["medium"], choices=list(PYMUNK_IDS))
    ap.add_argument("--methods", nargs="+", default=["diffuser", "bhd", "chd"])
    ap.add_argument("--episodes", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--budget", default=None)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    budget = resolve_budget(args.budget)
    commit, dirty = git_state()
    res = {"command": ["python", "-m", "chdlite.worlds", *(sys.argv[1:] if argv is None else argv)],
           "budget": budget, "commit": commit, "dirty": dirty, "machine": machine_info(), "rows": []}
    load = trained_planners(budget, progress=False)
    for maze in args.mazes:
        for method in args.methods:
            row = dict(rules_gap(load(method, maze), maze, args.episodes, args.seed), method=method)
            res["rows"].append(row)
            write_json_atomic(args.out, res)
            d = row["d4rl_score"]["pointmaze - d4rl"]
            print(f"{maze} {method}: D4RL score under D4RL's rules {row['d4rl_score']['d4rl_rules']:.1f}, under "
                  f"PointMaze's {row['d4rl_score']['pointmaze_rules']:.1f} (paired {d['mean']:+.1f} ± {d['se']:.1f})",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
