"""Named configurations and the two budgets.

``get(name, budget=...)`` returns a frozen dataclass. ``budget="default"`` is sized so every
chapter runs in minutes on a 2-core CPU; ``budget="full"`` gives the paper-scale settings
(Table 5 of the paper and the maze2d configs of Diffuser's public code). The environment
variable ``CHDLITE_BUDGET`` sets the budget for a whole notebook run.

Every field of a flat planner's config takes part in its cache key
(``chdlite.training.checkpoint_path``), the data settings included, so changing anything
retrains. This module holds the registry, the demonstrations' settings (:class:`DataConfig`) and
the planners over one whole trajectory (Diffuser, JDM); the hierarchical planners' config,
whose model fields build the keys of its components and whose sampling fields none, is
:mod:`chdlite.hier_configs`, and the kitchen's :mod:`chdlite.kitchen_configs`. Both register
their names here when the package is imported.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Callable, Dict, Optional, Tuple

from chdlite.data import check_dwell_prob
from chdlite.envs.maps import ENV_IDS
from chdlite.self_conditioning import check_supported

BUDGETS = ("default", "full")
# bump when a change to the code makes old checkpoints of the same config invalid
MODEL_FORMAT = 1

DEMO_WORLDS = ("pymunk", "pointmaze")
HIER_SUBGOALS = {"umaze": 5, "medium": 12, "large": 16}   # the paper's HL horizons K (Table 5)


@dataclass(frozen=True)
class DataConfig:
    """Which demonstrations to generate (the D4RL recipe, ``chdlite.data``). ``world``: the
    simulator the expert drives, the pymunk twin (the book's) or MuJoCo PointMaze (chapter 8's
    transfer gap); left out of the cache keys while it is the twin, so the models trained before
    the option existed keep their names."""

    maze: str = "umaze"
    n_steps: int = 200_000
    seed: int = 0
    action_noise: float = 0.5
    world: str = field(default="pymunk", metadata={"omit_at_default": True})
    # not D4RL's recipe: on arrival the expert waits up to this many steps (chdlite.data); left
    # out of the keys at 0, as the world
    dwell_steps: int = field(default=0, metadata={"omit_at_default": True})
    # the share of arrivals that wait (the others change goal at once): mixes the two paces
    dwell_prob: float = field(default=1.0, metadata={"omit_at_default": True})

    def __post_init__(self):
        if self.world not in DEMO_WORLDS:
            raise ValueError(f"DataConfig.world must be one of {DEMO_WORLDS}, got {self.world!r}")
        if (isinstance(self.dwell_steps, bool) or not isinstance(self.dwell_steps, int)
                or self.dwell_steps < 0):
            raise ValueError(f"DataConfig.dwell_steps must be a non-negative integer, got {self.dwell_steps!r}")
        try:
            check_dwell_prob(self.dwell_prob, self.dwell_steps)
        except ValueError as e:
            raise ValueError(f"DataConfig.{e}") from None


@dataclass(frozen=True)
class TrajectoryConfig:
    """What the planners over one whole trajectory [H, 6] share (Diffuser, JDM): the data, the
    horizon H, the diffusion schedule, the temporal U-Net and its training recipe."""

    name: str
    budget: str
    data: DataConfig
    horizon: int = 128
    n_diffusion_steps: int = 32
    predict: str = "x0"            # "x0" (Diffuser's maze2d choice) or "eps"
    schedule: str = "cosine"
    dim: int = 32
    dim_mults: Tuple[int, ...] = (1, 2, 4)
    batch_size: int = 32
    lr: float = 2e-4
    lr_warmup: int = 0
    train_steps: int = 4000
    ema_decay: float = 0.995
    seed: int = 0
    snapshot_every: int = 0        # keep EMA snapshots for a learning curve (0: none)
    model_format: int = MODEL_FORMAT
    kind: str = "trajectory"

    @property
    def env_id(self) -> str:
        return ENV_IDS[self.data.maze]


@dataclass(frozen=True)
class DiffuserConfig(TrajectoryConfig):
    """The flat Diffuser planner (Janner et al. 2022) and its training recipe."""

    endpoint_cond: bool = False    # also feed the inpainted start and goal to every layer (see diffuser.py)
    # Analog Bits' self-conditioning (chdlite.self_conditioning); left out of the cache key when
    # off, so the models trained before the option existed keep their names
    self_condition: bool = field(default=False, metadata={"omit_at_default": True})
    kind: str = "diffuser"

    def __post_init__(self):
        if self.self_condition:
            check_supported(self.name, self.predict)


@dataclass(frozen=True)
class JDMConfig(TrajectoryConfig):
    """The joint diffusion model (Sec. 3.1): subgoals tau^g and trajectory tau^x, each denoiser
    conditioned on the other level."""

    n_subgoals: int = 5
    hl_hidden: int = 256
    train_steps: int = 2000
    kind: str = "jdm"


def _diffuser(maze: str, budget: str) -> DiffuserConfig:
    if budget == "full":
        # Diffuser's public maze2d settings: horizon / steps 128/64, 256/256, 384/256;
        # channels 32 x (1, 4, 8); lr 2e-4; batch 32; the full D4RL-size stream.
        horizon, T = {"umaze": (128, 64), "medium": (256, 256), "large": (384, 256)}[maze]
        return DiffuserConfig(name=f"diffuser-{maze}", budget=budget,
                              data=DataConfig(maze=maze, n_steps=1_000_000),
                              horizon=horizon, n_diffusion_steps=T, dim_mults=(1, 4, 8),
                              lr=2e-4, train_steps=200_000, snapshot_every=20_000)
    # CPU recipe (chapter 3): a horizon that fits the demonstrations' pace (~43 steps per maze
    # unit; the U-maze's farthest start is 6 units from the goal), the endpoints as a global
    # condition, 32 steps, lr 1e-3 with warm-up, 24 base channels. The U-maze trains 900 steps
    # (chapter 3 draws its learning curve); the Medium and Large horizons are scaled the same way
    # but not yet tuned, and keep 1200.
    horizon = {"umaze": 192, "medium": 384, "large": 512}[maze]
    return DiffuserConfig(name=f"diffuser-{maze}", budget=budget, data=DataConfig(maze=maze),
                          horizon=horizon, n_diffusion_steps=32, endpoint_cond=True, dim=24, lr=1e-3, lr_warmup=200,
                          train_steps=900 if maze == "umaze" else 1200, snapshot_every=300)


def _jdm(maze: str, budget: str) -> JDMConfig:
    base = _diffuser(maze, budget)
    n_sub = HIER_SUBGOALS[maze]
    return JDMConfig(name=f"jdm-{maze}", budget=budget, data=base.data, horizon=base.horizon, n_subgoals=n_sub,
                     n_diffusion_steps=base.n_diffusion_steps, predict=base.predict, schedule=base.schedule,
                     dim=base.dim if budget == "full" else 16, dim_mults=base.dim_mults, lr=base.lr,
                     lr_warmup=base.lr_warmup, train_steps=base.train_steps if budget == "full" else 800,
                     snapshot_every=0)


_REGISTRY: Dict[str, Callable[[str], object]] = {}
for _m in ("umaze", "medium", "large"):
    _REGISTRY[f"diffuser-{_m}"] = (lambda m: lambda b: _diffuser(m, b))(_m)
    _REGISTRY[f"jdm-{_m}"] = (lambda m: lambda b: _jdm(m, b))(_m)


def register(name: str, factory: Callable[[str], object]):
    """Add a named config (``factory(budget) -> config``); later chapters' planners use this."""
    if name in _REGISTRY:
        raise ValueError(f"config {name!r} is already registered")
    _REGISTRY[name] = factory


