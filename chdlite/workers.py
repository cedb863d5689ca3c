"""Training several models at once, and evaluating many episodes at once, each process with one
torch thread.

A second intra-op thread speeds one training step of the book's small networks up far less than
twofold (the step is a chain of small convolutions, and two threads spend much of it waiting for
each other), so on a machine with two cores two models trained side by side, one thread each,
finish sooner than the same two trained one after the other with two threads each. A hierarchy
has three independent models (the HL, the LL and a classifier: Algorithm 1 trains each on its
own loss), which makes it the natural case.

* :class:`Job` is one model to train: a name, the checkpoint it writes, and a picklable
  callable that trains it into the cache (:func:`chdlite.training.cached`).
* :func:`run_jobs` runs jobs in up to :func:`train_processes` child processes
  (``python -m chdlite.workers JOB``) with ``CHDLITE_TRAIN_THREADS=1``, longest first as the
  caller orders them, and checks that each wrote its checkpoint; a failed child raises
  :class:`TrainingJobError` with the end of its log. With one process, or one job, it runs
  nothing and the caller trains in its own process, exactly as before.
* ``$CHDLITE_TRAIN_PROCESSES`` sets the count; unset means 1 (off), so commands that already run
  side by side are not multiplied. ``chdlite.book`` turns it on for the chapters.

A child trains with one thread, the in-process path with :func:`~chdlite.training.train_threads`;
thread counts can change the order of float sums, so the two paths may differ in the last bits.

Evaluation is the same case for a different reason: the episodes of one evaluation are
independent (episode k uses its own seed for the env and the planner) and each is a chain of
small single-threaded calls, so two processes can share them with nothing to coordinate.

* :func:`forked_map` returns ``[fn(0), ..., fn(n-1)]`` computed in up to
  :func:`eval_processes` forked children (``$CHDLITE_EVAL_PROCESSES``, unset means 1: off),
  one torch thread each, in order. A fork inherits ``fn`` and everything it reads (a planner
  with learner-written hooks, an env), so nothing needs to be picklable but the results.
  It falls back to the plain loop with one process or item, where ``fork`` is not available,
  and once CUDA is initialised (a forked child cannot use it). With one thread in the caller
  as well (``chdlite.book`` sets it) the results are the loop's, bit for bit.
"""
from __future__ import annotations

import multiprocessing
import os
import pickle
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, List, Optional

import torch
from tqdm import tqdm

from chdlite.cache import cache_dir
from chdlite.training import TRAIN_THREADS_ENV, positive_int_env

TRAIN_PROCESSES_ENV = "CHDLITE_TRAIN_PROCESSES"
EVAL_PROCESSES_ENV = "CHDLITE_EVAL_PROCESSES"
_PACKAGE_PARENT = str(Path(__file__).resolve().parent.parent)


class TrainingJobError(RuntimeError):
    """A training job's child process failed or did not write its checkpoint."""


@dataclass(frozen=True)
class Job:
    """One model to train into the cache: ``train()`` must write ``path`` (a checkpoint).
    ``prepare()``, if given, runs in the calling process before any child starts (building the
    cached demonstrations once, so that two children never generate the same file)."""

    name: str
    path: Path
    train: Callable[[], object]
    prepare: Optional[Callable[[], object]] = None


def train_processes() -> int:
    """Child processes for :func:`run_jobs`: ``$CHDLITE_TRAIN_PROCESSES``, else 1."""
    return positive_int_env(TRAIN_PROCESSES_ENV, 1)


def missing(name: str, path: Path, train: Callable[[], object], prepare=None, retrain: bool = False) -> List[Job]:
    """``[Job(...)]`` if the checkpoint at ``path`` does not exist yet (or ``retrain``), else ``[]``."""
    return [Job(name, path, train, prepare)] if retrain or not path.exists() else []


def _tail(path: Path, n: int = 2000) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return "(no log)"
    # a progress bar rewrites its line with carriage returns: keep the last state of each line
    lines = [line.rsplit("\r", 1)[-1] for line in text.splitlines()]
    return "\n".join(lines)[-n:]


