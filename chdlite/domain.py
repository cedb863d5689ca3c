"""The domains of a planner: what it needs to know about the world it plans in, and nothing else.

:class:`MazeDomain` (normalised floats) and :class:`KitchenDomain` (analog bits of tokens, end of
the file) answer the same questions, so Diffuser, BHD and CHD never ask which world they are in:

* ``layout``: the row widths (:class:`~chdlite.hierarchical_data.Layout`): an HL row is a state,
  an LL row a maze transition ``(x, y, vx, vy, ax, ay)`` (a state is its first four) or a kitchen
  action (no state in it);
* ``endpoints(obs, goal)``: a plan request as start and goal rows (refusing what cannot be planned);
* ``hl_condition(s0, sg, K)``: what the HL inpaints;
* ``hier_plan(...)`` / ``flat_plan(...)``: a finished chain read back in the domain's own terms
  (a :class:`~chdlite.planners.base.Plan` in env units, or a kitchen ``TokenPlan``).

:func:`for_config` picks the domain of a config. The JDM and the chapters' diagnostics are
maze-only and use :data:`STATE_DIM` / :data:`TRANSITION_DIM` directly.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np
import torch

from chdlite import windows as windows_lib
from chdlite.bits import N_BITS, from_bits, to_bits
from chdlite.envs import kitchen_domain as kd
from chdlite.envs.kitchen import SETTINGS
from chdlite.envs.maps import MazeLayout, get_layout
from chdlite.hierarchical_data import MAZE, Layout, join_segments, subgoal_condition, transitions  # noqa: F401 (transitions: re-export)
from chdlite.kitchen_data import ACTION_VALUES as KITCHEN_ACTION_DIM
from chdlite.kitchen_data import STATE_VALUES as KITCHEN_STATE_DIM
from chdlite.kitchen_data import KitchenDataConfig, TokenPlan
from chdlite.planners.base import Plan, check_plan_inputs

STATE_DIM, ACTION_DIM = MAZE.state_dim, MAZE.row_dim - MAZE.state_dim
TRANSITION_DIM = MAZE.row_dim
PAIR_DIM = MAZE.pair_dim            # a segment's two endpoint states side by side


def layout_for(cfg) -> Layout:
    """The row layout of a config's domain (what the networks' widths are built from)."""
    return kitchen_layout() if isinstance(cfg.data, KitchenDataConfig) else MAZE


def for_config(cfg, normalizer: windows_lib.Normalizer):
    """The domain a config plans in: a :class:`KitchenDomain` for a ``KitchenDataConfig``, else a
    :class:`MazeDomain` of ``cfg.data.maze`` with the model's normaliser."""
    if isinstance(cfg.data, KitchenDataConfig):
        return KitchenDomain(cfg.data.difficulty)
    return MazeDomain(cfg.data.maze, normalizer)


