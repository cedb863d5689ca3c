"""Where a chapter's running time goes: each notebook run alone, its slowest cells, the models it trained.

    python benchmarks/chapter_times.py                             # every notebook, CI's order, a cold cache
    python benchmarks/chapter_times.py book/04_bhd.ipynb book/05_chd.ipynb --cache .cache
    python benchmarks/chapter_times.py --out /tmp/chapter-times.json

The book's standard is "every chapter within 5 minutes on 2 cores from a cold cache, the models
of the chapters before it reused". ``run.py test`` runs two notebooks at a time, so its
durations are not a chapter's own. This runs the given notebooks one after the other (in the
order given; by default ``book/`` then ``exercises/``, sorted, as CI collects them) in a fresh
kernel each, on one cache folder: a new empty one unless ``--cache`` names one, so each chapter
finds what the chapters before it trained, as a reader who reads in order would. It prints, per
notebook, its wall time, its slowest cells (nbclient's per-cell timestamps) and each model it
added to the cache with the seconds and threads its checkpoint records, then the total.

A model's seconds are its own training's; two trained side by side (``chdlite.train_many``)
overlap, so the longest of a chapter's models, not their sum, bounds its training time.
A benchmark, not a test: it asserts nothing, and its seconds are this machine's at this moment.
On a shared virtual machine that moment matters (the same work can take twice as long an hour
later), so before the first notebook and after each one it also times a fixed reference workload
on one thread (:func:`reference_ms`: the forward and backward pass of one of the LL's
convolutions); a notebook that ran slow on a slow host shows it in that column.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def default_notebooks() -> list:
    return sorted((REPO / "book").glob("*.ipynb")) + sorted((REPO / "exercises").glob("*.ipynb"))


def cell_seconds(nb) -> list:
    """[(seconds, cell index, first line)] of every executed code cell, from nbclient's timestamps."""
    def t(s):
        return dt.datetime.fromisoformat(s.replace("Z", "+00:00"))

    rows = []
    for i, cell in enumerate(nb.cells):
        m = cell.get("metadata", {}).get("execution", {})
        if cell.cell_type == "code" and "iopub.execute_input" in m and "shell.execute_reply" in m:
            first = next((line for line in cell.source.splitlines() if line.strip()), "")
            rows.append(((t(m["shell.execute_reply"]) - t(m["iopub.execute_input"])).total_seconds(), i, first))
    return rows


def new_models(models: Path, before: set) -> list:
    """The checkpoints added to ``models`` since ``before``: name, training seconds and threads."""
    import torch
    out = []
    for p in sorted(set(models.glob("*.pt")) - before, key=lambda p: p.stat().st_mtime):
        if p.name.endswith(".resume.pt"):
            continue
        extra = torch.load(p, map_location="cpu", weights_only=False).get("extra", {})
        out.append({"file": p.name, "train_seconds": extra.get("train_seconds"),
                    "train_threads": extra.get("train_threads")})
    return out


def reference_ms(repeats: int = 5, passes: int = 20) -> float:
    """Milliseconds per pass of a fixed workload on one torch thread, the median of ``repeats``:
    a 5-tap conv1d, 128 -> 128 channels over [32, 128, 8] (the LL U-Net's deepest block),
    forward and backward."""
    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        g = torch.Generator().manual_seed(0)
        x = torch.randn(32, 128, 8, generator=g, requires_grad=True)
        w = torch.randn(128, 128, 5, generator=g, requires_grad=True)
        times = []
        for _ in range(repeats + 1):           # the first repeat warms up and is dropped
            t0 = time.perf_counter()
            for _ in range(passes):
                torch.nn.functional.conv1d(x, w, padding=2).sum().backward()
            times.append((time.perf_counter() - t0) / passes * 1e3)
        return sorted(times[1:])[repeats // 2]
    finally:
        torch.set_num_threads(threads)


def run_notebook(path: Path, timeout: int) -> tuple:
    """Execute ``path`` in a fresh kernel, in its own folder (as nbmake does); (notebook, error)."""
    import nbformat
    from nbclient import NotebookClient
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}})
    try:
        client.execute()
        return nb, None
    except Exception as e:                      # the cells run so far still carry their timestamps
        return nb, f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("notebooks", nargs="*", type=Path, help="notebooks to run, in this order (default: all)")
    ap.add_argument("--cache", type=Path, default=None,
                    help="the chdlite cache folder to use (default: a new empty one, i.e. a cold cache)")
    ap.add_argument("--top", type=int, default=5, help="slowest cells to print per notebook (default 5)")
    ap.add_argument("--timeout", type=int, default=1800, help="seconds per cell (default 1800)")
    ap.add_argument("--out", type=Path, default=None, help="also write the measurements to this JSON file")
    a = ap.parse_args(argv)
    notebooks = [p.resolve() for p in a.notebooks] or default_notebooks()
    missing = [str(p) for p in notebooks if not p.is_file() or p.suffix != ".ipynb"]
    if missing:
        ap.error(f"not a notebook file: {', '.join(missing)}")
    if a.top < 0:
        ap.error(f"--top must be >= 0, got {a.top}")
    cache = (a.cache or Path(tempfile.mkdtemp(prefix="chdlite-cold-cache-"))).resolve()
    cache.mkdir(parents=True, exist_ok=True)
    os.environ["CHDLITE_CACHE"] = str(cache)     # the kernels inherit it
    models = cache / "models"
    print(f"cache {cache} ({'given' if a.cache else 'new, cold'}); {len(notebooks)} notebooks, one at a time")
    report, failed = [], 0
    host = [reference_ms()]
    print(f"reference workload: {host[0]:.2f} ms per pass before the first notebook")
    for path in notebooks:
        before = set(models.glob("*.pt")) if models.is_dir() else set()
        t0 = time.perf_counter()
        nb, error = run_notebook(path, a.timeout)
        wall = time.perf_counter() - t0
        cells = cell_seconds(nb)
        trained = new_models(models, before) if models.is_dir() else []
        failed += error is not None
        host.append(reference_ms())
        rel = path.relative_to(REPO) if path.is_relative_to(REPO) else path
        print(f"\n{rel}: {wall:.0f} s" + (f"  FAILED ({error})" if error else "")
              + f"  (reference workload {host[-1]:.2f} ms per pass after it)")
        for sec, i, first in sorted(cells, reverse=True)[:a.top]:
            print(f"  {sec:7.1f} s  cell {i:3d}  {first[:80]}")
        for m in trained:
            print(f"  trained {m['file']}: {m['train_seconds']:.0f} s on {m['train_threads']} thread(s)"
                  if m["train_seconds"] is not None else f"  trained {m['file']}")
        report.append({"notebook": str(rel), "seconds": wall, "error": error, "trained": trained,
                       "reference_ms_after": host[-1],
                       "cells": [{"index": i, "seconds": sec, "first_line": first} for sec, i, first in cells]})
    total = sum(r["seconds"] for r in report)
    print(f"\ntotal {total:.0f} s; over 300 s: "
          + (", ".join(f"{r['notebook']} ({r['seconds']:.0f} s)" for r in report if r["seconds"] > 300) or "none"))
    if a.out:
        a.out.write_text(json.dumps({"cache": str(cache), "cold": a.cache is None, "cpu_count": os.cpu_count(),
                                     "reference_ms_before": host[0], "notebooks": report,
                                     "total_seconds": total}, indent=1) + "\n")
        print(f"wrote {a.out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
