"""The results file of ``python -m chdlite.results``: its schema, reading it back, and what
is done with files once written.

    from chdlite import results_file
    res = results_file.load("results/default.json")   # validates the file, or names what is wrong
    print(results_file.table(res))                     # scores per maze / task / method, paired differences

- :func:`load` checks a file against the schema (:data:`SCHEMA`, the fields every run and
  paired entry must have) and raises :class:`ResultsError` naming the first problem;
- :func:`table` prints it; :func:`config_drift` says where its models differ from what today's
  registered configs would train;
- :func:`resumable` and :func:`join` decide whether a run may keep a file's finished jobs, or
  several files become one (the settings of :data:`RESUME_FIELDS` must agree);
  :func:`check_isolation` whether an isolation summary may join a file (its validation seeds
  must miss the file's test seeds).

``chdlite.results``, the command that writes these files, re-exports all of them.
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from chdlite.records import jsonable

SCHEMA = 1
_RUN_KEYS = ("maze", "task", "env_id", "method", "config", "eval_seconds", "summary", "returns",
             "success", "start_cells", "goal_cells")
_TOP_KEYS = ("schema", "complete", "command", "budget", "seed", "episodes", "runs", "paired")
_PAIRED_KEYS = ("maze", "task", "a", "b", "metric", "mean", "se", "n")


class ResultsError(ValueError):
    """A results file that is missing, unreadable or not a valid chdlite results file."""


RESUME_FIELDS = ("budget", "seed", "episodes", "methods", "ablations", "chd_options", "reference", "world")


def _recorded(results: dict) -> dict:
    """A results file's settings as :data:`RESUME_FIELDS` compares them (files from before
    ``--world`` scored the twin)."""
    return {"world": "pymunk", **results}


def resumable(path, want: dict) -> Optional[dict]:
    """The results at ``path`` if its finished jobs may be kept by a run with the settings
    ``want`` (the fields of :data:`RESUME_FIELDS`), None if there is no file; raises
    :class:`ResultsError` naming what differs, or the models whose registered config changed
    since (:func:`config_drift`), rather than mixing two experiments in one file."""
    if not Path(path).exists():
        return None
    prior = load(path)
    recorded = _recorded(prior)
    diff = [k for k in RESUME_FIELDS if jsonable(recorded.get(k)) != jsonable(want.get(k))]
    if diff:
        raise ResultsError(f"cannot resume {path}: it was run with other {diff} "
                           f"({', '.join(f'{k}={recorded.get(k)!r}' for k in diff)}); use another --out")
    drift = config_drift(prior)
    if drift:
        raise ResultsError(f"cannot resume {path}: the registered configs changed since it was written "
                           f"(maze, method, field, recorded, now: {drift[:3]}{' ...' if len(drift) > 3 else ''})")
    return prior


def join(paths: Sequence) -> dict:
    """One results file from several runs of the same experiment (every :data:`RESUME_FIELDS`
    equal) over disjoint (maze, task) jobs, e.g. jobs run side by side; each run keeps the commit
    that made it, and the file lists them all (``commits``) and every command (``commands``)."""
    parts = [load(p) for p in paths]
    if not parts:
        raise ValueError("join needs at least one results file")
    recorded = [_recorded(p) for p in parts]
    for k in RESUME_FIELDS:
        values = {json.dumps(jsonable(r.get(k))) for r in recorded}
        if len(values) > 1:
            raise ResultsError(f"cannot join: the files differ in {k!r} ({sorted(values)})")
    seen = {}
    for k, (path, p) in enumerate(zip(paths, parts)):
        for job in {(r["maze"], r["task"]) for r in p["runs"]}:
            if job in seen:
                raise ResultsError(f"cannot join: job {job} is in both {paths[seen[job]]} and {path}")
            seen[job] = k
    out = dict(recorded[0], runs=[], paired=[], jobs=[], commits=sorted({p.get("commit") for p in parts} - {None}),
               commands=[p.get("command") for p in parts], complete=all(p.get("complete") for p in parts),
               dirty=any(p.get("dirty") for p in parts))
    for p in parts:
        out["runs"] += [dict(r, commit=r.get("commit") or p.get("commit")) for r in p["runs"]]
        out["paired"] += p["paired"]
        out["jobs"] += p["jobs"]
    return out


def check_isolation(summaries: Sequence[dict], budget: str, seed: int, episodes: int) -> None:
    """An isolation summary belongs in a results file of the same budget whose test episodes
    its validation episodes (where its settings were chosen) do not touch."""
    for k, iso in enumerate(summaries):
        if iso.get("budget") != budget:
            raise ResultsError(f"isolation part {k} is at budget {iso.get('budget')!r}, the results at {budget!r}")
        lo, hi = iso["val_seed"], iso["val_seed"] + iso["val_episodes"]
        if lo < seed + episodes and seed < hi:
            raise ResultsError(f"isolation part {k} chose its settings on seeds {lo}..{hi - 1}, which overlap "
                               f"this file's episodes (seeds {seed}..{seed + episodes - 1})")


# ----------------------------------------------------------------------------- reading back
def load(path) -> dict:
    """Read and validate a results file; raises :class:`ResultsError` naming the problem."""
    path = Path(path)
    hint = "make it with `python -m chdlite.results ...`"
    if not path.is_file():
        raise ResultsError(f"no results file at {path}; {hint}")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise ResultsError(f"{path} is not a readable JSON file ({type(e).__name__}: {e}); "
                           f"re-run the command that wrote it") from e
    if not isinstance(data, dict):
        raise ResultsError(f"{path} holds a JSON {type(data).__name__}, not a chdlite results object")
    if data.get("schema") != SCHEMA:
        raise ResultsError(f"{path} has results schema {data.get('schema')!r}; this chdlite reads "
                           f"schema {SCHEMA} ({hint})")
    missing = [k for k in _TOP_KEYS if k not in data]
    if missing:
        raise ResultsError(f"{path} lacks the field(s) {missing}")
    if not isinstance(data["runs"], list) or not isinstance(data["paired"], list):
        raise ResultsError(f"{path}: 'runs' and 'paired' must be lists")
    for i, r in enumerate(data["runs"]):
        if not isinstance(r, dict):
            raise ResultsError(f"{path}: runs[{i}] is not an object")
        gone = [k for k in _RUN_KEYS if k not in r]
        if gone:
            raise ResultsError(f"{path}: runs[{i}] lacks the field(s) {gone}")
        n = len(r["returns"])
        if any(len(r[k]) != n for k in ("success", "start_cells", "goal_cells")) or n != data["episodes"]:
            raise ResultsError(f"{path}: runs[{i}] ({r['method']} on {r['maze']}/{r['task']}) has "
                               f"per-episode lists of unequal length or not {data['episodes']} episodes")
    for i, p in enumerate(data["paired"]):
        if not isinstance(p, dict) or any(k not in p for k in _PAIRED_KEYS):
            raise ResultsError(f"{path}: paired[{i}] lacks one of {list(_PAIRED_KEYS)}")
    return data


def _pm(mean, se, scale=1.0, sign=False):
    if mean is None:
        return "n/a".rjust(16)
    f = ("{:+.1f}" if sign else "{:.1f}")
    m = f.format(scale * mean)
    s = "" if se is None else f" ± {scale * se:.1f}"
    return f"{m}{s}".rjust(16)


BASE_METHODS = ("diffuser", "bhd", "chd")


def config_drift(results, budget: Optional[str] = None) -> List[Tuple[str, str, str, object, object]]:
    """Where a results file's models differ from what today's registered configs would train:
    ``[(maze, method, field, recorded, current)]`` for the base rows (Diffuser, BHD, CHD; the
    ablation rows reuse CHD's networks), sampling-only fields of the hierarchical configs left out,
    and a field the file does not record left out where today's value is that field's default
    (new fields keep the old behaviour by default). Empty when the file matches the code's
    defaults at ``budget`` (default: the file's own)."""
    from chdlite import configs, hier_configs

    if isinstance(results, (str, os.PathLike)):
        results = load(results)
    budget = budget or results.get("budget") or "default"
    skip = set(hier_configs.HierConfig.SAMPLING_FIELDS) | {"name", "budget"}
    out = []
    for r in results["runs"]:
        if r["method"] not in BASE_METHODS or not isinstance(r.get("config"), dict):
            continue
        cfg = configs.get(f"{r['method']}-{r['maze']}", budget=budget)
        current = jsonable(cfg)
        # a field added after the file was written takes, by the library's convention, a default
        # that keeps the behaviour from before it: it drifts only where today's value differs
        defaults = {f.name: jsonable(f.default) for f in dataclasses.fields(cfg)
                    if f.default is not dataclasses.MISSING}
        for key in sorted(set(current) | set(r["config"])):
            if key in skip:
                continue
            a, b = r["config"].get(key), current.get(key)
            if key not in r["config"] and key in defaults and b == defaults[key]:
                continue
            if a != b:
                out.append((r["maze"], r["method"], key, a, b))
    return out


def table(results) -> str:
    """A text table: per (maze, task), each method's return, D4RL score and success (mean ±
    se), success from the far third of starts, then the paired differences a - b (mean ± se of
    the per-episode difference). ``results``: a dict from :func:`run` / :func:`load`, or a path."""
    if isinstance(results, (str, os.PathLike)):
        results = load(results)
    commit = results.get("commit")
    head = (f"budget {results.get('budget') or '?'}, {results['episodes']} episodes, seed {results['seed']}, "
            f"commit {commit[:10] if commit else 'unknown'}{' (dirty)' if results.get('dirty') else ''}")
    lines = [head + ("" if results.get("complete") else "  [PARTIAL: the run did not finish]")]
    groups: Dict[Tuple[str, str], List[dict]] = {}
    for r in results["runs"]:
        groups.setdefault((r["maze"], r["task"]), []).append(r)
    width = max([len(r["method"]) for r in results["runs"]] + [len(f"{p['a']} - {p['b']}") for p in
                 results["paired"]] + [len("paired a - b")]) + 2
    for (maze, task), runs in groups.items():
        lines += ["", f"{maze} / {task}  ({runs[0]['env_id']})",
                  f"  {'method':<{width}}{'return':>16}{'D4RL score':>16}{'success %':>16}{'far third %':>13}"]
        for r in runs:
            s = r["summary"]
            far = s.get("success_top_third")
            lines.append(f"  {r['method']:<{width}}{_pm(s.get('return_mean'), s.get('return_se'))}"
                         f"{_pm(s.get('d4rl_score_mean'), s.get('d4rl_score_se'))}"
                         f"{_pm(s.get('success_rate'), s.get('success_se'), scale=100)}"
                         f"{('n/a' if far is None else f'{100 * far:.1f}'):>13}")
        paired = [p for p in results["paired"] if (p["maze"], p["task"]) == (maze, task)]
        if paired:
            lines.append(f"  {'paired a - b':<{width}}{'Δ return':>16}{'Δ D4RL score':>16}{'Δ success pp':>16}")
            pairs = []
            for p in paired:
                if (p["a"], p["b"]) not in pairs:
                    pairs.append((p["a"], p["b"]))
            for a, b in pairs:
                by = {p["metric"]: p for p in paired if (p["a"], p["b"]) == (a, b)}
                cells = []
                for metric, scale in (("return", 1.0), ("d4rl_score", 1.0), ("success", 100.0)):
                    p = by.get(metric)
                    cells.append(_pm(None, None) if p is None else _pm(p["mean"], p["se"], scale=scale, sign=True))
                lines.append(f"  {f'{a} - {b}':<{width}}{''.join(cells)}")
    if not groups:
        lines.append("(no finished runs)")
    for iso in results.get("isolation", []):
        lines += ["", f"isolation (python -m chdlite.isolation; commit {str(iso.get('commit'))[:10]}): "
                      f"{iso['episodes']} test episodes (seeds {iso['seed']}..), settings chosen on "
                      f"{iso['val_episodes']} (seeds {iso['val_seed']}..)"]
        for m in iso["mazes"]:
            for ll, rows in m["rows"].items():
                lines.append(f"  {m['maze']}, LL {ll}: " + ", ".join(
                    f"{name} {100 * r['success']:.0f}% / {r['d4rl_mean']:.1f}" for name, r in rows.items()))
                lines.append("    " + "; ".join(f"{e['effect']} {e['mean']:+.1f} ± {e['se']:.1f}"
                                                for e in m["effects"][ll]))
    return "\n".join(lines)
