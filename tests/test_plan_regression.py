"""Regression pins: the same seeds give the same plans, release after release.

Tiny planners of every kind are trained on a small stream (deterministic on the CPU for a fixed
seed and one thread) and planned from fixed seeds; each plan's states and subgoals are compared
with the values pinned in ``plan_pins.json`` beside this file, to within ``ATOL`` env units. A
change that alters what a seed plans must say so by re-pinning, in a commit that explains why.

History of the pins:

* They were first recorded before the library's refactor into classifiers / concurrency /
  domain modules and a single stepping primitive (issue 11). One change on purpose then: the four
  ``chd-cond*`` cases (CHD's noisy-pair LLs), whose trainer used to build a throwaway HL network
  before the LL, which moved the LL's initial weights along torch's global generator.
* Until 2026-12-20 they were hashes of the plans rounded to 1e-4. Those hashes depended on the
  CPU: the same commit with the same packages on another host gave other hashes for every case,
  and on one host switching ATen's kernels (``ATEN_CPU_CAPABILITY=default`` or ``avx2`` against
  AVX-512) moved plan states by about 1e-4 env units in most cases and by up to 5e-3 in one
  (``chd-cond-segment-sync``), enough to flip a rounding. The pins were re-recorded as values at
  the commit that made the change (the plans of the unchanged code on the new host) and are
  compared with a tolerance of 1e-2: twice that instruction-set noise, and below the smallest
  difference between two pinned options (``chd-hlx0-segment-async`` against ``-sync``, 1.7e-2;
  most options move a plan by tenths of a unit or more).

``python tests/test_plan_regression.py`` rewrites ``plan_pins.json`` from the current code.
"""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import chdlite

TINY_FLAT = dict(train_steps=6, n_diffusion_steps=4, horizon=16, dim=8, dim_mults=(1, 2), batch_size=4,
                 snapshot_every=0, data=dict(n_steps=3000))
TINY_HIER = dict(train_steps=6, cls_train_steps=6, n_diffusion_steps=4, n_subgoals=3, h=8, hl_dim=8,
                 hl_dim_mults=(1, 2), ll_dim=8, ll_dim_mults=(1, 2), cls_dim=8, cls_dim_mults=(1, 2),
                 cls_hidden=16, batch_size=4, ll_batch_size=4, cls_batch_size=4, data=dict(n_steps=3000),
                 t_max=None, snapshot_every=0, parallel="serial")
START, GOAL = np.array([-1.0, -1.0, 0.1, 0.0]), np.array([-1.0, 1.0])     # U-maze cells (3, 1) -> (1, 1)

# CHD variants: (LL input, sampling options)
CHD_CASES = {
    "chd-hlx0-segment-async": ("hl_x0", {}),
    "chd-hlx0-segment-sync": ("hl_x0", dict(schedule_mode="sync")),
    "chd-hlx0-hl": ("hl_x0", dict(classifier="hl")),
    "chd-hlx0-trajectory": ("hl_x0", dict(classifier="trajectory")),
    "chd-hlx0-none": ("hl_x0", dict(classifier="none")),
    "chd-hlx0-lambda_g0": ("hl_x0", dict(lambda_g=0.0)),
    "chd-hlx0-2steps-stopgrad1": ("hl_x0", dict(n_guide_steps=2, t_stopgrad=1, t_max=3, lambda_x=0.5)),
    "chd-cond-segment-async": ("cond", {}),
    "chd-cond-segment-sync": ("cond", dict(schedule_mode="sync")),
    "chd-condinpaint-segment-async": ("cond+inpaint", {}),
    "chd-condinpaint-segment-sync": ("cond+inpaint", dict(schedule_mode="sync")),
}

PINS_FILE = Path(__file__).with_name("plan_pins.json")
# a missing file pins nothing, and test_every_case_is_pinned then fails
PINS = json.loads(PINS_FILE.read_text(encoding="utf-8")) if PINS_FILE.exists() else {}
ATOL = 1e-2     # env units; instruction-set rounding moves these plans by up to 5e-3 (see above)


def plan_values(plan) -> dict:
    """The plan's states (and subgoals) as nested lists, rounded to 1e-6 for the pin file."""
    out = {"states": np.round(np.asarray(plan.states, dtype=np.float64), 6).tolist()}
    if plan.subgoals is not None:
        out["subgoals"] = np.round(np.asarray(plan.subgoals, dtype=np.float64), 6).tolist()
    return out


def current_plans() -> dict:
    out = {}
    get = chdlite.configs.get
    d = chdlite.train(get("diffuser-umaze", **TINY_FLAT), progress=False)
    out["diffuser"] = plan_values(d.plan(START, GOAL, seed=3))
    j = chdlite.train(get("jdm-umaze", **TINY_FLAT, n_subgoals=3), progress=False)
    out["jdm"] = plan_values(j.plan(START, GOAL, seed=0))
    b = chdlite.train(get("bhd-umaze", **TINY_HIER), progress=False)
    pb = b.plan(START, GOAL, seed=0)
    out["bhd-hl"] = plan_values(pb)
    out["bhd-none"] = plan_values(b.with_options(classifier="none").plan(START, GOAL, seed=1))
    given = pb.subgoals.copy()
    given[1, :2] += 0.3
    out["bhd-given-subgoals"] = plan_values(b.plan(START, GOAL, seed=2, subgoals=given))
    trained = {}
    for name, (ll_input, options) in CHD_CASES.items():
        if ll_input not in trained:
            trained[ll_input] = chdlite.train(get("chd-umaze", **TINY_HIER, ll_subgoal_input=ll_input),
                                              progress=False)
        out[name] = plan_values(trained[ll_input].with_options(**options).plan(START, GOAL, seed=4))
    return out


@pytest.fixture(scope="module")
def plans(isolated_cache):
    return current_plans()


@pytest.mark.parametrize("name", sorted(PINS))
def test_same_seed_same_plan_as_pinned(plans, name):
    pin, now = PINS[name], plans[name]
    assert sorted(now) == sorted(pin), f"{name}: the plan's parts changed ({sorted(pin)} -> {sorted(now)})"
    for part in pin:
        a, b = np.asarray(pin[part]), np.asarray(now[part])
        assert a.shape == b.shape, f"{name}: {part} shape {a.shape} -> {b.shape}"
        err = float(np.abs(a - b).max())
        assert err <= ATOL, f"{name}: the {part} of a fixed seed moved by up to {err:.2e} env units (> {ATOL})"


def test_every_case_is_pinned(plans):
    assert sorted(plans) == sorted(PINS)


if __name__ == "__main__":
    import os
    import tempfile

    os.environ["CHDLITE_CACHE"] = tempfile.mkdtemp()
    os.environ["CHDLITE_TRAIN_THREADS"] = "1"
    torch.set_num_threads(1)
    PINS_FILE.write_text(json.dumps(current_plans(), indent=None) + "\n", encoding="utf-8")
    print(f"wrote {PINS_FILE}")
