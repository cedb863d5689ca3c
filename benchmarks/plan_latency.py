"""Plan latency of Diffuser, BHD and CHD with the same number of diffusion steps T.

    python benchmarks/plan_latency.py                 # untrained weights, U-maze, T = 32
    python benchmarks/plan_latency.py --maze large --plans 30
    python benchmarks/plan_latency.py --trained       # the cached (or freshly trained) models

All three planners use the same LL/flat network (a TemporalUnet of the hierarchical config's
``ll_dim`` x ``ll_dim_mults``); the flat Diffuser plans the whole L = (K-1)(h-1)+1 steps in one
piece. Each latency is the median of ``--plans`` plans after ``--warmup`` plans. The table also
gives the number of sequential network rounds (T flat, 2T BHD / CHD-sync, T+1 CHD-async) and
the ratios the paper reports (CHD/BHD 0.57 on the mazes, floor (T+1)/(2T) = 0.52 at T = 32).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import chdlite  # noqa: E402
from chdlite import data as data_lib  # noqa: E402
from chdlite.envs.maps import get_layout  # noqa: E402
from chdlite.planners import bhd, chd, diffuser  # noqa: E402
from chdlite.planners import hierarchy as H  # noqa: E402

def start_goal(maze: str):
    """D4RL's fixed goal cell and the free cell farthest from it, as (obs [4], goal_xy [2])."""
    layout = get_layout(maze)
    goal = layout.cell_to_xy(layout.goal_cell)
    far = max(layout.free_cells, key=lambda c: float(np.linalg.norm(layout.cell_to_xy(c) - goal)))
    return np.array([*layout.cell_to_xy(far), 0.0, 0.0]), np.asarray(goal, dtype=np.float64)


def _normalizer():
    # a plausible maze range: untrained planners only need some scaling to plan
    return data_lib.Normalizer(mins=[-6.0, -5.0, -5.0, -5.0, -1.0, -1.0], maxs=[6.0, 5.0, 5.0, 5.0, 1.0, 1.0])


def untrained(cfg_flat, cfg_bhd, cfg_chd):
    torch.manual_seed(0)
    norm = _normalizer()
    net, diff = diffuser.build(cfg_flat)
    flat = diffuser.DiffuserPlanner(cfg_flat, net, diff, norm)
    planners = {"flat": flat}
    for kind, cfg, mod, cls in (("bhd", cfg_bhd, bhd, bhd.BHDPlanner), ("chd", cfg_chd, chd, chd.CHDPlanner)):
        hl, ll, _ = mod.build(cfg)
        classifiers = {m: H.build_classifier(cfg, m).eval() for m in ("hl", "segment", "trajectory")}
        planners[kind] = cls(cfg, hl, ll, norm, classifiers)
    return planners


def trained(cfg_flat, cfg_bhd, cfg_chd):
    return {"flat": chdlite.train(cfg_flat), "bhd": chdlite.train(cfg_bhd), "chd": chdlite.train(cfg_chd)}


def time_rows(rows, obs, goal, n: int, warmup: int):
    """Median plan latency of every row, the rows interleaved (one plan of each in turn) so that
    a change in the machine's load hits all planners alike. Returns {key: (seconds, info)}."""
    for _, planner, _ in rows:
        for s in range(warmup):
            planner.plan(obs, goal, seed=s)
    ts = {key: [] for _, _, key in rows}
    info = {}
    for i in range(n):
        for _, planner, key in rows:
            t0 = time.perf_counter()
            p = planner.plan(obs, goal, seed=100 + i)
            ts[key].append(time.perf_counter() - t0)
            info[key] = p.info
    return {key: (statistics.median(v), info[key]) for key, v in ts.items()}


