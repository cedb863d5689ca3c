"""A plan as long as its start needs: the fixed-horizon HL sampled with fewer subgoals.

    python -m chdlite.horizon --maze large --val-episodes 100 --test-episodes 200

The paper's hierarchy plans K subgoals from every start (Table 5: K = 16 on Maze2D Large), so every
plan holds L = (K-1)(h-1)+1 states, and its Limitations name "fixed subgoal lengths" as one of
CHD's assumptions. Appendix A2 finds the registered Large BHD failing most where that fixed
length fits the path worst. This module asks whether a plan length that depends on the start
would help, without training anything: Diffuser's temporal U-Net is convolutional in time, so a
network trained on K subgoals can be sampled on any K' of them (Janner et al., 2022, call this
variable-length planning), and the inpainting LL fills any number of segments.

How long should the plan from a start be? Here the answer is an **oracle**: the waypoint
expert's steps n(c) from the start cell c to the goal (``recipe.expert_steps``: the map and the
expert, which no learned planner of the book reads), stretched by a slack rho,

    K'(c) = min(K, max(2, 1 + ceil(rho n(c) / (h - 1))))       (L' = (K'-1)(h-1)+1 >= rho n(c))

capped at the trained K, so that far starts keep the registered plan. It is a diagnostic (what
the fixed length costs), not a planner the comparisons of chapter 6 could use. The slack is
chosen on validation episodes, the choice scored on held-out test episodes, paired with the
fixed-length planner on the same episodes. The choice is by validation success (ties to the
higher mean D4RL), not by D4RL as ``isolation.choose``: the question is appendix A2's success
gate, and a shorter plan raises D4RL by arriving sooner even where it fails more often. Both run
without the HL classifier: it reads exactly K subgoals (its value head is sized for them).

=====================================  ==============================================
``shorter(planner, k)``                the same trained networks planning k subgoals
``subgoals_for(steps, h, K, rho)``     K'(c) above
``OracleLength(planner, steps, rho)``  a planner that picks K' from the start cell
``run`` / ``table`` / ``main``         the command: validation, choice, test
=====================================  ==============================================
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Dict, Optional, Sequence

import numpy as np

import chdlite
from chdlite import recipe
from chdlite.envs.maps import GOAL_CELLS, get_layout
from chdlite.evaluation import evaluate
from chdlite.mechanisms import VAL_SEED, check_seed_split, d4rl_scores
from chdlite.planners.hierarchy import HierPlanner, build_hl
from chdlite.records import REPO_ROOT, git_state, jsonable, machine_info, paired_difference, write_json_atomic

SLACKS = (1.0, 1.25, 1.5, 2.0)


def shorter(planner: HierPlanner, k: int) -> HierPlanner:
    """``planner`` with ``n_subgoals = k``: a new HL module of horizon k holding the trained HL's
    weights (the temporal U-Net's parameters do not depend on the horizon), the same LL (which
    fills k - 1 segments instead of K - 1), normaliser and hooks. Only for a planner without a
    classifier: the HL classifier reads exactly K subgoals."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 2:
        raise ValueError(f"k must be an integer number of subgoals >= 2, got {k!r}")
    if planner.cfg.classifier != "none":
        raise ValueError(f"shorter() needs a planner without a classifier (its {planner.cfg.classifier!r} "
                         "classifier is sized for the trained K); use planner.with_options(classifier='none')")
    if int(k) == planner.cfg.n_subgoals:
        return planner
    cfg = dataclasses.replace(planner.cfg, n_subgoals=int(k))
    hl = build_hl(cfg)
    hl.load_state_dict(planner.hl.state_dict())
    return type(planner)(cfg, hl.eval(), planner.ll, planner.normalizer, {}, planner.payloads, planner.device,
                         **planner.hooks)


