"""The joint diffusion model (JDM), Sec. 3.1 and Appendix C of the paper.

Two chains over the subgoals tau^g ``[B, K, 4]`` and the trajectory tau^x ``[B, H, 6]`` are
noised independently (Eqs. (2)-(3)) and denoised jointly (Eq. (4)):

    p(tau^g_{0:T}, tau^x_{0:T}) = p(tau^g_T) p(tau^x_T)
        prod_t  p_theta_g(tau^g_{t-1} | tau^g_t, tau^x_t)  p_theta_x(tau^x_{t-1} | tau^g_{t-1}, tau^x_t)

so the HL denoiser reads the noisy trajectory and the LL denoiser reads the HL sample one step
ahead. Here the subgoals are states of the trajectory itself (at K evenly spaced indices), the
setting in which the paper argues JDM is "equivalent to the flat diffusion planner": the HL
chain carries nothing the LL chain does not already hold.
"""
from __future__ import annotations

from functools import partial

import numpy as np
import torch

from chdlite import windows as windows_lib
from chdlite.configs import JDMConfig
from chdlite.diffusion import GaussianDiffusion
from chdlite.domain import STATE_DIM, TRANSITION_DIM, MazeDomain
from chdlite.hierarchical_data import subgoal_condition
from chdlite.nets import MLPDenoiser, TemporalUnet
from chdlite.planners.base import Plan
from chdlite.planners.diffuser import endpoint_condition, training_data
from chdlite.training import cached, checkpoint_path, fit, seed_everything
from chdlite.workers import missing


def subgoal_indices(horizon: int, n_subgoals: int) -> np.ndarray:
    """K evenly spaced trajectory indices from 0 to H-1 (the first is the start, the last the goal)."""
    if n_subgoals < 2:
        raise ValueError(f"need at least 2 subgoals (start and goal), got {n_subgoals}")
    return np.round(np.linspace(0, horizon - 1, n_subgoals)).astype(int)


def build(cfg: JDMConfig):
    K, H = cfg.n_subgoals, cfg.horizon
    hl = MLPDenoiser(K, STATE_DIM, hidden=cfg.hl_hidden, depth=3, cond_dim=H * TRANSITION_DIM)
    ll = TemporalUnet(H, TRANSITION_DIM, dim=cfg.dim, dim_mults=cfg.dim_mults, cond_dim=K * STATE_DIM)
    return hl, ll, GaussianDiffusion.for_config(cfg)


class JDMPlanner:
    """Samples (tau^g, tau^x) jointly; ``plan()`` returns the trajectory with the subgoals."""

    def __init__(self, cfg: JDMConfig, hl, ll, diffusion, normalizer, history=None, checkpoint=None):
        self.cfg, self.hl, self.ll, self.diffusion, self.normalizer = cfg, hl.eval(), ll.eval(), diffusion, normalizer
        self.history = history or {}
        self.checkpoint = checkpoint
        self.domain = MazeDomain(cfg.data.maze, normalizer)
        self.index = subgoal_indices(cfg.horizon, cfg.n_subgoals)

    @torch.no_grad()
    def plan(self, obs, goal_xy, seed: int = 0, return_frames: bool = False) -> Plan:
        s0, sg = self.domain.endpoints(obs, goal_xy)
        g = torch.Generator().manual_seed(int(seed))
        cfg, d = self.cfg, self.diffusion
        cond_g = subgoal_condition(s0, sg, cfg.n_subgoals)
        cond_x = endpoint_condition(s0, sg, cfg.horizon)
        tau_g = cond_g(torch.randn((1, cfg.n_subgoals, STATE_DIM), generator=g))
        tau_x = cond_x(torch.randn((1, cfg.horizon, TRANSITION_DIM), generator=g))
        frames_g, frames_x = [tau_g], [tau_x]
        for t in range(d.T, 0, -1):
            # HL step: tau^g_{t-1} ~ p(. | tau^g_t, tau^x_t)
            tau_x_flat = tau_x.flatten(1)
            step_g = d.reverse_step(lambda x, tt: self.hl(x, tt, tau_x_flat), tau_g, t, generator=g, condition=cond_g)
            tau_g = step_g.x
            # LL step: tau^x_{t-1} ~ p(. | tau^g_{t-1}, tau^x_t)
            tau_g_flat = tau_g.flatten(1)
            step_x = d.reverse_step(lambda x, tt: self.ll(x, tt, tau_g_flat), tau_x, t, generator=g, condition=cond_x)
            tau_x = step_x.x
            if return_frames:
                frames_g.append(tau_g)
                frames_x.append(tau_x)
        states, actions = self.domain.decode(tau_x[0])
        info = {"subgoal_index": self.index}
        if return_frames:
            info["frames"] = self.normalizer.unnormalize(torch.cat(frames_x).numpy())
            info["subgoal_frames"] = self.domain.decode_states(torch.cat(frames_g))
        return Plan(states=states, actions=actions, subgoals=self.domain.decode_states(tau_g[0]), info=info)

    @classmethod
    def from_checkpoint(cls, cfg: JDMConfig, payload: dict, use_ema: bool = True):
        hl, ll, diffusion = build(cfg)
        state = payload["ema" if use_ema else "state"]
        hl.load_state_dict(state["hl"])
        ll.load_state_dict(state["ll"])
        normalizer = windows_lib.Normalizer.from_state_dict(payload["extra"]["normalizer"])
        return cls(cfg, hl, ll, diffusion, normalizer, history=payload["extra"].get("history"), checkpoint=payload)


