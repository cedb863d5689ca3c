"""The segment rewards of BHD's and CHD's classifiers (App. E.1 and App. D.4), from raw windows.

A window is L = (K - 1)(h - 1) + 1 consecutive demonstration rows in env units (x, y first), cut
into K subgoals and K - 1 segments of h states by :func:`chdlite.windows.hierarchical_split`; its
goal is its last (x, y). Every reward here is minus a number of steps (0 is best);
:func:`steps_to_goal` returns the count itself.

=========================  ===============================  ==========================================
Function                   Shape                            Reward
=========================  ===============================  ==========================================
steps_to_goal              window [B, L, >=2] -> [B]        k*: first step within reach of the goal
segment_rewards            window [B, L, >=2] -> [B, K-1]   App. E.1: steps of segment i before k*
subgoal_segment_rewards    window [B, L, >=2] -> [B, K-1]   App. D.4: steps to segment i's own subgoal
reward_to_subgoal          [B, h, 2], [B, 2] -> [B]         D.4's against a given subgoal (may be missed)
=========================  ===============================  ==========================================

The classifiers that regress them are in :mod:`chdlite.classifiers`; the batches that feed them
(normalised windows, mismatched pairs) in :mod:`chdlite.hierarchical_data`.
"""
from __future__ import annotations

import math

import numpy as np

from chdlite.windows import as_numpy, hierarchical_length, subgoal_indices

REWARD_THRESHOLD = 0.5
"""A plan 'has reached' its goal within this distance (D4RL's sparse-reward radius)."""


def _check_threshold(threshold) -> None:
    if not (isinstance(threshold, (int, float)) and math.isfinite(threshold) and threshold >= 0):
        raise ValueError(f"threshold must be a finite number >= 0, got {threshold!r}")


def steps_to_goal(window, threshold: float = REWARD_THRESHOLD) -> np.ndarray:
    """k* = the first window index whose (x, y) lies within ``threshold`` of the window's final
    (x, y) (the goal). window: [B, L, >=2] or [L, >=2]. Returns int64 [B] (or a scalar); always
    <= L - 1 because the last step is at distance 0."""
    w = as_numpy(window)
    single = w.ndim == 2
    w = w[None] if single else w
    if w.ndim != 3 or w.shape[-1] < 2 or w.shape[1] < 1:
        raise ValueError(f"steps_to_goal expects windows [B, L, D>=2], got {list(np.shape(window))}")
    _check_threshold(threshold)
    d = np.linalg.norm(w[:, :, :2] - w[:, -1:, :2], axis=-1)     # [B, L]
    k = np.argmax(d <= threshold, axis=1).astype(np.int64)         # first True (the last is True)
    return k[0] if single else k


SEGMENT_REWARDS = ("goal", "subgoal")


def reward_to_subgoal(segment_xy, subgoal_xy, threshold: float = REWARD_THRESHOLD, pace: float = 1.0) -> np.ndarray:
    """App. D.4's segment reward measured against a *given* subgoal, which the segment may miss:
    R = -k*, the first index k in 0..h-1 whose (x, y) lies within ``threshold`` of the subgoal;
    a segment that never comes that close has spent all h - 1 steps and is still
    d = ||xy_{h-1} - subgoal|| away, so it is charged the steps it would need at the data's
    ``pace`` (mean distance per step): R = -(h - 1) - d / pace, below every segment that arrives.
    (The extension to missed subgoals is this book's, for classifiers trained on mismatched
    pairs; where the subgoal is the segment's own last state it equals
    :func:`subgoal_segment_rewards`.) segment_xy [B, h, 2], subgoal_xy [B, 2], raw env units.
    Returns float32 [B]."""
    seg, sub = as_numpy(segment_xy)[..., :2], as_numpy(subgoal_xy)[..., :2]
    if seg.ndim != 3 or sub.shape != (seg.shape[0], 2):
        raise ValueError(f"reward_to_subgoal expects segments [B, h, >=2] and subgoals [B, >=2], "
                         f"got {list(np.shape(segment_xy))} and {list(np.shape(subgoal_xy))}")
    if not (math.isfinite(pace) and pace > 0):
        raise ValueError(f"pace must be a finite number > 0, got {pace!r}")
    d = np.linalg.norm(seg - sub[:, None], axis=-1)                 # [B, h]
    hit = d <= threshold
    k = np.argmax(hit, axis=1).astype(np.float32)
    missed = ~hit.any(axis=1)
    k[missed] = (seg.shape[1] - 1) + d[missed, -1] / pace
    return -k


