"""What every planner returns, and the interface evaluation relies on."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Protocol

import numpy as np


@dataclass
class Plan:
    """One open-loop plan in environment coordinates.

    Attributes:
        states:   [H, 4] float array, rows (x, y, vx, vy); row 0 is the start.
        actions:  [H, 2] float array, the planned actions (not used by the tracker).
        subgoals: [K, 4] float array for hierarchical planners, ``None`` for flat ones.
        info:     free-form extras (denoising frames, timings) for the chapters.
    """

    states: np.ndarray
    actions: np.ndarray
    subgoals: Optional[np.ndarray] = None
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        self.states = np.asarray(self.states, dtype=np.float64)
        self.actions = np.asarray(self.actions, dtype=np.float64)
        if self.states.ndim != 2 or self.states.shape[1] != 4:
            raise ValueError(f"Plan.states must have shape [H, 4], got {self.states.shape}")
        if self.actions.shape != (self.states.shape[0], 2):
            raise ValueError(
                f"Plan.actions must have shape [{self.states.shape[0]}, 2] to match states, "
                f"got {self.actions.shape}")
        if self.subgoals is not None:
            self.subgoals = np.asarray(self.subgoals, dtype=np.float64)
            if self.subgoals.ndim != 2 or self.subgoals.shape[1] != 4:
                raise ValueError(f"Plan.subgoals must have shape [K, 4], got {self.subgoals.shape}")

    @property
    def horizon(self) -> int:
        return int(self.states.shape[0])


def check_plan_inputs(obs, goal_xy):
    """Validate a plan request, shared by every planner: obs (4,) = (x, y, vx, vy), goal_xy (2,),
    both finite. Returns them as float64 arrays."""
    obs = np.asarray(obs, dtype=np.float64)
    goal_xy = np.asarray(goal_xy, dtype=np.float64)
    if obs.shape != (4,) or not np.isfinite(obs).all():
        raise ValueError(f"obs must be a finite [x, y, vx, vy] vector of shape (4,), got shape {obs.shape}")
    if goal_xy.shape != (2,) or not np.isfinite(goal_xy).all():
        raise ValueError(f"goal_xy must be a finite (2,) vector, got shape {goal_xy.shape}")
    return obs, goal_xy


class Planner(Protocol):
    """Anything with ``plan(obs, goal_xy, seed) -> Plan`` can be evaluated."""

    def plan(self, obs: np.ndarray, goal_xy: np.ndarray, seed: int = 0) -> Plan: ...
