"""What a model trains on: windows cut from a demonstration stream, flat (Diffuser, JDM) or split
into HL subgoals and LL segments (BHD, CHD), and the min-max normaliser every model trains
through (the kitchen's too).

| Function | Returns | Shape |
|---|---|---|
| :func:`windows` | start index of every ``horizon``-step window | [M] int64 |
| :func:`stack_window` | the windows, state then action | [B, horizon, 6] |
| :func:`hierarchical_length` | L = (K - 1)(h - 1) + 1 | int |
| :func:`subgoal_indices` | window indices of the K subgoals | [K] int64 |
| :func:`hierarchical_windows` | start index of every L-step window | [M] int64 |
| :func:`hierarchical_split` | (tau_g, tau_x) of windows | [B, K, 4], [B, K-1, h, 6] |
| :func:`stack_hierarchical` | (window, tau_g, tau_x) for start indices | [B, L, 6], ... |
| :class:`Normalizer` | per-dimension min-max scaling to [-1, 1] | [..., D] -> [..., D] |
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:                    # only for annotations: the windows need no file format
    from chdlite.data import Demonstrations


# ----------------------------------------------------------------- normalisation
class Normalizer:
    """Per-dimension min-max scaling to [-1, 1] (Diffuser's ``LimitsNormalizer``).

    ``normalize(x) = 2 (x - min) / (max - min) - 1`` over the last axis of D dimensions, for
    numpy arrays or torch tensors ([..., D] in, the same shape out). Values outside the fitted
    range map outside [-1, 1]; unlike Diffuser, :meth:`unnormalize` does not clip them. A
    dimension that is constant in the fitting data raises ``ValueError`` (no epsilon): its
    scale would be arbitrary.
    """

    def __init__(self, mins=None, maxs=None):
        self.mins = self.maxs = None
        if (mins is None) != (maxs is None):
            raise ValueError("give both mins and maxs, or neither")
        if mins is not None:
            self._set(np.asarray(mins, dtype=np.float64), np.asarray(maxs, dtype=np.float64))

    def _set(self, mins: np.ndarray, maxs: np.ndarray) -> None:
        if mins.ndim != 1 or mins.shape != maxs.shape or mins.size == 0:
            raise ValueError(f"mins and maxs must be 1-D of the same length D >= 1, got {mins.shape} "
                             f"and {maxs.shape}")
        if not (np.all(np.isfinite(mins)) and np.all(np.isfinite(maxs))):
            raise ValueError("mins and maxs must be finite")
        flat = np.flatnonzero(maxs <= mins)
        if flat.size:
            raise ValueError(f"dimension(s) {flat.tolist()} have max <= min (constant in the data?): "
                             f"min-max scaling is undefined there")
        self.mins, self.maxs = mins, maxs

    @property
    def dim(self) -> int:
        self._check_fitted()
        return int(self.mins.size)

    def fit(self, x) -> "Normalizer":
        """Take the per-dimension min and max of ``x`` [N, D] (or [..., D]); returns self."""
        a = as_numpy(x)
        if a.ndim < 2 or a.shape[-1] == 0 or a.size == 0:
            raise ValueError(f"fit expects data of shape [N, D] with N, D >= 1, got {list(a.shape)}")
        a = a.reshape(-1, a.shape[-1])
        if not np.all(np.isfinite(a)):
            raise ValueError("fit data holds NaN or inf")
        self._set(a.min(0).astype(np.float64), a.max(0).astype(np.float64))
        return self

    def _check_fitted(self):
        if self.mins is None:
            raise RuntimeError("Normalizer is not fitted: call fit(data) or from_state_dict(...)")

    def _prepare(self, x):
        """(x as a float array/tensor, mins, maxs) on x's device, in x's float dtype."""
        self._check_fitted()
        if not _is_torch(x):
            x = np.asarray(x)
        if x.ndim == 0 or x.shape[-1] != self.mins.size:
            raise ValueError(f"expected a last dimension of {self.mins.size}, got shape {list(x.shape)}")
        if _is_torch(x):
            import torch

            dtype = x.dtype if x.dtype.is_floating_point else torch.float32
            return (x.to(dtype), torch.as_tensor(self.mins, dtype=dtype, device=x.device),
                    torch.as_tensor(self.maxs, dtype=dtype, device=x.device))
        dtype = x.dtype if x.dtype.kind == "f" else np.dtype(np.float64)
        return x.astype(dtype, copy=False), self.mins.astype(dtype), self.maxs.astype(dtype)

    def normalize(self, x):
        """[..., D] raw -> [..., D] scaled (data range -> [-1, 1]); numpy or torch."""
        x, lo, hi = self._prepare(x)
        return 2.0 * (x - lo) / (hi - lo) - 1.0

    def unnormalize(self, x):
        """[..., D] scaled -> [..., D] raw, the inverse of :meth:`normalize`; numpy or torch."""
        x, lo, hi = self._prepare(x)
        return (x + 1.0) * 0.5 * (hi - lo) + lo

    def state_dict(self) -> dict:
        """``{"mins": [D] list, "maxs": [D] list}``, JSON-friendly."""
        self._check_fitted()
        return {"mins": self.mins.tolist(), "maxs": self.maxs.tolist()}

    @classmethod
    def from_state_dict(cls, state: dict) -> "Normalizer":
        if not isinstance(state, dict) or set(state) != {"mins", "maxs"}:
            raise ValueError(f"Normalizer state must be a dict with exactly 'mins' and 'maxs', got "
                             f"{sorted(state) if isinstance(state, dict) else type(state).__name__}")
        return cls(state["mins"], state["maxs"])

    def __repr__(self) -> str:
        if self.mins is None:
            return "Normalizer(unfitted)"
        return f"Normalizer(mins={np.round(self.mins, 3).tolist()}, maxs={np.round(self.maxs, 3).tolist()})"


def _is_torch(x) -> bool:
    return type(x).__module__.split(".")[0] == "torch"


def as_numpy(x) -> np.ndarray:
    """A numpy array of ``x`` (a torch tensor is detached and copied to the CPU)."""
    if _is_torch(x):
        return x.detach().cpu().numpy()
    return np.asarray(x)


# ----------------------------------------------------------------- windows
def windows(demos: Demonstrations, horizon: int, stride: int = 1) -> np.ndarray:
    """Start indices [M] int64 of every ``horizon``-step window (0, stride, 2 stride, ...).

    Windows may cross goal changes: the stream is one continuous trajectory, so every window
    is physically consistent, and a planner trained on them learns to pass through cells
    without stopping at each former goal."""
    horizon = positive_int(horizon, "horizon")
    stride = positive_int(stride, "stride")
    n = len(demos)
    if horizon > n:
        raise ValueError(f"horizon {horizon} is longer than the {n} demonstration steps")
    return np.arange(0, n - horizon + 1, stride, dtype=np.int64)


def stack_window(demos: Demonstrations, starts, horizon: int) -> np.ndarray:
    """Windows [B, horizon, 6] float32 with columns (x, y, vx, vy, ax, ay), state then action,
    for the start indices ``starts`` [B] (each in 0 .. N - horizon)."""
    horizon = positive_int(horizon, "horizon")
    s = np.asarray(starts)
    if s.ndim != 1 or s.dtype.kind not in "iu":
        raise ValueError(f"starts must be a 1-D integer array, got {s.dtype} of shape {list(s.shape)}")
    n = len(demos)
    bad = s[(s < 0) | (s > n - horizon)]
    if bad.size:
        raise ValueError(f"window start(s) {bad[:5].tolist()} out of range: with {n} steps and "
                         f"horizon {horizon} starts must lie in 0..{n - horizon}")
    idx = s[:, None] + np.arange(horizon)[None, :]
    return np.concatenate([demos.observations[idx], demos.actions[idx]], axis=-1)


def waits_at_goal(demos: Demonstrations, horizon: int, goal_xy, radius: float = 0.5):
    """Every ``horizon``-step window whose last state lies within ``radius`` of ``goal_xy``, and
    how long it had been there: the window's start state and the steps from its first state
    within ``radius`` of the goal to its last (0: it got there on its last step). What a planner
    conditioned on a start and on ending at the goal learns to do with the steps it does not
    need (appendix A2.10).

    Returns ``(starts [M] int64, start_xy [M, 2], wait [M] int64)``."""
    horizon = positive_int(horizon, "horizon")
    g = np.asarray(goal_xy, dtype=np.float64)
    if g.shape != (2,) or not np.all(np.isfinite(g)):
        raise ValueError(f"goal_xy must be a finite (x, y), got {goal_xy!r}")
    if not (isinstance(radius, (int, float)) and not isinstance(radius, bool) and radius > 0):
        raise ValueError(f"radius must be a positive number, got {radius!r}")
    s = windows(demos, horizon)
    near = np.linalg.norm(demos.observations[:, :2].astype(np.float64) - g, axis=1) < radius
    s = s[near[s + horizon - 1]]
    at = np.flatnonzero(near)
    first = at[np.searchsorted(at, s)]          # the first state near the goal at or after each start
    return s, demos.observations[s, :2].copy(), (s + horizon - 1 - first).astype(np.int64)


def positive_int(v, name: str) -> int:
    """``v`` as an int >= 1, or a ValueError naming ``name`` (bools and floats are refused)."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"{name} must be a positive integer, got {v!r}")
    return int(v)


# ----------------------------------------------------------------- hierarchical split
def hierarchical_length(n_subgoals: int, h: int) -> int:
    """L = (K - 1)(h - 1) + 1: the steps covered by K subgoals joined by K - 1 segments of h
    states each, neighbouring segments sharing their endpoint (segment interval h - 1)."""
    K = positive_int(n_subgoals, "n_subgoals")
    h = positive_int(h, "h")
    if K < 2:
        raise ValueError(f"a hierarchical window needs n_subgoals >= 2 (start and goal), got {K}")
    if h < 2:
        raise ValueError(f"a segment needs h >= 2 states, got {h}")
    return (K - 1) * (h - 1) + 1


def subgoal_indices(n_subgoals: int, h: int) -> np.ndarray:
    """Window indices [K] of the subgoals: 0, h-1, 2(h-1), ..., L-1 (first = start, last = goal)."""
    hierarchical_length(n_subgoals, h)
    return np.arange(n_subgoals, dtype=np.int64) * (h - 1)


def hierarchical_windows(demos: Demonstrations, n_subgoals: int, h: int, stride: int = 1) -> np.ndarray:
    """Start indices [M] int64 of every hierarchical window of the stream.

    A window holds L = (K - 1)(h - 1) + 1 consecutive steps; cut it with
    :func:`hierarchical_split` (or take both parts at once with :func:`stack_hierarchical`):

    * the HL sample tau^g = the K boundary states at indices ``subgoal_indices(K, h)``, [K, 4];
      tau^g[0] is the window's start, tau^g[-1] its goal;
    * the LL samples tau^x = the N = K - 1 segments, [N, h, 6]; segment i runs from subgoal i to
      subgoal i + 1 inclusive (window indices i(h-1) .. (i+1)(h-1)), so neighbouring segments
      share one endpoint and segment i starts and ends exactly on its two subgoals.

    Like :func:`windows`, windows may cross the expert's goal changes."""
    return windows(demos, hierarchical_length(n_subgoals, h), stride)


def hierarchical_split(window, n_subgoals: int, h: int):
    """Cut windows into the HL and LL samples (no copy of the data beyond the gather).

    window: [B, L, 6] or [L, 6] (numpy or torch), L = (K-1)(h-1)+1, columns (x, y, vx, vy, ax, ay).
    Returns ``(tau_g, tau_x)``: tau_g [B, K, 4] (states at the subgoal indices) and
    tau_x [B, K-1, h, 6] (the segments), without the B axis for a single window.
    """
    L = hierarchical_length(n_subgoals, h)
    single = window.ndim == 2
    w = window[None] if single else window
    if w.ndim != 3 or w.shape[1] != L or w.shape[2] != 6:
        raise ValueError(f"hierarchical windows for K={n_subgoals}, h={h} have shape [B, {L}, 6], "
                         f"got {list(window.shape)}")
    sub = subgoal_indices(n_subgoals, h)
    seg = sub[:-1, None] + np.arange(h)[None, :]                 # [N, h] window indices
    if _is_torch(w):
        import torch

        tau_g = w[:, torch.as_tensor(sub), :4]
        tau_x = w[:, torch.as_tensor(seg)]
    else:
        tau_g = w[:, sub, :4]
        tau_x = w[:, seg]
    return (tau_g[0], tau_x[0]) if single else (tau_g, tau_x)


def stack_hierarchical(demos: Demonstrations, starts, n_subgoals: int, h: int):
    """Windows and their split for start indices ``starts`` [B] (from :func:`hierarchical_windows`).

    Returns ``(window [B, L, 6], tau_g [B, K, 4], tau_x [B, K-1, h, 6])``, float32, raw units."""
    L = hierarchical_length(n_subgoals, h)
    w = stack_window(demos, starts, L)
    tau_g, tau_x = hierarchical_split(w, n_subgoals, h)
    return w, tau_g, tau_x
