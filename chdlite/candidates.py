"""Best of N plans: is a plan that works among a hierarchy's own samples, and can a score the
planner computes pick it out? (Appendix A2.13.)

For every episode the planner draws ``n`` plans from the same start (candidate 0 with the
episode's own seed, so it is the plan :func:`chdlite.evaluation.evaluate` tracks; candidate j
with seed ``episode seed + j * CANDIDATE_SEED_STRIDE``), each plan is tracked on its own copy of
the episode (the same reset), and each gets every score of :data:`SCORES`. A selection rule
"best of the first m by score s" is then read off the record without planning again, so every
rule is paired with every other on the same candidates.

Scores (higher = preferred), each on the plan's clean subgoals tau^g_0 [1, K, 4] and segments
tau^x_0 [N, h, 6] (normalised):

==================  ==============================================================================
``hl_value``        the HL classifier's log p(O | tau^g_0) in reward steps (``classifiers.hl_log_p``):
                    Diffuser's practice of sorting a batch of plans by their value
``segment_value``   the coupled segment classifier, sum_i of p_phi(g_i, tau^x_i, 0) (Eq. 13) in steps
``hl_loss``         minus the HL's denoising error on its own tau^g_0 (inner subgoals, x0 error,
                    fixed noise at the levels ``LEVELS``): how typical the subgoals are to the HL
``ll_loss``         the same for the LL on its own segments (inner states), averaged over segments
``largest_jump``    minus the largest distance between consecutive plan states (``coherence``)
``map``             minus the share of plan states inside wall cells: reads the map, which no
                    planner of the book does; an oracle that bounds what a wall check would buy
==================  ==============================================================================

Run: ``python -m chdlite.candidates --maze large --split val --episodes 100 --n 8 --out F``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import gymnasium as gym
import numpy as np
import torch

import chdlite
from chdlite import coherence, recipe
from chdlite.classifiers import build_classifier, hl_log_p, reward_scale, segment_classifier_cond, train_classifier
from chdlite.envs.maps import GOAL_CELLS, get_layout
from chdlite.evaluation import d4rl_normalized
from chdlite.hierarchical_data import segment_endpoint_condition
from chdlite.mechanisms import VAL_SEED, check_seed_split
from chdlite.planners import hierarchy as H
from chdlite.records import REPO_ROOT, git_state, jsonable, machine_info, write_json_atomic
from chdlite.rollouts import episode_setups, rollout_policy, track_action, unwrap_maze

SCORES = ("hl_value", "segment_value", "hl_loss", "ll_loss", "largest_jump", "map")
MAP_FREE = tuple(s for s in SCORES if s != "map")
LEVELS = (2, 4, 8, 16, 24)                # noise levels of the two denoising errors (T = 32)
NOISE_DRAWS = 2                           # noise draws per level
CANDIDATE_SEED_STRIDE = 1_000_003         # candidate j's planner seed: episode seed + j * stride


class Scorer:
    """The scores of :data:`SCORES` for plans of one trained BHD (its HL classifier, a segment
    classifier trained or loaded for its config, its HL and LL, fixed noise for the losses).
    ``self.p``, the planner that draws the candidates, samples without the HL classifier: the
    classifier is one of the scores, not a guide."""

    def __init__(self, planner, noise_seed: int = 0):
        self.p = planner.with_options(classifier="none")          # sampling without guidance
        cfg = self.p.cfg
        self.cfg = cfg
        self.maze_layout = get_layout(cfg.data.maze)         # walls, for the map score
        if "hl" not in planner.classifiers:
            raise ValueError("the planner has no HL classifier loaded; build it with chdlite.train(cfg) "
                             "for a config whose classifier is 'hl'")
        self.hl_cls = planner.classifiers["hl"]
        self.seg_cls = H.load_module(build_classifier(cfg, "segment"),
                                     train_classifier(cfg, "segment", progress=False), "classifier").eval()
        g = torch.Generator().manual_seed(noise_seed)
        n = len(LEVELS) * NOISE_DRAWS
        self.eps_g = torch.randn(n, 1, cfg.n_subgoals, self.p.layout.state_dim, generator=g)
        self.eps_x = torch.randn(n, cfg.n_segments, cfg.h, self.p.layout.row_dim, generator=g)

    @torch.no_grad()
    def __call__(self, plan, obs, goal_xy) -> dict:
        p, cfg, d = self.p, self.cfg, self.p.diffusion
        s0, sg = p.domain.endpoints(obs, goal_xy, p.device)
        cond_g, _ = p.conditions(s0, sg)
        tau_g = torch.as_tensor(p.domain.states.normalize(plan.subgoals)[None], dtype=torch.float32)
        tau_x = torch.as_tensor(p.normalizer.normalize(plan.info["segments"]), dtype=torch.float32)
        zero = torch.zeros(1, dtype=torch.long)
        cond_x = segment_endpoint_condition(tau_g, cfg.h, p.layout)
        err_g, err_x = [], []
        for k in range(len(LEVELS) * NOISE_DRAWS):
            lv = LEVELS[k // NOISE_DRAWS]
            tg, tx = H.levels(lv, 1), H.levels(lv, cfg.n_segments)
            xg = cond_g(d.q_sample(tau_g, tg, self.eps_g[k]))
            err_g.append(float(((d.predicted_x0(p.hl(xg, tg), xg, tg) - tau_g)[:, 1:-1] ** 2).mean()))
            xx = cond_x(d.q_sample(tau_x, tx, self.eps_x[k]))
            x0 = d.predicted_x0(p.ll(xx, tx, *p.ll_cond(tau_g)), xx, tx)
            err_x.append(float(((x0 - tau_x)[:, 1:-1] ** 2).mean()))
        seg = self.seg_cls(tau_x, zero.expand(tau_x.shape[0]), segment_classifier_cond(tau_g, cfg.cls_goal_input))
        coh = coherence.plan_coherence(plan, self.maze_layout)
        return {"hl_value": float(hl_log_p(self.hl_cls, cfg, cond_g)(tau_g, zero)),
                "segment_value": float(seg.sum()) / reward_scale(cfg),
                "hl_loss": -float(np.mean(err_g)), "ll_loss": -float(np.mean(err_x)),
                "largest_jump": -float(coh["largest_jump"]), "map": -float(coh["states_in_walls"]),
                "subgoals_in_walls": int(coh["subgoals_in_walls"] or 0)}


def score_candidates(planner, *, episodes: int, seed: int, n: int, progress: bool = False) -> dict:
    """``n`` plans per episode (seeds ``seed``.., the maze's fixed goal), each tracked and scored:
    ``{"seed", "n", "episodes": [{"seed", "start_cell", "candidates": [{"success", "d4rl",
    "first_success", <scores>}]}]}``."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n (plans per episode) must be a positive integer, got {n!r}")
    cfg = planner.cfg
    scorer = Scorer(planner)
    env = gym.make(cfg.env_id)
    u = unwrap_maze(env)
    maze = u.layout.name
    setups = episode_setups(u.layout, "maze2d", episodes, seed, fixed_goal=GOAL_CELLS[maze])
    out, t0 = [], time.perf_counter()
    for k, (sk, start, goal_cell) in enumerate(setups):
        obs, _ = env.reset(seed=int(sk), options={"reset_cell": start, "goal_cell": goal_cell})
        s, goal = obs["observation"].copy(), np.array(u.goal)
        cands = []
        for j in range(n):
            plan = scorer.p.plan(s, goal, seed=int(sk) + j * CANDIDATE_SEED_STRIDE)
            res = rollout_policy(lambda o, t, plan=plan: track_action(plan.states, t, o), env, sk, start, goal_cell)
            cands.append({"success": bool(res.success), "first_success": int(res.first_success),
                          "d4rl": float(d4rl_normalized([res.episode_return], maze)[0]),
                          **scorer(plan, s, goal)})
        out.append({"seed": int(sk), "start_cell": list(start), "candidates": cands})
        if progress and (k + 1) % 10 == 0:
            print(f"{k + 1}/{episodes} episodes, {time.perf_counter() - t0:.0f} s", flush=True)
    env.close()
    return {"seed": int(seed), "n": int(n), "episodes": out}