def _train(cfg: JDMConfig, progress: bool = True) -> dict:
    demos, normalizer, starts = training_data(cfg)
    gen = seed_everything(cfg.seed)
    hl, ll, d = build(cfg)
    index = torch.as_tensor(subgoal_indices(cfg.horizon, cfg.n_subgoals))

    def loss_fn(step, g):
        idx = torch.randint(0, len(starts), (cfg.batch_size,), generator=g).numpy()
        x0 = torch.as_tensor(normalizer.normalize(windows_lib.stack_window(demos, starts[idx], cfg.horizon)),
                             dtype=torch.float32)
        g0 = x0[:, index, :STATE_DIM]                      # tau^g_0: states on the trajectory
        B = x0.shape[0]
        t = torch.randint(1, d.T + 1, (B,), generator=g)
        cond_x = endpoint_condition(x0[:, 0, :STATE_DIM], x0[:, -1, :STATE_DIM], cfg.horizon)
        cond_g = subgoal_condition(g0[:, 0], g0[:, -1], cfg.n_subgoals)
        # independent forward processes (Eqs. (2)-(3)); the LL reads tau^g one level less noisy
        x_t = cond_x(d.q_sample(x0, t, generator=g))
        g_prev = cond_g(d.q_sample(g0, t - 1, generator=g))
        loss_g = d.training_loss(lambda x, tt: hl(x, tt, x_t.flatten(1)), g0, generator=g, condition=cond_g, t=t)
        loss_x = d.training_loss(lambda x, tt: ll(x, tt, g_prev.flatten(1)), x0, generator=g, condition=cond_x, t=t)
        return {"loss_g": loss_g, "loss_x": loss_x}

    res = fit({"hl": hl, "ll": ll}, loss_fn, steps=cfg.train_steps, lr=cfg.lr, generator=gen,
              ema_decay=cfg.ema_decay, desc=f"train {cfg.name}", progress=progress, lr_warmup=cfg.lr_warmup)
    return res.checkpoint_parts(normalizer)


def train(cfg: JDMConfig, retrain: bool = False, progress: bool = True) -> JDMPlanner:
    """Train (or load from the cache) the joint diffusion model of ``cfg``."""
    payload = cached("jdm", cfg, lambda: _train(cfg, progress), retrain=retrain)
    return JDMPlanner.from_checkpoint(cfg, payload)


def training_jobs(cfg: JDMConfig, retrain: bool = False) -> list:
    """The model of ``cfg`` as a :class:`~chdlite.workers.Job` if it is not cached yet (or
    ``retrain``), for :func:`chdlite.train_many`."""
    return missing(cfg.name, checkpoint_path("jdm", cfg), partial(train, cfg, retrain),
                   partial(training_data, cfg), retrain)
