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
    from chdlite.evaluation import D4RL_REF
    from chdlite.results import paired_difference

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
        lo, hi = D4RL_REF[a["maze"]]
        score = lambda r: 100.0 * (np.asarray(r, dtype=np.float64) - lo) / (hi - lo)   # D4RL-normalised
        for metric, va, vb in (("success", np.asarray(a["success"], dtype=np.float64),
                                np.asarray(b["success"], dtype=np.float64)),
                               ("d4rl_score", score(a["returns"]), score(b["returns"]))):
            row[metric] = {"pymunk": float(va.mean()), "pointmaze": float(vb.mean()),
                           "pointmaze - pymunk": paired_difference(vb, va)}
        out.append(row)
    return out
