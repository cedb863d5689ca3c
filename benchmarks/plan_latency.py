"""Plan latency of Diffuser, BHD and CHD with the same number of diffusion steps T.

    python benchmarks/plan_latency.py                 # untrained weights, U-maze, T = 32
    python benchmarks/plan_latency.py --maze large --plans 30
    python benchmarks/plan_latency.py --balanced      # an HL whose call costs as much as the LL's
    python benchmarks/plan_latency.py --trained       # the cached (or freshly trained) models
    python benchmarks/plan_latency.py --device cuda   # on a GPU: CHD's two calls on two CUDA streams
    python benchmarks/plan_latency.py --out run.json  # also write every number, the commit and the machine

The machinery is ``chdlite.latency`` (chapter 6 uses it too): all three planners use the same
LL/flat network, each latency is the median of ``--plans`` plans after ``--warmup`` plans,
interleaved. The table gives the number of sequential network rounds (T flat, 2T BHD /
CHD-sync, T+1 CHD-async), the cost of one call of each network, and the ratios the paper
reports (CHD/BHD 0.57 on the mazes; floor (T+1)/(2T) = 0.52 at T = 32 when the HL and LL
calls cost the same). A benchmark, not a test: it asserts nothing.
"""
from __future__ import annotations

import argparse
import datetime as dt
import os
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from chdlite import latency, records  # noqa: E402
from benchmarks.chapter_times import reference_ms  # noqa: E402


