"""Demonstrations for the toy kitchen, and the optimal reference plan they are measured against.

A demonstration is made in two passes:

1. **Scripted routines**, one per sub-task, in a random order that respects what must come
   first (wash before the chicken goes into the pot; the pot filled and the chicken in it before
   cooking; cooking before the lid comes off and the meal is served). Each routine reads the
   current state and does what it needs: opens the door in the way, clears the stove of the
   kettle, moves the pot out of the sink, and closes what it opened.
2. **Redundant behaviours**: at every point where the hand is empty, with probability
   ``SETTINGS[d]["redundancy"]`` (again and again, geometrically), one behaviour that changes
   nothing is inserted: open-and-close a door, pick-and-put-back an object, or carry an object to
   another surface and back; never the same behaviour twice in a row (three in a row is what
   ``chdlite.kitchen_eval.repetition_trap`` calls a loop). A behaviour is only kept if the segment it lands in (the actions
   between two sub-task completions) stays within the LL horizon of the setting, and the whole
   demonstration within the flat planners' horizon.

The paper says at most 10 actions per sub-task and gives LL horizons of 10 / 12 / 14 with mean
demonstration lengths of 50 / 70 / 90; with ten sub-tasks a mean of 90 needs more than 9 actions
per segment, so we cap a segment at the LL horizon, not at 10.

The optimal plan a demonstration is measured against is in :mod:`chdlite.envs.kitchen_optimal`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Tuple

import numpy as np

from chdlite.envs import kitchen_domain as kd
from chdlite.envs.kitchen import N_SUBGOALS, SETTINGS, Problem, run_actions, sample_problem, subtask_holds

# sub-task index -> the sub-tasks that must be finished before its routine runs
_AFTER = {0: (), 1: (0,), 2: (1,), 3: (1,), 4: (), 5: (), 6: (0, 1, 4), 7: (), 8: (6,), 9: (2, 3, 6, 7, 8)}


@dataclass
class Demonstration:
    """One demonstration: the problem, its actions and the states they pass through.

    ============  ============  =================================================
    Field         Shape         Meaning
    ============  ============  =================================================
    ``actions``   [L, 2] int    (motion, target) token ids
    ``states``    [L + 1, 14]   value indices, ``states[0]`` the initial state
    ``finished``  [10] int      the action count at which each sub-task finished
    ============  ============  =================================================
    """
    problem: Problem
    actions: np.ndarray
    states: np.ndarray
    finished: np.ndarray

    def __len__(self) -> int:
        return len(self.actions)

    def segment_bounds(self) -> List[Tuple[int, int]]:
        """(start, end) action indices of the ten segments, in the order sub-tasks finished."""
        ends = np.sort(self.finished)
        starts = np.concatenate([[0], ends[:-1]])
        return [(int(a), int(b)) for a, b in zip(starts, ends)]


class _Recorder:
    def __init__(self, problem: Problem):
        self.problem = problem
        self.state = np.array(problem.initial, dtype=np.int64)
        self.actions: List[Tuple[str, str]] = []

    def do(self, motion, target):
        nxt, why = kd.apply(self.state, motion, target)
        if why is not None:
            raise RuntimeError(f"demonstration script bug: {motion} {target} is infeasible ({why}) in\n"
                               f"{kd.state_text(self.state)}")
        self.state = nxt
        self.actions.append((motion, target))

    def at(self, row):
        return kd.value(self.state, row)

    def goal(self, row):
        return kd.value(self.problem.goal, row)

    def move(self, obj, place):
        """Carry ``obj`` to ``place``, opening (and afterwards closing) any door in the way."""
        opened = []
        source = self.at("Pot") if self.at(obj) == "InPot" else self.at(obj)
        for door in dict.fromkeys((source, place)):
            if door in kd.CONTAINERS and self.at(door) == "Closed":
                self.do("Open", door)
                opened.append(door)
        self.do("Pick", obj)
        self.do("Place", place)
        for door in opened:
            self.do("Close", door)

    def clear(self, place, keep=()):
        """Move whatever stands in the one-item ``place`` to the counter."""
        for obj in kd.MOVABLE:
            if self.at(obj) == place and obj not in keep:
                self.move(obj, self.goal("Kettle") if obj == "Kettle" else "Counter")

    def pot_out(self):
        if self.at("Pot") in kd.CONTAINERS:
            self.move("Pot", "Counter")

    def lid_off(self):
        if self.at("Lid") == "OnPot":
            self.move("Lid", self.goal("Lid"))


def _routine(r: _Recorder, k: int) -> None:
    if k == 0:                                   # wash chicken
        r.clear("Sink")
        r.move("Chicken", "Sink")
        r.do("TurnOn", "Faucet")
        r.do("TurnOff", "Faucet")
    elif k == 1:                                 # chicken in pot
        r.pot_out()
        r.lid_off()
        r.move("Chicken", "Pot")
    elif k in (2, 3):                            # salt / pepper, then the shaker to its place
        shaker = "Salt" if k == 2 else "Pepper"
        r.pot_out()
        r.lid_off()
        src, dst = r.at(shaker), r.goal(shaker)
        for door in {src, dst} & set(kd.CONTAINERS):
            if r.at(door) == "Closed":
                r.do("Open", door)
        r.do("Pick", shaker)
        r.do("Sprinkle", "Pot")
        r.do("Place", dst)
        for door in {src, dst} & set(kd.CONTAINERS):
            r.do("Close", door)
    elif k == 4:                                 # fill pot
        r.clear("Sink", keep=("Pot",))
        if r.at("Pot") != "Sink":
            r.move("Pot", "Sink")
        r.do("TurnOn", "Faucet")
        r.do("TurnOff", "Faucet")
    elif k in (5, 6):                            # pot on stove; cook
        r.clear("Stove", keep=("Pot",))
        if r.at("Pot") != "Stove":
            r.move("Pot", "Stove")
        if k == 6:
            if r.at("Lid") != "OnPot":
                r.move("Lid", "Pot")
            r.do("TurnOn", "StoveKnob")
            r.do("TurnOff", "StoveKnob")
    elif k == 7:                                 # bowl to its place
        r.move("Bowl", r.goal("Bowl"))
    elif k == 8:                                 # lid to its place
        r.move("Lid", r.goal("Lid"))
    elif k == 9:                                 # serve
        r.do("Scoop", "Bowl")


def _redundant(state, rng) -> List[Tuple[str, str]]:
    """One behaviour that leaves ``state`` as it was (hand empty), or [] if the draw fails."""
    kind = int(rng.integers(3))
    if kind == 0:
        door = kd.DOORS[int(rng.integers(2))]
        return [("Open", door), ("Close", door)] if kd.value(state, door) == "Closed" else \
            [("Close", door), ("Open", door)]
    obj = kd.MOVABLE[int(rng.integers(len(kd.MOVABLE)))]
    where = kd.value(state, obj)
    back = {"InPot": "Pot", "OnPot": "Pot"}.get(where, where)
    if back not in kd.PLACES + ("Pot",):
        return []
    if kind == 1:
        return [("Pick", obj), ("Place", back)]
    other = "Table" if where != "Table" else "Counter"
    return [("Pick", obj), ("Place", other), ("Pick", obj), ("Place", back)]


def demonstrate(problem: Problem, difficulty: str, rng: np.random.Generator) -> Demonstration:
    """One scripted, padded-out demonstration of ``problem`` (see the module docstring)."""
    if difficulty not in SETTINGS:
        raise ValueError(f"difficulty must be one of {list(SETTINGS)}, got {difficulty!r}")
    r = _Recorder(problem)
    done = np.zeros(N_SUBGOALS, dtype=bool)
    while not done.all():
        ready = [k for k in range(N_SUBGOALS) if not done[k] and all(done[j] for j in _AFTER[k])]
        k = ready[int(rng.integers(len(ready)))]
        if not subtask_holds(r.state, problem.goal)[k]:
            _routine(r, k)
        done[k] = True
        done |= _finished_so_far(problem, r.actions)
    base = r.actions
    states, finished, bad, _ = run_actions(problem, base)
    if bad >= 0 or (finished < 0).any() or not np.array_equal(states[-1], problem.goal):
        raise RuntimeError("demonstration script bug: the scripted plan does not reach the terminal state")
    cap, p = SETTINGS[difficulty]["ll_horizon"], SETTINGS[difficulty]["redundancy"]
    seg_of = np.searchsorted(np.sort(finished), np.arange(len(base)), side="right")  # segment of action i
    seg_len = np.bincount(seg_of, minlength=N_SUBGOALS)
    if seg_len.max() > cap:
        raise RuntimeError(f"a scripted segment has {seg_len.max()} actions, more than the cap {cap}")
    flat, total = SETTINGS[difficulty]["flat_horizon"], len(base)   # the flat planners' horizon
    out: List[Tuple[str, str]] = []
    for i, act in enumerate(base):
        s = states[i]
        finished_before = (finished >= 0) & (finished <= i)
        if kd.held(s) is None:
            last = None
            while rng.random() < p:
                extra = _redundant(s, rng)
                fits = bool(extra) and seg_len[seg_of[i]] + len(extra) <= cap and total + len(extra) <= flat
                if fits and extra != last and _changes_nothing(s, extra, problem.goal, finished_before):
                    out.extend(extra)
                    seg_len[seg_of[i]] += len(extra)
                    total += len(extra)
                    last = extra
        out.append(act)
    states, finished, bad, _ = run_actions(problem, out)
    if bad >= 0 or not np.array_equal(states[-1], problem.goal):
        raise RuntimeError("demonstration script bug: a redundant behaviour changed the demonstration's outcome")
    ids = np.array([kd.action_tokens(m, t) for m, t in out], dtype=np.int64)
    return Demonstration(problem, ids, states, finished)


def _changes_nothing(state, actions, goal, finished_before) -> bool:
    """True if ``actions`` are feasible, end in ``state`` and finish no sub-task on the way."""
    s = state
    for m, t in actions:
        s, why = kd.apply(s, m, t)
        if why is not None or (subtask_holds(s, goal) & ~finished_before).any():
            return False
    return bool(np.array_equal(s, state))


def _finished_so_far(problem, actions) -> np.ndarray:
    return run_actions(problem, actions).finished >= 0


def demonstrations(difficulty: str, task: str, n: int, seed: int) -> List[Demonstration]:
    """``n`` demonstrations, problem k drawn from ``default_rng(seed + k)``."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    out = []
    for k in range(int(n)):
        rng = np.random.default_rng(seed + k)
        out.append(demonstrate(sample_problem(rng, task), difficulty, rng))
    return out


def replay(demo: Demonstration) -> np.ndarray:
    """Execute a demonstration's tokens afresh; the states it passes through [L + 1, 14].

    Raises ValueError if an action is infeasible or it does not end in the terminal state."""
    actions = [kd.decode_action(a) for a in demo.actions]
    states, finished, bad, _ = run_actions(demo.problem, actions)
    if bad >= 0:
        raise ValueError(f"action {int(bad)} {actions[int(bad)]} is infeasible")
    if not np.array_equal(states[-1], demo.problem.goal):
        raise ValueError("the demonstration does not end in its terminal state")
    return states
