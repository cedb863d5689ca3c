"""Measurements the chapters make of trained hierarchical planners (nothing here plans).

* :func:`classifier_accuracy`: held-out R^2 of a classifier against the noise level.
* :func:`cond_reliance`: whether CHD's ``"cond"`` LL believes its own noisy states or its
  subgoal pair about where a segment ends.
* :func:`subgoal_adherence`: the ``"cond"`` LL's chain alone between given subgoals: how far its
  segment ends land from them.
"""
from __future__ import annotations

import dataclasses
from typing import Dict, Optional

import torch

from chdlite.classifiers import noisy_classifier_inputs
from chdlite.diffusion import GaussianDiffusion
from chdlite.domain import STATE_DIM, TRANSITION_DIM
from chdlite.hierarchical_data import HierData, plan_endpoint_condition, subgoal_condition, subgoal_pairs


@torch.no_grad()
def classifier_accuracy(planner, mode: Optional[str] = None, levels=None, n: int = 1024,
                        data_seed: int = 12345, seed: int = 0) -> Dict[int, float]:
    """Held-out R^2 of a trained classifier against the noise level: {t: R^2}.

    The inputs are drawn as in training (``noisy_classifier_inputs`` at a fixed level t) from a
    fresh demonstration stream (``data_seed``, not the training data); R^2 = 1 - SSE / SST of
    the predicted (scaled) reward of the segment (``"segment"``) or window (``"hl"``,
    ``"trajectory"``). ``levels`` default: 0, 4, ..., T."""
    cfg = planner.cfg
    mode = mode or cfg.classifier
    if mode not in planner.classifiers:
        raise ValueError(f"classifier {mode!r} is not loaded in this planner (loaded: {sorted(planner.classifiers)})")
    if n < 2:
        raise ValueError(f"n must be at least 2 to compute R^2, got {n}")
    held_out = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, seed=data_seed))
    hd = HierData(held_out, normalizer=planner.normalizer)    # the trained model's scaling, not a refit
    d = GaussianDiffusion.for_config(cfg)
    net = planner.classifiers[mode].cpu()
    levels = list(range(0, d.T + 1, 4)) if levels is None else [int(v) for v in levels]
    out = {}
    for t in levels:
        if not 0 <= t <= d.T:
            raise ValueError(f"noise level {t} outside 0..{d.T}")
        g = torch.Generator().manual_seed(seed + t)
        x, tt, cond, target = noisy_classifier_inputs(cfg, d, hd, n, g, mode, level=t)
        pred = net(x, tt, cond).double()
        target = target.double()
        out[t] = float(1.0 - ((pred - target) ** 2).sum() / ((target - target.mean()) ** 2).sum())
    net.to(planner.device)
    return out


@torch.no_grad()
def cond_reliance(planner, levels=None, n: int = 256, seed: int = 0) -> dict:
    """Which input the LL believes about a segment's end: its own noisy states or its subgoal pair.

    For each level t, segment inputs are built as in training (``hierarchical_data.noisy_pair_ll_batch``) but with the
    cond pair taken from ANOTHER window B while tau^x_t comes from window A. With A's end e_A
    and B's end e_B (inner segment endpoints, normalised x, y) and the LL's predicted clean end
    e_hat, the reliance is the projection
        alpha_t = <e_hat - e_A, e_B - e_A> / |e_B - e_A|^2,
    0 if the LL follows its own states, 1 if it follows the subgoal pair. Returns
    {"levels": [...], "alpha": [...] (median over segments), "end_error": [...] (median
    |e_hat - e_A| with the matching pair, in normalised units)}. Only for the ``"cond"`` LL."""
    c, d = planner.cfg, planner.diffusion
    if c.ll_subgoal_input != "cond":
        raise ValueError(f"cond_reliance measures the 'cond' LL; this planner's LL reads {c.ll_subgoal_input!r}")
    hd = HierData(c)
    levels = list(range(1, d.T + 1, 3)) if levels is None else [int(v) for v in levels]
    g = torch.Generator().manual_seed(seed)
    out = {"levels": levels, "alpha": [], "end_error": []}
    for t in levels:
        if not 1 <= t <= d.T:
            raise ValueError(f"LL levels are 1..{d.T}, got {t}")
        s = hd.draw_starts(n, g)
        i = torch.randint(0, c.n_segments - 1, (n,), generator=g)       # the end is an inner subgoal
        xa = hd.segments(s, i)
        xb = hd.segments(hd.draw_starts(n, g), i)
        tt = torch.full((n,), t)
        x_t = d.q_sample(xa, tt, generator=g)
        start_clean = i == 0                                             # the plan's start stays clean
        x_t[start_clean, 0, :STATE_DIM] = xa[start_clean, 0, :STATE_DIM]
        pair = lambda x: torch.cat([x[:, 0, :STATE_DIM], x[:, -1, :STATE_DIM]], -1)
        noise = torch.randn(n, 2 * STATE_DIM, generator=g)
        pa, pb = (d.q_sample(pair(x), tt - 1, noise=noise) for x in (xa, xb))
        x0_of = lambda pairs: d.p_mean_variance(planner.ll(x_t, tt, *planner.ll_cond_from_pairs(pairs)),
                                                x_t, tt).x0[:, -1, :2]
        e_a, e_b = xa[:, -1, :2], xb[:, -1, :2]
        e_hat = x0_of(pb)
        v = e_b - e_a
        ok = v.norm(dim=-1) > 0.1                                        # windows that end apart
        alpha = ((e_hat - e_a) * v).sum(-1)[ok] / (v * v).sum(-1)[ok]
        out["alpha"].append(float(alpha.median()))
        out["end_error"].append(float((x0_of(pa) - e_a).norm(dim=-1).median()))
    return out


