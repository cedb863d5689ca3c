"""The command line of ``python -m chdlite.results`` (:mod:`chdlite.results` runs the comparison):
its options, their parsing and checks, and :func:`main`.

Options:
    --budget default|full       (default: $CHDLITE_BUDGET, else "default")
    --mazes umaze medium large  --tasks maze2d multi2d  --methods diffuser bhd chd
    --episodes N (>= 1, default 100)  --seed S (default 0)  --out PATH (default results/<budget>.json)
    --chd-options key=value ... sampling fields for CHD (``HierConfig.SAMPLING_FIELDS``, applied
                                with ``with_options``; ``none`` means None for t_max / intra_op_threads)
    --ablations                 also CHD with classifier none / hl / trajectory, lambda_g=0 and
                                schedule_mode=sync (each ``with_options`` on top of --chd-options;
                                the ablation classifiers are trained once if not cached)
    --no-reference              skip the self-measured normalisation (random / expert rollouts)
    --threads N                 torch.set_num_threads(N) before anything runs (planning; models not
                                cached yet train with ``$CHDLITE_TRAIN_THREADS``, see
                                ``chdlite.training.train_threads``)
    --no-progress               no progress bars
    --resume                    keep the (maze, task) jobs that --out already holds from the same
                                command, if no registered config changed since (``resumable``)
    --isolation JSON ...        summarise finished isolation runs (``chdlite.isolation.summary``:
                                rows, coherence, chosen settings, validation and test seeds) into
                                the file's ``isolation``
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
from pathlib import Path
from typing import Optional, Sequence

from chdlite.records import git_state, jsonable, machine_info, write_json_atomic
from chdlite import results
from chdlite.results import ABLATIONS, MAZES, METHODS, TASKS
from chdlite.results_file import check_isolation, join, load, resumable, table


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {v}")
    return v


def _parse_value(field, text: str):
    """A --chd-options value, typed after the HierConfig field's annotation."""
    ann = str(field.type)
    low = text.strip().lower()
    if "Optional" in ann and low in ("none", "null"):
        return None
    if "bool" in ann:
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expects true/false, got {text!r}")
    if "int" in ann:
        return int(text)
    if "float" in ann:
        return float(text)
    return text


def parse_chd_options(items: Sequence[str], budget: str = "default") -> dict:
    """``["key=value", ...]`` -> typed CHD sampling fields, validated by building the config."""
    from chdlite import configs
    from chdlite.hier_configs import HierConfig

    fields = {f.name: f for f in dataclasses.fields(HierConfig)}
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--chd-options takes key=value, got {item!r}")
        if key not in HierConfig.SAMPLING_FIELDS:
            raise ValueError(f"--chd-options: {key!r} is not a CHD sampling field; choose from "
                             f"{', '.join(HierConfig.SAMPLING_FIELDS)}")
        try:
            out[key] = _parse_value(fields[key], value)
        except ValueError as e:
            raise ValueError(f"--chd-options {key}: {e}") from None
    try:
        configs.get("chd-umaze", budget=budget, **out)     # HierConfig.__post_init__ checks the values
    except (ValueError, TypeError) as e:
        raise ValueError(f"--chd-options: {e}") from None
    return out


