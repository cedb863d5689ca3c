"""Maze2D-style demonstrations: generation, a checked file format and a cache. The windows a
model trains on, and their normalisation, are cut from them in :mod:`chdlite.windows`.

The recipe is D4RL's: one continuous stream (no resets between goals) in which the waypoint
expert drives to a random goal cell, its actions get N(0, noise^2) added and are then clipped
to [-1, 1], and a new goal is drawn on arrival or after a step limit. One option departs
from D4RL (off by default): ``dwell_steps`` keeps the expert on a reached goal for a random
number of steps before the next goal is drawn (appendix A2.10: windows that arrive early and wait),
and ``dwell_prob`` does so after only a share of the arrivals (A2.11: the two paces mixed).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
from tqdm import tqdm

from chdlite.cache import atomic_write, cache_dir, config_hash
from chdlite.envs.expert import WaypointExpert
from chdlite.envs.maps import EPISODE_STEPS, get_layout
from chdlite.envs.maze import PymunkMazeEnv, nonnegative_float
from chdlite.windows import positive_int

FORMAT_VERSION = 1
"""Version of the ``.npz`` demonstration format; bump it when the layout or recipe changes."""

ARRIVAL_DISTANCE = 0.1
"""A goal counts as reached within this distance of its cell centre (D4RL's ``solve_thresh``)."""

ARRIVAL_SPEED = 0.5
"""... and below this speed. D4RL's own speed test compares a per-step displacement with 0.1,
which always passes below its velocity clip; we ask the agent to have settled, which costs
about ten steps per goal and makes the data show it stopping at goals."""

_ARRAYS = ("observations", "actions", "goals", "new_goal")


class DatasetError(ValueError):
    """A demonstration file that cannot be trusted: unreadable, incomplete, altered or of
    another format version."""


@dataclass
class Demonstrations:
    """One continuous stream of expert transitions.

    Attributes:
        observations: [N, 4] float32, (x, y, vx, vy) before each action.
        actions:      [N, 2] float32, the noisy clipped action taken.
        goals:        [N, 2] float32, the goal (x, y) the expert was driving to.
        new_goal:     [N] bool, True where a goal starts (always at index 0).
        meta:         dict with maze, seed, action_noise, n_steps, format_version, ...
    """

    observations: np.ndarray
    actions: np.ndarray
    goals: np.ndarray
    new_goal: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        n = len(self.observations)
        specs = {"observations": (4, np.float32), "actions": (2, np.float32),
                 "goals": (2, np.float32), "new_goal": (None, np.bool_)}
        for name, (width, dtype) in specs.items():
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.dtype != dtype:
                raise ValueError(f"Demonstrations.{name} must be a {np.dtype(dtype).name} numpy array, "
                                 f"got {type(arr).__name__} {getattr(arr, 'dtype', '')}")
            want = (n,) if width is None else (n, width)
            if arr.shape != want:
                raise ValueError(f"Demonstrations.{name} must have shape {list(want)}, got {list(arr.shape)}")
            if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
                raise ValueError(f"Demonstrations.{name} holds NaN or inf")
        if n == 0:
            raise ValueError("Demonstrations must hold at least one step")
        if not isinstance(self.meta, dict):
            raise ValueError(f"Demonstrations.meta must be a dict, got {type(self.meta).__name__}")

    def __len__(self) -> int:
        return len(self.observations)

    @property
    def n_goals(self) -> int:
        return int(self.new_goal.sum())


# ----------------------------------------------------------------- generation
def generate_demonstrations(maze="umaze", n_steps: int = 100_000, seed: int = 0,
                            action_noise: float = 0.5, max_segment_steps: Optional[int] = None,
                            progress: bool = True, world: str = "pymunk",
                            dwell_steps: int = 0, dwell_prob: float = 1.0) -> Demonstrations:
    """Run the noisy expert for ``n_steps`` in one continuous episode of the pymunk twin, or
    (``world="pointmaze"``, a named maze only) of MuJoCo PointMaze, the D4RL recipe on MuJoCo.

    The start is a random free cell (D4RL reset noise); every goal is a random free cell other
    than the agent's current one (so no goal is reached at its first step). A new goal comes
    when the agent is within ``ARRIVAL_DISTANCE`` of the goal and slower than
    ``ARRIVAL_SPEED``, or after ``max_segment_steps`` steps on one goal (default: the maze's
    episode length, 300 for custom grids). Every random draw comes from ``seed``.

    ``dwell_steps`` D > 0 (not D4RL's recipe): on arrival the expert keeps driving to the goal it
    reached for d ~ Uniform{0, ..., D} more steps (drawn from the same ``rng``) and only then gets
    a new goal, so the stream holds windows that reach a goal early and wait on it. D = 0 draws
    nothing extra: the stream is the one the option did not exist for. ``dwell_prob`` p < 1 waits
    after only a share p of the arrivals (one more uniform draw per arrival decides; after the
    others the goal changes at once, as in D4RL's stream), so the stream mixes the two paces; at
    p = 1 no draw is made and the stream is the one of ``dwell_steps`` alone.

    Returns a :class:`Demonstrations` with N = ``n_steps``.
    """
    n_steps = positive_int(n_steps, "n_steps")
    seed = _int(seed, "seed")
    action_noise = nonnegative_float(action_noise, "action_noise")
    layout = get_layout(maze)
    if max_segment_steps is None:
        max_segment_steps = EPISODE_STEPS.get(layout.name, 300)
    max_segment_steps = positive_int(max_segment_steps, "max_segment_steps")
    dwell_steps = nonnegative_int(dwell_steps, "dwell_steps")
    dwell_prob = check_dwell_prob(dwell_prob, dwell_steps)

    rng = np.random.default_rng(seed)
    if world == "pymunk":
        env = PymunkMazeEnv(layout, task="multi2d")
    elif world == "pointmaze":
        from chdlite.envs.pointmaze import PointMazeD4RL   # MuJoCo is imported only when asked for

        if layout.name not in ("umaze", "medium", "large"):
            raise ValueError(f"PointMaze demonstrations need a named maze (umaze, medium, large), got {layout.name!r}")
        env = PointMazeD4RL(layout.name, task="multi2d")
    else:
        raise ValueError(f"world must be 'pymunk' or 'pointmaze', got {world!r}")
    env.reset(seed=int(rng.integers(2**31)))
    expert = WaypointExpert(layout, rng)
    noise = rng.normal(0.0, action_noise, size=(n_steps, 2)) if action_noise > 0 else np.zeros((n_steps, 2))

    obs = np.empty((n_steps, 4), np.float32)
    act = np.empty((n_steps, 2), np.float32)
    goals = np.empty((n_steps, 2), np.float32)
    new_goal = np.zeros(n_steps, bool)
    free = layout.free_cells

    def draw_goal(xy):
        here = layout.xy_to_cell(xy)
        choices = [c for c in free if c != here]
        cell = choices[int(rng.integers(len(choices)))]
        expert.set_goal(cell)
        return layout.cell_to_xy(cell)

    state = env.state
    goal = draw_goal(state[:2])
    gx, gy = float(goal[0]), float(goal[1])
    new_goal[0] = True
    seg = 0
    hold = None          # steps left on a reached goal (dwell_steps > 0), None while driving
    arrivals = timeouts = 0
    bar = tqdm(total=n_steps, desc=f"demos {layout.name}", leave=False, disable=not progress,
               mininterval=0.5)
    chunk = 5000
    noise_list = noise.tolist()  # python floats: cheaper per step than numpy scalars
    for t in range(n_steps):
        ax, ay = expert.act(state).tolist()
        nx, ny = noise_list[t]
        a = (min(max(ax + nx, -1.0), 1.0), min(max(ay + ny, -1.0), 1.0))
        obs[t] = state
        act[t] = a
        goals[t, 0], goals[t, 1] = gx, gy
        o, *_ = env.step(a)
        state = o["observation"]
        seg += 1
        if hold is not None:
            hold -= 1
            switch = hold <= 0
        else:
            arrived = (math.hypot(state[0] - gx, state[1] - gy) < ARRIVAL_DISTANCE
                       and math.hypot(state[2], state[3]) < ARRIVAL_SPEED)
            # the share draw comes first and only when p < 1: at p = 1 the stream is unchanged
            if (arrived and dwell_steps and t + 1 < n_steps
                    and (dwell_prob == 1.0 or rng.random() < dwell_prob)):
                arrivals += 1
                hold = int(rng.integers(dwell_steps + 1))
                switch = hold == 0
            else:
                switch = arrived or seg >= max_segment_steps
                if switch and t + 1 < n_steps:
                    arrivals += arrived
                    timeouts += not arrived
        if switch and t + 1 < n_steps:
            hold = None
            goal = draw_goal(state[:2])
            gx, gy = float(goal[0]), float(goal[1])
            new_goal[t + 1] = True
            seg = 0
        if (t + 1) % chunk == 0:
            bar.update(chunk)
    bar.update(n_steps - bar.n)
    bar.close()
    meta = {"maze": layout.name, "grid": layout.grid.tolist(), "seed": seed,
            "action_noise": action_noise, "n_steps": n_steps, "max_segment_steps": max_segment_steps,
            "arrival_distance": ARRIVAL_DISTANCE, "arrival_speed": ARRIVAL_SPEED,
            "arrivals": int(arrivals), "timeouts": int(timeouts), "format_version": FORMAT_VERSION}
    if world != "pymunk":
        meta["world"] = world       # the twin's files keep the meta they always had
    if dwell_steps:
        meta["dwell_steps"] = dwell_steps
    if dwell_prob != 1.0:
        meta["dwell_prob"] = dwell_prob
    env.close()
    return Demonstrations(obs, act, goals, new_goal, meta)


def waiting_steps(demos: Demonstrations) -> np.ndarray:
    """[N] bool: the steps on which the expert had already reached its current goal and waits for
    the next one (``dwell_steps``). None in D4RL's stream, where the goal changes on arrival.

    Step t moves obs[t] to obs[t + 1], and the arrival test of :func:`generate_demonstrations`
    reads obs[t + 1] against goals[t]; the steps after the first step of a goal that passed it,
    up to the next goal, are the wait (recomputed on the stored float32 states)."""
    obs = demos.observations.astype(np.float64)
    arrived = np.zeros(len(demos), bool)
    arrived[:-1] = ((np.linalg.norm(obs[1:, :2] - demos.goals[:-1], axis=1) < ARRIVAL_DISTANCE)
                    & (np.linalg.norm(obs[1:, 2:], axis=1) < ARRIVAL_SPEED))
    waiting = np.zeros(len(demos), bool)
    starts = np.r_[np.flatnonzero(demos.new_goal), len(demos)]
    for a, b in zip(starts[:-1], starts[1:]):
        hit = np.flatnonzero(arrived[a:b])
        if hit.size:
            waiting[a + hit[0] + 1:b] = True
    return waiting


# ----------------------------------------------------------------- file format
def _checksum(arrays: dict, meta_json: str) -> str:
    h = hashlib.sha256()
    for name in _ARRAYS:
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    h.update(meta_json.encode("utf-8"))
    return h.hexdigest()


def save_demonstrations(path, demos: Demonstrations) -> Path:
    """Write ``demos`` to ``path`` (must end in ``.npz``) atomically: a temporary file in the
    same folder, then a rename, so a crash never leaves a half-written file under ``path``.

    The file holds the four arrays, ``meta`` (JSON), ``format_version`` and ``checksum``
    (sha256 of the arrays and meta)."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"demonstration files end in .npz, got {path}")
    if not isinstance(demos, Demonstrations):
        raise ValueError(f"save_demonstrations expects Demonstrations, got {type(demos).__name__}")
    meta = dict(demos.meta, format_version=FORMAT_VERSION)
    try:
        meta_json = json.dumps(meta, sort_keys=True)
    except TypeError as e:
        raise ValueError(f"Demonstrations.meta must be JSON-serialisable: {e}") from None
    arrays = {name: getattr(demos, name) for name in _ARRAYS}
    with atomic_write(path, binary=True) as f:
        np.savez(f, **arrays, meta=np.array(meta_json), format_version=np.array(FORMAT_VERSION),
                 checksum=np.array(_checksum(arrays, meta_json)))
    return path


def load_demonstrations(path) -> Demonstrations:
    """Read a file written by :func:`save_demonstrations`, checking everything.

    Raises ``FileNotFoundError`` if it does not exist and :class:`DatasetError` if it is
    truncated or corrupted, lacks a field, has another format version or fails its checksum.
    Nothing is repaired: delete the file to regenerate it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no demonstration file at {path}")
    want = set(_ARRAYS) | {"meta", "format_version", "checksum"}
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = sorted(want - set(z.files))
            if missing:
                raise DatasetError(f"{path}: missing field(s) {missing}; not a chdlite demonstration "
                                   f"file of format {FORMAT_VERSION} (delete it to regenerate)")
            version = z["format_version"]
            if version.shape != () or version.dtype.kind not in "iu" or int(version) != FORMAT_VERSION:
                raise DatasetError(f"{path}: format version {version.tolist()!r}, this chdlite reads "
                                   f"version {FORMAT_VERSION} (delete the file to regenerate it)")
            data = {k: z[k] for k in want}
    except DatasetError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, zipfile.LargeZipFile) as e:
        raise DatasetError(f"{path}: unreadable or truncated demonstration file ({type(e).__name__}: "
                           f"{e}); delete it to regenerate") from e
    meta_json = str(data["meta"])
    if _checksum(data, meta_json) != str(data["checksum"]):
        raise DatasetError(f"{path}: checksum mismatch, the arrays were altered or corrupted "
                           f"(delete the file to regenerate it)")
    try:
        meta = json.loads(meta_json)
        return Demonstrations(*(data[k] for k in _ARRAYS), meta=meta)
    except (ValueError, TypeError) as e:
        raise DatasetError(f"{path}: invalid contents: {e}") from e


