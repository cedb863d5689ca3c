"""The domains of a planner: what it needs to know about the world it plans in, and nothing else.

:class:`MazeDomain` serves today's planners; :class:`KitchenDomain` (end of the file) is the
kitchen's counterpart in analog bits, for the planners on tokens that come next (issue 9).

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
from chdlite.bits import N_BITS, from_bits, to_bits
from chdlite.envs import kitchen_domain as kd
from chdlite.envs.kitchen import SETTINGS, Problem
from chdlite.envs.maps import MazeLayout, get_layout
from chdlite.kitchen_data import ACTION_VALUES as KITCHEN_ACTION_DIM
from chdlite.kitchen_data import STATE_VALUES as KITCHEN_STATE_DIM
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


# ---------------------------------------------------------------- the kitchen
class KitchenDomain:
    """The toy kitchen as a planner sees it: analog bits in, token plans out.

    Rows: an HL row is one state, 14 (object, value) token pairs as 8 analog bits each
    (:data:`KITCHEN_STATE_DIM` = 224 values); an LL or flat row is one action, 2 tokens
    (:data:`KITCHEN_ACTION_DIM` = 16). The object half of every state row is the same in every
    state, so :attr:`constant_state_bits` lets a planner inpaint it. Unlike the maze's segments,
    a kitchen segment holds actions only, so its subgoal pair reaches the LL as a cond vector
    (the paper's ε_θx(g, τ^x, t), App. D.1), never by inpainting.

    ========================  ================  ==========================================
    Method                    Shape             Description
    ========================  ================  ==========================================
    ``endpoints``             Problem           -> (s0 [1, 224], sg [1, 224]) float32 bits
    ``decode_actions``        [..., L, 16]      -> token ids [..., L, 2] (thresholded)
    ``decode_states``         [..., 224]        -> token ids [..., 14, 2]
    ``segment_reward``        see below         -> -(actions to reach the subgoal), or -(h + 1)
    ========================  ================  ==========================================
    """

    def __init__(self, difficulty: str):
        if difficulty not in SETTINGS:
            raise ValueError(f"difficulty must be one of {list(SETTINGS)}, got {difficulty!r}")
        self.difficulty = difficulty
        self.h = SETTINGS[difficulty]["ll_horizon"]
        self.flat_horizon = SETTINGS[difficulty]["flat_horizon"]
        self.state_dim, self.action_dim = KITCHEN_STATE_DIM, KITCHEN_ACTION_DIM
        self.pair_dim = 2 * KITCHEN_STATE_DIM
        self.constant_state_bits = _object_bit_mask()

    def endpoints(self, problem, device="cpu") -> Tuple[torch.Tensor, torch.Tensor]:
        """The analog bits of the problem's initial and terminal states, each [1, 224]."""
        if not isinstance(problem, Problem):
            raise ValueError(f"a kitchen plan request is a kitchen Problem, got {type(problem).__name__}")
        rows = [to_bits(kd.state_tokens(np.asarray(s))).reshape(1, -1) for s in (problem.initial, problem.goal)]
        return tuple(torch.as_tensor(r, dtype=torch.float32, device=device) for r in rows)

    def decode_actions(self, x: torch.Tensor) -> np.ndarray:
        """Action rows [..., L, 16] -> token ids [..., L, 2]; any real vector decodes to some code."""
        a = x.detach().cpu().numpy()
        if a.shape[-1] != KITCHEN_ACTION_DIM:
            raise ValueError(f"kitchen action rows have {KITCHEN_ACTION_DIM} values, got shape {list(a.shape)}")
        return from_bits(a.reshape(*a.shape[:-1], 2, N_BITS))

    def decode_states(self, x: torch.Tensor) -> np.ndarray:
        """State rows [..., 224] -> token ids [..., 14, 2] (they need not form a valid state)."""
        a = x.detach().cpu().numpy()
        if a.shape[-1] != KITCHEN_STATE_DIM:
            raise ValueError(f"kitchen state rows have {KITCHEN_STATE_DIM} values, got shape {list(a.shape)}")
        return from_bits(a.reshape(*a.shape[:-1], kd.N_ROWS, 2, N_BITS))

    def segment_reward(self, start_tokens, subgoal_tokens, action_tokens) -> float:
        """App. D.4's segment reward, from the simulator: ``-k`` if executing the segment's
        actions from its start state reaches the subgoal state after ``k`` actions (the first
        time it does), else ``-(h + 1)``, worse than any segment that arrives. A start or
        subgoal that is not a valid state, an infeasible action or a [PAD] before arriving all
        count as not arriving."""
        try:
            s = kd.tokens_to_state(start_tokens)
            goal = kd.tokens_to_state(subgoal_tokens)
        except ValueError:
            return -(self.h + 1.0)
        if np.array_equal(s, goal):
            return 0.0
        for k, a in enumerate(np.asarray(action_tokens)[: self.h], start=1):
            if int(a[0]) == kd.PAD_ID:
                break
            s, why = kd.apply(s, *kd.decode_action(a))
            if why is not None:
                break
            if np.array_equal(s, goal):
                return -float(k)
        return -(self.h + 1.0)


def _object_bit_mask() -> torch.Tensor:
    """[224] bool, True at the bits of the object tokens (the first token of each state row)."""
    m = torch.zeros(kd.N_ROWS, 2, N_BITS, dtype=torch.bool)
    m[:, 0] = True
    return m.reshape(-1)