def plan_table(record: dict, field: str) -> np.ndarray:
    """One field of every plan of a :func:`score_candidates` record, [episodes, n] (for example
    ``"success"``, or ``"subgoals_in_walls"`` compared with 0 by the caller)."""
    eps = record["episodes"]
    if eps and field not in eps[0]["candidates"][0]:
        raise ValueError(f"a plan of this record has no field {field!r}; it has {sorted(eps[0]['candidates'][0])}")
    return np.array([[c[field] for c in ep["candidates"]] for ep in eps])


def pick(record: dict, score: str, m: int) -> dict:
    """The rule "best of the first ``m`` candidates by ``score``" (``"first"``: candidate 0, the
    planner's usual plan; ``"any"``: a successful one if there is one, the oracle ceiling) on a
    :func:`score_candidates` record: ``{"success" [E] bool, "d4rl" [E], "index" [E]}``."""
    n = record["n"]
    if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or not 1 <= m <= n:
        raise ValueError(f"m must be an integer in 1..{n} (the record's plans per episode), got {m!r}")
    if score not in (*SCORES, "first", "any"):
        raise ValueError(f"score must be one of {SCORES + ('first', 'any')}, got {score!r}")
    idx = []
    for ep in record["episodes"]:
        c = ep["candidates"][:m]
        key = [x["success"] for x in c] if score == "any" else [0] * m if score == "first" else [x[score] for x in c]
        idx.append(int(np.argmax(key)))            # the first of equals: candidate 0 when none differs
    ch = [ep["candidates"][i] for ep, i in zip(record["episodes"], idx)]
    return {"success": np.array([c["success"] for c in ch], bool), "d4rl": np.array([c["d4rl"] for c in ch]),
            "index": np.array(idx)}


