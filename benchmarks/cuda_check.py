"""Does CHD's two-stream round (chdlite.concurrency.Concurrent on CUDA) plan what the CPU plans?

    python benchmarks/cuda_check.py            # needs a CUDA device; exits 1 on a mismatch
    python benchmarks/cuda_check.py --device cpu --seeds 1   # a dry run of the script on the CPU

The CUDA path of the async sampler has no test in the suite (CI has no GPU), so this is the
check to run first when a GPU is lent, before ``plan_latency.py --device cuda`` times it.
Untrained U-maze planners (the default configs' networks, random weights, seeded) plan the same
request with the same seed:

* CHD async on two CUDA streams against CHD serial on CUDA: the same kernels in another order
  of launch, so the plans should agree to float rounding; a missing stream synchronisation
  shows up here as a large difference (one call reading the other's unfinished output);
* CHD and BHD on CUDA against the same planners on the CPU: the noise comes from CPU
  generators on both, so only the devices' arithmetic differs.

It prints the largest absolute difference of each pair (plan states and subgoals, maze units)
and fails if one exceeds its tolerance (``--tol`` on one device, ``--tol-device`` across).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from chdlite import latency  # noqa: E402


def plans(planner, obs, goal, seeds):
    return [planner.plan(obs, goal, seed=s) for s in seeds]


def largest_gap(a, b) -> float:
    """Largest |difference| of the plans' states and subgoals, in maze units."""
    gaps = [np.abs(pa.states - pb.states).max() for pa, pb in zip(a, b)]
    gaps += [np.abs(pa.subgoals - pb.subgoals).max() for pa, pb in zip(a, b) if pa.subgoals is not None]
    return float(max(gaps))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--maze", default="umaze", choices=["umaze", "medium", "large"])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--tol", type=float, default=1e-4,
                    help="largest difference allowed on one device (async vs serial), maze units")
    ap.add_argument("--tol-device", type=float, default=0.05,
                    help="largest difference allowed between the device and the CPU (TF32 convolutions on "
                         "a GPU round differently; a missing synchronisation moves states by whole cells)")
    args = ap.parse_args(argv)
    try:
        device = latency.check_device(args.device)
    except ValueError as e:
        ap.error(f"--device: {e}")
    torch.set_num_threads(1)
    cfg_flat, cfg_bhd, cfg_chd = latency.configs_for(args.maze)
    cpu = latency.untrained(cfg_flat, cfg_bhd, cfg_chd)            # seeded: the same weights twice
    gpu = {k: p.to(device) for k, p in latency.untrained(cfg_flat, cfg_bhd, cfg_chd).items()}
    obs, goal = latency.start_goal(args.maze)
    seeds = range(args.seeds)
    d = device.type.upper()
    rows = []                                   # (what, largest difference, tolerance)
    for label, opts in (("CHD guided", {"classifier": "segment"}), ("CHD unguided", {"classifier": "none"})):
        on = lambda p, **kw: p["chd"].with_options(**opts, **kw)
        threads = plans(on(gpu, parallel="threads"), obs, goal, seeds)
        rows.append((f"{label}: {d} async vs {d} serial", largest_gap(threads, plans(on(gpu, parallel="serial"), obs, goal, seeds)), args.tol))
        rows.append((f"{label}: {d} async vs CPU serial", largest_gap(threads, plans(on(cpu, parallel="serial"), obs, goal, seeds)), args.tol_device))
    for label, opts in (("BHD guided", {"classifier": "hl"}), ("BHD unguided", {"classifier": "none"})):
        rows.append((f"{label}: {d} vs CPU", largest_gap(plans(gpu["bhd"].with_options(**opts), obs, goal, seeds),
                                                       plans(cpu["bhd"].with_options(**opts), obs, goal, seeds)), args.tol_device))
    rows.append((f"Diffuser: {d} vs CPU", largest_gap(plans(gpu["flat"], obs, goal, seeds), plans(cpu["flat"], obs, goal, seeds)), args.tol_device))
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "the CPU: a dry run of the check itself"
    print(f"# {args.maze}, {args.seeds} seeds, device {device} ({name})")
    bad = 0
    for what, gap, tol in rows:
        ok = gap <= tol
        bad += not ok
        print(f"{what:44s} largest difference {gap:.2e} (tolerance {tol:.0e})  {'ok' if ok else 'MISMATCH'}")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