def report(res: dict) -> None:
    T, c = res["T"], res["configs"]["chd"]
    print(f"# plan latency, {res['maze']}, T={T}, K={c.n_subgoals}, h={c.h}, L={c.plan_length}, "
          f"HL net {c.hl_dim} x {tuple(c.hl_dim_mults)}, LL net {c.ll_dim} x {tuple(c.ll_dim_mults)}, "
          f"torch threads {res['threads']}, {os.cpu_count()} cores, device {res['device']}, "
          f"median of {res['plans']} plans")
    print(f"# CHD guidance: classifier levels t <= {c.t_max} (t_max), n_guide_steps {c.n_guide_steps}")
    print(f"{'planner':36s} {'latency ms':>11s} {'rounds':>7s} {'classifier calls':>17s}")
    for name, key, sec, rounds, calls in res["rows"]:
        print(f"{name:36s} {1e3 * sec:11.1f} {rounds:7d} {calls:17d}")
    print("\n# one network evaluation (median of 50):")
    for k, v in res["costs"].items():
        print(f"  {k:28s} {1e3 * v:7.2f} ms")
    s = res["seconds"]
    hl_c, ll_c = res["costs"]["HL call"], res["costs"]["LL call (CHD)"]
    print()
    print(f"CHD/BHD (guided, async threads)          {s['chd'] / s['bhd']:.3f}   "
          f"(floor (T+1)/2T = {(T + 1) / (2 * T):.3f}; paper 0.57)")
    print(f"CHD/BHD (no classifier, async threads)   {s['chd0'] / s['bhd0']:.3f}")
    print(f"CHD/Diffuser (guided, async threads)     {s['chd'] / s['flat']:.3f}")
    print(f"CHD/Diffuser (no classifier)             {s['chd0'] / s['flat']:.3f}")
    print(f"CHD async threads / serial (guided)      {s['chd'] / s['chd_serial']:.3f}")
    print(f"CHD async threads / serial (no classif.) {s['chd0'] / s['chd0_serial']:.3f}")
    print(f"CHD sync / async threads (guided)        {s['chd_sync'] / s['chd']:.3f}")
    print(f"ideal-overlap floor of CHD/BHD for these networks (T+1) max(HL, LL) / (T (HL + LL)) = "
          f"{res['floor']:.3f}  (HL/LL cost {hl_c / ll_c:.2f}; 0.516 needs HL = LL)")
    f, ov = res["floors"], res["overheads"]
    print("\n# measured async ratio beside its ideal-overlap floor from the same run's call costs "
          "(chdlite.latency.ideal_seconds), and what each plan spends above its own ideal path")
    for label, a, b in (("unguided", "chd0", "bhd0"), ("guided", "chd", "bhd")):
        m = s[a] / s[b]
        print(f"CHD/BHD {label:9s} measured {m:.3f}   floor {f[label]:.3f}   measured - floor {m - f[label]:+.3f}   "
              f"above ideal: CHD {1e3 * ov[label]['chd']:.1f} ms, BHD {1e3 * ov[label]['bhd']:.1f} ms")
    pair = res["costs"].get("HL + LL at once")
    if pair is not None:
        print(f"\n# the HL and LL calls run at once cost {1e3 * pair:.2f} ms, against max(HL, LL) = "
              f"{1e3 * max(hl_c, ll_c):.2f} ms alone: the floor with that round cost (contended)")
        for label, a, b in (("unguided", "chd0", "bhd0"), ("guided", "chd", "bhd")):
            m, fc = s[a] / s[b], f[f"{label}, contended"]
            print(f"CHD/BHD {label:9s} measured {m:.3f}   contended floor {fc:.3f}   measured - floor {m - fc:+.3f}")
    print(f"\n# the same, turn by turn over the {res['plans']} turns (mean ± s.e., and the median turn): each turn's "
          f"CHD/BHD ratio against the floor of the calls timed right after it (chdlite.latency.paired_floors)")
    for label, p in res["paired"].items():
        m, fl, d = p["measured"], p["floor"], p["measured - floor"]
        print(f"CHD/BHD {label:20s} measured {m['mean']:.3f} ± {m['se']:.3f}   floor {fl['mean']:.3f} ± {fl['se']:.3f}   "
              f"measured - floor {d['mean']:+.3f} ± {d['se']:.3f} (median turn {d['median']:+.3f})")
    seg, hlc = res["costs"]["segment classifier grad"], res["costs"]["HL classifier grad"]
    if seg > max(hl_c, ll_c) / 2:
        print(f"# the segment classifier's gradient ({1e3 * seg:.2f} ms) is a large part of a guided round: a "
              f"smaller classifier net, fewer guided levels (t_max) or n_guide_steps = 1 would cut it")


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def record(res: dict, argv, balanced=None, started=None, reference=None) -> dict:
    """One run as JSON data: the command, the commit, the machine, the one-thread reference
    workload's milliseconds before and after (``chapter_times.reference_ms``: how fast the host
    was while it ran), the balanced HL's width search if any, and everything ``measure``
    returned (rows, call costs, floors, each planner's seconds above its ideal, the turn-by-turn
    pairs)."""
    commit, dirty = records.git_state()
    return {"benchmark": "plan_latency", "command": ["python", "benchmarks/plan_latency.py", *argv],
            "commit": commit, "dirty": dirty, "machine": records.machine_info(),
            "started": started, "finished": _now(),
            "reference_ms": reference or {}, "balanced": balanced, "result": records.jsonable(res)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maze", default="umaze", choices=["umaze", "medium", "large"])
    ap.add_argument("--T", type=int, default=32, help="diffusion steps of every planner")
    ap.add_argument("--plans", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads for every planner (default 1: on a shared 2-core machine two "
                         "OpenMP threads per call were 2-3x slower, sometimes 100x)")
    ap.add_argument("--intra-op", type=int, default=None,
                    help="intra-op threads inside a threaded CHD round (default: cores // 2)")
    ap.add_argument("--trained", action="store_true", help="use the cached trained models (trains if missing)")
    ap.add_argument("--balanced", action="store_true",
                    help="give the HL the width at which its call costs as much as the LL call (untrained)")
    ap.add_argument("--budget", default=None)
    ap.add_argument("--no-trace", action="store_true", help="run the denoisers eagerly (no torch.jit.trace)")
    ap.add_argument("--device", default="cpu",
                    help="cpu (default) or cuda[:n]: every planner on that device; each timed call waits for its kernels")
    ap.add_argument("--out", type=Path, default=None, help="also write the run to this JSON file (record())")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = ap.parse_args(argv)
    if args.plans < 1:
        ap.error("--plans must be >= 1")
    if args.balanced and args.trained:
        ap.error("--balanced builds an HL of another width, which has no trained model: drop --trained")
    try:
        device = latency.check_device(args.device)
    except ValueError as e:
        ap.error(f"--device: {e}")
    torch.set_num_threads(args.threads)
    started = _now()
    ref_before = reference_ms() if args.out else None
    over, balanced = {"intra_op_threads": args.intra_op}, None
    if args.balanced:
        _, _, cfg = latency.configs_for(args.maze, args.T, args.budget)
        dim, costs, ll_c = latency.balanced_hl_dim(cfg, device=device)
        print(f"# balanced HL: width {dim} x (1, 2, 4); HL call ms by width "
              f"{ {d: round(1e3 * v, 2) for d, v in costs.items()} }, LL call {1e3 * ll_c:.2f} ms")
        over.update(hl_dim=dim, hl_dim_mults=(1, 2, 4))
        balanced = {"hl_dim": dim, "hl_call_seconds_by_width": costs, "ll_call_seconds": ll_c}
    res = latency.measure(args.maze, args.T, args.plans, args.warmup, use_trained=args.trained,
                          budget=args.budget, trace=not args.no_trace, device=device, **over)
    report(res)
    if args.out:
        ref = {"before": ref_before, "after": reference_ms()}
        records.write_json_atomic(args.out, record(res, argv, balanced, started, ref))
        print(f"\nwrote {args.out} (reference workload {ref['before']:.2f} ms before, {ref['after']:.2f} ms after)")
    return res


if __name__ == "__main__":
    main()
