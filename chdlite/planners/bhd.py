"""The baseline hierarchical diffuser (BHD), Sec. 2.3 and Appendix B of the paper.

Two stages, strictly one after the other (2T sequential network rounds):

1. HL: the subgoal diffuser p_theta_g(tau^g_{t-1} | tau^g_t) over tau^g [1, K, 4], start and goal
   inpainted, guided by the HL classifier p(O | tau^g_t) (Appendix B, "HL reverse process"):
   mean <- mu_theta_g + lambda_g Sigma_t grad J(mu_theta_g), T steps.
2. LL: the segment diffuser fills all N = K-1 segments [N, h, 6] in one batch, each with its two
   clean subgoals inpainted as endpoints (p_theta_x(tau^x_{t-1} | tau^x_t, tau^g_0)), T steps.

The LL is trained Diffuser-style on h-step windows with both endpoints inpainted (the "LL
planner" of Appendix B); the HL and the classifier are shared with CHD (``hierarchy``).
"""
from __future__ import annotations

import time
from typing import Optional

import numpy as np
import torch

from chdlite.hier_configs import HierConfig
from chdlite.diffusion import GaussianDiffusion
from chdlite.domain import STATE_DIM     # given subgoals are a maze experiment (chapter 4)
from chdlite.guidance import ValueGuide
from chdlite.hierarchical_data import segment_endpoint_condition
from chdlite.planners import hierarchy as H
from chdlite.planners.base import Plan


def build(cfg: HierConfig):
    """(hl, ll, diffusion) of a BHD config."""
    if cfg.kind != "bhd":
        raise ValueError(f"bhd.build needs kind 'bhd', got {cfg.kind!r}")
    return H.build_hl(cfg), H.build_ll(cfg), GaussianDiffusion.for_config(cfg)


class BHDPlanner(H.HierPlanner):
    """BHD: HL subgoals first (optionally guided by the HL classifier), then the LL segments;
    ``plan()`` as in :class:`~chdlite.planners.hierarchy.HierPlanner`, 2T sequential rounds."""

    kind = "bhd"

    def hl_guide(self, cond_g) -> Optional[ValueGuide]:
        """BHD's HL classifier guidance (Appendix B): :meth:`HierPlanner.hl_value_guide`."""
        return self.hl_value_guide(cond_g)

    @torch.no_grad()
    def plan(self, obs, goal_xy, seed: int = 0, return_frames: bool = False,
             subgoals: Optional[np.ndarray] = None) -> Plan:
        """One BHD plan from ``obs`` (x, y, vx, vy) to ``goal_xy``. With ``return_frames``, ``info``
        holds ``subgoal_frames`` [T+1, K, 4] (tau^g_T..tau^g_0) and ``frames`` [T+1, L, 6] (the
        joined LL chain; its first frame is pure noise with the subgoals inpainted).

        ``subgoals`` [K, 4] (env units) skips the HL stage and fills the segments between these
        subgoals instead (BHD's LL never moves them: the experiment of chapter 4). Their first
        and last rows must be the start state and (goal, zero velocity)."""
        c, d = self.cfg, self.diffusion
        hl, ll = self.hl_net(), self.ll_net()          # traced once, outside the timing
        t0 = time.perf_counter()
        s0, sg = self.domain.endpoints(obs, goal_xy, self.device)
        z = self.noise(seed)
        cond_g, _ = self.conditions(s0, sg)
        guide = self.hl_guide(cond_g)
        if subgoals is not None:
            tau_g = self._given_subgoals(subgoals, s0, sg)
            frames_g = [tau_g]
            guide = None
        else:
            tau_g = cond_g(z.g_T)
            frames_g = [tau_g]
            for t in range(d.T, 0, -1):                          # rounds 1..T: the HL chain
                tt = H.levels(t, 1, self.device)
                post = d.p_mean_variance(hl(tau_g, tt), tau_g, tt)
                tau_g = d.step(post, tt, guide=guide, noise=z.z_g[t], condition=cond_g).x
                frames_g.append(tau_g)
        t_hl = time.perf_counter() - t0
        # the subgoals are final: every segment is a Diffuser inpainting problem between two of them
        cond_x = segment_endpoint_condition(tau_g, c.h, self.layout)
        tau_x = cond_x(z.x_T)
        frames_x = [tau_x]
        ll_cond = self.ll_cond(tau_g)
        for t in range(d.T, 0, -1):                          # rounds T+1..2T: the LL chain
            tt = H.levels(t, c.n_segments, self.device)
            post = d.p_mean_variance(ll(tau_x, tt, *ll_cond), tau_x, tt)
            tau_x = d.step(post, tt, noise=z.z_x[t], condition=cond_x).x
            frames_x.append(tau_x)
        n_hl = 0 if subgoals is not None else d.T
        info = {"rounds": n_hl + d.T, "hl_calls": n_hl, "ll_calls": d.T,
                "classifier_calls": 0 if guide is None else d.T * c.n_guide_steps,
                "seconds": time.perf_counter() - t0, "hl_seconds": t_hl}
        if not return_frames:
            frames_g = frames_x = None
        return self.assemble(tau_g, tau_x, info, frames_g, frames_x)

    def _given_subgoals(self, subgoals, s0, sg):
        """Validated user subgoals [K, 4] (env units) -> normalised tau^g_0 [1, K, 4]."""
        K = self.cfg.n_subgoals
        if self.layout.row_states is None:
            raise ValueError("given subgoals are a maze experiment (chapter 4); this planner's domain "
                             f"is {type(self.domain).__name__}")
        sub = np.asarray(subgoals, dtype=np.float64)
        if sub.shape != (K, STATE_DIM):
            raise ValueError(f"subgoals must have shape ({K}, {STATE_DIM}) for this config, got {sub.shape}")
        if not np.all(np.isfinite(sub)):
            raise ValueError("subgoals contain NaN or inf")
        states = self.domain.states
        tau_g = torch.as_tensor(states.normalize(sub)[None], dtype=torch.float32, device=self.device)
        for which, row, want in (("first", tau_g[0, 0], s0[0]), ("last", tau_g[0, -1], sg[0])):
            if not torch.allclose(row, want, atol=1e-3):
                expected = states.unnormalize(want[None].cpu().numpy())[0]
                raise ValueError(f"the {which} subgoal must be {np.round(expected, 4).tolist()} (the plan's "
                                 f"{'start state' if which == 'first' else 'goal with zero velocity'}), "
                                 f"got {sub[0 if which == 'first' else -1].tolist()}")
        return tau_g


def train(cfg: HierConfig, retrain: bool = False, progress: bool = True) -> BHDPlanner:
    """Train (or load from the cache) the HL, the LL and the classifier of a BHD config."""
    if cfg.kind != "bhd":
        raise ValueError(f"bhd.train needs a config of kind 'bhd', got {cfg.kind!r}")
    return BHDPlanner.from_checkpoint(cfg, H.load_payloads(cfg, retrain, progress))
