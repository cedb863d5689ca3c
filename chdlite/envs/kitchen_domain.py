"""The toy symbolic kitchen's rules, written once as tables, and the one interpreter of them.

A state is the paper's ``s = [(Object, Position)_n]`` (App. E.2): one row per object in the
fixed order :data:`ROWS`, each row an (object token, value token) pair. Values are places for
movable things, ``Open``/``Closed`` or ``On``/``Off`` for articulated ones, and the progress of
the meal for three bookkeeping rows. An action is a ``(Motion, Target)`` token pair.

Everything the simulator knows is in four tables, read by :func:`apply` and nothing else:

* :data:`ROWS`: each row's allowed values;
* :data:`SCHEMAS`: per motion, its targets, its preconditions (named predicates from
  :data:`PREDICATES`, each with the reason printed when it fails) and its effect;
* :data:`DERIVED`: what the world does by itself after each action (running water washes what
  is in the sink, a lidded full pot on a lit stove cooks);
* :data:`SUBTASKS` (in ``chdlite.envs.kitchen``): the ten goal conditions of "cook a meal".

The robot has one arm (the paper's real-robot setting, App. F): it holds at most one thing, and
opening, closing and switching need the hand empty. :func:`describe_rules` prints the same tables for
the chapter. (A PDDL file and the ``pddl`` parser were the alternative; that package pins
``lark<1.2``, which breaks JupyterLab's own dependencies, so the rules stay Python tables.)
"""
from __future__ import annotations

from typing import Dict, List, Optional, Tuple

import numpy as np

# ---------------------------------------------------------------- rows and vocabulary
PLACES = ("Fridge", "Cabinet", "Counter", "Table", "Sink", "Stove")
CONTAINERS = ("Fridge", "Cabinet")           # closed ones hide what is inside
CAPACITY_ONE = ("Sink", "Stove")             # one item each
ROWS: Dict[str, Tuple[str, ...]] = {
    # movable objects: where they are
    "Chicken": ("Fridge", "Counter", "Table", "Sink", "InPot", "InBowl", "Hand"),
    "Pot": ("Cabinet", "Counter", "Table", "Sink", "Stove", "Hand"),
    "Lid": ("Cabinet", "Counter", "Table", "OnPot", "Hand"),
    "Bowl": ("Cabinet", "Counter", "Table", "Hand"),
    "Salt": ("Cabinet", "Counter", "Table", "Hand"),
    "Pepper": ("Cabinet", "Counter", "Table", "Hand"),
    "Kettle": ("Counter", "Table", "Stove", "Hand"),
    # articulated objects
    "Fridge": ("Closed", "Open"),
    "Cabinet": ("Closed", "Open"),
    "Faucet": ("Off", "On"),
    "StoveKnob": ("Off", "On"),
    # progress of the meal
    "ChickenState": ("Raw", "Washed", "Cooked"),
    "PotWater": ("Empty", "Full"),
    "Seasoning": ("Plain", "Salted", "Peppered", "Seasoned"),
}
ROW_NAMES = tuple(ROWS)
N_ROWS = len(ROW_NAMES)
ROW_INDEX = {r: i for i, r in enumerate(ROW_NAMES)}
MOVABLE = ROW_NAMES[:7]
DOORS, SWITCHES = ("Fridge", "Cabinet"), ("Faucet", "StoveKnob")
MOTIONS = ("Pick", "Place", "Open", "Close", "TurnOn", "TurnOff", "Sprinkle", "Scoop")
SPECIAL = ("[PAD]", "[BOS]", "[EOS]", "[SEP]")

_words: List[str] = list(SPECIAL) + list(MOTIONS)
for _name, _values in ROWS.items():
    for _w in (_name,) + _values:
        if _w not in _words:
            _words.append(_w)
VOCAB: Tuple[str, ...] = tuple(_words)
"""Every token, ids 0..len-1; ids up to 255 (8 bits) that are not listed are not tokens."""
TOKEN_ID = {w: i for i, w in enumerate(VOCAB)}
PAD_ID = TOKEN_ID["[PAD]"]
N_CODES = 256                                 # 8 analog bits per token
assert len(VOCAB) <= N_CODES


def check_state(state) -> np.ndarray:
    """A state as value indices [N_ROWS] (int64); ValueError naming what is wrong.

    Checks the shape, each row's value range and the domain's invariants: at most one thing in
    the hand; the sink and the stove hold at most one item each; a served chicken is cooked."""
    s = np.asarray(state)
    if s.shape != (N_ROWS,) or not np.issubdtype(s.dtype, np.integer):
        raise ValueError(f"a kitchen state is {N_ROWS} integer value indices (one per row "
                         f"{list(ROW_NAMES)}), got shape {list(s.shape)} of {s.dtype}")
    for i, row in enumerate(ROW_NAMES):
        if not 0 <= int(s[i]) < len(ROWS[row]):
            raise ValueError(f"row {row} has value index {int(s[i])}; its values are {list(ROWS[row])}")
    problem = invariant_violation(s)
    if problem is not None:
        raise ValueError(f"the state breaks the domain's invariants: {problem}")
    return s.astype(np.int64)


