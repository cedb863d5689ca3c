"""The flat Diffuser planner (Janner et al. 2022): one diffusion model over the whole trajectory.

A trajectory is ``tau = [B, H, 6]`` with rows ``(x, y, vx, vy, ax, ay)`` min-max normalised to
[-1, 1]. Goal-reaching is conditioning by inpainting: the start state at index 0 and the goal
state (goal xy, zero velocity) at index H-1 are written in after the initial noise and after
every reverse step, and in training (so they carry no loss).

In the kitchen a row is one action in analog bits ([B, H, 16]) and holds no state, so nothing
is inpainted and the start and goal states reach the network only as its cond vector
(``endpoint_cond``, which the kitchen's configs therefore keep on).
"""
from __future__ import annotations

import dataclasses
from functools import partial
from typing import Callable, Optional

import torch

from chdlite import data as data_lib
from chdlite import windows as windows_lib
from chdlite.configs import DiffuserConfig
from chdlite.diffusion import GaussianDiffusion
from chdlite.domain import MAZE, for_config, layout_for, transitions
from chdlite.guidance import Inpaint, ValueGuide
from chdlite.nets import TemporalUnet
from chdlite.self_conditioning import SelfConditionedChain, training_denoiser
from chdlite.training import cached, checkpoint_path, fit, seed_everything
from chdlite.workers import missing


def build(cfg: DiffuserConfig):
    """The network and the diffusion schedule of a config."""
    lay = layout_for(cfg)
    if lay.row_states is None and not cfg.endpoint_cond:
        raise ValueError(f"{cfg.name}: this domain's rows hold no state, so the start and goal can only reach "
                         "the network as its cond vector; keep endpoint_cond=True")
    net = TemporalUnet(cfg.horizon, lay.row_dim, dim=cfg.dim, dim_mults=cfg.dim_mults,
                       cond_dim=lay.pair_dim if cfg.endpoint_cond else 0,
                       in_dim=2 * lay.row_dim if cfg.self_condition else None)
    return net, GaussianDiffusion.for_config(cfg)


def endpoint_condition(start: torch.Tensor, goal: torch.Tensor, horizon: int, layout=MAZE) -> Inpaint:
    """Inpaint the normalised start state at index 0 and goal state at index H-1.

    start, goal: ``[B, 4]`` normalised states. Returns a condition for ``[B, H, 6]`` samples
    (empty where rows hold no state, as in the kitchen).
    """
    B = start.shape[0]
    shape = (B, horizon, layout.row_dim)
    if layout.row_states is None:
        return Inpaint(torch.zeros(shape, dtype=torch.bool), torch.zeros(shape))
    return Inpaint.at_indices(shape, {0: start, -1: goal}, dims=layout.row_states)


