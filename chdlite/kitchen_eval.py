"""Executing a kitchen plan and scoring it: completed sub-tasks (Table 1), steps per sub-task
against the optimal plan (Fig. 5), infeasible actions and repetition traps.

A plan is a sequence of (motion, target) token pairs. It is executed from the problem's initial
state until the first ``[PAD]`` or ``[EOS]`` in the motion slot (the plan's end), the first
infeasible action (the plan cannot go on: the paper's planners hand their actions to a solver
that fails there), or the episode's cap (100 / 120 / 140 actions).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from chdlite.envs import kitchen_domain as kd
from chdlite.envs.kitchen import N_SUBGOALS, SETTINGS, Problem, run_actions

END_IDS = (kd.TOKEN_ID["[PAD]"], kd.TOKEN_ID["[EOS]"])


@dataclass
class Execution:
    """What executing one plan did.

    ``finished[k]`` is the action count at which sub-task k finished (-1: never); ``executed`` the
    actions carried out; ``infeasible`` the reason execution stopped early (None if it did not);
    ``repetition`` the repeated block of actions if the plan fell into a repetition trap."""
    finished: np.ndarray
    executed: int
    infeasible: Optional[str]
    repetition: Optional[Tuple[Tuple[str, str], ...]]
    final_state: np.ndarray

    @property
    def completed(self) -> int:
        return int((self.finished >= 0).sum())


def repetition_trap(actions, max_block: int = 4, repeats: int = 3):
    """The first block of 1..``max_block`` actions that occurs ``repeats`` times back to back, or None.

    ``actions`` is a list of (motion, target) pairs. A demonstration's redundant behaviours are
    single open-close or pick-place pairs, so three repeats in a row mark a loop, not a detour."""
    a = [tuple(x) for x in actions]
    for start in range(len(a)):
        for size in range(1, max_block + 1):
            end = start + size * repeats
            if end > len(a):
                break
            block = a[start:start + size]
            if all(a[start + r * size:start + (r + 1) * size] == block for r in range(1, repeats)):
                return tuple(block)
    return None


def execute(problem: Problem, plan_tokens, difficulty: str) -> Execution:
    """Execute ``plan_tokens`` [L, 2] (token ids) on ``problem`` (see the module docstring)."""
    if difficulty not in SETTINGS:
        raise ValueError(f"difficulty must be one of {list(SETTINGS)}, got {difficulty!r}")
    a = np.asarray(plan_tokens)
    if a.ndim != 2 or a.shape[1] != 2 or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"a plan is integer token ids of shape [L, 2], got {a.dtype} {list(a.shape)}")
    words = []
    for row in a[: SETTINGS[difficulty]["episode_steps"]]:
        if int(row[0]) in END_IDS:
            break
        words.append(kd.decode_action(row))
    states, finished, stopped_at, why = run_actions(problem, words)
    executed = len(states) - 1
    return Execution(finished, executed, why, repetition_trap(words[:executed]), states[-1])


def normalized_cumulative_steps(finished: np.ndarray, optimal_finished: np.ndarray) -> np.ndarray:
    """Fig. 5's quantity for one episode: for the j-th sub-task to finish (j = 1..10, in the order
    they finished), the actions spent until then over the optimal plan's actions until its own
    j-th completion; NaN where fewer than j sub-tasks finished."""
    f = np.sort(finished[finished >= 0])
    opt = np.sort(np.asarray(optimal_finished))
    if (opt < 0).any():
        raise ValueError("the optimal plan must finish every sub-task")
    out = np.full(N_SUBGOALS, np.nan)
    out[: len(f)] = f / opt[: len(f)]
    return out