def value(state, row: str) -> str:
    return ROWS[row][int(state[ROW_INDEX[row]])]


def held(state) -> Optional[str]:
    """The object in the hand, or None."""
    for obj in MOVABLE:
        if value(state, obj) == "Hand":
            return obj
    return None


def invariant_violation(state) -> Optional[str]:
    """The first broken invariant as a sentence, or None."""
    in_hand = [o for o in MOVABLE if value(state, o) == "Hand"]
    if len(in_hand) > 1:
        return f"{' and '.join(in_hand)} are all in the one hand"
    for place in CAPACITY_ONE:
        there = [o for o in MOVABLE if value(state, o) == place]
        if len(there) > 1:
            return f"{' and '.join(there)} share the {place}, which holds one item"
    if value(state, "Chicken") == "InBowl" and value(state, "ChickenState") != "Cooked":
        return "the chicken is in the bowl but not cooked"
    return None


# ---------------------------------------------------------------- predicates
def _where(state, obj):
    return value(state, obj)


def _reachable(state, obj):
    v = _where(state, obj)
    if v in CONTAINERS and value(state, v) == "Closed":
        return False, f"the {obj} is inside the closed {v}"
    if obj == "Chicken" and v == "InPot" and value(state, "Lid") == "OnPot":
        return False, "the lid covers the pot the chicken is in"
    if obj == "Chicken" and v == "InPot" and _where(state, "Pot") in CONTAINERS \
            and value(state, _where(state, "Pot")) == "Closed":
        return False, "the chicken's pot is inside the closed Cabinet"
    return True, ""


PREDICATES = {
    # name: f(state, target, holding) -> (ok, reason when not ok)
    "hand_empty": lambda s, t, h: (h is None, f"the hand already holds the {h}"),
    "holding": lambda s, t, h: (h is not None, "the hand is empty"),
    "movable": lambda s, t, h: (t in MOVABLE, f"{t} cannot be picked up"),
    "not_held": lambda s, t, h: (h != t, f"the {t} is already in the hand"),
    "reachable": lambda s, t, h: _reachable(s, t),
    "a_place": lambda s, t, h: (t in PLACES + ("Pot",), f"{t} is not a place to put things"),
    "fits": lambda s, t, h: (_place_value(h, t) is not None,
                             f"the {h} cannot be placed {'in' if t in CONTAINERS else 'on'} the {t}"),
    "container_open": lambda s, t, h: (t not in CONTAINERS or value(s, t) == "Open", f"the {t} is closed"),
    "free": lambda s, t, h: _free(s, t),
    "pot_uncovered": lambda s, t, h: (value(s, "Lid") != "OnPot", "the lid covers the pot"),
    "pot_reachable": lambda s, t, h: _reachable_pot(s),
    "a_door": lambda s, t, h: (t in DOORS, f"{t} has no door"),
    "a_switch": lambda s, t, h: (t in SWITCHES, f"{t} is not a switch"),
    "is_closed": lambda s, t, h: (value(s, t) == "Closed", f"the {t} is already open"),
    "is_open": lambda s, t, h: (value(s, t) == "Open", f"the {t} is already closed"),
    "is_off": lambda s, t, h: (value(s, t) == "Off", f"the {t} is already on"),
    "is_on": lambda s, t, h: (value(s, t) == "On", f"the {t} is already off"),
    "target_pot": lambda s, t, h: (t == "Pot", f"one sprinkles into the Pot, not the {t}"),
    "shaker": lambda s, t, h: (h in ("Salt", "Pepper"), f"the hand holds {h or 'nothing'}, not a shaker"),
    "chicken_in_pot": lambda s, t, h: (value(s, "Chicken") == "InPot", "the chicken is not in the pot"),
    "not_yet_seasoned": lambda s, t, h: (not _has_spice(s, h), f"the pot already has {h}"),
    "target_bowl": lambda s, t, h: (t == "Bowl", f"one scoops into the Bowl, not the {t}"),
    "chicken_cooked": lambda s, t, h: (value(s, "ChickenState") == "Cooked", "the chicken is not cooked"),
    "bowl_out": lambda s, t, h: (value(s, "Bowl") in ("Counter", "Table"),
                                 "the bowl is not out on the Counter or the Table"),
}