def demonstrations(maze="umaze", n_steps: int = 100_000, seed: int = 0, action_noise: float = 0.5,
                   max_segment_steps: Optional[int] = None, progress: bool = True,
                   world: str = "pymunk", dwell_steps: int = 0, dwell_prob: float = 1.0) -> Demonstrations:
    """:func:`generate_demonstrations`, cached under ``<cache_dir>/data/<maze>-<hash>.npz``.

    The hash covers the arguments, the maze grid and ``FORMAT_VERSION``. A cached file that
    fails its checks raises :class:`DatasetError` rather than being regenerated silently."""
    layout = get_layout(maze)
    n_steps = positive_int(n_steps, "n_steps")
    if max_segment_steps is None:
        max_segment_steps = EPISODE_STEPS.get(layout.name, 300)
    key = {"maze": layout.name, "grid": layout.grid.tolist(), "n_steps": n_steps,
           "seed": _int(seed, "seed"), "action_noise": float(action_noise),
           "max_segment_steps": positive_int(max_segment_steps, "max_segment_steps"),
           "arrival": [ARRIVAL_DISTANCE, ARRIVAL_SPEED], "format_version": FORMAT_VERSION}
    if world != "pymunk":
        key["world"] = world        # the twin's files keep their names
    dwell_steps = nonnegative_int(dwell_steps, "dwell_steps")
    if dwell_steps:
        key["dwell_steps"] = dwell_steps    # as the world: files without the option keep their names
    dwell_prob = check_dwell_prob(dwell_prob, dwell_steps)
    if dwell_prob != 1.0:
        key["dwell_prob"] = dwell_prob
    path = cache_dir() / "data" / f"{layout.name}-{config_hash(key)}.npz"
    if path.exists():
        demos = load_demonstrations(path)
        got = {k: demos.meta.get(k) for k in ("maze", "n_steps", "seed", "action_noise", "max_segment_steps")}
        got["world"] = demos.meta.get("world", "pymunk")
        got["dwell_steps"] = demos.meta.get("dwell_steps", 0)
        got["dwell_prob"] = demos.meta.get("dwell_prob", 1.0)
        want = {**{k: key[k] for k in got if k not in ("world", "dwell_steps", "dwell_prob")}, "world": world,
                "dwell_steps": dwell_steps, "dwell_prob": dwell_prob}
        if got != want:
            raise DatasetError(f"{path}: holds {got}, not the requested {want}")
        return demos
    demos = generate_demonstrations(layout, n_steps, seed, action_noise, max_segment_steps, progress, world,
                                    dwell_steps, dwell_prob)
    save_demonstrations(path, demos)
    return demos


