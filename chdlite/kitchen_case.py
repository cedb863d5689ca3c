"""One drawn case for chapter 07: an LL segment that cannot reach its subgoal, and what the
coupling does about it.

    python -m chdlite.kitchen_case --setting easy-single --planner chd-hlx0 --out results/kitchen-case-default.json

BHD's HL never sees the LL, so a subgoal its LL cannot reach stays where the HL put it. CHD's HL
is moved, at every round, by the gradient of the segment classifier (Eqs. 10-11), which scores
how well each LL segment reaches its subgoal. With ``lambda_g = 0`` that feedback is off and,
from the same noise, CHD's subgoal chain is exactly BHD's unguided one (``hierarchy.Noise``), so
the difference between the two chains is what the feedback did.

The command plans validation problems (seeds from ``kitchen_results.VAL_SEED``, never test ones)
with CHD at a scale ``lambda`` (default: the one the results file chose) and with the feedback
switched off, and keeps the first problem where the feedback-off plan has a segment that does not
reach its subgoal (the simulator's reward, ``KitchenDomain.segment_reward``) and CHD's plan has
fewer such segments. It records both subgoal chains (tokens at every level), the segments'
rewards and what executing each plan completes; it also counts, over all problems it looked at,
the unreached segments of each plan (paired), so the case can be read against the rate.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from chdlite.cache import plain
from chdlite.configs import resolve_budget
from chdlite.kitchen_eval import execute
from chdlite.kitchen_results import VAL_SEED, test_problems, train_planner
from chdlite.records import git_state, paired_difference, write_json_atomic


def segment_rewards(domain, plan) -> np.ndarray:
    """[N] the simulator's reward of each planned segment against its own subgoals: segment i run
    from subgoal i towards subgoal i + 1 (-k: arrives after k actions; -(h + 1): does not)."""
    sub, segs = plan.subgoals, plan.info["segments"]
    return np.array([domain.segment_reward(sub[i], sub[i + 1], segs[i]) for i in range(len(segs))])


def unreached(domain, plan) -> int:
    """How many segments of a plan do not reach their subgoal."""
    return int((segment_rewards(domain, plan) <= -(domain.h + 1)).sum())


def find_case(chd, setting: str, scale: float, n_problems: int) -> dict:
    """Plan ``n_problems`` validation problems of ``setting`` with the kitchen CHD planner ``chd``,
    feedback on (lambda_g = lambda_x = ``scale``) and off (lambda_g = 0); see the module docstring."""
    difficulty, task = setting.split("-")
    coupled = chd.with_options(lambda_g=scale, lambda_x=scale)
    off = chd.with_options(lambda_g=0.0, lambda_x=scale)            # the LL -> HL feedback switched off
    dom = chd.domain
    counts, case = {"coupled": [], "feedback_off": []}, None
    for k, p in enumerate(test_problems(task, n_problems, seed=VAL_SEED)):
        plans = {name: q.plan(p.initial, p.goal, seed=k, return_frames=True)
                 for name, q in (("coupled", coupled), ("feedback_off", off))}
        r = {name: segment_rewards(dom, pl) for name, pl in plans.items()}
        miss = {name: int((v <= -(dom.h + 1)).sum()) for name, v in r.items()}
        for name in counts:
            counts[name].append(miss[name])
        if case is None and miss["feedback_off"] > 0 and miss["coupled"] < miss["feedback_off"]:
            frames = {name: pl.info["subgoal_frames"] for name, pl in plans.items()}
            moved = (frames["coupled"] != frames["feedback_off"]).any(axis=(2, 3))      # [T+1, K]
            case = {"problem_index": k, "problem_seed": VAL_SEED + k, "initial": list(p.initial), "goal": list(p.goal),
                    "subgoal_frames": {n: f.tolist() for n, f in frames.items()},
                    "moved": moved.tolist(),
                    "segments": {n: pl.info["segments"].tolist() for n, pl in plans.items()},
                    "segment_rewards": {n: v.tolist() for n, v in r.items()},
                    "completed": {n: execute(p, pl.actions, difficulty).completed for n, pl in plans.items()}}
    n = len(counts["coupled"])
    summary = {name: {"mean": float(np.mean(v)), "se": float(np.std(v, ddof=1) / math.sqrt(n))}
               for name, v in counts.items()}
    return {"setting": setting, "lambda": scale, "budget": chd.cfg.budget, "problems": n, "val_seed": VAL_SEED,
            "config": plain(chd.cfg, strict=False), "unreached_segments": counts, "summary": summary,
            "paired": paired_difference(counts["coupled"], counts["feedback_off"]), "case": case}


def chosen_scale(results_path: Path, setting: str, planner: str = "chd") -> float:
    """A CHD planner's guidance scale as the results file chose it on validation problems."""
    res = json.loads(results_path.read_text())
    return float(res["settings"][setting]["planners"][planner]["guidance"]["lambda_g"])


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m chdlite.kitchen_case", description=__doc__.splitlines()[0])
    ap.add_argument("--setting", default="easy-single")
    ap.add_argument("--planner", default="chd", choices=("chd", "chd-hlx0"),
                    help="the paper's CHD, or the book's variant (BHD's LL fed the HL's clean estimate)")
    ap.add_argument("--scale", type=float, default=None, help="CHD's lambda (default: the results file's choice)")
    ap.add_argument("--results", type=Path, default=Path("results/kitchen-diffusion-default.json"))
    ap.add_argument("--problems", type=int, default=40)
    ap.add_argument("--budget", default=None)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    scale = args.scale if args.scale is not None else chosen_scale(args.results, args.setting, args.planner)
    difficulty, task = args.setting.split("-")
    chd = train_planner(args.planner, difficulty, task, resolve_budget(args.budget), progress=True).planner
    out = find_case(chd, args.setting, scale, args.problems)
    out["planner"] = args.planner
    out["commit"], out["dirty"] = git_state()
    out["command"] = ["python -m chdlite.kitchen_case"] + list(argv if argv is not None else __import__("sys").argv[1:])
    write_json_atomic(args.out, out)
    s = out["summary"]
    print(f"unreached segments per plan: coupled {s['coupled']['mean']:.2f} ± {s['coupled']['se']:.2f}, "
          f"feedback off {s['feedback_off']['mean']:.2f} ± {s['feedback_off']['se']:.2f} ({out['problems']} problems)")
    print("case:", "none found" if out["case"] is None else f"validation problem {out['case']['problem_index']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
