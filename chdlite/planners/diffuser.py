"""The flat Diffuser planner (Janner et al. 2022): one diffusion model over the whole trajectory.

A trajectory is ``tau = [B, H, 6]`` with rows ``(x, y, vx, vy, ax, ay)`` min-max normalised to
[-1, 1]. Goal-reaching is conditioning by inpainting: the start state at index 0 and the goal
state (goal xy, zero velocity) at index H-1 are written in after the initial noise and after
every reverse step, and in training (so they carry no loss).
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from chdlite import data as data_lib
from chdlite.configs import DiffuserConfig
from chdlite.diffusion import GaussianDiffusion
from chdlite.domain import PAIR_DIM, STATE_DIM, TRANSITION_DIM, MazeDomain, transitions
from chdlite.guidance import Inpaint
from chdlite.nets import TemporalUnet
from chdlite.planners.base import Plan
from chdlite.training import cached, fit, seed_everything


def build(cfg: DiffuserConfig):
    """The network and the diffusion schedule of a config."""
    net = TemporalUnet(cfg.horizon, TRANSITION_DIM, dim=cfg.dim, dim_mults=cfg.dim_mults,
                       cond_dim=PAIR_DIM if cfg.endpoint_cond else 0)
    return net, GaussianDiffusion.for_config(cfg)


def endpoint_condition(start: torch.Tensor, goal: torch.Tensor, horizon: int) -> Inpaint:
    """Inpaint the normalised start state at index 0 and goal state at index H-1.

    start, goal: ``[B, 4]`` normalised states. Returns a condition for ``[B, H, 6]`` samples.
    """
    B = start.shape[0]
    return Inpaint.at_indices((B, horizon, TRANSITION_DIM), {0: start, -1: goal}, dims=slice(0, STATE_DIM))


def endpoint_vector(cond: Inpaint) -> torch.Tensor:
    """The inpainted start and goal states as one flat vector per sample: [B, 8]."""
    return torch.cat([cond.values[:, 0, :STATE_DIM], cond.values[:, -1, :STATE_DIM]], dim=-1)


def make_denoiser(net: TemporalUnet, cfg: DiffuserConfig, cond: Inpaint):
    """f(x_t, t) for the sampler and the loss.

    With ``cfg.endpoint_cond`` the network also receives the inpainted start and goal as a flat
    vector added to its time embedding. This is our addition to Diffuser, not the paper's: a pure
    inpainting model has to carry the endpoint information through the convolutions from the
    two ends of the horizon, which takes many training steps to learn; giving the same
    information to every layer shortens that (chapter 3 trains both).
    Inpainting is still applied, so the endpoints stay exact. ``endpoint_cond=False`` is plain
    Diffuser (the full budget, and an exercise of chapter 3).
    """
    if not cfg.endpoint_cond:
        return lambda x, t: net(x, t)
    vec = endpoint_vector(cond)
    return lambda x, t: net(x, t, vec)


class DiffuserPlanner:
    """Plans with a trained (EMA) temporal U-Net.

    ==============================  ===========  ==============================================
    ``plan(obs, goal_xy, seed)``    Shape        Description
    ==============================  ===========  ==============================================
    obs                             (4,)         start state (x, y, vx, vy), env units
    goal_xy                         (2,)         goal position (the goal state has zero velocity)
    -> ``Plan.states``              [H, 4]       the planned states, H = ``cfg.horizon``
    -> ``Plan.actions``             [H, 2]       planned actions
    ==============================  ===========  ==============================================
    """

    def __init__(self, cfg: DiffuserConfig, net: TemporalUnet, diffusion: GaussianDiffusion,
                 normalizer: "data_lib.Normalizer", history: Optional[dict] = None, checkpoint: Optional[dict] = None):
        self.cfg, self.net, self.diffusion, self.normalizer = cfg, net.eval(), diffusion, normalizer
        self.domain = MazeDomain(cfg.data.maze, normalizer)
        self.history = history or {}
        self.checkpoint = checkpoint

    @property
    def horizon(self) -> int:
        return self.cfg.horizon

    def denoiser_for(self, cond: Inpaint):
        """The denoiser f(x_t, t) of one planning problem (``cond``: its endpoint condition)."""
        return make_denoiser(self.net, self.cfg, cond)

    def condition_for(self, obs, goal_xy, batch: int = 1) -> Inpaint:
        """The endpoint condition of a plan request (refused with a ValueError where the domain
        cannot plan it), for ``batch`` samples."""
        s0, sg = self.domain.endpoints(obs, goal_xy)
        return endpoint_condition(s0.expand(batch, -1), sg.expand(batch, -1), self.horizon)

    @torch.no_grad()
    def plan(self, obs, goal_xy, seed: int = 0, return_frames: bool = False) -> Plan:
        """Sample one trajectory from ``obs`` ([x, y, vx, vy]) to ``goal_xy``.

        Returns a Plan with states [H, 4] and actions [H, 2] in environment coordinates; with
        ``return_frames`` the whole chain x_T..x_0 is in ``plan.info["frames"]`` ([T+1, H, 6]).
        """
        g = torch.Generator().manual_seed(int(seed))
        cond = self.condition_for(obs, goal_xy)
        shape = (1, self.horizon, TRANSITION_DIM)
        out = self.diffusion.sample(self.denoiser_for(cond), shape, generator=g, condition=cond, return_frames=return_frames)
        x0, frames = out if return_frames else (out, None)
        states, actions = self.domain.decode(x0[0])
        info = {}
        if frames is not None:
            info["frames"] = self.normalizer.unnormalize(frames[:, 0].numpy())
        return Plan(states=states, actions=actions, subgoals=None, info=info)

    @classmethod
    def from_checkpoint(cls, cfg: DiffuserConfig, payload: dict, use_ema: bool = True, snapshot: Optional[int] = None):
        net, diffusion = build(cfg)
        if snapshot is not None:
            state = payload["snapshots"][str(snapshot)]["net"]
        else:
            state = payload["ema" if use_ema else "state"]["net"]
        net.load_state_dict(state)
        normalizer = data_lib.Normalizer.from_state_dict(payload["extra"]["normalizer"])
        return cls(cfg, net, diffusion, normalizer, history=payload["extra"].get("history"), checkpoint=payload)

    def snapshots(self):
        """Training steps at which EMA snapshots were kept (for learning curves)."""
        return sorted(int(k) for k in (self.checkpoint or {}).get("snapshots", {}))

    def at_snapshot(self, step: int) -> "DiffuserPlanner":
        return DiffuserPlanner.from_checkpoint(self.cfg, self.checkpoint, snapshot=step)


def training_data(cfg):
    """Demonstrations, the fitted normaliser and the valid window starts for a config."""
    demos = data_lib.demonstrations(maze=cfg.data.maze, n_steps=cfg.data.n_steps, seed=cfg.data.seed,
                                    action_noise=cfg.data.action_noise)
    normalizer = data_lib.Normalizer().fit(transitions(demos))
    starts = data_lib.windows(demos, cfg.horizon)
    return demos, normalizer, starts


def _train(cfg: DiffuserConfig, progress: bool = True) -> dict:
    demos, normalizer, starts = training_data(cfg)
    gen = seed_everything(cfg.seed)
    net, diffusion = build(cfg)

    def loss_fn(step, g):
        idx = torch.randint(0, len(starts), (cfg.batch_size,), generator=g).numpy()
        batch = data_lib.stack_window(demos, starts[idx], cfg.horizon)
        x0 = torch.as_tensor(normalizer.normalize(batch), dtype=torch.float32)
        cond = endpoint_condition(x0[:, 0, :STATE_DIM], x0[:, -1, :STATE_DIM], cfg.horizon)
        return {"loss": diffusion.training_loss(make_denoiser(net, cfg, cond), x0, generator=g, condition=cond)}

    res = fit({"net": net}, loss_fn, steps=cfg.train_steps, lr=cfg.lr, generator=gen, ema_decay=cfg.ema_decay,
              snapshot_every=cfg.snapshot_every, desc=f"train {cfg.name}", progress=progress,
              lr_warmup=cfg.lr_warmup)
    return res.checkpoint_parts(normalizer)


def train(cfg: DiffuserConfig, retrain: bool = False, progress: bool = True) -> DiffuserPlanner:
    """Train (or load from the cache) a Diffuser planner for ``cfg``."""
    payload = cached("diffuser", cfg, lambda: _train(cfg, progress), retrain=retrain)
    return DiffuserPlanner.from_checkpoint(cfg, payload)
