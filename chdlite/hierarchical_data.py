"""The HL/LL split of a plan, and the training data drawn in that layout (BHD and CHD).

Shapes (B plans stack in front):

* tau_g: ``[B, K, 4]`` subgoals (x, y, vx, vy), normalised; tau_g[:, 0] is the start and
  tau_g[:, -1] the goal.
* tau_x: ``[B * N, h, 6]`` segments (x, y, vx, vy, ax, ay), N = K - 1, plan-major; segment i runs
  from subgoal i to subgoal i + 1 inclusive, so neighbours share an endpoint and a joined plan has
  L = N (h - 1) + 1 states.
* a subgoal pair ``(g_i, g_{i+1})``: ``[B * N, 8]``, one row per segment.

The splitting of raw windows and the segment rewards are in :mod:`chdlite.data`; this module
turns them into tensors for the networks: :class:`HierData` (the normalised demonstrations of a
config) and one batch builder per trained component.
"""
from __future__ import annotations

import functools

from typing import Optional, Tuple

import numpy as np
import torch

from chdlite import data as data_lib
from chdlite.diffusion import GaussianDiffusion
from chdlite.domain import PAIR_DIM, STATE_DIM, TRANSITION_DIM, transitions
from chdlite.guidance import Inpaint

Tensor = torch.Tensor


# ----------------------------------------------------------------------------- the layout
def subgoal_pairs(tau_g: Tensor) -> Tensor:
    """(g_i, g_{i+1}) for every segment: [B, K, 4] -> [B * N, 8] (plan-major, then segment)."""
    return torch.cat([tau_g[:, :-1], tau_g[:, 1:]], dim=-1).reshape(-1, PAIR_DIM)


def endpoint_pairs(tau_x: Tensor) -> Tensor:
    """Each segment's own first and last states side by side: [M, h, 6] -> [M, 8]."""
    return torch.cat([tau_x[:, 0, :STATE_DIM], tau_x[:, -1, :STATE_DIM]], dim=-1)