def run_jobs(jobs: Iterable[Job], progress: bool = True) -> bool:
    """Run the jobs in child processes if there is more than one and ``train_processes() > 1``,
    and return True when all their checkpoints exist; otherwise run nothing and return False
    (the caller then trains in its own process, as it would without this module). Raises
    :class:`TrainingJobError` (and stops the other children) if a child fails."""
    jobs = list(jobs)
    paths = [j.path for j in jobs]
    if len(set(paths)) != len(paths):
        raise ValueError(f"two jobs write the same checkpoint: {[str(p) for p in paths]}")
    procs = min(train_processes(), len(jobs))
    if procs <= 1:
        return False
    width = max(len(j.name) for j in jobs)
    for j in jobs:
        if j.prepare is not None:
            j.prepare()
    logs = cache_dir() / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, **{TRAIN_THREADS_ENV: "1", "OMP_NUM_THREADS": "1", "CHDLITE_CACHE": str(cache_dir())})
    env["PYTHONPATH"] = os.pathsep.join([_PACKAGE_PARENT] + [p for p in [env.get("PYTHONPATH")] if p])
    if progress:
        print(f"training {len(jobs)} models in {procs} processes, one torch thread each (logs: {logs}):",
              flush=True)
    waiting, running = list(enumerate(jobs)), {}
    with tempfile.TemporaryDirectory(prefix="chdlite-jobs-") as tmp:
        try:
            while waiting or running:
                while waiting and len(running) < procs:
                    k, j = waiting.pop(0)
                    spec = Path(tmp) / f"job{k}.pkl"
                    spec.write_bytes(pickle.dumps(j.train))
                    log = logs / f"{j.path.stem}.log"
                    with open(log, "w") as fh:
                        p = subprocess.Popen([sys.executable, "-m", "chdlite.workers", str(spec)], env=env,
                                             stdout=fh, stderr=subprocess.STDOUT)
                    running[p] = (j, log, time.perf_counter())
                time.sleep(0.2)
                for p in [p for p in running if p.poll() is not None]:
                    j, log, t0 = running.pop(p)
                    if p.returncode != 0 or not j.path.exists():
                        why = f"exit code {p.returncode}" if p.returncode else f"no checkpoint at {j.path}"
                        raise TrainingJobError(f"training job {j.name!r} failed ({why}); the end of {log}:\n"
                                               + _tail(log))
                    if progress:
                        print(f"  {j.name:{width}s} {j.path.name:36s} trained in {time.perf_counter() - t0:4.0f} s",
                              flush=True)
        finally:
            for p in running:
                p.kill()
                p.wait()
    return True


def eval_processes() -> int:
    """Forked children for :func:`forked_map`: ``$CHDLITE_EVAL_PROCESSES``, else 1."""
    return positive_int_env(EVAL_PROCESSES_ENV, 1)


# what a forked child calls: set by forked_map just before it forks, read only in the children
_FORKED_FN: Optional[Callable[[int], object]] = None


def _one_thread():
    # a second OpenMP thread per child would put four on two cores (see chdlite.book)
    torch.set_num_threads(1)


def _call_forked(i: int):
    return _FORKED_FN(i)


def forked_map(fn: Callable[[int], object], n: int, processes: Optional[int] = None,
               desc: str = "", progress: bool = False) -> list:
    """``[fn(i) for i in range(n)]``, in up to ``processes`` (default :func:`eval_processes`)
    forked children with one torch thread each, or in this process where that is off or not
    possible (see the module docstring). ``fn``'s results must be picklable; an exception in a
    child is raised here. ``desc`` / ``progress``: a progress bar over the items."""
    global _FORKED_FN
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    procs = min(eval_processes() if processes is None else processes, n)
    if procs < 1 and n:
        raise ValueError(f"processes must be >= 1, got {processes}")
    bar = lambda it: tqdm(it, total=n, desc=desc, leave=False, disable=not progress)
    if procs <= 1 or "fork" not in multiprocessing.get_all_start_methods() or torch.cuda.is_initialized():
        return [fn(i) for i in bar(range(n))]
    if _FORKED_FN is not None:
        raise RuntimeError("forked_map is not reentrant: fn called forked_map itself")
    _FORKED_FN = fn
    try:
        with multiprocessing.get_context("fork").Pool(procs, initializer=_one_thread) as pool:
            return list(bar(pool.imap(_call_forked, range(n))))
    finally:
        _FORKED_FN = None


def _main(argv: List[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m chdlite.workers JOB.pkl (written by chdlite.workers.run_jobs)", file=sys.stderr)
        return 2
    train = pickle.loads(Path(argv[0]).read_bytes())
    train()
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