def names():
    return sorted(_REGISTRY)


def resolve_budget(budget: Optional[str] = None) -> str:
    """The budget to use: the argument, else ``$CHDLITE_BUDGET``, else ``"default"``."""
    b = budget if budget is not None else os.environ.get("CHDLITE_BUDGET", "default")
    if b not in BUDGETS:
        raise ValueError(f"unknown budget {b!r} (from {'argument' if budget else 'CHDLITE_BUDGET'}); "
                         f"choose one of {BUDGETS}")
    return b


def get(name: str, budget: Optional[str] = None, **overrides):
    """The named config at a budget, with optional field overrides (``data=`` takes a DataConfig
    or a dict of DataConfig fields)."""
    if name not in _REGISTRY:
        raise KeyError(f"unknown config {name!r}; known: {', '.join(names())}")
    cfg = _REGISTRY[name](resolve_budget(budget))
    if "data" in overrides and isinstance(overrides["data"], dict):
        overrides["data"] = dataclasses.replace(cfg.data, **overrides["data"])
    unknown = set(overrides) - {f.name for f in dataclasses.fields(cfg)}
    if unknown:
        raise TypeError(f"{type(cfg).__name__} has no field(s) {sorted(unknown)}")
    return dataclasses.replace(cfg, **overrides)
