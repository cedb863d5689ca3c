"""The transfer gap: planners trained on MuJoCo PointMaze's own demonstrations against the same
planners trained on the twin's, all scored on PointMaze.

    python -m chdlite.transfer --mazes umaze medium --episodes 150

The book trains every maze planner on demonstrations made in its pymunk twin and scores it in
either world (chapter 8). This command repeats the D4RL recipe in MuJoCo: the same noisy
waypoint expert, seed and stream length, driving PointMaze (``DataConfig(world="pointmaze")``,
``data.generate_demonstrations``). It trains the registered Diffuser, BHD and CHD on that stream
(every other field as registered), scores them on PointMaze's Maze2D test episodes (seeds 0..,
D4RL's rules), and pairs each with the twin-trained planner's run in
``results/worlds-<budget>-pointmaze.json`` on the same episodes. The difference is what training
in the real simulator instead of the twin gains. It writes ``results/transfer-<budget>-<mazes>.json``.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Optional, Sequence

import torch

import chdlite
from chdlite import worlds
from chdlite.evaluation import d4rl_normalized, evaluate
from chdlite.mechanisms import mean_se
from chdlite.records import REPO_ROOT, git_state, jsonable, machine_info, write_json_atomic
from chdlite.results import stored_train_seconds

METHODS = ("diffuser", "bhd", "chd")


def pointmaze_trained(name: str, budget: str = "default", data_world: str = "pointmaze", **overrides):
    """The registered config ``name`` (with field ``overrides``) with its demonstrations made in
    ``data_world`` (PointMaze; the twin for the control row, with another training ``seed``)."""
    cfg = chdlite.configs.get(name, budget, **overrides)
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, world=data_world))


def run(mazes: Sequence[str], *, episodes: int = 150, seed: int = 0, budget: str = "default",
        methods: Sequence[str] = METHODS, task: str = "maze2d", out: Optional[Path] = None, command: str = "",
        overrides: Optional[dict] = None, data_world: str = "pointmaze") -> dict:
    """``overrides``: config fields replaced in every planner (tests train tiny ones; the
    control row, ``data_world="pymunk"`` with ``{"seed": 1}``, retrains the twin's planners with
    another training seed, so its paired difference is what two training runs of one recipe
    differ by)."""
    commit, dirty = git_state()
    twin_runs = worlds.committed_runs(budget, "pointmaze", REPO_ROOT)
    res = {"schema": 1, "command": command, "budget": budget, "commit": commit, "dirty": dirty,
           "machine": machine_info(), "torch_threads": torch.get_num_threads(), "episodes": episodes, "seed": seed,
           "task": task, "world": "pointmaze", "data_world": data_world, "overrides": dict(overrides or {}),
           "runs": []}
    for maze in mazes:
        for method in methods:
            cfg = pointmaze_trained(f"{method}-{maze}", budget, data_world, **(overrides or {}))
            planner = chdlite.train(cfg, progress=False)
            train_seconds, from_cache = stored_train_seconds(planner)
            s = evaluate(planner, worlds.env_id(maze, "pointmaze"), episodes=episodes, seed=seed, task=task,
                         reference=False, progress=False)
            res["runs"].append({
                "maze": maze, "method": method, "config": jsonable(cfg), "train_seconds": train_seconds,
                "from_cache": from_cache,
                "returns": s.returns, "success": s.success, "start_cells": s.start_cells, "goal_cells": s.goal_cells,
                **worlds.score_summary(s),
                # trained in PointMaze - trained in the twin, both scored in PointMaze
                "paired_vs_twin_trained": worlds.paired_with_runs(s, maze, task, twin_runs, (method,)).get(method)})
            if out is not None:
                write_json_atomic(out, jsonable(res))
    return jsonable(res)


def table(res) -> str:
    lines = [f"{'maze':7s} {'method':9s} {'trained in PointMaze':>22s} {'success':>8s} {'- trained in the twin':>24s}"]
    for r in res["runs"]:
        p = r["paired_vs_twin_trained"]
        gap = "n/a" if p is None else f"{p['d4rl']['mean']:+.1f} ± {p['d4rl']['se']:.1f} ({100 * p['success']['mean']:+.0f} pp)"
        lines.append(f"{r['maze']:7s} {r['method']:9s} {mean_se(d4rl_normalized(r['returns'], r['maze'])):>22s} "
                     f"{100 * r['success_rate']:7.1f}% {gap:>24s}")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mazes", nargs="+", default=["umaze", "medium"], choices=["umaze", "medium", "large"])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--episodes", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--budget", default="default", choices=["default", "full"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--data-world", default="pointmaze", choices=["pointmaze", "pymunk"],
                    help="where the demonstrations are made (pymunk with --model-seed: the control row)")
    ap.add_argument("--model-seed", type=int, default=None, help="the planners' training seed (default: registered)")
    ap.add_argument("--out", default=None, help="default: results/transfer-<budget>-<mazes>.json")
    a = ap.parse_args(argv)
    if a.episodes < 2:
        ap.error("--episodes must be >= 2")
    torch.set_num_threads(a.threads)
    out = Path(a.out) if a.out else REPO_ROOT / "results" / f"transfer-{a.budget}-{'-'.join(a.mazes)}.json"
    if a.data_world == "pymunk" and a.model_seed is None:
        ap.error("--data-world pymunk retrains the committed twin planners: give --model-seed (another training seed)")
    res = run(a.mazes, episodes=a.episodes, seed=a.seed, budget=a.budget, methods=a.methods, out=out,
              command="python -m chdlite.transfer " + " ".join(sys.argv[1:]), data_world=a.data_world,
              overrides=None if a.model_seed is None else {"seed": a.model_seed})
    print(table(res))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