def _median_call(fn, n=50):
    for _ in range(5):
        fn()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def component_costs(planner_chd, planner_bhd):
    """Median seconds of one HL call, one LL call (all N segments), one coupled classifier
    gradient and one HL-classifier gradient, as the planners make them."""
    c = planner_chd.cfg
    dev = planner_chd.device
    tau_g = torch.randn(1, c.n_subgoals, 4, device=dev)
    tau_x = torch.randn(c.n_segments, c.h, 6, device=dev)
    s0, sg = tau_g[:, 0], tau_g[:, -1]
    planner_chd._cond_g, planner_chd._cond_x = planner_chd.conditions(s0, sg)
    hl, ll, llb = planner_chd.hl_net(), planner_chd.ll_net(), planner_bhd.ll_net()
    t1, tN = planner_chd._t(5, 1), planner_chd._t(5, c.n_segments)
    pairs = H.subgoal_pairs(tau_g)
    hl_cls = planner_bhd.classifiers["hl"]

    def hl_grad():
        with torch.enable_grad():
            x = tau_g.clone().requires_grad_(True)
            torch.autograd.grad(hl_cls(x, t1).sum(), x)

    with torch.no_grad():
        out = {"HL call": _median_call(lambda: hl(tau_g, t1)),
               "LL call (CHD, cond)": _median_call(lambda: ll(tau_x, tN, pairs)),
               "LL call (BHD)": _median_call(lambda: llb(tau_x, tN, *((pairs,) if planner_bhd.ll.embed.cond_dim
                                                                       else ()))),
               "segment classifier grad": _median_call(lambda: planner_chd.coupled_gradients(tau_g, tau_x, 5)),
               "HL classifier grad": _median_call(hl_grad)}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maze", default="umaze", choices=["umaze", "medium", "large"])
    ap.add_argument("--T", type=int, default=32, help="diffusion steps of every planner")
    ap.add_argument("--plans", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads for every planner (default 1: on the shared 2-core machine two "
                         "OpenMP threads per call were 2-3x slower, sometimes 100x)")
    ap.add_argument("--intra-op", type=int, default=None,
                    help="intra-op threads inside a threaded CHD round (default: cores // 2)")
    ap.add_argument("--trained", action="store_true", help="use the cached trained models (trains if missing)")
    ap.add_argument("--budget", default=None)
    ap.add_argument("--no-trace", action="store_true", help="run the denoisers eagerly (no torch.jit.trace)")
    args = ap.parse_args(argv)
    if args.plans < 1:
        ap.error("--plans must be >= 1")
    torch.set_num_threads(args.threads)
    cfg_bhd = chdlite.configs.get(f"bhd-{args.maze}", args.budget, n_diffusion_steps=args.T)
    cfg_chd = chdlite.configs.get(f"chd-{args.maze}", args.budget, n_diffusion_steps=args.T,
                                  intra_op_threads=args.intra_op)
    cfg_flat = chdlite.configs.get(f"diffuser-{args.maze}", args.budget, n_diffusion_steps=args.T,
                                   horizon=cfg_chd.plan_length, dim=cfg_chd.ll_dim, dim_mults=cfg_chd.ll_dim_mults)
    if args.no_trace:
        cfg_bhd, cfg_chd = (dataclasses.replace(c, trace=False) for c in (cfg_bhd, cfg_chd))
    p = trained(cfg_flat, cfg_bhd, cfg_chd) if args.trained else untrained(cfg_flat, cfg_bhd, cfg_chd)
    if not args.no_trace:
        # the flat planner gets the same execution engine as the hierarchical ones
        ex = [torch.zeros(1, cfg_flat.horizon, 6), torch.ones(1, dtype=torch.long)]
        if p["flat"].net.embed.cond_dim:                  # the chapter-3 recipe's endpoint cond vector
            ex.append(torch.zeros(1, p["flat"].net.embed.cond_dim))
        p["flat"].net = H.trace_network(p["flat"].net, *ex)
    obs, goal = start_goal(args.maze)
    rows = [
        ("Diffuser (flat)", p["flat"], "flat"),
        ("BHD, HL classifier", p["bhd"].with_options(classifier="hl"), "bhd"),
        ("BHD, no classifier", p["bhd"].with_options(classifier="none"), "bhd0"),
        ("CHD async threads", p["chd"].with_options(classifier="segment", parallel="threads"), "chd"),
        ("CHD async serial", p["chd"].with_options(classifier="segment", parallel="serial"), "chd_serial"),
        ("CHD sync", p["chd"].with_options(classifier="segment", schedule_mode="sync"), "chd_sync"),
        ("CHD async threads, no classifier", p["chd"].with_options(classifier="none", parallel="threads"), "chd0"),
        ("CHD async serial, no classifier", p["chd"].with_options(classifier="none", parallel="serial"), "chd0_serial"),
    ]
    print(f"# plan latency, {args.maze}, T={args.T}, K={cfg_chd.n_subgoals}, h={cfg_chd.h}, "
          f"L={cfg_chd.plan_length}, {'trained' if args.trained else 'untrained'} weights, "
          f"torch threads {torch.get_num_threads()}, {os.cpu_count()} cores, median of {args.plans} plans, "
          f"{'eager' if args.no_trace else 'traced'} denoisers")
    print(f"# CHD guidance: classifier levels t <= {cfg_chd.t_max} (t_max), n_guide_steps {cfg_chd.n_guide_steps}")
    timed = time_rows(rows, obs, goal, args.plans, args.warmup)
    res = {key: sec for key, (sec, _) in timed.items()}
    print(f"{'planner':36s} {'latency ms':>11s} {'rounds':>7s} {'classifier calls':>17s}")
    for name, _, key in rows:
        sec, info = timed[key]
        print(f"{name:36s} {1e3 * sec:11.1f} {info.get('rounds', args.T):7d} {info.get('classifier_calls', 0):17d}")
    costs = component_costs(rows[3][1], rows[1][1])
    print()
    print("# one network evaluation (median of 50):")
    for k, v in costs.items():
        print(f"  {k:28s} {1e3 * v:7.2f} ms")
    hl_c, ll_c = costs["HL call"], costs["LL call (CHD, cond)"]
    T = args.T
    print()
    print(f"CHD/BHD (guided, async threads)          {res['chd'] / res['bhd']:.3f}   (floor (T+1)/2T = {(T + 1) / (2 * T):.3f}; paper 0.57)")
    print(f"CHD/BHD (no classifier, async threads)   {res['chd0'] / res['bhd0']:.3f}")
    print(f"CHD/Diffuser (guided, async threads)     {res['chd'] / res['flat']:.3f}")
    print(f"CHD/Diffuser (no classifier)             {res['chd0'] / res['flat']:.3f}")
    print(f"CHD async threads / serial (guided)      {res['chd'] / res['chd_serial']:.3f}")
    print(f"CHD async threads / serial (no classif.) {res['chd0'] / res['chd0_serial']:.3f}")
    print(f"CHD sync / async threads (guided)        {res['chd_sync'] / res['chd']:.3f}")
    floor = (T + 1) * max(hl_c, ll_c) / (T * (hl_c + ll_c))
    print(f"ideal-overlap floor of CHD/BHD for these networks (T+1) max(HL, LL) / (T (HL + LL)) = {floor:.3f}"
          f"  (HL/LL cost {hl_c / ll_c:.2f}; 0.516 needs HL = LL)")
    return res


if __name__ == "__main__":
    main()