def build_parser() -> argparse.ArgumentParser:
    from chdlite.configs import BUDGETS

    p = argparse.ArgumentParser(prog="python -m chdlite.results",
                                description="Diffuser vs BHD vs CHD on the same seeded episodes, "
                                            "with per-episode paired differences, as a JSON file.")
    p.add_argument("--budget", choices=BUDGETS, default=None,
                   help="config budget (default: $CHDLITE_BUDGET, else 'default')")
    p.add_argument("--mazes", nargs="+", choices=MAZES, default=list(MAZES), metavar="MAZE",
                   help=f"mazes to run, from {', '.join(MAZES)} (default: all)")
    p.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS), metavar="TASK",
                   help="maze2d (fixed goal) and/or multi2d (random goals) (default: both)")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS), metavar="METHOD",
                   help=f"methods, from {', '.join(METHODS)} (default: all)")
    p.add_argument("--world", choices=("pymunk", "pointmaze"), default="pymunk",
                   help="score in the pymunk twin (default) or in gymnasium-robotics' MuJoCo PointMaze")
    p.add_argument("--episodes", type=_positive_int, default=100, help="episodes per (maze, task), >= 1")
    p.add_argument("--seed", type=int, default=0, help="episode k uses seed + k (default 0)")
    p.add_argument("--out", default=None, help="JSON path (default results/<budget>.json)")
    p.add_argument("--chd-options", nargs="+", default=[], metavar="KEY=VALUE",
                   help="CHD sampling fields via with_options, e.g. lambda_g=0.5 t_max=none")
    p.add_argument("--ablations", action="store_true",
                   help="also evaluate CHD with classifier none/hl/trajectory, lambda_g=0, schedule_mode=sync")
    p.add_argument("--no-reference", action="store_true",
                   help="skip the self-measured normalisation (random and expert rollouts)")
    p.add_argument("--threads", type=_positive_int, default=None, help="torch.set_num_threads(N)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--resume", action="store_true",
                   help="keep the (maze, task) jobs --out already holds from the same command (configs unchanged)")
    p.add_argument("--join", nargs="+", default=None, metavar="JSON",
                   help="join results files of one experiment over disjoint jobs into --out, and stop")
    p.add_argument("--isolation", nargs="+", default=[], metavar="JSON",
                   help="isolation results (python -m chdlite.isolation) to summarise into the file")
    return p


def _unique(xs):
    return list(dict.fromkeys(xs))


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    """Parse and validate the command line (errors exit through ``argparse`` with a message)."""
    from chdlite.configs import resolve_budget

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.budget = resolve_budget(args.budget)
    except ValueError as e:
        parser.error(str(e))
    args.mazes, args.tasks, args.methods = _unique(args.mazes), _unique(args.tasks), _unique(args.methods)
    if (args.chd_options or args.ablations) and "chd" not in args.methods:
        parser.error("--chd-options and --ablations need chd among --methods")
    try:
        args.chd_options = parse_chd_options(args.chd_options, args.budget)
    except ValueError as e:
        parser.error(str(e))
    args.out = Path(args.out if args.out is not None else f"results/{args.budget}.json")
    if args.out.is_dir():
        parser.error(f"--out {args.out} is a directory; give a file path such as {args.out / 'results.json'}")
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=args.out.parent, prefix=args.out.name + ".", suffix=".tmp")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        parser.error(f"--out {args.out}: cannot create or write its folder {args.out.parent} ({e.strerror or e})")
    return args


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    if args.join:
        write_json_atomic(args.out, jsonable(join(args.join)))
        print(table(load(args.out)))
        print(f"\nwrote {args.out}")
        return 0
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    from chdlite.training import train_threads

    commit, dirty = git_state()
    meta = {"command": ["python", "-m", "chdlite.results", *argv], "budget": args.budget,
            "commit": commit, "dirty": dirty, "torch_threads": results.torch_threads_now(),
            "train_threads": train_threads(), "machine": machine_info()}
    jobs = [(m, t) for m in args.mazes for t in args.tasks]
    progress = not args.no_progress
    from chdlite import isolation as isolation_lib

    summaries = [isolation_lib.summary(Path(f)) for f in args.isolation]
    check_isolation(summaries, args.budget, args.seed, args.episodes)
    want = {"budget": args.budget, "seed": args.seed, "episodes": args.episodes, "methods": args.methods,
            "world": args.world,
            "ablations": list(ABLATIONS) if args.ablations else [], "chd_options": args.chd_options,
            "reference": not args.no_reference}
    prior = resumable(args.out, want) if args.resume else None
    # looked up on the module when called, so a test can stand cheap planners in for the trained ones
    res = results.run(jobs, results.trained_planners(args.budget, progress=progress), episodes=args.episodes,
                      seed=args.seed, methods=args.methods, chd_options=args.chd_options,
                      ablations=args.ablations, reference=not args.no_reference, out=args.out, meta=meta,
                      progress=progress, prior=prior, isolation=summaries, world=args.world)
    print(table(res))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