def _place_value(obj, place) -> Optional[str]:
    """The row value that ``Place place`` gives ``obj``, or None if it cannot go there."""
    if obj is None:
        return None
    v = {"Pot": {"Chicken": "InPot", "Lid": "OnPot"}.get(obj)}.get(place, place)
    return v if v in ROWS[obj] else None


def _free(state, place):
    if place not in CAPACITY_ONE:
        return True, ""
    there = [o for o in MOVABLE if value(state, o) == place]
    return not there, f"the {place} is taken by the {there[0] if there else ''}"


def _reachable_pot(state):
    v = value(state, "Pot")
    if v in CONTAINERS and value(state, v) == "Closed":
        return False, f"the pot is inside the closed {v}"
    return True, ""


def _has_spice(state, shaker):
    s = value(state, "Seasoning")
    return s == "Seasoned" or s == {"Salt": "Salted", "Pepper": "Peppered"}.get(shaker)


# ---------------------------------------------------------------- action schemas
SCHEMAS = {
    # motion: (targets, preconditions in the order they are checked, effect)
    "Pick": (MOVABLE, ("hand_empty", "movable", "not_held", "reachable"), "take"),
    "Place": (PLACES + ("Pot",), ("holding", "a_place", "fits", "container_open", "free", "into_open_pot"),
              "put"),
    "Open": (DOORS, ("hand_empty", "a_door", "is_closed"), "set:Open"),
    "Close": (DOORS, ("hand_empty", "a_door", "is_open"), "set:Closed"),
    "TurnOn": (SWITCHES, ("hand_empty", "a_switch", "is_off"), "set:On"),
    "TurnOff": (SWITCHES, ("hand_empty", "a_switch", "is_on"), "set:Off"),
    "Sprinkle": (("Pot",), ("target_pot", "shaker", "chicken_in_pot", "pot_uncovered", "pot_reachable",
                            "not_yet_seasoned"), "season"),
    "Scoop": (("Bowl",), ("target_bowl", "hand_empty", "chicken_in_pot", "chicken_cooked", "pot_uncovered",
                          "pot_reachable", "bowl_out"), "serve"),
}


def _into_open_pot(state, target, holding):
    """Putting the chicken or the lid into / onto the pot needs the pot reachable and uncovered."""
    if target != "Pot":
        return True, ""
    ok, why = _reachable_pot(state)
    if ok and holding == "Chicken" and value(state, "Lid") == "OnPot":
        return False, "the lid covers the pot"
    return ok, why


PREDICATES["into_open_pot"] = _into_open_pot

DERIVED = (
    # (conditions as (row, allowed values), effect (row, value)): applied until nothing changes
    ((("Faucet", ("On",)), ("Chicken", ("Sink",)), ("ChickenState", ("Raw",))), ("ChickenState", "Washed")),
    ((("Faucet", ("On",)), ("Pot", ("Sink",)), ("PotWater", ("Empty",))), ("PotWater", "Full")),
    ((("StoveKnob", ("On",)), ("Pot", ("Stove",)), ("Lid", ("OnPot",)), ("PotWater", ("Full",)),
      ("Chicken", ("InPot",)), ("ChickenState", ("Washed",))), ("ChickenState", "Cooked")),
)


def holds(state, conditions) -> bool:
    """True if every ``(row, allowed values)`` of ``conditions`` holds in ``state``."""
    return all(value(state, row) in allowed for row, allowed in conditions)


def _set(state, row, v):
    state[ROW_INDEX[row]] = ROWS[row].index(v)


def apply(state, motion: str, target: str) -> Tuple[np.ndarray, Optional[str]]:
    """One action: ``(next state, None)``, or ``(the same state, reason)`` if it is infeasible.

    The state is not modified in place. Unknown motions or targets are infeasible too (with a
    reason), so that a decoded plan can be executed whatever it says."""
    s = np.array(state, dtype=np.int64)
    if motion not in SCHEMAS:
        return s, f"{motion!r} is not a motion (motions: {', '.join(MOTIONS)})"
    targets, pre, effect = SCHEMAS[motion]
    if target not in targets:
        return s, f"{motion} cannot take {target!r} (it takes {', '.join(targets)})"
    h = held(s)
    for name in pre:
        ok, why = PREDICATES[name](s, target, h)
        if not ok:
            return s, why
    if effect == "take":
        _set(s, target, "Hand")
    elif effect == "put":
        _set(s, h, _place_value(h, target))
    elif effect.startswith("set:"):
        _set(s, target, effect[4:])
    elif effect == "season":
        other = {"Salt": "Peppered", "Pepper": "Salted"}[h]
        _set(s, "Seasoning", "Seasoned" if value(s, "Seasoning") == other else
             {"Salt": "Salted", "Pepper": "Peppered"}[h])
    elif effect == "serve":
        _set(s, "Chicken", "InBowl")
    changed = True
    while changed:                      # the derived rules, to a fixed point
        changed = False
        for conditions, (row, v) in DERIVED:
            if holds(s, conditions) and value(s, row) != v:
                _set(s, row, v)
                changed = True
    return s, None


