"""The preface's first figure, written to a file so that the book can show its end first:

    python -m chdlite.showcase --maze medium

One CHD plan (the registered ``chd-<maze>``) from the free cell farthest from the goal, with its
subgoals at every denoising level (``return_frames``), and BHD's plan of the same episode for
comparison, each with its coherence (:func:`chdlite.coherence.plan_coherence`). The file
(``results/showcase-<budget>-<maze>.json``) records the commit and configs like the other
results files; the preface draws it with :func:`draw`.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

import chdlite
from chdlite import coherence
from chdlite.envs.maps import get_layout
from chdlite.plotting import draw_maze
from chdlite.records import REPO_ROOT, git_state, jsonable, machine_info, write_json_atomic


def far_start(layout) -> np.ndarray:
    """The free cell farthest (in moves) from the goal, as an observation at rest."""
    return np.array([*layout.cell_to_xy(layout.farthest_cell(layout.goal_cell)), 0.0, 0.0])


def run(maze: str = "medium", seed: int = 0, budget: str = "default", command: str = "") -> dict:
    layout = get_layout(maze)
    obs, goal = far_start(layout), np.asarray(layout.cell_to_xy(layout.goal_cell), dtype=np.float64)
    chd = chdlite.train(chdlite.configs.get(f"chd-{maze}", budget))
    bhd = chdlite.train(chdlite.configs.get(f"bhd-{maze}", budget))
    pc = chd.plan(obs, goal, seed=seed, return_frames=True)
    pb = bhd.plan(obs, goal, seed=seed)
    commit, dirty = git_state()
    return {"maze": maze, "budget": budget, "seed": seed, "commit": commit, "dirty": dirty, "command": command,
            "machine": machine_info(), "configs": {"chd": jsonable(chd.cfg), "bhd": jsonable(bhd.cfg)},
            "start": obs, "goal": goal,
            "chd": {"states": pc.states, "subgoals": pc.subgoals,
                    "subgoal_frames": np.asarray(pc.info["subgoal_frames"])[:, :, :2],
                    "coherence": coherence.plan_coherence(pc, layout)},
            "bhd": {"states": pb.states, "subgoals": pb.subgoals, "coherence": coherence.plan_coherence(pb, layout)}}


def draw(axes, res: dict, last_levels: Optional[int] = None):
    """Two panels: CHD's plan with each inner subgoal's path over the denoising levels (thin
    lines, from its noisy start to the final star), and BHD's plan of the same episode."""
    layout = get_layout(res["maze"])
    frames = np.asarray(res["chd"]["subgoal_frames"])
    if last_levels is not None:
        frames = frames[-(last_levels + 1):]
    for ax, key, title in ((axes[0], "chd", "CHD"), (axes[1], "bhd", "BHD")):
        p = res[key]
        draw_maze(ax, layout, start=res["start"], goal=res["goal"], plan=np.asarray(p["states"]),
                  subgoals=np.asarray(p["subgoals"]))
        c = p["coherence"]
        ax.set_title(f"{title}: subgoals in walls {c['subgoals_in_walls']}, crosses a wall: {c['crosses_wall']}",
                     fontsize=9)
    for k in range(1, frames.shape[1] - 1):
        axes[0].plot(frames[:, k, 0], frames[:, k, 1], "-", color="#e76f51", alpha=0.6, lw=0.9)
        axes[0].scatter(frames[0, k, 0], frames[0, k, 1], s=6, color="#e76f51", alpha=0.6)


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maze", default="medium", choices=["umaze", "medium", "large"])
    ap.add_argument("--seed", type=int, default=0, help="the plan's seed (0: not chosen after looking)")
    ap.add_argument("--budget", default="default", choices=["default", "full"])
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(a.out) if a.out else REPO_ROOT / "results" / f"showcase-{a.budget}-{a.maze}.json"
    res = run(a.maze, a.seed, a.budget, command="python -m chdlite.showcase " + " ".join(sys.argv[1:]))
    write_json_atomic(out, jsonable(res))
    print(json.dumps({k: res[k]["coherence"] for k in ("chd", "bhd")}, default=str)[:400])
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
