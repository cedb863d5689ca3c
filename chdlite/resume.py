"""Training that survives being stopped: :func:`chdlite.training.fit` can write its whole state
every so many steps and pick up from it, so a long run (the Large maze's HL trains for over an
hour on one CPU thread) can be stopped and continued in another session.

    CHDLITE_RESUME_EVERY=1000 python -m chdlite.recipe --maze large --only "..." --out ...

With ``$CHDLITE_RESUME_EVERY`` = N (unset: off), a model that :func:`chdlite.training.cached`
trains writes ``<cache>/models/<kind>-<hash>.resume.pt`` every N steps, and a later run of the
same config continues from the last one written. The state holds everything the next step
depends on: the step, the modules, their EMA copies, the optimizer's moments, the batch
generator's and torch's global RNG states, the loss history and the EMA snapshots so far. So a
run stopped and resumed gives the same checkpoint, bit for bit, as one that never stopped (on
the same thread count; tests/test_resume.py checks it). The file also records the arguments of
``fit`` it was written with, and a run with other arguments refuses it rather than mix two
trainings. The cache deletes it once the finished model is saved; ``retrain`` deletes it first.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, Optional

import torch
from torch import nn

RESUME_ENV = "CHDLITE_RESUME_EVERY"
FORMAT = "chdlite-resume-state"


class ResumeError(ValueError):
    """A resume file that belongs to another training run (other ``fit`` arguments) or is damaged."""


def resume_path(checkpoint: Path) -> Path:
    """Where the resume state of the model cached at ``checkpoint`` lives."""
    checkpoint = Path(checkpoint)
    return checkpoint.with_name(checkpoint.stem + ".resume.pt")


def save(path: Path, *, fingerprint: dict, step: int, modules: Dict[str, nn.Module], ema: Dict[str, nn.Module],
         optimizer: torch.optim.Optimizer, generator: torch.Generator, history: dict, acc: dict,
         snapshots: dict, seconds: float) -> None:
    """Write the state after optimizer step ``step`` atomically (a temporary file, then a rename):
    a run killed while writing leaves the previous state in place."""
    state = {"format": FORMAT, "fingerprint": fingerprint, "step": int(step), "seconds": float(seconds),
             "modules": {k: m.state_dict() for k, m in modules.items()},
             "ema": {k: m.state_dict() for k, m in ema.items()},
             "optimizer": optimizer.state_dict(), "generator": generator.get_state(),
             "torch_rng": torch.get_rng_state(), "history": history, "acc": acc,
             "snapshots": {str(k): v for k, v in snapshots.items()}}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + f".tmp{os.getpid()}")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load(path: Path, *, fingerprint: dict, modules: Dict[str, nn.Module], ema: Dict[str, nn.Module],
         optimizer: torch.optim.Optimizer, generator: torch.Generator) -> Optional[dict]:
    """Restore the state at ``path`` into the given modules, EMA copies, optimizer and generator
    (and torch's global RNG); returns ``{"step", "seconds", "history", "acc", "snapshots"}``, or
    None when there is no file. A file written with other ``fit`` arguments raises
    :class:`ResumeError` naming them."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ResumeError(f"{path}: cannot read the resume state ({type(e).__name__}: {e}); delete it to start over") from e
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ResumeError(f"{path} is not a chdlite resume state; delete it to start over")
    if state["fingerprint"] != fingerprint:
        diffs = [f"{k}: {state['fingerprint'].get(k)!r} (file) vs {fingerprint.get(k)!r} (this run)"
                 for k in sorted(set(state["fingerprint"]) | set(fingerprint))
                 if state["fingerprint"].get(k) != fingerprint.get(k)]
        raise ResumeError(f"{path} was written by a training run with other arguments ({'; '.join(diffs)}); "
                          f"delete it to start over")
    for k, m in modules.items():
        m.load_state_dict(state["modules"][k])
    for k, m in ema.items():
        m.load_state_dict(state["ema"][k])
    optimizer.load_state_dict(state["optimizer"])
    generator.set_state(state["generator"])
    torch.set_rng_state(state["torch_rng"])
    return {"step": state["step"], "seconds": state["seconds"], "history": state["history"], "acc": state["acc"],
            "snapshots": {int(k): v for k, v in state["snapshots"].items()}}