def grounded_actions() -> List[Tuple[str, str]]:
    """Every (motion, target) pair the schemas allow, in a fixed order (25 pairs)."""
    return [(m, t) for m, (targets, _, _) in SCHEMAS.items() for t in targets]


# ---------------------------------------------------------------- text and tokens
def state_tokens(state) -> np.ndarray:
    """A state -> token ids [N_ROWS, 2] (object token, value token)."""
    s = check_state(state)
    return np.array([[TOKEN_ID[r], TOKEN_ID[ROWS[r][int(s[i])]]] for i, r in enumerate(ROW_NAMES)],
                    dtype=np.int64)


def tokens_to_state(tokens) -> np.ndarray:
    """Token ids [N_ROWS, 2] -> a state; ValueError naming the first wrong token."""
    t = np.asarray(tokens)
    if t.shape != (N_ROWS, 2):
        raise ValueError(f"state tokens have shape [{N_ROWS}, 2], got {list(t.shape)}")
    s = np.zeros(N_ROWS, dtype=np.int64)
    for i, row in enumerate(ROW_NAMES):
        obj, val = (_word(int(x)) for x in t[i])
        if obj != row:
            raise ValueError(f"state row {i} must name {row}, got {obj}")
        if val not in ROWS[row]:
            raise ValueError(f"{val} is not a value of {row} (its values are {list(ROWS[row])})")
        s[i] = ROWS[row].index(val)
    return check_state(s)


def _word(token_id: int) -> str:
    if not 0 <= token_id < len(VOCAB):
        return f"<code {token_id}: not a token>"
    return VOCAB[token_id]


def action_tokens(motion: str, target: str) -> np.ndarray:
    for w in (motion, target):
        if w not in TOKEN_ID:
            raise ValueError(f"{w!r} is not a token of the kitchen vocabulary")
    return np.array([TOKEN_ID[motion], TOKEN_ID[target]], dtype=np.int64)


def decode_action(tokens) -> Tuple[str, str]:
    """Token ids (2,) -> (motion, target) words; a non-token code reads as its id (infeasible)."""
    a = np.asarray(tokens)
    if a.shape != (2,):
        raise ValueError(f"an action is 2 token ids, got shape {list(a.shape)}")
    return _word(int(a[0])), _word(int(a[1]))


def state_text(state) -> str:
    """One "Object Value" line per row: the state as text a reader (or a language model) reads."""
    s = check_state(state)
    return "\n".join(f"{r} {ROWS[r][int(s[i])]}" for i, r in enumerate(ROW_NAMES))


def parse_state(text: str) -> np.ndarray:
    """The inverse of :func:`state_text`; ValueError naming the first bad line."""
    lines = [ln.split() for ln in text.strip().splitlines() if ln.strip()]
    if len(lines) != N_ROWS:
        raise ValueError(f"a state has {N_ROWS} lines, one per row {list(ROW_NAMES)}; got {len(lines)}")
    tokens = np.zeros((N_ROWS, 2), dtype=np.int64)
    for i, words in enumerate(lines):
        if len(words) != 2:
            raise ValueError(f"line {i + 1} {' '.join(words)!r} is not 'Object Value'")
        for k, w in enumerate(words):
            if w not in TOKEN_ID:
                raise ValueError(f"line {i + 1}: {w!r} is not a token of the kitchen vocabulary")
            tokens[i, k] = TOKEN_ID[w]
    return tokens_to_state(tokens)


def describe_rules() -> str:
    """The schemas and derived rules as a plain-text table, for the chapter (read from the same
    tables :func:`apply` interprets, so it cannot drift from the simulator)."""
    out = [f"{'motion':<9} {'targets':<44} preconditions -> effect"]
    for motion, (targets, pre, effect) in SCHEMAS.items():
        out.append(f"{motion:<9} {', '.join(targets):<44} {', '.join(pre)} -> {effect}")
    out.append("derived (after every action, until nothing changes):")
    for conditions, (row, v) in DERIVED:
        cond = " and ".join(f"{r} in {'/'.join(a)}" for r, a in conditions)
        out.append(f"  if {cond}: {row} := {v}")
    return "\n".join(out)
