"""The check of exercise 4: a sweep of the HL guidance scale lambda^g (Eq. (10)), written by the
learner, checked on :class:`FakeSweepPlanner` (a duck-typed planner that plans in a second).
Like :mod:`chdlite.exercises`, a check never raises on a wrong answer.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from chdlite.checks import CheckResult, call as _call, fail as _fail, guarded as _guarded, ok as _ok

__all__ = ["FakeSweepPlanner", "check_lambda_sweep"]


UMAZE = "chdlite/PymunkMaze-UMaze-v0"


class FakeSweepPlanner:
    """A duck-typed stand-in for a CHD planner, for checking a lambda sweep in a second.

    * ``with_options(**kw)`` returns a copy with the given sampling fields (it remembers
      ``lambda_g``); unknown fields raise TypeError, as :meth:`HierPlanner.with_options` does.
    * ``plan(obs, goal_xy, seed)`` returns a valid :class:`chdlite.Plan`: a straight line of
      ``horizon`` states from ``obs`` to the goal, ``info = {"lambda_g": ..., "seed": ...}``.

    All copies share ``calls``, a list of ``(lambda_g, seed)`` for every plan made."""

    def __init__(self, lambda_g: float = 1.0, horizon: int = 40, calls: Optional[list] = None):
        self.lambda_g = lambda_g
        self.horizon = horizon
        self.calls = [] if calls is None else calls

    def with_options(self, *, progress: bool = False, **kw) -> "FakeSweepPlanner":
        from chdlite.hier_configs import HierConfig

        bad = set(kw) - set(HierConfig.SAMPLING_FIELDS)
        if bad:
            raise TypeError(f"with_options changes sampling fields only, not {sorted(bad)}")
        return FakeSweepPlanner(kw.get("lambda_g", self.lambda_g), self.horizon, self.calls)

    def plan(self, obs, goal_xy, seed: int = 0):
        from chdlite.planners.base import Plan, check_plan_inputs

        obs, goal_xy = check_plan_inputs(obs, goal_xy)
        goal = np.array([goal_xy[0], goal_xy[1], 0.0, 0.0])
        states = np.linspace(obs, goal, self.horizon)
        self.calls.append((self.lambda_g, int(seed)))
        return Plan(states=states, actions=np.zeros((self.horizon, 2)),
                    info={"lambda_g": self.lambda_g, "seed": int(seed)})


@_guarded
def check_lambda_sweep(fn) -> CheckResult:
    """Check ``fn(planner, lambdas, env_id, episodes, seed) -> {float(lambda): Scores}`` on a
    :class:`FakeSweepPlanner`: one Scores per lambda^g (Eq. (10)'s guidance scale),
    each made by ``planner.with_options(lambda_g=lam)``, all on the SAME seeded episodes
    (paired), with the requested env, episode count and ``reference=False``."""
    from chdlite.evaluation import Scores

    base_lambda, lambdas, episodes, seed = 1.0, [0.0, 0.5, 2.0], 3, 11
    planner = FakeSweepPlanner(lambda_g=base_lambda)
    out = _call(fn, planner, list(lambdas), UMAZE, episodes, seed)
    if not isinstance(out, dict):
        return _fail(f"lambda_sweep must return a dict {{lambda: Scores}}, got {type(out).__name__}")
    try:
        keys = {float(k): v for k, v in out.items()}
    except (TypeError, ValueError):
        return _fail(f"the dict's keys must be the lambdas (floats), got {list(out)}")
    want = [float(x) for x in lambdas]
    missing, extra = [x for x in want if x not in keys], [k for k in keys if k not in want]
    if missing or extra:
        return _fail(f"the dict's keys must be exactly the lambdas {want}; missing {missing}, unexpected {extra}")
    if planner.lambda_g != base_lambda:
        return _fail("the sweep changed the planner it was given (planner.lambda_g); use "
                     "planner.with_options(lambda_g=lam), which returns a new planner")
    expected_seeds = list(range(seed, seed + episodes))
    first = None
    for lam in want:
        s = keys[lam]
        if not isinstance(s, Scores):
            return _fail(f"lambda_g={lam}: expected a chdlite.evaluation.Scores (what chdlite.evaluate "
                         f"returns), got {type(s).__name__}")
        if s.env_id != UMAZE:
            return _fail(f"lambda_g={lam} was evaluated on {s.env_id!r}, not the env_id passed in ({UMAZE!r})")
        if len(s.returns) != episodes:
            return _fail(f"lambda_g={lam} has {len(s.returns)} episodes; {episodes} were asked for")
        used = sorted({(ep.plan.info.get("lambda_g") if ep.plan is not None else None) for ep in s.episodes},
                      key=repr)
        if used != [lam]:
            hint = (" (the planner's own setting: did you evaluate `planner` instead of "
                    "planner.with_options(lambda_g=lam)?)" if used == [base_lambda] else "")
            return _fail(f"the Scores under key {lam} were made by a planner with lambda_g = "
                         f"{used[0] if len(used) == 1 else used}{hint}")
        seeds = [ep.seed for ep in s.episodes]
        if seeds != expected_seeds:
            return _fail(f"lambda_g={lam} was evaluated on episode seeds {seeds}, not {expected_seeds}: use the "
                         f"seed passed in ({seed}) for EVERY lambda, so that all lambdas see the same starts, "
                         f"goals and noise (a paired comparison)")
        if first is None:
            first = s
        elif not (np.array_equal(s.start_cells, first.start_cells)
                  and np.array_equal(s.goal_cells, first.goal_cells)):
            return _fail(f"lambda_g={lam} saw other start / goal cells than lambda_g={want[0]}: the episodes "
                         f"must be the same for every lambda (paired)")
        if s.ref_random is not None:
            return _fail("pass reference=False to chdlite.evaluate: the random / expert reference "
                         "returns are not needed for a sweep and cost two extra rollouts per episode")
    plan_seeds = sorted(sd for _, sd in planner.calls)
    if plan_seeds != sorted(expected_seeds * len(want)):
        return _fail(f"the planner was asked for {len(planner.calls)} plans; a sweep of {len(want)} lambdas x "
                     f"{episodes} episodes makes {len(want) * episodes}")
    return _ok(f"lambda_sweep evaluates each of {len(want)} lambdas with planner.with_options(lambda_g=lam) "
               f"on the same {episodes} seeded episodes (paired).")