@torch.no_grad()
def subgoal_adherence(planner, n: int = 64, seed: int = 0, chain: str = "clean") -> dict:
    """Run the LL chain ALONE between given demonstration subgoals and measure whether the
    segments meet them: the subgoal chain is teacher-forced, either the clean tau^g_0 at every
    level (``chain="clean"``) or a genuine forward-noised chain tau^g_0 -> tau^g_T
    (``"forward"``, the marginals the LL was trained on).

    Returns ``{"end_error": [n, N-1] distance (env units) of each inner segment end from its
    subgoal, "junction_gap": [n, N-1] distance between segment i's last and segment i+1's
    first state}``. For the inpainting LLs ("hl_x0" / "cond+inpaint") the inner endpoints are
    written in, so use it for the ``"cond"`` LL."""
    c, d = planner.cfg, planner.diffusion
    if chain not in ("clean", "forward"):
        raise ValueError(f"chain must be 'clean' or 'forward', got {chain!r}")
    if c.ll_subgoal_input != "cond":
        raise ValueError(f"subgoal_adherence measures the 'cond' LL; this planner's LL reads {c.ll_subgoal_input!r}")
    hd = HierData(c)
    g = torch.Generator().manual_seed(seed)
    g0 = hd.windows(hd.draw_starts(n, g))[:, hd.sub_index, :STATE_DIM]
    levels = [g0]
    for t in range(1, d.T + 1):
        levels.append(d.q_step(levels[-1], t, generator=g) if chain == "forward" else g0)
    N, h = c.n_segments, c.h
    cond_g = subgoal_condition(g0[:, 0], g0[:, -1], c.n_subgoals)
    cond_x = plan_endpoint_condition(g0[:, 0], g0[:, -1], N, h)
    x = cond_x(torch.randn(n * N, h, TRANSITION_DIM, generator=g))
    for t in range(d.T, 0, -1):
        tt = torch.full((n * N,), t)
        pairs = subgoal_pairs(cond_g(levels[t - 1]))
        post = d.p_mean_variance(planner.ll(x, tt, *planner.ll_cond_from_pairs(pairs)), x, tt)
        x = cond_x(d.add_noise(post.mean, post.log_var, tt, generator=g))
    xs = torch.as_tensor(planner.normalizer.unnormalize(x.reshape(n, N, h, TRANSITION_DIM).numpy()))
    sub = torch.as_tensor(planner.domain.states.unnormalize(g0.numpy()))
    return {"end_error": (xs[:, :-1, -1, :2] - sub[:, 1:-1, :2]).norm(dim=-1).numpy(),
            "junction_gap": (xs[:, :-1, -1, :2] - xs[:, 1:, 0, :2]).norm(dim=-1).numpy()}
