"""The HL/LL split of a plan, and the training data drawn in that layout (BHD and CHD).

Shapes (B plans stack in front), for the maze (the kitchen's are in :mod:`chdlite.kitchen_data`):

* tau_g: ``[B, K, 4]`` subgoals (x, y, vx, vy), normalised; tau_g[:, 0] is the start and
  tau_g[:, -1] the goal.
* tau_x: ``[B * N, h, 6]`` segments (x, y, vx, vy, ax, ay), N = K - 1, plan-major; segment i runs
  from subgoal i to subgoal i + 1 inclusive, so neighbours share an endpoint and a joined plan has
  L = N (h - 1) + 1 states.
* a subgoal pair ``(g_i, g_{i+1})``: ``[B * N, 8]``, one row per segment.

A :class:`Layout` says what differs between domains: the widths of an HL row (a state) and of an
LL row, and where an LL row holds its state. A maze row holds one (its first four values), so a
segment's endpoints can be inpainted; a kitchen row is one action and holds none, so its subgoal
pair reaches the LL only as a cond vector and every "write the state into the row" below is empty.

The splitting of raw windows is in :mod:`chdlite.data` and the segment rewards in
:mod:`chdlite.rewards`; this module turns them into tensors for the networks: :class:`HierData`
(the normalised demonstrations of a config) and one batch builder per trained component.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch

from chdlite import data as data_lib
from chdlite import windows as windows_lib
from chdlite import rewards as rewards_lib     # HierData has a method named rewards
from chdlite.diffusion import GaussianDiffusion
from chdlite.guidance import Inpaint

Tensor = torch.Tensor


# ----------------------------------------------------------------------------- the layout
@dataclass(frozen=True)
class Layout:
    """The row widths of a domain's plans.

    ``state_dim``: one HL row (a subgoal state); ``row_dim``: one LL (or flat) row;
    ``row_states``: the slice of an LL row that holds its state, or None where rows hold no state
    (the kitchen's rows are actions); ``known``: the state values that are the same in every state of
    the domain (the kitchen's object tokens), which the HL inpaints at every subgoal, or None."""

    state_dim: int
    row_dim: int
    row_states: Optional[slice]
    known: Optional[Tensor] = None        # [state_dim] bool: values every state shares, or None

    def known_pair(self) -> Optional[Tensor]:
        """``known`` for both halves of a subgoal pair, [2 * state_dim], or None."""
        return None if self.known is None else torch.cat([self.known, self.known])

    @property
    def pair_dim(self) -> int:
        """A subgoal pair (g_i, g_{i+1}) side by side."""
        return 2 * self.state_dim

    def require_row_states(self, what: str) -> slice:
        """``row_states``, or a ValueError naming ``what`` needed them."""
        if self.row_states is None:
            raise ValueError(f"{what} writes subgoal states into the LL's rows, but this domain's rows "
                             f"({self.row_dim} values) hold no state; its LL reads the pair as a cond vector "
                             "(ll_subgoal_input='cond' or BHD's LL)")
        return self.row_states


MAZE = Layout(state_dim=4, row_dim=6, row_states=slice(0, 4))


def transitions(demos) -> np.ndarray:
    """All maze demonstration steps as rows (x, y, vx, vy, ax, ay): [S, 6]."""
    return np.concatenate([demos.observations, demos.actions], axis=1)


def subgoal_pairs(tau_g: Tensor) -> Tensor:
    """(g_i, g_{i+1}) for every segment: [B, K, D] -> [B * N, 2D] (plan-major, then segment)."""
    return torch.cat([tau_g[:, :-1], tau_g[:, 1:]], dim=-1).reshape(-1, 2 * tau_g.shape[-1])


def endpoint_pairs(tau_x: Tensor, layout: Layout = MAZE) -> Tensor:
    """Each segment's own first and last states side by side: [M, h, 6] -> [M, 8]."""
    st = layout.require_row_states("endpoint_pairs")
    return torch.cat([tau_x[:, 0, st], tau_x[:, -1, st]], dim=-1)


def join_segments(tau_x: Tensor, n_segments: int) -> Tensor:
    """Join maze segments without duplicate endpoints: [B * N, h, D] -> [B, N (h-1) + 1, D].

    Segment i contributes its first h - 1 states (the steps it owns, as in
    ``rewards.segment_rewards``); the last segment also contributes its final state. (Kitchen
    segments share no row; ``KitchenDomain.hier_plan`` joins them at their [PAD]s.)"""
    BN, h, D = tau_x.shape
    x = tau_x.reshape(BN // n_segments, n_segments, h, D)
    body = x[:, :, :-1].reshape(x.shape[0], n_segments * (h - 1), D)
    return torch.cat([body, x[:, -1, -1:]], dim=1)


def subgoal_condition(start: Tensor, goal: Tensor, K: int, layout: Layout = MAZE) -> Inpaint:
    """Inpaint tau^g[:, 0] = start and tau^g[:, -1] = goal (all state dims): [B, K, D]; with
    ``layout.known`` also those values at every subgoal (taken from the start)."""
    cond = Inpaint.at_indices((start.shape[0], K, start.shape[-1]), {0: start, -1: goal})
    if layout.known is None:
        return cond
    known = layout.known.to(cond.mask.device)
    mask = cond.mask | known
    values = torch.where(cond.mask, cond.values, start.detach().to(cond.values.device)[:, None].to(cond.values.dtype))
    return Inpaint(mask, values)


def segment_endpoint_condition(tau_g: Tensor, h: int, layout: Layout = MAZE) -> Inpaint:
    """The inpainting LL's condition: segment i's first state = g_i and last state = g_{i+1}.

    tau_g [B, K, 4] -> an Inpaint for segments [B * N, h, 6] (on tau_g's device); for rows that
    hold no state (the kitchen) an empty condition, the pair then enters only as the cond vector."""
    pairs = subgoal_pairs(tau_g)
    shape = (pairs.shape[0], h, layout.row_dim)
    if layout.row_states is None:
        return Inpaint(torch.zeros(shape, dtype=torch.bool, device=tau_g.device),
                       torch.zeros(shape, dtype=tau_g.dtype, device=tau_g.device))
    D = layout.state_dim
    cond = Inpaint.at_indices(shape, {0: pairs[:, :D], -1: pairs[:, D:]}, dims=layout.row_states)
    return cond.to(tau_g.device)


def with_segment_endpoints(tau_x: Tensor, tau_g: Tensor, layout: Layout = MAZE) -> Tensor:
    """``segment_endpoint_condition(tau_g, h)(tau_x)`` without building the condition: tau_x
    [B * N, h, 6] with segment i's first state set to g_i and its last to g_{i+1} (tau_g [B, K, 4]).
    The same values (a copy, then two slice writes); CHD's rounds call it, where building and
    checking a fresh mask every round would cost more than the write."""
    st = layout.require_row_states("writing a segment's endpoints")
    D = layout.state_dim
    pairs = subgoal_pairs(tau_g).to(tau_x.dtype)
    if pairs.shape[0] != tau_x.shape[0]:
        raise ValueError(f"{tau_g.shape[0]} plan(s) of {tau_g.shape[1]} subgoals give {pairs.shape[0]} segments, "
                         f"but tau_x holds {tau_x.shape[0]}")
    out = tau_x.clone()
    out[:, 0, st] = pairs[:, :D]
    out[:, -1, st] = pairs[:, D:]
    return out


def plan_endpoint_condition(start: Tensor, goal: Tensor, n_segments: int, h: int,
                            layout: Layout = MAZE) -> Inpaint:
    """Only the plan's known start (segment 1, index 0) and goal (segment N, index h - 1); empty
    where rows hold no state.

    start, goal: [B, 4] -> an Inpaint for segments [B * N, h, 6]."""
    B = start.shape[0]
    mask = torch.zeros(B, n_segments, h, layout.row_dim, dtype=torch.bool)
    values = torch.zeros(B, n_segments, h, layout.row_dim, dtype=start.dtype)
    if layout.row_states is not None:
        st = layout.row_states
        mask[:, 0, 0, st] = True
        values[:, 0, 0, st] = start.cpu()
        mask[:, -1, -1, st] = True
        values[:, -1, -1, st] = goal.cpu()
    shape = (B * n_segments, h, layout.row_dim)
    return Inpaint(mask.reshape(shape), values.reshape(shape))


# ----------------------------------------------------------------------------- the data
def hier_data(cfg, normalizer: Optional[windows_lib.Normalizer] = None):
    """The data source of a config: :class:`HierData` for a maze, ``KitchenHierData`` for the
    kitchen (whose config's ``data`` is a ``KitchenDataConfig``; its bits need no normaliser)."""
    make = getattr(cfg.data, "hier_data", None)
    if make is not None:
        return make(cfg)
    return HierData(cfg, normalizer)


class HierData:
    """The demonstrations of a config, normalised once, with samplers for every component.

    ================  ==========  ===========================================================
    Attribute         Shape       Description
    ================  ==========  ===========================================================
    ``stream``        [S, 6]      normalised transitions (float32 tensor)
    ``raw``           [S, 6]      the same in env units (numpy), for the rewards
    ``starts``        [M]         starts of the length-L hierarchical windows
    ``sub_index``     [K]         window indices of the subgoals
    ================  ==========  ===========================================================

    The batch builders below read a data source only through ``layout``, ``draw_starts``,
    ``subgoals``, ``segments``, ``segment_pairs``, ``any_segments_with_pairs``,
    ``all_segments``, ``rewards`` and ``mismatch_rewards``; the kitchen's
    :class:`~chdlite.kitchen_data.KitchenHierData` offers the same methods.
    """

    layout = MAZE

    def __init__(self, cfg, normalizer: Optional[windows_lib.Normalizer] = None):
        self.cfg = cfg
        demos = data_lib.demonstrations_for(cfg.data)
        raw = transitions(demos)
        # a given normaliser (a trained model's) scales held-out data as that model saw its own
        self.normalizer = normalizer if normalizer is not None else windows_lib.Normalizer().fit(raw)
        self.stream = torch.as_tensor(self.normalizer.normalize(raw), dtype=torch.float32)
        self.raw = raw
        self.K, self.h, self.N, self.L = cfg.n_subgoals, cfg.h, cfg.n_segments, cfg.plan_length
        self.starts = windows_lib.hierarchical_windows(demos, self.K, self.h)
        self.sub_index = torch.as_tensor(windows_lib.subgoal_indices(self.K, self.h))

    def draw_starts(self, B: int, g: torch.Generator) -> np.ndarray:
        return self.starts[torch.randint(0, len(self.starts), (B,), generator=g).numpy()]

    def windows(self, s: np.ndarray) -> Tensor:
        """Normalised windows [B, L, 6] at starts s [B]."""
        return self.stream[torch.as_tensor(s)[:, None] + torch.arange(self.L)[None]]

    def subgoals(self, s: np.ndarray) -> Tensor:
        """The clean subgoals tau^g_0 [B, K, 4] of the windows at starts s [B]."""
        return self.windows(s)[:, self.sub_index, :MAZE.state_dim]

    def all_segments(self, s: np.ndarray) -> Tensor:
        """All N segments of the windows at starts s [B]: [B, N, h, 6]."""
        return windows_lib.hierarchical_split(self.windows(s), self.K, self.h)[1]

    def rewards(self, s: np.ndarray, target: Optional[str] = None) -> np.ndarray:
        """Segment rewards [B, N] of the raw windows at starts s (``rewards.segment_rewards`` with
        ``target``, default the config's ``segment_reward``)."""
        w = self.raw[s[:, None] + np.arange(self.L)[None], :2]
        return rewards_lib.segment_rewards(w, self.K, self.h, self.cfg.reward_threshold,
                                        self.cfg.segment_reward if target is None else target)

    @functools.cached_property
    def pace(self) -> float:
        """The demonstrations' mean distance per step (env units), for :func:`rewards.reward_to_subgoal`."""
        return float(np.linalg.norm(np.diff(self.raw[:, :2], axis=0), axis=-1).mean())

    def raw_segments(self, s: np.ndarray, i: Tensor) -> np.ndarray:
        """Segment i [B] of the windows at s [B] in env units: (x, y) [B, h, 2]."""
        first = np.asarray(s) + i.numpy() * (self.h - 1)
        return self.raw[first[:, None] + np.arange(self.h)[None], :2]

    def segments(self, s: np.ndarray, i: Tensor) -> Tensor:
        """Segment i [B] of the windows at s [B]: normalised [B, h, 6]."""
        first = torch.as_tensor(s) + i * (self.h - 1)
        return self.stream[first[:, None] + torch.arange(self.h)[None]]

    def segment_pairs(self, s: np.ndarray, i: Tensor, x0: Tensor) -> Tensor:
        """The subgoal pairs [B, 8] of segments x0 = ``segments(s, i)``: their own endpoint states."""
        return endpoint_pairs(x0)

    def mismatch_rewards(self, s: np.ndarray, i: Tensor, s_other: Tensor, j: Tensor) -> np.ndarray:
        """App. D.4's reward [B] of segment i of the windows at s, scored against another window's
        subgoal: subgoal j + 1 of the window at ``s_other`` (``rewards.reward_to_subgoal``, env units)."""
        sub_raw = self.raw[np.asarray(s_other) + (np.asarray(j) + 1) * (self.h - 1), :2]
        return rewards_lib.reward_to_subgoal(self.raw_segments(s, i), sub_raw, self.cfg.reward_threshold, self.pace)

    def any_segments(self, B: int, g: torch.Generator) -> Tensor:
        """B h-step windows starting anywhere in the stream: normalised [B, h, 6]."""
        first = torch.randint(0, self.stream.shape[0] - self.h + 1, (B,), generator=g)
        return self.stream[first[:, None] + torch.arange(self.h)[None]]

    def any_segments_with_pairs(self, B: int, g: torch.Generator) -> Tuple[Tensor, Tensor]:
        """B h-step windows starting anywhere [B, h, 6] and their own endpoint pairs [B, 8] (the
        inpainting LL's training data: any window's two ends are a subgoal pair it may be given)."""
        x0 = self.any_segments(B, g)
        return x0, endpoint_pairs(x0)


# ----------------------------------------------------------------------------- training batches
LLBatch = Tuple[Tensor, Optional[Tensor], Optional[Tensor], Inpaint]


def inpainting_ll_batch(cfg, hd: HierData, B: int, g: torch.Generator) -> LLBatch:
    """The inpainting LL (BHD's, and CHD's ``"hl_x0"``): any h-step window of the stream with both
    endpoint states inpainted clean (so they carry no loss), and with ``cfg.ll_endpoint_cond`` the
    same pair as the cond vector. Returns (x0 [B, h, 6], t None (drawn by the loss), pair [B, 8]
    or None, Inpaint)."""
    x0, pair = hd.any_segments_with_pairs(B, g)
    D = hd.layout.state_dim
    cond = Inpaint.at_indices(tuple(x0.shape), {0: pair[:, :D], -1: pair[:, D:]}, dims=hd.layout.row_states) \
        if hd.layout.row_states is not None else Inpaint(torch.zeros_like(x0, dtype=torch.bool), x0)
    return x0, None, pair if cfg.ll_cond_vector else None, cond


def noisy_pair_ll_batch(cfg, d: GaussianDiffusion, hd: HierData, B: int, g: torch.Generator) -> LLBatch:
    """CHD's LL term of L_Diff (App. D.1), eps_theta_x(g_{t-1,i}, tau^x_{t,i}, t): (x0 [B, h, 6],
    t [B], the cond pair g_{t-1} [B, 8], Inpaint).

    Each element is segment i ~ U{0..N-1} of a random L-step window; t ~ U{1..T}; its subgoal
    pair is the window's subgoals (its own endpoint states) noised to level t-1 with noise drawn
    independently of the segment's (the two levels' forward processes are independent,
    Sec. 3.1). As at sampling time, the plan's start (i = 0: the pair's first half and the
    segment's first state) and goal (i = N-1: second half, last state) stay clean. The Inpaint
    overwrites entries of x_t that carry no loss: the plan's clean start / goal, and with
    ``ll_subgoal_input="cond+inpaint"`` both endpoint states, set to the pair at x_t's level.
    With ``cfg.ll_cond_dropout`` p the cond is [B, 9]: the pair and a 1 flag, or, with
    probability p, zeros and a 0 flag (the LL then also learns without its pair, for
    classifier-free guidance)."""
    s = hd.draw_starts(B, g)
    i = torch.randint(0, cfg.n_segments, (B,), generator=g)
    t = torch.randint(1, d.T + 1, (B,), generator=g)
    x0 = hd.segments(s, i)
    pair0 = hd.segment_pairs(s, i, x0)
    lay = hd.layout
    D = lay.state_dim
    keep = torch.zeros_like(pair0, dtype=torch.bool)
    keep[i == 0, :D] = True
    keep[i == cfg.n_segments - 1, D:] = True
    if lay.known is not None:                 # inpainted at every subgoal: clean at every level
        keep |= lay.known_pair()
    pair_t = torch.where(keep, pair0, d.q_sample(pair0, t - 1, generator=g))       # g_{t-1}: the cond
    mask = torch.zeros_like(x0, dtype=torch.bool)
    values = x0.clone()
    if cfg.ll_input == "cond+inpaint":
        # the endpoint states of x_t hold the pair one forward step further, g_t ~ q(g_t | g_{t-1}),
        # as the HL chain's tau^g_t is at sampling time (clean where it is the start / goal)
        st = lay.require_row_states("ll_subgoal_input='cond+inpaint'")
        pair_in = torch.where(keep, pair0, d.q_step(pair_t, t, generator=g))
        mask[:, 0, st] = True
        mask[:, -1, st] = True
        values[:, 0, st] = pair_in[:, :D]
        values[:, -1, st] = pair_in[:, D:]
    elif lay.row_states is not None:
        mask[i == 0, 0, lay.row_states] = True
        mask[i == cfg.n_segments - 1, -1, lay.row_states] = True
    if cfg.ll_cond_dropout > 0:
        present = (torch.rand(B, generator=g) >= cfg.ll_cond_dropout).to(pair_t.dtype)[:, None]
        pair_t = torch.cat([pair_t * present, present], dim=-1)
    return x0, t, pair_t, Inpaint(mask, values)
