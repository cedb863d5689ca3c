"""The maze domain: what a planner needs to know about the world it plans in, and nothing else.

Every planner (Diffuser, JDM, BHD, CHD) works on normalised tensors and asks its domain three
things: the row layout (:data:`STATE_DIM`, :data:`TRANSITION_DIM`), how a plan request becomes
normalised start and goal states (:meth:`MazeDomain.endpoints`, which refuses what cannot be
planned), and how a normalised plan is read back in environment units (:meth:`MazeDomain.decode`,
:meth:`MazeDomain.decode_states`). A second domain (the kitchen) supplies the same three.

Rows of a trajectory are transitions ``(x, y, vx, vy, ax, ay)``; a state is the first four.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np
import torch

from chdlite import data as data_lib
from chdlite.envs.maps import MazeLayout, get_layout
from chdlite.planners.base import check_plan_inputs

STATE_DIM, ACTION_DIM = 4, 2
TRANSITION_DIM = STATE_DIM + ACTION_DIM
PAIR_DIM = 2 * STATE_DIM            # a segment's two endpoint states side by side


def transitions(demos) -> np.ndarray:
    """All demonstration steps as rows (x, y, vx, vy, ax, ay): [S, 6]."""
    return np.concatenate([demos.observations, demos.actions], axis=1)


def state_normalizer(normalizer: data_lib.Normalizer) -> data_lib.Normalizer:
    """The state part (first :data:`STATE_DIM` dimensions) of a transition normaliser."""
    return data_lib.Normalizer(normalizer.mins[:STATE_DIM], normalizer.maxs[:STATE_DIM])


class MazeDomain:
    """A maze layout and the normaliser of the data a planner was trained on.

    Args:
        maze: a maze name ("umaze", "medium", "large"), a 0/1 grid or a :class:`MazeLayout`.
        normalizer: the fitted transition normaliser (D = 6).

    ================  ==============  =====================================================
    Method            Shape           Description
    ================  ==============  =====================================================
    ``endpoints``     obs (4,),       -> (s0 [1, 4], sg [1, 4]) normalised float32 tensors;
                      goal_xy (2,)    sg is the goal with zero velocity
    ``decode``        [L, 6]          -> (states [L, 4], actions [L, 2]) in env units
    ``decode_states`` [..., 4]        -> the same shape in env units
    ================  ==============  =====================================================
    """

    def __init__(self, maze, normalizer: data_lib.Normalizer):
        self.layout: MazeLayout = get_layout(maze)
        if normalizer.dim != TRANSITION_DIM:
            raise ValueError(f"a maze planner's normaliser must cover {TRANSITION_DIM} dimensions "
                             f"(x, y, vx, vy, ax, ay), got {normalizer.dim}")
        self.normalizer = normalizer
        self.states = state_normalizer(normalizer)

    def check_position(self, xy: np.ndarray, what: str) -> None:
        """Raise ValueError naming ``xy`` if it lies outside the map or inside a wall cell."""
        lay = self.layout
        x_half, y_half = lay.width / 2.0, lay.height / 2.0
        if not (-x_half <= xy[0] <= x_half and -y_half <= xy[1] <= y_half):
            raise ValueError(f"{what} {np.round(xy, 4).tolist()} lies outside the {lay.name} maze, whose "
                             f"extent is x in [{-x_half}, {x_half}], y in [{-y_half}, {y_half}]")
        edge = np.array([x_half, y_half]) - 1e-9          # points on the outer edge belong to the map
        cell = lay.xy_to_cell(np.clip(xy, -edge, edge))
        if not lay.is_free(cell):
            raise ValueError(f"{what} {np.round(xy, 4).tolist()} lies inside the wall cell {cell} of the "
                             f"{lay.name} maze; a plan must start and end in a free cell")

    def endpoints(self, obs, goal_xy, device="cpu") -> Tuple[torch.Tensor, torch.Tensor]:
        """Normalised start state s0 = obs and goal state sg = (goal_xy, 0, 0), each [1, 4].

        Refuses (ValueError) a request that is not a finite (4,) / (2,) pair, or whose start or
        goal lies outside the maze or inside a wall."""
        obs, goal_xy = check_plan_inputs(obs, goal_xy)
        self.check_position(obs[:2], "the start position obs[:2]")
        self.check_position(goal_xy, "goal_xy")
        s0 = self.states.normalize(obs[None])
        sg = self.states.normalize(np.array([[goal_xy[0], goal_xy[1], 0.0, 0.0]]))
        as_tensor = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)
        return as_tensor(s0), as_tensor(sg)

    def decode(self, traj: torch.Tensor) -> Tuple[np.ndarray, np.ndarray]:
        """A normalised plan [L, 6] -> (states [L, 4], actions [L, 2]) in env units."""
        rows = self.normalizer.unnormalize(traj.detach().cpu().numpy())
        return rows[..., :STATE_DIM], rows[..., STATE_DIM:]

    def decode_states(self, states: torch.Tensor) -> np.ndarray:
        """Normalised states [..., 4] (e.g. subgoals) -> env units."""
        return self.states.unnormalize(states.detach().cpu().numpy())