def segment_rewards(window, n_subgoals: int, h: int, threshold: float = REWARD_THRESHOLD,
                    target: str = "goal") -> np.ndarray:
    """Per-segment reward: the negative number of steps spent before reaching the goal
    (``target="goal"``, below), or before reaching the segment's own subgoal
    (``target="subgoal"``, :func:`subgoal_segment_rewards`).

    Definition (exact). The goal is the window's final (x, y). Let k* be the first index
    k in 0..L-1 with ||xy_k - xy_{L-1}|| <= ``threshold`` (:func:`steps_to_goal`). The step
    reward is r_k = -1 for k < k* and 0 for k >= k*. Step k belongs to the segment that *starts*
    it: segment i (0-based) owns the h - 1 steps k = i(h-1) .. (i+1)(h-1) - 1, i.e. its first
    state and every other one except its last, which it shares with segment i + 1 (the very last
    window state L - 1 is owned by nobody: being at the goal costs nothing). So each shared
    endpoint is counted once, in the segment it begins, and

        R_i = sum_{k = i(h-1)}^{(i+1)(h-1)-1} r_k = -clip(k* - i(h-1), 0, h - 1),
        sum_i R_i = -k*   (the window's total reward, what the HL classifier predicts).

    This is the paper's segment sum sum_{k=(i-1)h}^{ih-1} r(s_k, a_k) (Appendix D) with the
    segments overlapping by one state. window: [B, L, >=2] or [L, >=2] raw env units with
    L = (K-1)(h-1)+1. Returns float32 [B, K-1] (or [K-1] for one window), values in [-(h-1), 0].
    """
    if target not in SEGMENT_REWARDS:
        raise ValueError(f"segment reward target must be one of {SEGMENT_REWARDS}, got {target!r}")
    if target == "subgoal":
        return subgoal_segment_rewards(window, n_subgoals, h, threshold)
    w = _checked_windows(window, n_subgoals, h)
    k = np.atleast_1d(steps_to_goal(w, threshold))                 # [B]
    first = subgoal_indices(n_subgoals, h)[:-1]                    # [N] first step of each segment
    r = -np.clip(k[:, None] - first[None, :], 0, h - 1).astype(np.float32)
    return r[0] if w.ndim == 2 else r


def _checked_windows(window, n_subgoals: int, h: int) -> np.ndarray:
    L = hierarchical_length(n_subgoals, h)
    w = as_numpy(window)
    if w.ndim not in (2, 3) or w.shape[-2] != L:
        raise ValueError(f"segment_rewards expects windows [B, {L}, D] or [{L}, D] for K={n_subgoals}, "
                         f"h={h}, got {list(w.shape)}")
    return w


def subgoal_segment_rewards(window, n_subgoals: int, h: int, threshold: float = REWARD_THRESHOLD) -> np.ndarray:
    """Per-segment reward of App. D.4, "calculated by the spent time steps to achieve the
    subgoal": R_i = -k*_i, where k*_i is the first index k in 0..h-1 of segment i whose (x, y)
    lies within ``threshold`` of the segment's own subgoal, its last state g_{i+1}.

    Every segment gets a signal (dense), and R_i depends on segment i and its pair only, which is
    what Eq. 13's classifier p_phi(O_i | g_{t,i}, tau^x_{t,i}) can read. It can be gamed: subgoals
    bunched near the start make every segment "fast" and the plan slow, which the total reward
    of :func:`segment_rewards` (``target="goal"``) does not allow. window: [B, L, >=2] or [L, >=2]
    raw env units, L = (K-1)(h-1)+1. Returns float32 [B, K-1] (or [K-1]), values in [-(h-1), 0]."""
    w = _checked_windows(window, n_subgoals, h)
    _check_threshold(threshold)
    single = w.ndim == 2
    w = w[None] if single else w
    first = subgoal_indices(n_subgoals, h)[:-1]                    # [N] first step of each segment
    seg = w[:, first[:, None] + np.arange(h)[None, :], :2]         # [B, N, h, 2]
    d = np.linalg.norm(seg - seg[:, :, -1:], axis=-1)              # to the segment's own end g_{i+1}
    r = -np.argmax(d <= threshold, axis=-1).astype(np.float32)     # first True (the last is True)
    return r[0] if single else r
