"""What every results command writes beside its numbers, and the one statistic they all report.

* where a file came from: :func:`git_state` (commit, and whether the checkout had changes
  outside ``results/``), :func:`machine_info` (platform, CPU model, cores, library versions);
* how it is written: :func:`jsonable` (numpy values and non-finite floats made plain JSON) and
  :func:`write_json_atomic` (a reader never sees half a file);
* :func:`paired_difference`: methods compared on the same seeded episodes, the mean of the
  per-episode differences with its standard error (:func:`unpaired_difference` for contrast).

``chdlite.results``, ``isolation``, ``mechanisms``, ``recipe`` and the other commands share them.
"""
from __future__ import annotations

import json
import math
import os
import platform
import subprocess
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from chdlite.cache import atomic_write, plain

REPO_ROOT = Path(__file__).resolve().parent.parent


def jsonable(obj):
    """``obj`` as plain JSON data for a results file (``cache.plain``, lenient: non-finite floats
    to None, unknown objects to their repr)."""
    return plain(obj, strict=False)


def git_state(root: Path = REPO_ROOT) -> Tuple[Optional[str], Optional[bool]]:
    """(HEAD commit, dirty) of the checkout holding chdlite; (None, None) without git.

    ``dirty`` is True when ``git status --porcelain`` lists anything outside ``results/``
    (the folder this command writes into)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                              timeout=20)
        if head.returncode != 0:
            return None, None
        status = subprocess.run(["git", "status", "--porcelain"], cwd=root, capture_output=True, text=True,
                                timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None, None
    commit = head.stdout.strip() or None
    if status.returncode != 0:
        return commit, None
    changed = [ln[3:] for ln in status.stdout.splitlines() if ln.strip()]
    return commit, any(not p.strip('"').startswith("results/") for p in changed)


def cpu_model() -> Optional[str]:
    """The CPU's model name from /proc/cpuinfo (Linux), else None. ``platform.processor()`` is
    often empty on Linux, and two hosts with the same platform string can train at different
    speeds: the model name tells their timings apart."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip() or None
    except OSError:
        pass
    return None


def machine_info() -> dict:
    import torch

    return {"platform": platform.platform(), "machine": platform.machine(),
            "processor": platform.processor(), "cpu_model": cpu_model(), "python": platform.python_version(),
            "cpu_count": os.cpu_count(), "torch": torch.__version__, "numpy": np.__version__,
            "cuda": torch.cuda.is_available()}


def write_json_atomic(path, data: dict) -> Path:
    """Write ``data`` to ``path`` via a temporary file in the same folder and ``os.replace``."""
    path = Path(path)
    with atomic_write(path) as f:
        json.dump(data, f, indent=1, allow_nan=False)
        f.write("\n")
    return path


# -- paired statistics ---------------------------------------------------------------------------
def paired_difference(a, b) -> dict:
    """Per-episode differences d_k = a_k - b_k: ``{"mean", "se", "n"}`` with
    se = std(d, ddof=1) / sqrt(n) (None for n = 1). ``a`` and ``b`` must be the same episodes."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim != 1 or a.shape != b.shape or a.size == 0:
        raise ValueError(f"paired values need two equal-length 1-d arrays of at least one episode, "
                         f"got shapes {list(a.shape)} and {list(b.shape)}")
    d = a - b
    n = int(d.size)
    se = float(d.std(ddof=1) / math.sqrt(n)) if n > 1 else None
    return {"mean": float(d.mean()), "se": se, "n": n}


def unpaired_difference(a, b) -> dict:
    """Difference of the two means with the unpaired se sqrt(se_a^2 + se_b^2), for comparison."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    se = math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size) if min(a.size, b.size) > 1 else None
    return {"mean": float(a.mean() - b.mean()), "se": se, "n": int(min(a.size, b.size))}
