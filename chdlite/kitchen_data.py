"""The kitchen's demonstrations as arrays a planner trains on: tokens for the flat and the
hierarchical layouts, and their analog bits.

The paper's layout (App. E.2, Table 5): the HL plans the states at which sub-tasks finish, the LL
plans the actions between two adjacent ones, padded with ``[PAD]`` to the LL horizon ``h``; the
single-layer planners (Transformer, Diffuser) plan the whole action sequence, padded to the flat
horizon. A state is 14 rows of (object, value) tokens and an action 2 tokens, 8 bits each, so an
HL row holds 14 * 2 * 8 = 224 values and an LL or flat row 16.

==================  ==================  ===============================================
Field               Shape               Meaning
==================  ==================  ===============================================
``hl_tokens``       [n, 11, 14, 2]      s_0 then the state at each of the 10 completions
``ll_tokens``       [n, 10, h, 2]       each segment's actions, then [PAD]
``flat_tokens``     [n, H, 2]           all actions, then [PAD]
``lengths``         [n, 10]             real (unpadded) actions per segment
==================  ==================  ===============================================
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List

import numpy as np

from chdlite.bits import N_BITS, to_bits
from chdlite.envs import kitchen_domain as kd
from chdlite.envs.kitchen import N_SUBGOALS, SETTINGS
from chdlite.envs.kitchen_demos import Demonstration, demonstrations

STATE_VALUES = kd.N_ROWS * 2 * N_BITS      # 224: one HL row
ACTION_VALUES = 2 * N_BITS                  # 16: one LL / flat row


@dataclass
class KitchenData:
    difficulty: str
    task: str
    demos: List[Demonstration]
    hl_tokens: np.ndarray
    ll_tokens: np.ndarray
    flat_tokens: np.ndarray
    lengths: np.ndarray

    @property
    def h(self) -> int:
        return self.ll_tokens.shape[2]

    def hl_bits(self) -> np.ndarray:
        """[n, 11, 224] analog bits of the HL sequences."""
        return to_bits(self.hl_tokens).reshape(len(self.demos), N_SUBGOALS + 1, STATE_VALUES)

    def ll_bits(self) -> np.ndarray:
        """[n * 10, h, 16] analog bits of the LL segments, demonstration-major."""
        return to_bits(self.ll_tokens).reshape(-1, self.h, ACTION_VALUES)

    def pair_bits(self) -> np.ndarray:
        """[n * 10, 448]: each segment's two endpoint states (its LL condition), side by side."""
        hl = self.hl_bits()
        return np.concatenate([hl[:, :-1], hl[:, 1:]], axis=-1).reshape(-1, 2 * STATE_VALUES)

    def flat_bits(self) -> np.ndarray:
        """[n, H, 16] analog bits of the whole padded action sequences."""
        return to_bits(self.flat_tokens).reshape(len(self.demos), -1, ACTION_VALUES)


def pad_actions(actions: np.ndarray, length: int, what: str) -> np.ndarray:
    """Action tokens [L, 2] -> [length, 2] with [PAD] after them; refuses L > length."""
    a = np.asarray(actions, dtype=np.int64).reshape(-1, 2)
    if len(a) > length:
        raise ValueError(f"{what} has {len(a)} actions, more than its horizon {length}")
    out = np.full((length, 2), kd.PAD_ID, dtype=np.int64)
    out[: len(a)] = a
    return out


def from_demonstrations(demos: List[Demonstration], difficulty: str, task: str) -> KitchenData:
    """Split each demonstration at its sub-task completions (see the module docstring)."""
    if not demos:
        raise ValueError("no demonstrations given")
    s = SETTINGS[difficulty]
    h, H = s["ll_horizon"], s["flat_horizon"]
    hl, ll, flat, lengths = [], [], [], []
    for k, d in enumerate(demos):
        bounds = d.segment_bounds()
        ends = [b for _, b in bounds]
        hl.append(np.stack([kd.state_tokens(d.states[i]) for i in [0] + ends]))
        ll.append(np.stack([pad_actions(d.actions[a:b], h, f"demonstration {k}, segment {i}")
                            for i, (a, b) in enumerate(bounds)]))
        flat.append(pad_actions(d.actions, H, f"demonstration {k}"))
        lengths.append([b - a for a, b in bounds])
    return KitchenData(difficulty, task, demos, np.stack(hl), np.stack(ll), np.stack(flat),
                       np.array(lengths, dtype=np.int64))


def kitchen_dataset(difficulty: str, task: str, n: int, seed: int) -> KitchenData:
    """``n`` fresh demonstrations of one setting (problem k from ``default_rng(seed + k)``)."""
    return from_demonstrations(demonstrations(difficulty, task, n, seed), difficulty, task)