def endpoint_vector(start: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """The start and goal states as one flat vector per sample: [B, 8] (kitchen [B, 448])."""
    return torch.cat([start, goal], dim=-1)


def make_denoiser(net: Callable, cfg: DiffuserConfig, vec: torch.Tensor):
    """f(x_t, t) for the sampler and the loss, from the network (or, with ``cfg.self_condition``,
    its self-conditioned wrapper: :mod:`chdlite.self_conditioning`).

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
                 normalizer: "windows_lib.Normalizer", history: Optional[dict] = None, checkpoint: Optional[dict] = None):
        self.cfg, self.net, self.diffusion, self.normalizer = cfg, net.eval(), diffusion, normalizer
        self.device = next(net.parameters()).device
        self.domain = for_config(cfg, normalizer)
        self.layout = self.domain.layout
        self.history = history or {}
        self.checkpoint = checkpoint

    @property
    def horizon(self) -> int:
        return self.cfg.horizon

    def endpoints(self, obs, goal, batch: int = 1):
        """(inpainting condition, endpoint vector [batch, 2 D]) of a plan request, on the
        planner's device (refused with a ValueError where the domain cannot plan it)."""
        s0, sg = self.domain.endpoints(obs, goal)
        s0, sg = s0.expand(batch, -1), sg.expand(batch, -1)
        cond = endpoint_condition(s0, sg, self.horizon, self.layout).to(self.device)
        return cond, endpoint_vector(s0, sg).to(self.device)

    def to(self, device) -> "DiffuserPlanner":
        """Move the network and the schedule to ``device`` (e.g. "cuda"), in place; returns self.
        The plan's noise still comes from a CPU generator, so a seed plans the same samples on
        every device (up to the device's arithmetic)."""
        self.device = torch.device(device)
        self.net.to(self.device)
        self.diffusion.to(self.device)
        return self

    @torch.no_grad()
    def plan(self, obs, goal_xy, seed: int = 0, return_frames: bool = False, guide: Optional[ValueGuide] = None):
        """Sample one trajectory from ``obs`` ([x, y, vx, vy]) to ``goal_xy``.

        ``guide``: classifier guidance of each reverse mean (a :class:`ValueGuide` without a
        condition; the plan's start and goal inpainting is added to it here, so gradient steps
        never move them). ``chdlite.flat_value.GuidedDiffuser`` builds it from a trained value.

        Returns a Plan with states [H, 4] and actions [H, 2] in environment coordinates; with
        ``return_frames`` the whole chain x_T..x_0 is in ``plan.info["frames"]`` ([T+1, H, 6]).
        In the kitchen: ``plan(initial_state, goal_state)`` -> a TokenPlan (actions [H, 2]).
        """
        g = torch.Generator().manual_seed(int(seed))
        cond, vec = self.endpoints(obs, goal_xy)
        shape = (1, self.horizon, self.layout.row_dim)
        net = SelfConditionedChain(self.net, self.diffusion.T) if self.cfg.self_condition else self.net
        if guide is not None:
            if guide.condition is not None:
                raise ValueError("give plan() a ValueGuide without a condition: the plan adds its own endpoints")
            guide = dataclasses.replace(guide, condition=cond)
        out = self.diffusion.sample(make_denoiser(net, self.cfg, vec), shape, generator=g, condition=cond,
                                    return_frames=return_frames, guide=guide)
        x0, frames = out if return_frames else (out, None)
        return self.domain.flat_plan(x0[0], None if frames is None else frames[:, 0])

    @classmethod
    def from_checkpoint(cls, cfg: DiffuserConfig, payload: dict, use_ema: bool = True, snapshot: Optional[int] = None):
        net, diffusion = build(cfg)
        if snapshot is not None:
            state = payload["snapshots"][str(snapshot)]["net"]
        else:
            state = payload["ema" if use_ema else "state"]["net"]
        net.load_state_dict(state)
        normalizer = windows_lib.Normalizer.from_state_dict(payload["extra"]["normalizer"])
        return cls(cfg, net, diffusion, normalizer, history=payload["extra"].get("history"), checkpoint=payload)

    def snapshots(self):
        """Training steps at which EMA snapshots were kept (for learning curves)."""
        return sorted(int(k) for k in (self.checkpoint or {}).get("snapshots", {}))

    def at_snapshot(self, step: int) -> "DiffuserPlanner":
        return DiffuserPlanner.from_checkpoint(self.cfg, self.checkpoint, snapshot=step)


def training_data(cfg):
    """Demonstrations, the fitted normaliser and the valid window starts for a config."""
    demos = data_lib.demonstrations_for(cfg.data)
    normalizer = windows_lib.Normalizer().fit(transitions(demos))
    starts = windows_lib.windows(demos, cfg.horizon)
    return demos, normalizer, starts


class MazeWindows:
    """The flat planner's training data in a maze: H-step windows of the demonstration stream."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.demos, self.normalizer, self.starts = training_data(cfg)

    def batch(self, B: int, g: torch.Generator):
        """(x0 [B, H, 6], start [B, 4], goal [B, 4]), normalised: the windows' own two ends."""
        idx = torch.randint(0, len(self.starts), (B,), generator=g).numpy()
        rows = windows_lib.stack_window(self.demos, self.starts[idx], self.cfg.horizon)
        x0 = torch.as_tensor(self.normalizer.normalize(rows), dtype=torch.float32)
        st = MAZE.row_states
        return x0, x0[:, 0, st], x0[:, -1, st]


def flat_data(cfg):
    """The training data of a flat config: its ``data`` field's ``flat_data`` (the kitchen's) or
    :class:`MazeWindows`."""
    make = getattr(cfg.data, "flat_data", None)
    return make(cfg) if make is not None else MazeWindows(cfg)


def _train(cfg: DiffuserConfig, progress: bool = True) -> dict:
    data = flat_data(cfg)
    gen = seed_everything(cfg.seed)
    net, diffusion = build(cfg)
    lay = layout_for(cfg)

    def loss_fn(step, g):
        x0, start, goal = data.batch(cfg.batch_size, g)
        cond = endpoint_condition(start, goal, cfg.horizon, lay)
        f = training_denoiser(net, g) if cfg.self_condition else net
        denoiser = make_denoiser(f, cfg, endpoint_vector(start, goal))
        return {"loss": diffusion.training_loss(denoiser, x0, generator=g, condition=cond)}

    res = fit({"net": net}, loss_fn, steps=cfg.train_steps, lr=cfg.lr, generator=gen, ema_decay=cfg.ema_decay,
              snapshot_every=cfg.snapshot_every, desc=f"train {cfg.name}", progress=progress,
              lr_warmup=cfg.lr_warmup)
    return res.checkpoint_parts(data.normalizer)


def train(cfg: DiffuserConfig, retrain: bool = False, progress: bool = True) -> DiffuserPlanner:
    """Train (or load from the cache) a Diffuser planner for ``cfg``."""
    payload = cached("diffuser", cfg, lambda: _train(cfg, progress), retrain=retrain)
    return DiffuserPlanner.from_checkpoint(cfg, payload)


def training_jobs(cfg: DiffuserConfig, retrain: bool = False) -> list:
    """The model of ``cfg`` as a :class:`~chdlite.workers.Job` if it is not cached yet (or
    ``retrain``), for :func:`chdlite.train_many`."""
    return missing(cfg.name, checkpoint_path("diffuser", cfg), partial(train, cfg, retrain),
                   partial(flat_data, cfg), retrain)
