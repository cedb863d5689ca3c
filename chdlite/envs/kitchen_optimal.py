"""The optimal plan of a kitchen problem: A* over (state, finished sub-tasks).

Its length is the normaliser of the paper's Fig. 5 (steps per sub-task against the optimum).
The search needs an admissible bound on the actions still needed, :func:`lower_bound`; with it,
A* expands only states whose cost plus bound stays under the optimum. (Breadth-first search
over the same space would have to hold every state nearer than the optimum: the rows alone
allow 2 * 10^7 value combinations.)
"""
from __future__ import annotations

import heapq
from typing import List, Tuple

import numpy as np

from chdlite.envs import kitchen_domain as kd
from chdlite.envs.kitchen import N_SUBGOALS, Problem, subtask_holds


def lower_bound(state, mask: int, goal) -> int:
    """An admissible (and consistent) estimate of the actions still needed, for A*.

    Every action is one of: a pick or place of one object, a door opened, a switch turned,
    a sprinkle, a scoop. Each term below counts actions of one kind that no plan finishing the
    unfinished sub-tasks (``mask`` bit k set = sub-task k finished) can avoid, so their sum never
    exceeds the true remainder; ``tests/test_kitchen.py`` checks consistency on random states."""
    v = lambda row: kd.value(state, row)
    g = lambda row: kd.value(goal, row)
    left = [not (mask >> k) & 1 for k in range(N_SUBGOALS)]
    wash, in_pot, salt, pepper, fill, on_stove, cook, bowl, lid, serve = left
    held = kd.held(state)
    grab = lambda obj: 0 if held == obj else 1          # a pick, unless it is already in the hand
    cooked = v("ChickenState") == "Cooked"
    need = 0
    # seasoning: a sprinkle per missing spice, the shaker picked (if not held) and put back
    for todo, shaker, spice in ((salt, "Salt", ("Salted", "Seasoned")), (pepper, "Pepper", ("Peppered", "Seasoned"))):
        if todo:
            if v("Seasoning") not in spice:
                need += 1 + grab(shaker) + 1
            elif v(shaker) != g(shaker):
                need += grab(shaker) + 1
    if serve and v("Chicken") != "InBowl":
        need += 1                                          # the scoop
    # the faucet: on (if off) and off again, while washing or filling is owed
    if (wash and v("ChickenState") == "Raw") or (fill and v("PotWater") == "Empty"):
        need += 2 if v("Faucet") == "Off" else 1
    elif (wash or fill) and v("Faucet") == "On":
        need += 1
    # the stove knob likewise for cooking
    if cook and not cooked:
        need += 2 if v("StoveKnob") == "Off" else 1
    elif cook and v("StoveKnob") == "On":
        need += 1
    # the chicken: to the sink (if raw), then into the pot (if it still has to be cooked there)
    chicken_to_pot = (in_pot or (cook and not cooked)) and v("Chicken") != "InPot"
    if v("ChickenState") == "Raw":
        need += (0 if v("Chicken") == "Sink" else grab("Chicken") + 1) + 2
    elif chicken_to_pot:
        need += grab("Chicken") + 1
    # the pot: to the sink (if empty), then to the stove (if it must stand or cook there)
    needs_stove = on_stove or (cook and not cooked)
    if v("PotWater") == "Empty":
        need += (0 if v("Pot") == "Sink" else grab("Pot") + 1) + (2 if needs_stove else 0)
    elif needs_stove and v("Pot") != "Stove":
        need += grab("Pot") + 1
    if needs_stove and v("Kettle") in ("Stove", "Hand"):
        need += grab("Kettle") + 1                         # the kettle off the stove, or out of the hand
    # the lid: on the pot to cook, then to its place
    if lid:
        if not cooked:
            need += (0 if v("Lid") == "OnPot" else grab("Lid") + 1) + 2
        elif v("Lid") != g("Lid"):
            need += grab("Lid") + 1
    elif cook and not cooked and v("Lid") != "OnPot":
        need += grab("Lid") + 1
    # the bowl: to its place
    if (bowl or serve) and v("Bowl") != g("Bowl"):
        need += grab("Bowl") + 1
    # doors: one opening for each closed container that something must leave or enter
    for door in kd.CONTAINERS:
        if v(door) == "Closed" and _must_pass(state, goal, door, left, cooked):
            need += 1
    return need


def _must_pass(state, goal, door, left, cooked) -> bool:
    wash, in_pot, salt, pepper, fill, on_stove, cook, bowl, lid, serve = left
    v = lambda row: kd.value(state, row)
    inside = [o for o in kd.MOVABLE if v(o) == door]
    moving = {"Chicken": v("ChickenState") == "Raw" or in_pot or (cook and not cooked) or serve,
              "Pot": v("PotWater") == "Empty" or on_stove or (cook and not cooked),
              "Lid": lid or (cook and not cooked), "Bowl": bowl or serve,
              "Salt": salt, "Pepper": pepper, "Kettle": False}
    if any(moving[o] for o in inside):
        return True
    return any(todo and kd.value(goal, o) == door and v(o) != door
               for todo, o in ((salt, "Salt"), (pepper, "Pepper"), (lid, "Lid")))


def optimal_plan(problem: Problem) -> List[Tuple[str, str]]:
    """A shortest action sequence that finishes all ten sub-tasks (A* with :func:`lower_bound`).

    Doors may be left open and the kettle anywhere: only the ten sub-tasks count, so the optimum
    can be shorter than any tidy demonstration."""
    actions = kd.grounded_actions()
    goal = np.asarray(problem.goal)
    full = (1 << N_SUBGOALS) - 1
    bits = 1 << np.arange(N_SUBGOALS)
    start = (tuple(problem.initial), 0)
    best = {start: 0}
    parent = {start: None}
    frontier = [(lower_bound(problem.initial, 0, goal), 0, start)]
    while frontier:
        _, cost, node = heapq.heappop(frontier)
        if cost > best[node]:
            continue
        s, mask = node
        if mask == full:
            plan = []
            while parent[node] is not None:
                node, a = parent[node]
                plan.append(a)
            return plan[::-1]
        for a in actions:
            nxt, why = kd.apply(s, *a)
            if why is not None:
                continue
            m = mask | int(np.dot(subtask_holds(nxt, goal), bits))
            child = (tuple(int(x) for x in nxt), m)
            if cost + 1 < best.get(child, 1 << 30):
                best[child] = cost + 1
                parent[child] = (node, a)
                heapq.heappush(frontier, (cost + 1 + lower_bound(nxt, m, goal), cost + 1, child))
    raise ValueError("no plan finishes all ten sub-tasks from this initial state")