def state_normalizer(normalizer: windows_lib.Normalizer) -> windows_lib.Normalizer:
    """The state part (first :data:`STATE_DIM` dimensions) of a transition normaliser."""
    return windows_lib.Normalizer(normalizer.mins[:STATE_DIM], normalizer.maxs[:STATE_DIM])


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

    layout = MAZE

    def __init__(self, maze, normalizer: windows_lib.Normalizer):
        self.maze: MazeLayout = get_layout(maze)
        if normalizer.dim != TRANSITION_DIM:
            raise ValueError(f"a maze planner's normaliser must cover {TRANSITION_DIM} dimensions "
                             f"(x, y, vx, vy, ax, ay), got {normalizer.dim}")
        self.normalizer = normalizer
        self.states = state_normalizer(normalizer)

    def check_position(self, xy: np.ndarray, what: str) -> None:
        """Raise ValueError naming ``xy`` if it lies outside the map or inside a wall cell."""
        lay = self.maze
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

    def hl_condition(self, s0: torch.Tensor, sg: torch.Tensor, K: int):
        """The HL's inpainting: tau^g[:, 0] = s0 and tau^g[:, -1] = sg."""
        return subgoal_condition(s0, sg, K, self.layout)

    def hier_plan(self, tau_g: torch.Tensor, tau_x: torch.Tensor, n_segments: int, info: dict,
                  frames_g=None, frames_x=None) -> Plan:
        """A Plan in env units from tau^g_0 [1, K, 4] and tau^x_0 [N, h, 6] (and the chains'
        frames, lists of those shapes, when given)."""
        states, actions = self.decode(join_segments(tau_x, n_segments)[0])
        h = tau_x.shape[1]
        info = dict(info, subgoal_index=windows_lib.subgoal_indices(tau_g.shape[1], h),
                    segments=self.normalizer.unnormalize(tau_x.cpu().numpy()))      # [N, h, 6], unjoined
        if frames_g is not None:
            info["subgoal_frames"] = self.decode_states(torch.cat(frames_g))
            joined = torch.cat([join_segments(f, n_segments) for f in frames_x])
            info["frames"] = self.normalizer.unnormalize(joined.cpu().numpy())
            info["segment_frames"] = self.normalizer.unnormalize(torch.stack(frames_x).cpu().numpy())
        return Plan(states=states, actions=actions, subgoals=self.decode_states(tau_g[0]), info=info)

    def flat_plan(self, x0: torch.Tensor, frames=None) -> Plan:
        """A Plan in env units from a flat sample [H, 6] (and its chain [T+1, H, 6])."""
        states, actions = self.decode(x0)
        info = {} if frames is None else {"frames": self.normalizer.unnormalize(frames.cpu().numpy())}
        return Plan(states=states, actions=actions, subgoals=None, info=info)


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
    ``endpoints``             2 states          -> (s0 [1, 224], sg [1, 224]) float32 bits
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
        self.layout = kitchen_layout()

    @property
    def constant_state_bits(self) -> torch.Tensor:
        """[224] bool: the object-token bits, the same in every state (``layout.known``)."""
        return self.layout.known

    def endpoints(self, obs, goal, device="cpu") -> Tuple[torch.Tensor, torch.Tensor]:
        """The analog bits of an initial state ``obs`` and a terminal state ``goal`` (domain
        states, as in ``Problem.initial`` / ``Problem.goal``), each [1, 224]. A state that is not
        valid is refused with the domain's reason."""
        rows = []
        for what, state in (("the initial state", obs), ("the goal state", goal)):
            try:
                rows.append(to_bits(kd.state_tokens(np.asarray(state))).reshape(1, -1))
            except ValueError as e:
                raise ValueError(f"{what} cannot be planned from: {e}") from e
        return tuple(torch.as_tensor(r, dtype=torch.float32, device=device) for r in rows)

    def hl_condition(self, s0: torch.Tensor, sg: torch.Tensor, K: int):
        """The HL's inpainting: the start and goal states, and the object tokens of every subgoal
        (the same in every state: only the value tokens are planned)."""
        return subgoal_condition(s0, sg, K, self.layout)

    def hier_plan(self, tau_g: torch.Tensor, tau_x: torch.Tensor, n_segments: int, info: dict,
                  frames_g=None, frames_x=None) -> TokenPlan:
        """A TokenPlan from tau^g_0 [1, K, 224] and tau^x_0 [N, h, 16]: each segment's actions up to
        its first [PAD], one segment after the other ([<= N h, 2]; the unpadded segments are in
        ``info["segments"]`` [N, h, 2]), the subgoals' tokens [K, 14, 2]; with frames, the subgoal tokens
        of every HL level (``subgoal_frames`` [T+1, K, 14, 2]) and the segments' action tokens
        (``segment_frames`` [T+1, N, h, 2])."""
        info = dict(info, segments=self.decode_actions(tau_x))
        if frames_g is not None:
            info["subgoal_frames"] = self.decode_states(torch.cat(frames_g))
            info["segment_frames"] = self.decode_actions(torch.stack(frames_x))
        # a segment's actions end at its first [PAD]: the rest pads it to the LL horizon
        kept = [seg[: _first_pad(seg)] for seg in info["segments"]]
        actions = np.concatenate(kept).astype(np.int64) if kept else np.zeros((0, 2), np.int64)
        return TokenPlan(actions=actions, subgoals=self.decode_states(tau_g[0]), info=info)

    def flat_plan(self, x0: torch.Tensor, frames=None) -> TokenPlan:
        """A TokenPlan from a flat sample [H, 16] (and its chain [T+1, H, 16])."""
        info = {} if frames is None else {"frames": self.decode_actions(frames)}
        return TokenPlan(actions=self.decode_actions(x0), subgoals=None, info=info)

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


def _first_pad(segment: np.ndarray) -> int:
    """The index of the first row whose motion slot is [PAD] (the segment's length), else its length."""
    pads = np.flatnonzero(segment[:, 0] == kd.PAD_ID)
    return int(pads[0]) if len(pads) else len(segment)


def kitchen_layout() -> Layout:
    """The kitchen's rows: a state is 224 bits (its object tokens known), an LL row one action of
    16 bits, no state in it (``KitchenDomain.hier_plan`` joins the segments at their [PAD]s)."""
    return Layout(state_dim=KITCHEN_STATE_DIM, row_dim=KITCHEN_ACTION_DIM, row_states=None, known=_object_bit_mask())


def _object_bit_mask() -> torch.Tensor:
    """[224] bool, True at the bits of the object tokens (the first token of each state row)."""
    m = torch.zeros(kd.N_ROWS, 2, N_BITS, dtype=torch.bool)
    m[:, 0] = True
    return m.reshape(-1)
