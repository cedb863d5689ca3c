"""Classifier guidance for the flat Diffuser: the baseline the paper compares against.

The paper's Diffuser baseline is guided (App. E: "U-net as the diffusion backbone and classifier
guidance for reward maximization", for every method). This module gives the flat planner the
classifier BHD's HL has, over the whole trajectory instead of the subgoals:

    J_phi(tau_t, t) ~ R(tau) = -k*(tau),     k* = steps before the goal is reached

where the goal is the trajectory's final (x, y) and "reached" means within ``reward_threshold``
(``rewards.steps_to_goal``, the return App. E.1 names, the same target as BHD's HL classifier).
The sampler then moves each reverse mean by lambda * Sigma_t * grad J (Diffuser's guided
sampling; Eq. (15) of App. B written for the flat trajectory), inside the guidance window
t_stopgrad <= t <= t_max, with the start and goal inpainted again after every gradient step.

======  ==========  ==============================================================
Symbol  Shape       Description
======  ==========  ==============================================================
tau_t   [B, H, 6]   the noisy trajectory at level t, start and goal inpainted
t       [B]         its noise level, 0..T (0 = clean)
J       [B]         predicted return in steps (log p(O = 1 | tau) up to a constant)
======  ==========  ==============================================================

``python -m chdlite.diffuser_recipe`` chooses lambda (and the horizon and training length)
on validation seeds; this module only trains the value and builds the guided planner.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch

from chdlite import windows as windows_lib
from chdlite import rewards
from chdlite.configs import DiffuserConfig
from chdlite.diffusion import GaussianDiffusion
from chdlite.domain import MAZE, layout_for
from chdlite.guidance import ValueGuide
from chdlite.nets import ValueNet
from chdlite.planners.diffuser import DiffuserPlanner, MazeWindows, endpoint_condition
from chdlite.training import cached, fit, seed_everything

Tensor = torch.Tensor


@dataclass(frozen=True)
class FlatValueConfig:
    """The value network J_phi of one Diffuser config and its training recipe (the sizes of the
    hierarchies' segment classifier: ``HierConfig.cls_dim`` / ``cls_dim_mults``)."""

    dim: int = 16
    dim_mults: Tuple[int, ...] = (1, 2, 4)
    batch_size: int = 64
    train_steps: int = 2000
    lr: float = 1e-3
    reward_threshold: float = rewards.REWARD_THRESHOLD

    def __post_init__(self):
        if self.train_steps < 1 or self.batch_size < 1:
            raise ValueError(f"FlatValueConfig needs train_steps >= 1 and batch_size >= 1, "
                             f"got {self.train_steps} and {self.batch_size}")


def value_key(cfg: DiffuserConfig, vcfg: FlatValueConfig) -> dict:
    """The value's cache key: what shapes its training data (the Diffuser's data, horizon and
    noise schedule, the seed) and its own recipe. The Diffuser's network is not part of it, so
    one value serves every Diffuser trained on the same windows."""
    return {"data": cfg.data, "horizon": cfg.horizon, "n_diffusion_steps": cfg.n_diffusion_steps,
            "schedule": cfg.schedule, "seed": cfg.seed, "value": vcfg}


def reward_scale(horizon: int) -> float:
    """The net regresses R / (H - 1), a target in [-1, 0]; :func:`log_p` undoes it, so that
    lambda = 1 is the plain posterior with log p(O = 1 | tau) = R in steps (as
    ``classifiers.reward_scale`` does for the hierarchies)."""
    return 1.0 / (horizon - 1)


def noisy_value_inputs(cfg: DiffuserConfig, vcfg: FlatValueConfig, d: GaussianDiffusion, windows: MazeWindows,
                       B: int, g: torch.Generator):
    """One training batch (tau_t [B, H, 6], t [B], target [B]): demonstration windows noised to
    a level t ~ U{0..T}, their start and goal kept clean as the sampler inpaints them, and the
    scaled return -k* / (H - 1) of the clean window."""
    idx = torch.randint(0, len(windows.starts), (B,), generator=g).numpy()
    rows = windows_lib.stack_window(windows.demos, windows.starts[idx], cfg.horizon)            # raw units
    R = -rewards.steps_to_goal(rows, vcfg.reward_threshold).astype(np.float32)
    x0 = torch.as_tensor(windows.normalizer.normalize(rows), dtype=torch.float32)
    t = torch.randint(0, d.T + 1, (B,), generator=g)
    st = MAZE.row_states
    cond = endpoint_condition(x0[:, 0, st], x0[:, -1, st], cfg.horizon)
    x_t = cond(d.q_sample(x0, t, generator=g))
    return x_t, t, torch.as_tensor(R * reward_scale(cfg.horizon))


def _train_value(cfg: DiffuserConfig, vcfg: FlatValueConfig, progress: bool) -> dict:
    windows = MazeWindows(cfg)
    gen = seed_everything(cfg.seed + 1)
    net, d = ValueNet(cfg.horizon, MAZE.row_dim, dim=vcfg.dim, dim_mults=vcfg.dim_mults), GaussianDiffusion.for_config(cfg)

    def loss_fn(step, g):
        x, t, target = noisy_value_inputs(cfg, vcfg, d, windows, vcfg.batch_size, g)
        return {"loss_value": ((net(x, t) - target) ** 2).mean()}

    res = fit({"value": net}, loss_fn, steps=vcfg.train_steps, lr=vcfg.lr, generator=gen,
              desc=f"train {cfg.name} value", progress=progress)
    return res.checkpoint_parts(windows.normalizer)


def train_value(cfg: DiffuserConfig, vcfg: FlatValueConfig = FlatValueConfig(), retrain: bool = False,
                progress: bool = True) -> ValueNet:
    """The trained (EMA) value network of a maze Diffuser config, from the cache if it is there."""
    return load_value(cfg, vcfg, retrain, progress)[0]


def load_value(cfg: DiffuserConfig, vcfg: FlatValueConfig = FlatValueConfig(), retrain: bool = False,
               progress: bool = True):
    """(the trained value network, its checkpoint payload: training seconds and loss history)."""
    if layout_for(cfg).row_states is None:
        raise ValueError(f"{cfg.name}: the flat value is a maze classifier (its reward counts steps to a goal "
                         "position); the kitchen's Diffuser is unguided")
    payload = cached("diffuser-value", value_key(cfg, vcfg), lambda: _train_value(cfg, vcfg, progress), retrain=retrain)
    net = ValueNet(cfg.horizon, MAZE.row_dim, dim=vcfg.dim, dim_mults=vcfg.dim_mults)
    net.load_state_dict(payload["ema"]["value"])
    return net.eval(), payload


def log_p(net: ValueNet, horizon: int):
    """log p(O = 1 | tau_t) = J_phi(tau_t, t) in steps: the function :class:`ValueGuide` climbs."""
    scale = reward_scale(horizon)
    return lambda x, t: net(x, t) / scale


@dataclass(frozen=True)
class FlatGuidance:
    """The sampling settings of the guided Diffuser (BHD's HL guidance fields, same meaning):
    ``scale`` lambda (0: unguided, the registered ``diffuser-<maze>``), ``n_guide_steps``,
    ``t_stopgrad`` and ``t_max`` (the window t_stopgrad <= t <= t_max; None: no upper cut-off)."""

    scale: float = 1.0
    n_guide_steps: int = 1
    t_stopgrad: int = 0
    t_max: Optional[int] = 8

    def __post_init__(self):
        if not np.isfinite(self.scale) or self.scale < 0:
            raise ValueError(f"guidance scale lambda must be a finite number >= 0, got {self.scale!r}")
        if self.n_guide_steps < 0 or self.t_stopgrad < 0:
            raise ValueError(f"n_guide_steps and t_stopgrad must be >= 0, got {self.n_guide_steps} and {self.t_stopgrad}")


class GuidedDiffuser:
    """The Diffuser with classifier guidance: ``DiffuserPlanner.plan`` with a :class:`ValueGuide`
    on J_phi. The same network and sampler as the unguided planner; only the mean moves.

    ``plan(obs, goal_xy, seed)`` -> ``Plan`` (states [H, 4], actions [H, 2]), as the Diffuser's."""

    def __init__(self, planner: DiffuserPlanner, value: ValueNet, guidance: FlatGuidance = FlatGuidance()):
        if not isinstance(planner, DiffuserPlanner):
            raise TypeError(f"GuidedDiffuser guides a DiffuserPlanner, got {type(planner).__name__}")
        if value.horizon != planner.horizon:
            raise ValueError(f"the value reads horizon {value.horizon}, the Diffuser plans {planner.horizon}")
        self.planner, self.value, self.guidance = planner, value, guidance
        self.cfg = planner.cfg

    @property
    def horizon(self) -> int:
        return self.planner.horizon

    def with_options(self, **changes) -> "GuidedDiffuser":
        """The same networks with other :class:`FlatGuidance` settings."""
        return GuidedDiffuser(self.planner, self.value, dataclasses.replace(self.guidance, **changes))

    def guide(self) -> Optional[ValueGuide]:
        """The ValueGuide of these settings (without its inpainting condition, which the
        Diffuser adds per plan); None when lambda = 0."""
        c = self.guidance
        if c.scale == 0:
            return None
        return ValueGuide(log_p(self.value, self.horizon), scale=c.scale, n_guide_steps=c.n_guide_steps,
                          t_stopgrad=c.t_stopgrad, t_max=c.t_max)

    def plan(self, obs, goal_xy, seed: int = 0, return_frames: bool = False):
        return self.planner.plan(obs, goal_xy, seed=seed, return_frames=return_frames, guide=self.guide())
