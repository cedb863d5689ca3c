"""Training loop, EMA weights, checkpoints and the on-disk model cache.

* :func:`fit` runs seeded Adam steps on a loss function with an EMA copy of the weights and a
  tqdm bar, with :func:`train_threads` intra-op threads; it is deterministic on the CPU for a
  fixed seed and thread count.
* :func:`save_checkpoint` / :func:`load_checkpoint` write and read one ``.pt`` file holding the
  state dicts, the EMA state dicts, the full config and small extras (normaliser, history).
  Loading uses ``torch.load(weights_only=True)``; a corrupted file or a config that differs from
  the one expected raises :class:`CheckpointError`.
* :func:`cached` trains once per config: the file name is a hash of the full config (data
  included), so a later chapter reuses what an earlier one trained and any change retrains.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import time
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional

import torch
from torch import nn
from tqdm import tqdm

from chdlite import resume
from chdlite.cache import cache_dir, config_hash, locked

CHECKPOINT_FORMAT = "chdlite-checkpoint"
CHECKPOINT_VERSION = 1


TRAIN_THREADS_ENV = "CHDLITE_TRAIN_THREADS"


def train_threads() -> int:
    """Intra-op torch threads for training: ``$CHDLITE_TRAIN_THREADS``, else min(2, cores).

    The chapters plan with one thread (two planner threads of a CHD round must not each spawn
    a thread team), but a training step's convolutions are large enough to share between two
    threads. Set the variable to use more, or to 1 on a machine busy with other work (a
    thread team that shares its cores with another busy process can run several times slower
    than one thread). The count may change the order of float sums, so checkpoints trained with
    different counts can differ in the last bits."""
    return positive_int_env(TRAIN_THREADS_ENV, max(1, min(2, os.cpu_count() or 1)))


def positive_int_env(name: str, default: int) -> int:
    """The positive integer in environment variable ``name``; ``default`` if unset or empty.
    Anything else raises ``ValueError`` naming the variable."""
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"{name} must be a positive integer, got {raw!r}")
    return n


@contextmanager
def torch_threads(n: int):
    """Run the block with ``torch.set_num_threads(n)`` and restore the previous count after."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: corrupted, of another format, or for another config."""


def seed_everything(seed: int) -> torch.Generator:
    """Seed torch's global RNG (network init) and return a generator for batches and noise."""
    torch.manual_seed(seed)
    g = torch.Generator()
    g.manual_seed(seed)
    return g


class EMA:
    """Exponential moving average of a module's parameters: theta_ema <- d theta_ema + (1 - d) theta."""

    def __init__(self, model: nn.Module, decay: float = 0.995):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"EMA decay must be in [0, 1), got {decay}")
        self.decay = decay
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: nn.Module):
        # one multi-tensor op instead of two small ones per parameter: a 1M-parameter U-Net has
        # ~150 parameter tensors, and their per-op overhead is a noticeable part of a CPU step
        torch._foreach_lerp_(list(self.model.parameters()), [p.detach() for p in model.parameters()],
                             1.0 - self.decay)
        for be, b in zip(self.model.buffers(), model.buffers()):
            be.copy_(b)


@dataclass
class FitResult:
    """What :func:`fit` returns: the trained modules, their EMA copies and the loss history."""

    modules: Dict[str, nn.Module]
    ema: Dict[str, nn.Module]
    history: Dict[str, List[float]] = field(default_factory=dict)
    snapshots: Dict[int, Dict[str, dict]] = field(default_factory=dict)
    seconds: float = 0.0            # wall-clock seconds of the loop
    threads: int = 1                # intra-op threads it ran with

    def checkpoint_parts(self, normalizer) -> dict:
        """What :func:`cached` expects a trainer to return: the keyword arguments of
        :func:`save_checkpoint` other than path, kind and config. ``extra`` holds the data's
        normaliser (every planner needs it to plan), the loss history, the training seconds and
        the thread count."""
        extra = {"normalizer": normalizer.state_dict(), "history": self.history, "train_seconds": self.seconds,
                 "train_threads": self.threads}
        return dict(modules=self.modules, ema=self.ema, extra=extra, snapshots=self.snapshots)


