"""Named configurations and the two budgets.

``get(name, budget=...)`` returns a frozen dataclass. ``budget="default"`` is sized so every
chapter runs in minutes on a 2-core CPU; ``budget="full"`` gives the paper-scale settings
(Table 5 of the paper and Diffuser's maze2d configs, see ``shared/notes/anchors.md``). The
environment variable ``CHDLITE_BUDGET`` sets the budget for a whole notebook run.

Every field takes part in the cache key (``chdlite.training.checkpoint_path``), the data
settings included, so changing anything retrains.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Callable, Dict, Optional, Tuple

BUDGETS = ("default", "full")
# bump when a change to the code makes old checkpoints of the same config invalid
MODEL_FORMAT = 1

MAZE_EPISODE_STEPS = {"umaze": 300, "medium": 600, "large": 800}
ENV_IDS = {"umaze": "chdlite/PymunkMaze-UMaze-v0", "medium": "chdlite/PymunkMaze-Medium-v0",
           "large": "chdlite/PymunkMaze-Large-v0"}


@dataclass(frozen=True)
class DataConfig:
    """Which demonstrations to generate (the D4RL recipe, ``chdlite.data``)."""

    maze: str = "umaze"
    n_steps: int = 200_000
    seed: int = 0
    action_noise: float = 0.5


@dataclass(frozen=True)
class DiffuserConfig:
    """The flat Diffuser planner (Janner et al. 2022) and its training recipe."""

    name: str
    budget: str
    data: DataConfig
    horizon: int = 128
    n_diffusion_steps: int = 32
    predict: str = "x0"            # "x0" (Diffuser's maze2d choice) or "eps"
    schedule: str = "cosine"
    dim: int = 32
    dim_mults: Tuple[int, ...] = (1, 2, 4)
    endpoint_cond: bool = False    # also feed the inpainted start and goal to every layer (see diffuser.py)
    batch_size: int = 32
    lr: float = 2e-4
    lr_warmup: int = 0
    train_steps: int = 4000
    ema_decay: float = 0.995
    seed: int = 0
    snapshot_every: int = 0        # keep EMA snapshots for a learning curve (0: none)
    model_format: int = MODEL_FORMAT
    kind: str = "diffuser"

    @property
    def env_id(self) -> str:
        return ENV_IDS[self.data.maze]


@dataclass(frozen=True)
class JDMConfig:
    """The joint diffusion model (Sec. 3.1): subgoals tau^g and trajectory tau^x, each denoiser
    conditioned on the other level."""

    name: str
    budget: str
    data: DataConfig
    horizon: int = 128
    n_subgoals: int = 5
    n_diffusion_steps: int = 32
    predict: str = "x0"
    schedule: str = "cosine"
    dim: int = 32
    dim_mults: Tuple[int, ...] = (1, 2, 4)
    hl_hidden: int = 256
    batch_size: int = 32
    lr: float = 2e-4
    lr_warmup: int = 0
    train_steps: int = 2000
    ema_decay: float = 0.995
    seed: int = 0
    snapshot_every: int = 0
    model_format: int = MODEL_FORMAT
    kind: str = "jdm"

    @property
    def env_id(self) -> str:
        return ENV_IDS[self.data.maze]


def _diffuser(maze: str, budget: str) -> DiffuserConfig:
    if budget == "full":
        # Diffuser's maze2d settings (anchors.md): horizon / steps 128/64, 256/256, 384/256;
        # channels 32 x (1, 4, 8); lr 2e-4; batch 32; the full D4RL-size stream.
        horizon, T = {"umaze": (128, 64), "medium": (256, 256), "large": (384, 256)}[maze]
        return DiffuserConfig(name=f"diffuser-{maze}", budget=budget,
                              data=DataConfig(maze=maze, n_steps=1_000_000),
                              horizon=horizon, n_diffusion_steps=T, dim_mults=(1, 4, 8),
                              lr=2e-4, train_steps=200_000, snapshot_every=20_000)
    # CPU recipe (chapter 3): a horizon that fits the demonstrations' pace (~43 steps per maze
    # unit; the U-maze's farthest start is 6 units from the goal), the endpoints as a global
    # condition, 32 steps, lr 1e-3 with warm-up, 24 base channels. Measured on the U-maze: 95-100 % success after
    # 900-1200 steps. The Medium and Large horizons are scaled the same way but not yet tuned.
    horizon = {"umaze": 192, "medium": 384, "large": 512}[maze]
    return DiffuserConfig(name=f"diffuser-{maze}", budget=budget, data=DataConfig(maze=maze),
                          horizon=horizon, n_diffusion_steps=32, endpoint_cond=True, dim=24, lr=1e-3, lr_warmup=200,
                          train_steps=1200, snapshot_every=300)


def _jdm(maze: str, budget: str) -> JDMConfig:
    base = _diffuser(maze, budget)
    n_sub = {"umaze": 5, "medium": 12, "large": 16}[maze]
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
