"""The first cell of every chapter and exercise: ``from chdlite.book import *``.

What it sets, and prints when imported:

* the imports the chapters share: ``math``, ``time``, ``json``, ``pathlib``, ``numpy as np``,
  ``torch``, ``matplotlib.pyplot as plt``, ``chdlite`` and from it ``configs``, ``data_lib``
  (``chdlite.data``), ``windows_lib`` (``chdlite.windows``), ``diagrams``, ``evaluate``,
  ``get_layout``, ``draw_maze``;
* one torch thread for planning (``torch.set_num_threads(1)``): two OpenMP threads on a busy
  2-core machine can run many times slower than one. Training picks its own count
  (``chdlite.training.train_threads``);
* up to three training processes (``$CHDLITE_TRAIN_PROCESSES``, kept if already set, else
  min(3, cores)): the models a chapter misses from a cold cache train side by side, one thread
  each (``chdlite.workers``), which on two cores takes less time than one after the other;
* on Linux, up to four evaluation processes (``$CHDLITE_EVAL_PROCESSES``, kept if already set,
  else min(4, cores)): ``evaluate`` plays its episodes in forked children, one thread each
  (``chdlite.workers.forked_map``), with the same results as one after the other. Elsewhere
  ``fork`` is not safe with every system library torch may use, so it stays at 1;
* ``BUDGET``: the config budget (``$CHDLITE_BUDGET``, else "default", ``configs.resolve_budget``);
* ``REPO``: the repository folder (where ``results/`` lies; chdlite is installed editable);
* ``CHAPTER_START``: the clock each chapter's last cell reads to print its running time;
* numpy prints 3 decimals without scientific notation;
* ``load_solutions()``: the exercises' reference solutions, ``exercises/solutions.py``, as a
  module (an exercise passes the learner's function, or the reference, to its check).

A chapter imports what only it uses in the same cell, after this line.
"""
import importlib.util
import json
import math
import os
import pathlib
import sys
import time

import matplotlib.pyplot as plt
import numpy as np
import torch

import chdlite
from chdlite import configs, diagrams
from chdlite import data as data_lib
from chdlite import windows as windows_lib
from chdlite.envs import get_layout
from chdlite.evaluation import evaluate
from chdlite.plotting import draw_maze
from chdlite.workers import EVAL_PROCESSES_ENV, TRAIN_PROCESSES_ENV, eval_processes, train_processes

__all__ = ["json", "math", "pathlib", "time", "plt", "np", "torch", "chdlite", "configs", "diagrams",
           "data_lib", "windows_lib", "get_layout", "evaluate", "draw_maze", "BUDGET", "REPO", "CHAPTER_START", "load_solutions"]

torch.set_num_threads(1)
os.environ.setdefault(TRAIN_PROCESSES_ENV, str(max(1, min(3, os.cpu_count() or 1))))
os.environ.setdefault(EVAL_PROCESSES_ENV, str(max(1, min(4, os.cpu_count() or 1))) if sys.platform == "linux" else "1")
np.set_printoptions(precision=3, suppress=True)
BUDGET = configs.resolve_budget()
REPO = pathlib.Path(chdlite.__file__).resolve().parent.parent
CHAPTER_START = time.perf_counter()


def load_solutions():
    """``exercises/solutions.py`` of this repository, imported as the module ``solutions``."""
    path = REPO / "exercises" / "solutions.py"
    if not path.is_file():
        raise FileNotFoundError(f"no reference solutions at {path}: chdlite is not installed from a checkout "
                                "of the repository (pip install -e .)")
    spec = importlib.util.spec_from_file_location("solutions", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


print(f"chdlite.book: budget {BUDGET!r}, cache {chdlite.cache.cache_dir()}, torch threads "
      f"{torch.get_num_threads()}, training processes {train_processes()}, evaluation processes "
      f"{eval_processes()}, repository {REPO}")