def join_segments(tau_x: Tensor, n_segments: int) -> Tensor:
    """Join segments without duplicate endpoints: [B * N, h, D] -> [B, N (h-1) + 1, D].

    Segment i contributes its first h - 1 states (the steps it owns, as in
    ``data.segment_rewards``); the last segment also contributes its final state."""
    BN, h, D = tau_x.shape
    x = tau_x.reshape(BN // n_segments, n_segments, h, D)
    body = x[:, :, :-1].reshape(x.shape[0], n_segments * (h - 1), D)
    return torch.cat([body, x[:, -1, -1:]], dim=1)


def subgoal_condition(start: Tensor, goal: Tensor, K: int) -> Inpaint:
    """Inpaint tau^g[:, 0] = start and tau^g[:, -1] = goal (all 4 state dims): [B, K, 4]."""
    return Inpaint.at_indices((start.shape[0], K, STATE_DIM), {0: start, -1: goal})


def segment_endpoint_condition(tau_g: Tensor, h: int) -> Inpaint:
    """The inpainting LL's condition: segment i's first state = g_i and last state = g_{i+1}.

    tau_g [B, K, 4] -> an Inpaint for segments [B * N, h, 6] (on tau_g's device)."""
    pairs = subgoal_pairs(tau_g)
    cond = Inpaint.at_indices((pairs.shape[0], h, TRANSITION_DIM),
                              {0: pairs[:, :STATE_DIM], -1: pairs[:, STATE_DIM:]}, dims=slice(0, STATE_DIM))
    return cond.to(tau_g.device)


def with_segment_endpoints(tau_x: Tensor, tau_g: Tensor) -> Tensor:
    """``segment_endpoint_condition(tau_g, h)(tau_x)`` without building the condition: tau_x
    [B * N, h, 6] with segment i's first state set to g_i and its last to g_{i+1} (tau_g [B, K, 4]).
    The same values (a copy, then two slice writes); CHD's rounds call it, where building and
    checking a fresh mask every round would cost more than the write."""
    pairs = subgoal_pairs(tau_g).to(tau_x.dtype)
    if pairs.shape[0] != tau_x.shape[0]:
        raise ValueError(f"{tau_g.shape[0]} plan(s) of {tau_g.shape[1]} subgoals give {pairs.shape[0]} segments, "
                         f"but tau_x holds {tau_x.shape[0]}")
    out = tau_x.clone()
    out[:, 0, :STATE_DIM] = pairs[:, :STATE_DIM]
    out[:, -1, :STATE_DIM] = pairs[:, STATE_DIM:]
    return out


def plan_endpoint_condition(start: Tensor, goal: Tensor, n_segments: int, h: int) -> Inpaint:
    """Only the plan's known start (segment 1, index 0) and goal (segment N, index h - 1).

    start, goal: [B, 4] -> an Inpaint for segments [B * N, h, 6]."""
    B = start.shape[0]
    mask = torch.zeros(B, n_segments, h, TRANSITION_DIM, dtype=torch.bool)
    values = torch.zeros(B, n_segments, h, TRANSITION_DIM, dtype=start.dtype)
    mask[:, 0, 0, :STATE_DIM] = True
    values[:, 0, 0, :STATE_DIM] = start.cpu()
    mask[:, -1, -1, :STATE_DIM] = True
    values[:, -1, -1, :STATE_DIM] = goal.cpu()
    shape = (B * n_segments, h, TRANSITION_DIM)
    return Inpaint(mask.reshape(shape), values.reshape(shape))


# ----------------------------------------------------------------------------- the data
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
    """

    def __init__(self, cfg, normalizer: Optional[data_lib.Normalizer] = None):
        self.cfg = cfg
        demos = data_lib.demonstrations(maze=cfg.data.maze, n_steps=cfg.data.n_steps, seed=cfg.data.seed,
                                        action_noise=cfg.data.action_noise)
        raw = transitions(demos)
        # a given normaliser (a trained model's) scales held-out data as that model saw its own
        self.normalizer = normalizer if normalizer is not None else data_lib.Normalizer().fit(raw)
        self.stream = torch.as_tensor(self.normalizer.normalize(raw), dtype=torch.float32)
        self.raw = raw
        self.K, self.h, self.N, self.L = cfg.n_subgoals, cfg.h, cfg.n_segments, cfg.plan_length
        self.starts = data_lib.hierarchical_windows(demos, self.K, self.h)
        self.sub_index = torch.as_tensor(data_lib.subgoal_indices(self.K, self.h))

    def draw_starts(self, B: int, g: torch.Generator) -> np.ndarray:
        return self.starts[torch.randint(0, len(self.starts), (B,), generator=g).numpy()]

    def windows(self, s: np.ndarray) -> Tensor:
        """Normalised windows [B, L, 6] at starts s [B]."""
        return self.stream[torch.as_tensor(s)[:, None] + torch.arange(self.L)[None]]

    def subgoals(self, s: np.ndarray) -> Tensor:
        """The clean subgoals tau^g_0 [B, K, 4] of the windows at starts s [B]."""
        return self.windows(s)[:, self.sub_index, :STATE_DIM]

    def rewards(self, s: np.ndarray, target: Optional[str] = None) -> np.ndarray:
        """Segment rewards [B, N] of the raw windows at starts s (``data.segment_rewards`` with
        ``target``, default the config's ``segment_reward``)."""
        w = self.raw[s[:, None] + np.arange(self.L)[None], :2]
        return data_lib.segment_rewards(w, self.K, self.h, self.cfg.reward_threshold,
                                        self.cfg.segment_reward if target is None else target)

    @functools.cached_property
    def pace(self) -> float:
        """The demonstrations' mean distance per step (env units), for :func:`data.reward_to_subgoal`."""
        return float(np.linalg.norm(np.diff(self.raw[:, :2], axis=0), axis=-1).mean())

    def raw_segments(self, s: np.ndarray, i: Tensor) -> np.ndarray:
        """Segment i [B] of the windows at s [B] in env units: (x, y) [B, h, 2]."""
        first = np.asarray(s) + i.numpy() * (self.h - 1)
        return self.raw[first[:, None] + np.arange(self.h)[None], :2]

    def segments(self, s: np.ndarray, i: Tensor) -> Tensor:
        """Segment i [B] of the windows at s [B]: normalised [B, h, 6]."""
        first = torch.as_tensor(s) + i * (self.h - 1)
        return self.stream[first[:, None] + torch.arange(self.h)[None]]

    def any_segments(self, B: int, g: torch.Generator) -> Tensor:
        """B h-step windows starting anywhere in the stream: normalised [B, h, 6]."""
        first = torch.randint(0, self.stream.shape[0] - self.h + 1, (B,), generator=g)
        return self.stream[first[:, None] + torch.arange(self.h)[None]]


# ----------------------------------------------------------------------------- training batches
LLBatch = Tuple[Tensor, Optional[Tensor], Optional[Tensor], Inpaint]


def inpainting_ll_batch(cfg, hd: HierData, B: int, g: torch.Generator) -> LLBatch:
    """The inpainting LL (BHD's, and CHD's ``"hl_x0"``): any h-step window of the stream with both
    endpoint states inpainted clean (so they carry no loss), and with ``cfg.ll_endpoint_cond`` the
    same pair as the cond vector. Returns (x0 [B, h, 6], t None (drawn by the loss), pair [B, 8]
    or None, Inpaint)."""
    x0 = hd.any_segments(B, g)
    cond = Inpaint.at_indices(tuple(x0.shape), {0: x0[:, 0, :STATE_DIM], -1: x0[:, -1, :STATE_DIM]},
                              dims=slice(0, STATE_DIM))
    return x0, None, endpoint_pairs(x0) if cfg.ll_cond_vector else None, cond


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
    pair0 = endpoint_pairs(x0)
    keep = torch.zeros_like(pair0, dtype=torch.bool)
    keep[i == 0, :STATE_DIM] = True
    keep[i == cfg.n_segments - 1, STATE_DIM:] = True
    pair_t = torch.where(keep, pair0, d.q_sample(pair0, t - 1, generator=g))       # g_{t-1}: the cond
    mask = torch.zeros_like(x0, dtype=torch.bool)
    values = x0.clone()
    if cfg.ll_input == "cond+inpaint":
        # the endpoint states of x_t hold the pair one forward step further, g_t ~ q(g_t | g_{t-1}),
        # as the HL chain's tau^g_t is at sampling time (clean where it is the start / goal)
        pair_in = torch.where(keep, pair0, d.q_step(pair_t, t, generator=g))
        mask[:, 0, :STATE_DIM] = True
        mask[:, -1, :STATE_DIM] = True
        values[:, 0, :STATE_DIM] = pair_in[:, :STATE_DIM]
        values[:, -1, :STATE_DIM] = pair_in[:, STATE_DIM:]
    else:
        mask[i == 0, 0, :STATE_DIM] = True
        mask[i == cfg.n_segments - 1, -1, :STATE_DIM] = True
    if cfg.ll_cond_dropout > 0:
        present = (torch.rand(B, generator=g) >= cfg.ll_cond_dropout).to(pair_t.dtype)[:, None]
        pair_t = torch.cat([pair_t * present, present], dim=-1)
    return x0, t, pair_t, Inpaint(mask, values)
