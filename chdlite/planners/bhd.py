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

from chdlite.configs import HierConfig
from chdlite.guidance import ValueGuide
from chdlite.planners import hierarchy as H
from chdlite.planners.base import Plan
from chdlite.planners.diffuser import STATE_DIM
from chdlite.training import fit, seed_everything


def build(cfg: HierConfig):
    """(hl, ll, diffusion) of a BHD config; the LL takes no cond vector."""
    if cfg.kind != "bhd":
        raise ValueError(f"bhd.build needs kind 'bhd', got {cfg.kind!r}")
    return H.build_hl(cfg), H.build_ll(cfg), H.build_diffusion(cfg)


class BHDPlanner(H.HierPlanner):
    """BHD: HL subgoals first (optionally guided by the HL classifier), then the LL segments.

    ``plan(obs, goal_xy, seed)`` returns a Plan with states [L, 4], actions [L, 2] and
    subgoals [K, 4], L = (K-1)(h-1)+1; ``info["rounds"] = 2T``."""

    kind = "bhd"

    def hl_guide(self, cond_g) -> Optional[ValueGuide]:
        """BHD's HL classifier guidance (Appendix B): J(mu) = grad log p(O | tau^g)|_{tau^g = mu},
        scaled by lambda_g Sigma_t, at the steps t_stopgrad <= t <= t_max; log p(O) = the
        predicted total reward in steps."""
        c = self.cfg
        if c.classifier == "none" or c.lambda_g == 0:
            return None
        net, unit = self.classifiers["hl"], 1.0 / H.reward_scale(c)     # log p(O) = R in steps
        return ValueGuide(lambda x, t: unit * net(cond_g(x), t), scale=c.lambda_g, n_guide_steps=c.n_guide_steps,
                          t_stopgrad=c.t_stopgrad, t_max=c.t_max, condition=cond_g)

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
        s0, sg = self._endpoints(obs, goal_xy)
        z = self._noise(seed)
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
                tt = self._t(t, 1)
                post = d.p_mean_variance(hl(tau_g, tt), tau_g, tt)
                mean = post.mean if guide is None else guide(post.mean, H.guidance_var(post), tt)
                tau_g = cond_g(d.add_noise(mean, post.log_var, tt, noise=z.z_g[t]))
                frames_g.append(tau_g)
        t_hl = time.perf_counter() - t0
        # the subgoals are final: every segment is a Diffuser inpainting problem between two of them
        cond_x = H.on_device(H.segment_endpoint_condition(tau_g, c.h), self.device)
        tau_x = cond_x(z.x_T)
        frames_x = [tau_x]
        ll_cond = (H.subgoal_pairs(tau_g),) if self.ll.embed.cond_dim else ()
        for t in range(d.T, 0, -1):                          # rounds T+1..2T: the LL chain
            tt = self._t(t, c.n_segments)
            post = d.p_mean_variance(ll(tau_x, tt, *ll_cond), tau_x, tt)
            tau_x = cond_x(d.add_noise(post.mean, post.log_var, tt, noise=z.z_x[t]))
            frames_x.append(tau_x)
        n_hl = 0 if subgoals is not None else d.T
        info = {"rounds": n_hl + d.T, "hl_calls": n_hl, "ll_calls": d.T,
                "classifier_calls": 0 if guide is None else d.T * c.n_guide_steps,
                "seconds": time.perf_counter() - t0, "hl_seconds": t_hl}
        if not return_frames:
            frames_g = frames_x = None
        return self._plan(tau_g, tau_x, info, frames_g, frames_x)

    def _given_subgoals(self, subgoals, s0, sg):
        """Validated user subgoals [K, 4] (env units) -> normalised tau^g_0 [1, K, 4]."""
        K = self.cfg.n_subgoals
        sub = np.asarray(subgoals, dtype=np.float64)
        if sub.shape != (K, STATE_DIM):
            raise ValueError(f"subgoals must have shape ({K}, {STATE_DIM}) for this config, got {sub.shape}")
        if not np.all(np.isfinite(sub)):
            raise ValueError("subgoals contain NaN or inf")
        tau_g = torch.as_tensor(self.states.normalize(sub)[None], dtype=torch.float32, device=self.device)
        for which, row, want in (("first", tau_g[0, 0], s0[0]), ("last", tau_g[0, -1], sg[0])):
            if not torch.allclose(row, want, atol=1e-3):
                expected = self.states.unnormalize(want[None].cpu().numpy())[0]
                raise ValueError(f"the {which} subgoal must be {np.round(expected, 4).tolist()} (the plan's "
                                 f"{'start state' if which == 'first' else 'goal with zero velocity'}), "
                                 f"got {sub[0 if which == 'first' else -1].tolist()}")
        return tau_g

    @classmethod
    def from_checkpoint(cls, cfg: HierConfig, payloads: dict, use_ema: bool = True, device="cpu") -> "BHDPlanner":
        """``payloads``: {"hl": ..., "ll": ..., "classifier-<mode>": ...} checkpoint payloads."""
        hl, ll, classifiers, normalizer = H.modules_from_payloads(cfg, payloads, use_ema)
        return cls(cfg, hl, ll, normalizer, classifiers, payloads, device)


def _train_ll(cfg: HierConfig, progress: bool = True) -> dict:
    """BHD's LL: any h-step window of the stream, both endpoint states inpainted clean (so they
    carry no loss), and with ``ll_endpoint_cond`` also given as the cond vector [B, 8]; the DDPM
    simple loss. ``ll_batch_size`` segments per step."""
    hd = H.HierData(cfg)
    gen = seed_everything(cfg.seed)
    ll, d = H.build_ll(cfg), H.build_diffusion(cfg)      # also CHD's "hl_x0" LL
    n_starts = hd.stream.shape[0] - cfg.h + 1

    def loss_fn(step, g):
        first = torch.randint(0, n_starts, (cfg.ll_batch_size,), generator=g)
        x0 = hd.stream[first[:, None] + torch.arange(cfg.h)[None]]
        cond = H.Inpaint.at_indices(tuple(x0.shape), {0: x0[:, 0, :STATE_DIM], -1: x0[:, -1, :STATE_DIM]},
                                    dims=slice(0, STATE_DIM))
        if ll.embed.cond_dim:
            pair = torch.cat([x0[:, 0, :STATE_DIM], x0[:, -1, :STATE_DIM]], dim=-1)
            return {"loss_x": d.training_loss(lambda x, tt: ll(x, tt, pair), x0, generator=g, condition=cond)}
        return {"loss_x": d.training_loss(ll, x0, generator=g, condition=cond)}

    res = fit({"ll": ll}, loss_fn, steps=cfg.train_steps, lr=cfg.lr, generator=gen, ema_decay=cfg.ema_decay,
              desc=f"train {cfg.name} LL", progress=progress, lr_warmup=cfg.lr_warmup,
              snapshot_every=cfg.snapshot_every)
    return dict(modules=res.modules, ema=res.ema, extra=H._extra(hd, res), snapshots=res.snapshots)


def train(cfg: HierConfig, retrain: bool = False, progress: bool = True) -> BHDPlanner:
    """Train (or load from the cache) the HL, the LL and the classifier of a BHD config."""
    if cfg.kind != "bhd":
        raise ValueError(f"bhd.train needs a config of kind 'bhd', got {cfg.kind!r}")
    payloads = H.load_payloads(cfg, "bhd-ll", lambda: _train_ll(cfg, progress), retrain, progress)
    return BHDPlanner.from_checkpoint(cfg, payloads)