def demonstrations_for(data_cfg, progress: bool = True) -> Demonstrations:
    """:func:`demonstrations` for a ``configs.DataConfig``: every field of it is an argument here,
    so a field added to the config reaches the stream (and its cache key) in one place."""
    if not dataclasses.is_dataclass(data_cfg) or isinstance(data_cfg, type):
        raise ValueError(f"data_cfg must be a DataConfig, got {data_cfg!r}")
    return demonstrations(**dataclasses.asdict(data_cfg), progress=progress)


def _int(v, name: str) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {v!r}")
    return int(v)


def check_dwell_prob(p, dwell_steps: int) -> float:
    """``dwell_prob`` as a float in (0, 1]; below 1 it needs ``dwell_steps`` > 0 to act on."""
    if isinstance(p, (bool, np.bool_)) or not isinstance(p, (int, float, np.integer, np.floating)):
        raise ValueError(f"dwell_prob must be a number in (0, 1], got {p!r}")
    p = float(p)
    if not 0.0 < p <= 1.0:
        raise ValueError(f"dwell_prob must be in (0, 1], got {p}")
    if p != 1.0 and not dwell_steps:
        raise ValueError(f"dwell_prob = {p} needs dwell_steps > 0 (without waits there is nothing to share)")
    return p


def nonnegative_int(v, name: str) -> int:
    v = _int(v, name)
    if v < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {v}")
    return v
