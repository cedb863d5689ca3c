"""Plans on the Large maze, start cell by start cell, like the paper's Fig. 11:

    python -m chdlite.gallery --maze large --world pointmaze

The paper's Fig. 11 (App. E) draws Diffuser, BHD and CHD plans on Maze2D Large from the start
cells its text names, the goal fixed at the bottom right. This command plans from the same
cells (:data:`PAPER_CASES`, grouped as the paper groups them) with the registered default
planners, tracks each plan in the chosen world (one episode per cell and method, the same seed
for every method, so every method gets the same reset noise), and stores the plans, the
subgoals and the executed paths with each episode's outcome. The cells are the paper's, not
chosen after looking at our plans. It writes ``results/gallery-<budget>-<maze>-<world>.json``;
:func:`draw` draws it.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

import chdlite
from chdlite import coherence, worlds
from chdlite.envs.maps import get_layout
from chdlite.evaluation import d4rl_normalized, evaluate
from chdlite.plotting import draw_maze
from chdlite.records import REPO_ROOT, git_state, jsonable, machine_info, write_json_atomic

# The start cells (row, column) that App. E's text names for Fig. 11, in its three groups.
PAPER_CASES = {
    "far apart": ((1, 4), (1, 8), (2, 4), (2, 6), (3, 5), (7, 1)),
    "near, several ways": ((3, 6), (3, 9), (5, 10)),
    "near, many corners": ((5, 4), (6, 6), (6, 8), (7, 4), (7, 10)),
}
METHODS = ("diffuser", "bhd", "chd")


def _xy(a, every: int = 1) -> list:
    """(x, y) rows rounded to 0.01 maze units (enough to draw), every ``every``-th row and the last."""
    a = np.asarray(a)[:, :2]
    keep = np.unique(np.r_[np.arange(0, len(a), every), len(a) - 1])
    return np.round(a[keep], 2).tolist()


def run(maze: str = "large", world: str = "pointmaze", seed: int = 0, budget: str = "default",
        methods: Sequence[str] = METHODS, command: str = "", planners: Optional[dict] = None) -> dict:
    """``planners`` ({method: planner}) replaces the registered ``<method>-<maze>`` (tests)."""
    layout = get_layout(maze)
    cases = [c for group in PAPER_CASES.values() for c in group]
    for c in cases:
        layout.check_cell(c, "gallery start cell")
    commit, dirty = git_state()
    res = {"maze": maze, "world": world, "budget": budget, "seed": seed, "commit": commit, "dirty": dirty,
           "command": command, "machine": machine_info(), "groups": {k: [list(c) for c in v] for k, v in PAPER_CASES.items()},
           "goal_cell": list(layout.goal_cell), "configs": {}, "episodes": {}}
    for m in methods:
        planner = (planners or {}).get(m) or chdlite.train(chdlite.configs.get(f"{m}-{maze}", budget))
        res["configs"][m] = jsonable(planner.cfg)
        for c in cases:
            s = evaluate(planner, worlds.env_id(maze, world), episodes=1, seed=seed, task="maze2d",
                         start_cells=[c], reference=False, progress=False)
            ep = s.episodes[0]
            res["episodes"][f"{m} {c[0]},{c[1]}"] = {
                "method": m, "cell": list(c), "success": bool(ep.success), "first_success": int(ep.first_success),
                "d4rl": float(d4rl_normalized([ep.episode_return], maze)[0]),
                "plan": _xy(ep.plan.states), "subgoals": None if ep.plan.subgoals is None else _xy(ep.plan.subgoals),
                "path": _xy(ep.path, every=4), "coherence": coherence.plan_coherence(ep.plan, layout)}
    return jsonable(res)


def draw(fig, res: dict, cells: Optional[Sequence] = None, methods: Sequence[str] = METHODS):
    """One row per start cell, one column per method: the plan (coloured by time), its subgoals
    (stars), the path the tracker executed (dashed) and the outcome in the title."""
    layout = get_layout(res["maze"])
    cells = [tuple(c) for g in res["groups"].values() for c in g] if cells is None else [tuple(c) for c in cells]
    axes = fig.subplots(len(cells), len(methods), squeeze=False)
    goal = layout.cell_to_xy(tuple(res["goal_cell"]))
    for r, c in enumerate(cells):
        for k, m in enumerate(methods):
            e = res["episodes"][f"{m} {c[0]},{c[1]}"]
            ax = axes[r, k]
            plan = np.asarray(e["plan"])
            draw_maze(ax, layout, start=plan[0], goal=goal, plan=plan,
                      subgoals=None if e["subgoals"] is None else np.asarray(e["subgoals"]),
                      path=np.asarray(e["path"]))
            outcome = f"arrives at step {e['first_success']}" if e["success"] else "never arrives"
            ax.set_title(f"{m.upper() if m != 'diffuser' else 'Diffuser'} from {c}: {outcome}", fontsize=8)
            ax.set_xticks([]), ax.set_yticks([])
    return axes


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maze", default="large", choices=["large"], help="the cells are the paper's Large-maze cells")
    ap.add_argument("--world", default="pointmaze", choices=list(worlds.WORLDS))
    ap.add_argument("--seed", type=int, default=0, help="every episode's seed (0: not chosen after looking)")
    ap.add_argument("--budget", default="default", choices=["default", "full"])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(a.out) if a.out else REPO_ROOT / "results" / f"gallery-{a.budget}-{a.maze}-{a.world}.json"
    res = run(a.maze, a.world, a.seed, a.budget, a.methods, command="python -m chdlite.gallery " + " ".join(sys.argv[1:]))
    write_json_atomic(out, res)
    for m in a.methods:
        eps = [e for e in res["episodes"].values() if e["method"] == m]
        print(f"{m:9s} arrives in {sum(e['success'] for e in eps)}/{len(eps)} cases, "
              f"mean D4RL {np.mean([e['d4rl'] for e in eps]):.1f}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