def choose(val_record: dict, m: int, scores: Sequence[str] = MAP_FREE) -> str:
    """The map-free score whose best-of-``m`` plans reach the goal most often on the validation
    record (ties to the higher mean D4RL, then to the order of ``scores``)."""
    ranked = [(float(np.mean(r["success"])), float(np.mean(r["d4rl"])), -i, s)
              for i, s in enumerate(scores) for r in [pick(val_record, s, m)]]
    return max(ranked)[3]


def run(maze: str, candidate: str, *, split: str, episodes: int, n: int, out: Optional[Path] = None,
        command: str = "", progress: bool = False) -> dict:
    """Train (or load) the recipe candidate named ``candidate`` and score ``n`` plans per episode
    on the ``split`` episodes ("val": seeds ``VAL_SEED``.., "test": seeds 0.., the isolation
    table's test episodes)."""
    cfg = recipe.named_config(maze, candidate)          # refuses an unknown name
    if split not in ("val", "test"):
        raise ValueError(f"split must be 'val' or 'test', got {split!r}")
    seed = VAL_SEED if split == "val" else 0
    if split == "test":                 # test seeds 0..episodes-1 must stay below the validation seeds
        check_seed_split(0, episodes, VAL_SEED, 1)
    planner = chdlite.train(cfg, progress=progress)
    commit, dirty = git_state()
    t0 = time.perf_counter()
    rec = score_candidates(planner, episodes=episodes, seed=seed, n=n, progress=progress)
    res = {"maze": maze, "candidate": candidate, "split": split, "commit": commit, "dirty": dirty,
           "machine": machine_info(), "command": command, "levels": list(LEVELS), "noise_draws": NOISE_DRAWS,
           "wall_seconds": time.perf_counter() - t0, **rec}
    if out is not None:
        write_json_atomic(out, jsonable(res))
    return res


def record_name(maze: str, split: str, tag: str = "") -> str:
    """``candidates-default-<maze>[-<tag>]-<split>.json``: a record's file name in results/."""
    return f"candidates-default-{maze}{'-' + tag if tag else ''}-{split}.json"


def load(maze: str, split: str, tag: str = "", folder: Optional[Path] = None) -> Optional[dict]:
    """The committed record :func:`record_name` (maze, split, tag), or None."""
    path = Path(folder or REPO_ROOT / "results") / record_name(maze, split, tag)
    if not path.exists():
        return None
    return json.loads(path.read_text())


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maze", default="large", choices=["umaze", "medium", "large"])
    ap.add_argument("--candidate", required=True, help="a name of recipe.CANDIDATES")
    ap.add_argument("--split", required=True, choices=["val", "test"])
    ap.add_argument("--episodes", type=int, required=True)
    ap.add_argument("--n", type=int, default=8, help="plans per episode")
    ap.add_argument("--tag", default="", help="a word in the default file name, for a second candidate")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(a.out) if a.out else REPO_ROOT / "results" / record_name(a.maze, a.split, a.tag)
    run(a.maze, a.candidate, split=a.split, episodes=a.episodes, n=a.n, out=out, progress=True,
        command="python -m chdlite.candidates " + " ".join(sys.argv[1:]))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
