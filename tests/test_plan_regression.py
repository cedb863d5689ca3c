"""Regression pins: the same seeds give the same plans, release after release.

Tiny planners of every kind are trained on a small stream (deterministic on the CPU for a fixed
seed and one thread) and planned from fixed seeds; each plan's states and subgoals, rounded to
1e-4 env units, are hashed and compared with the values pinned here. The pins were recorded
before the library's refactor into classifiers / concurrency / domain modules and a single
stepping primitive (issue 11) and stay as a regression test: a change that alters what a seed
plans must say so by updating a pin, in a commit that explains why.

One change of a pin so far, on purpose: the four ``chd-cond*`` cases (CHD's noisy-pair LLs). Their
trainer used to build a throwaway HL network before the LL, which moved the LL's initial weights
along torch's global generator; the unified LL trainer builds only the LL, as BHD's always did.
With that one line put back, all seventeen plans match the pins recorded before the refactor.

``python tests/test_plan_regression.py`` prints the current hashes in the form of ``PINS``.
"""
import hashlib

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

PINS = {
    "diffuser": "315496e658420694",
    "jdm": "da88807c42703107",
    "bhd-hl": "d66a007a5bd9fc95",
    "bhd-none": "e4825caa7e4fce39",
    "bhd-given-subgoals": "5f49bc13a46eac74",
    "chd-hlx0-segment-async": "cc5c419a62b049d8",
    "chd-hlx0-segment-sync": "3c23363fcb81ae95",
    "chd-hlx0-hl": "4492c408158bc7ac",
    "chd-hlx0-trajectory": "ad4750e8cd558f79",
    "chd-hlx0-none": "000cf5955ec55918",
    "chd-hlx0-lambda_g0": "caf4ae6d7437bf19",
    "chd-hlx0-2steps-stopgrad1": "dd4b42fc62f2c883",
    "chd-cond-segment-async": "4069fcfc9025a839",
    "chd-cond-segment-sync": "3466ba731fc2d844",
    "chd-condinpaint-segment-async": "43179f627e13ee45",
    "chd-condinpaint-segment-sync": "9cd0607c93e0d36b",
}


def plan_hash(plan) -> str:
    parts = [plan.states] + ([plan.subgoals] if plan.subgoals is not None else [])
    h = hashlib.sha256()
    for a in parts:
        h.update((np.round(np.asarray(a, dtype=np.float64), 4) + 0.0).tobytes())
    return h.hexdigest()[:16]


def current_hashes() -> dict:
    out = {}
    get = chdlite.configs.get
    d = chdlite.train(get("diffuser-umaze", **TINY_FLAT), progress=False)
    out["diffuser"] = plan_hash(d.plan(START, GOAL, seed=3))
    j = chdlite.train(get("jdm-umaze", **TINY_FLAT, n_subgoals=3), progress=False)
    out["jdm"] = plan_hash(j.plan(START, GOAL, seed=0))
    b = chdlite.train(get("bhd-umaze", **TINY_HIER), progress=False)
    pb = b.plan(START, GOAL, seed=0)
    out["bhd-hl"] = plan_hash(pb)
    out["bhd-none"] = plan_hash(b.with_options(classifier="none").plan(START, GOAL, seed=1))
    given = pb.subgoals.copy()
    given[1, :2] += 0.3
    out["bhd-given-subgoals"] = plan_hash(b.plan(START, GOAL, seed=2, subgoals=given))
    trained = {}
    for name, (ll_input, options) in CHD_CASES.items():
        if ll_input not in trained:
            trained[ll_input] = chdlite.train(get("chd-umaze", **TINY_HIER, ll_subgoal_input=ll_input),
                                              progress=False)
        out[name] = plan_hash(trained[ll_input].with_options(**options).plan(START, GOAL, seed=4))
    return out


@pytest.fixture(scope="module")
def hashes(isolated_cache):
    return current_hashes()


@pytest.mark.parametrize("name", sorted(PINS))
def test_same_seed_same_plan_as_pinned(hashes, name):
    assert hashes[name] == PINS[name], (f"{name}: the plan of a fixed seed changed "
                                        f"(pinned {PINS[name]}, now {hashes[name]})")


def test_every_case_is_pinned(hashes):
    assert sorted(hashes) == sorted(PINS)


if __name__ == "__main__":
    import os
    import tempfile

    os.environ["CHDLITE_CACHE"] = tempfile.mkdtemp()
    os.environ["CHDLITE_TRAIN_THREADS"] = "1"
    torch.set_num_threads(1)
    for k, v in current_hashes().items():
        print(f'    "{k}": "{v}",')