LossFn = Callable[[int, torch.Generator], Dict[str, torch.Tensor]]

# where the model that :func:`cached` is training keeps its resume state (chdlite.resume): set
# by cached around its train() call, so fit needs no path argument threaded through every trainer
_RESUME_AT: ContextVar[Optional[Path]] = ContextVar("chdlite_resume_at", default=None)

LR_SCHEDULES = ("constant", "cosine")


def lr_at(step: int, steps: int, lr: float, lr_warmup: int = 0, lr_schedule: str = "constant") -> float:
    """The learning rate of optimizer step ``step`` (1-based) of ``steps``.

    A linear warm-up over the first ``lr_warmup`` steps, times the schedule's factor:
    ``"constant"`` 1; ``"cosine"`` (Loshchilov and Hutter 2017, without restarts)
    (1 + cos(pi (step - 1) / steps)) / 2, which falls from 1 at the first step towards 0 at
    the last, so the final weights (and their EMA) average over small steps only.
    """
    if lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {lr_schedule!r}")
    factor = min(1.0, step / lr_warmup) if lr_warmup else 1.0
    if lr_schedule == "cosine":
        factor *= 0.5 * (1.0 + math.cos(math.pi * (step - 1) / steps))
    return lr * factor


def fit(modules: Dict[str, nn.Module], loss_fn: LossFn, *, steps: int, lr: float, generator: torch.Generator,
        ema_decay: float = 0.995, grad_clip: Optional[float] = None, snapshot_every: int = 0,
        desc: str = "training", log_every: int = 10, progress: bool = True,
        lr_warmup: int = 0, lr_schedule: str = "constant") -> FitResult:
    """Minimise ``sum(loss_fn(step, generator).values())`` with Adam over all ``modules``.

    Args:
        modules: name -> module, all trained jointly by one optimizer.
        loss_fn: returns a dict of named scalar losses for one batch (drawn from ``generator``).
        steps: number of optimizer steps; lr: Adam learning rate; lr_warmup: linear warm-up steps;
            lr_schedule: ``"constant"`` or ``"cosine"`` decay over the steps (:func:`lr_at`).
        ema_decay: EMA decay applied after every step.
        snapshot_every: if > 0, keep the EMA state dicts every that many steps (learning curves).
        log_every: record the mean loss over this many steps in ``history``.

    Runs with :func:`train_threads` intra-op threads and restores the caller's count after.
    Inside :func:`cached`, with ``$CHDLITE_RESUME_EVERY`` = N, it writes its state every N steps
    and continues from a state left by an earlier run (:mod:`chdlite.resume`).
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {lr_schedule!r}")
    every = positive_int_env(resume.RESUME_ENV, 0)
    with torch_threads(train_threads()):
        return _fit(modules, loss_fn, steps=steps, lr=lr, generator=generator, ema_decay=ema_decay,
                    grad_clip=grad_clip, snapshot_every=snapshot_every, desc=desc, log_every=log_every,
                    progress=progress, lr_warmup=lr_warmup, lr_schedule=lr_schedule,
                    resume_at=_RESUME_AT.get() if every else None, resume_every=every)


def _fit(modules, loss_fn, *, steps, lr, generator, ema_decay, grad_clip, snapshot_every, desc, log_every,
         progress, lr_warmup, lr_schedule, resume_at=None, resume_every=0) -> FitResult:
    params = [p for m in modules.values() for p in m.parameters()]
    # the fused CPU kernel: one pass over all parameters instead of a loop over ~150 tensors
    opt = torch.optim.Adam(params, lr=lr, fused=True)
    ema = {k: EMA(m, ema_decay) for k, m in modules.items()}
    history: Dict[str, List[float]] = {"step": []}
    acc: Dict[str, float] = {}
    snapshots: Dict[int, Dict[str, dict]] = {}
    for m in modules.values():
        m.train()
    first, before = 1, 0.0
    if resume_at is not None:
        # the arguments the run depends on, thread count included: a different one changes the bits
        fingerprint = {"steps": steps, "lr": lr, "ema_decay": ema_decay, "grad_clip": grad_clip,
                       "snapshot_every": snapshot_every, "log_every": log_every, "lr_warmup": lr_warmup,
                       "lr_schedule": lr_schedule, "modules": sorted(modules), "threads": torch.get_num_threads()}
        ema_models = {k: e.model for k, e in ema.items()}
        state = resume.load(resume_at, fingerprint=fingerprint, modules=modules, ema=ema_models,
                            optimizer=opt, generator=generator)
        if state is not None:
            first, before = state["step"] + 1, state["seconds"]
            history, acc, snapshots = state["history"], state["acc"], state["snapshots"]
    t0 = time.perf_counter()
    bar = tqdm(range(first, steps + 1), desc=desc, disable=not progress, mininterval=2.0, dynamic_ncols=True,
               initial=first - 1, total=steps)
    for step in bar:
        if lr_warmup or lr_schedule != "constant":
            for group in opt.param_groups:
                group["lr"] = lr_at(step, steps, lr, lr_warmup, lr_schedule)
        losses = loss_fn(step, generator)
        total = sum(losses.values())
        if not torch.isfinite(total):
            raise FloatingPointError(f"non-finite loss at step {step}: { {k: float(v) for k, v in losses.items()} }")
        opt.zero_grad(set_to_none=True)
        total.backward()
        if grad_clip:
            torch.nn.utils.clip_grad_norm_(params, grad_clip)
        opt.step()
        for k, m in modules.items():
            ema[k].update(m)
        for k, v in losses.items():
            acc[k] = acc.get(k, 0.0) + float(v.detach())
        if step % log_every == 0 or step == steps:
            n = log_every if step % log_every == 0 else step % log_every
            history["step"].append(step)
            for k in losses:
                history.setdefault(k, []).append(acc[k] / n)
            acc = {}
            bar.set_postfix({k: f"{history[k][-1]:.4f}" for k in losses})
        if snapshot_every and (step % snapshot_every == 0 or step == steps):
            snapshots[step] = {k: {n: v.clone() for n, v in e.model.state_dict().items()} for k, e in ema.items()}
        if resume_at is not None and step % resume_every == 0 and step < steps:
            resume.save(resume_at, fingerprint=fingerprint, step=step, modules=modules, ema=ema_models,
                        optimizer=opt, generator=generator, history=history, acc=acc, snapshots=snapshots,
                        seconds=before + time.perf_counter() - t0)
    bar.close()
    for m in modules.values():
        m.eval()
    return FitResult(modules=modules, ema={k: e.model for k, e in ema.items()}, history=history,
                     snapshots=snapshots, seconds=before + time.perf_counter() - t0, threads=torch.get_num_threads())


# -- checkpoints --------------------------------------------------------------------------------

def config_to_dict(config) -> dict:
    """A dataclass config, or a dict that holds dataclasses (a component's cache key), as plain
    JSON-able data; a field marked ``omit_at_default`` is left out while it holds its default."""
    def plain(v):
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            # an option added after models were cached stays out of their key while it is off, at
            # any depth (a DataConfig option inside a planner's config too)
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)
                    if not (f.metadata.get("omit_at_default") and getattr(v, f.name) == f.default)}
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    return json.loads(json.dumps(plain(config), sort_keys=True))


def save_checkpoint(path, *, kind: str, config, modules: Dict[str, nn.Module], ema: Dict[str, nn.Module],
                    extra: Optional[dict] = None, snapshots: Optional[dict] = None) -> Path:
    """Write a checkpoint atomically (temp file, then rename). ``extra`` must be tensors, numbers,
    strings, lists or dicts of those (anything ``weights_only`` loading accepts)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cfg = config_to_dict(config)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "kind": kind,
        "config_json": json.dumps(cfg, sort_keys=True),
        "config_hash": config_hash(cfg),
        "state": {k: m.state_dict() for k, m in modules.items()},
        "ema": {k: m.state_dict() for k, m in ema.items()},
        "extra": extra or {},
        "snapshots": {str(k): v for k, v in (snapshots or {}).items()},
    }
    tmp = path.with_suffix(path.suffix + f".tmp{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def _diff(a: dict, b: dict, prefix: str = "") -> List[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        if k not in a or k not in b:
            out.append(f"{prefix}{k}: {'missing' if k not in a else a[k]!r} vs {'missing' if k not in b else b[k]!r}")
        elif isinstance(a[k], dict) and isinstance(b[k], dict):
            out += _diff(a[k], b[k], prefix + k + ".")
        elif a[k] != b[k]:
            out.append(f"{prefix}{k}: {a[k]!r} (file) vs {b[k]!r} (expected)")
    return out


def load_checkpoint(path, *, kind: Optional[str] = None, config=None) -> dict:
    """Read a checkpoint with ``weights_only=True`` and validate it.

    Raises :class:`CheckpointError` when the file is missing, unreadable or truncated, not a chdlite
    checkpoint, of another version or kind, or (when ``config`` is given) made with a different
    config — the message lists the differing fields.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for a damaged zip
        raise CheckpointError(f"checkpoint {path} is corrupted or not a torch file: {type(e).__name__}: {e}") from e
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a chdlite checkpoint")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} has checkpoint version {payload.get('version')}, "
                              f"this chdlite reads version {CHECKPOINT_VERSION}")
    if kind is not None and payload.get("kind") != kind:
        raise CheckpointError(f"{path} holds a {payload.get('kind')!r} model, expected {kind!r}")
    stored = json.loads(payload["config_json"])
    if config_hash(stored) != payload.get("config_hash"):
        raise CheckpointError(f"{path}: stored config does not match its hash (file damaged or edited)")
    if config is not None:
        want = config_to_dict(config)
        if want != stored:
            diffs = _diff(stored, want)
            raise CheckpointError(f"{path} was trained with a different config: " + "; ".join(diffs[:8]))
    payload["config"] = stored
    return payload


def checkpoint_path(kind: str, config) -> Path:
    """Where the cache keeps the model of this config: ``<cache>/models/<kind>-<hash>.pt``."""
    return cache_dir() / "models" / f"{kind}-{config_hash(config_to_dict(config))}.pt"


def cached(kind: str, config, train: Callable[[], dict], retrain: bool = False) -> dict:
    """Load the cached checkpoint of ``config`` or call ``train()`` and cache what it returns.

    ``train`` returns the keyword arguments of :func:`save_checkpoint` other than path, kind and
    config (modules, ema, extra, snapshots). Returns the loaded checkpoint payload either way, so
    both paths give the same object. Training holds the entry's lock (:func:`chdlite.cache.locked`):
    a second process asking for the same config meanwhile waits and then loads this checkpoint.
    """
    path = checkpoint_path(kind, config)
    if path.exists() and not retrain:
        return load_checkpoint(path, kind=kind, config=config) | {"path": str(path), "from_cache": True}
    # another process training the same config holds the lock: wait, then load what it saved
    with locked(path):
        if path.exists() and not retrain:
            return load_checkpoint(path, kind=kind, config=config) | {"path": str(path), "from_cache": True}
        return _train_and_save(path, kind, config, train, retrain)


def _train_and_save(path: Path, kind: str, config, train: Callable[[], dict], retrain: bool) -> dict:
    state = resume.resume_path(path)
    if retrain:
        state.unlink(missing_ok=True)             # retrain means from the first step
    token = _RESUME_AT.set(state)
    try:
        parts = train()
    finally:
        _RESUME_AT.reset(token)
    save_checkpoint(path, kind=kind, config=config, **parts)
    state.unlink(missing_ok=True)                 # the finished model replaces it
    return load_checkpoint(path, kind=kind, config=config) | {"path": str(path), "from_cache": False}