def subgoals_for(steps: int, h: int, K: int, slack: float) -> int:
    """K'(c) = min(K, max(2, 1 + ceil(slack * steps / (h - 1)))): the fewest subgoals whose plan
    holds ``slack`` times ``steps`` states, at most the trained ``K``."""
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be a positive integer (the expert's steps to the goal), got {steps!r}")
    if not (isinstance(slack, (int, float)) and math.isfinite(slack) and slack > 0):
        raise ValueError(f"slack must be a positive number, got {slack!r}")
    if h < 2 or K < 2:
        raise ValueError(f"need h >= 2 and K >= 2, got h={h}, K={K}")
    return min(int(K), max(2, 1 + math.ceil(slack * int(steps) / (h - 1))))


class OracleLength:
    """A planner that plans from start cell c with :func:`subgoals_for` (``steps[c]``) subgoals.

    ``steps``: ``{cell: expert steps to the goal}`` (``recipe.expert_steps``); a start cell it
    lacks, or one the expert never left (-1), is refused. ``plan()`` records the subgoal count in
    ``info["n_subgoals"]``."""

    def __init__(self, planner: HierPlanner, steps: Dict[tuple, int], slack: float):
        self.base = planner.with_options(classifier="none") if planner.cfg.classifier != "none" else planner
        self.steps, self.slack = dict(steps), float(slack)
        subgoals_for(1, planner.cfg.h, planner.cfg.n_subgoals, self.slack)     # checks the slack
        self.maze = get_layout(planner.cfg.data.maze)      # the map: cells of the start state
        self._planners: Dict[int, HierPlanner] = {}

    def n_subgoals(self, cell) -> int:
        cell = tuple(int(v) for v in cell)
        if cell not in self.steps:
            raise ValueError(f"no expert steps for start cell {cell}; steps has {sorted(self.steps)}")
        if self.steps[cell] < 1:
            raise ValueError(f"the expert never reached the goal from {cell}: no plan length to derive")
        c = self.base.cfg
        return subgoals_for(self.steps[cell], c.h, c.n_subgoals, self.slack)

    def plan(self, obs, goal_xy, seed: int = 0):
        k = self.n_subgoals(self.maze.xy_to_cell(np.asarray(obs)[:2]))
        if k not in self._planners:
            self._planners[k] = shorter(self.base, k)
        p = self._planners[k].plan(obs, goal_xy, seed=seed)
        p.info["n_subgoals"] = k
        return p


def _record(s, name: str, setting) -> dict:
    return {"name": name, "setting": setting, "success": s.success, "d4rl": d4rl_scores(s),
            "first_success": s.first_success, "start_cells": s.start_cells,
            "n_subgoals": [int(e.plan.info.get("n_subgoals", len(e.plan.subgoals))) for e in s.episodes]}


def run(maze: str, *, candidate: Optional[str] = None, slacks: Sequence[float] = SLACKS, val_episodes: int = 100,
        val_seed: int = VAL_SEED, test_episodes: int = 200, test_seed: int = 0, budget: str = "default",
        overrides: Optional[dict] = None, out: Optional[Path] = None, command: str = "",
        progress: bool = False) -> dict:
    """The fixed-length planner (``bhd-<maze>``, or the ``recipe.CANDIDATES`` row ``candidate``;
    without its classifier) and :class:`OracleLength` at each slack on the validation episodes;
    the slack with the best validation success (ties to the higher mean D4RL, then the first)
    and the fixed length on the test episodes. ``overrides``: model fields (tests use tiny networks)."""
    check_seed_split(test_seed, test_episodes, val_seed, val_episodes)
    if not slacks:
        raise ValueError("slacks must name at least one slack")
    if candidate is None:
        cfg = chdlite.configs.get(f"bhd-{maze}", budget, **(overrides or {}))
    else:
        cfg = recipe.named_config(maze, candidate, budget, **(overrides or {}))
    fixed = chdlite.train(cfg, progress=progress).with_options(classifier="none")
    layout = get_layout(maze)
    cells = [c for c in layout.free_cells if c != tuple(GOAL_CELLS[maze])]
    t0 = time.perf_counter()
    steps = recipe.expert_steps(maze, cells)
    commit, dirty = git_state()
    res = {"maze": maze, "budget": budget, "candidate": candidate, "commit": commit, "dirty": dirty,
           "machine": machine_info(), "command": command, "K": cfg.n_subgoals, "h": cfg.h,
           "plan_length": cfg.plan_length, "val_seed": val_seed, "val_episodes": val_episodes,
           "test_seed": test_seed, "test_episodes": test_episodes, "slacks": list(slacks),
           "selection_rule": "best validation success, ties to the higher mean D4RL",
           "expert_steps": [[list(c), int(n)] for c, n in steps.items()],
           "expert_seconds": time.perf_counter() - t0, "validation": []}

    def scores(planner, seed, episodes):
        return evaluate(planner, cfg.env_id, episodes=episodes, seed=seed, reference=False, progress=progress)

    res["validation"].append(_record(scores(fixed, val_seed, val_episodes), "fixed length", None))
    for rho in slacks:
        res["validation"].append(_record(scores(OracleLength(fixed, steps, rho), val_seed, val_episodes),
                                         "oracle length", float(rho)))
    oracle_val = res["validation"][1:]
    best = max(range(len(oracle_val)), key=lambda k: (float(np.mean(oracle_val[k]["success"])),
                                                      float(np.mean(oracle_val[k]["d4rl"])), -k))
    res["chosen_slack"] = oracle_val[best]["setting"]
    res["test"] = [_record(scores(fixed, test_seed, test_episodes), "fixed length", None),
                   _record(scores(OracleLength(fixed, steps, res["chosen_slack"]), test_seed, test_episodes),
                           "oracle length", res["chosen_slack"])]
    if out is not None:
        write_json_atomic(out, jsonable(res))
    return res


def table(res) -> str:
    """The validation rows and the paired test comparison of a :func:`run` result (or its file)."""
    if isinstance(res, (str, Path)):
        res = json.loads(Path(res).read_text())
    lines = [f"{res['maze']}: K = {res['K']} (L = {res['plan_length']}), validation seeds from {res['val_seed']} "
             f"({res['val_episodes']}), test seeds from {res['test_seed']} ({res['test_episodes']})",
             f"{'planner':16s} {'slack':>6s} {'success':>8s} {'D4RL':>7s} {'mean K':>7s}"]
    for part in ("validation", "test"):
        lines.append(f"-- {part}")
        for r in res[part]:
            rho = "-" if r["setting"] is None else f"{r['setting']:.2f}"
            lines.append(f"{r['name']:16s} {rho:>6s} {np.mean(r['success']):8.3f} {np.mean(r['d4rl']):7.1f} "
                         f"{np.mean(r['n_subgoals']):7.2f}")
    f, o = res["test"]
    for what in ("success", "d4rl"):
        d = paired_difference(o[what], f[what])
        lines.append(f"test, oracle - fixed, {what}: {d['mean']:+.3f} ± {d['se'] or float('nan'):.3f}")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--maze", default="large", choices=sorted(GOAL_CELLS))
    ap.add_argument("--candidate", default=None, help="a recipe.CANDIDATES name (default: the registered bhd-<maze>)")
    ap.add_argument("--slacks", type=float, nargs="+", default=list(SLACKS))
    ap.add_argument("--val-episodes", type=int, default=100)
    ap.add_argument("--test-episodes", type=int, default=200)
    ap.add_argument("--budget", default="default")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    out = a.out or REPO_ROOT / "results" / f"horizon-{a.budget}-{a.maze}.json"
    res = run(a.maze, candidate=a.candidate, slacks=a.slacks, val_episodes=a.val_episodes,
              test_episodes=a.test_episodes, budget=a.budget, out=out, progress=True,
              command="python -m chdlite.horizon " + " ".join(sys.argv[1:] if argv is None else argv))
    print(table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
