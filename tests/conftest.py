"""Test-wide settings: one intra-op thread, so tests stay fast when the cores are shared
(two oversubscribed OpenMP threads can run an order of magnitude slower than one), and an
isolated model cache for tests that train tiny models."""
import pytest
import torch

from chdlite.kitchen_data import KitchenDataConfig

# A hierarchical config small enough to train in seconds (field overrides of any bhd-/chd- config);
# the comparison commands' tests (mechanisms, isolation, recipe) share it.
TINY_HIER = dict(train_steps=6, cls_train_steps=6, n_diffusion_steps=4, n_subgoals=3, h=8, hl_dim=8,
                 hl_dim_mults=(1, 2), ll_dim=8, ll_dim_mults=(1, 2), cls_dim=8, cls_dim_mults=(1, 2), cls_hidden=16,
                 batch_size=4, ll_batch_size=4, cls_batch_size=4, data=dict(n_steps=3000), snapshot_every=0)

# A kitchen hierarchical config as small (field overrides of any {bhd,chd}-kitchen-* config): the
# kitchen planners' tests share it.
TINY_KITCHEN = dict(train_steps=6, cls_train_steps=6, n_diffusion_steps=3, hl_dim=8, ll_dim=8, cls_dim=8,
                    cls_hidden=16, batch_size=4, ll_batch_size=4, cls_batch_size=8, lr_warmup=0, snapshot_every=0,
                    data=KitchenDataConfig("easy", "single", n_demos=12), parallel="serial")

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def isolated_cache(tmp_path_factory):
    """A fresh CHDLITE_CACHE for the module, one training thread (deterministic checkpoints)."""
    mp = pytest.MonkeyPatch()
    path = tmp_path_factory.mktemp("cache")
    mp.setenv("CHDLITE_CACHE", str(path))
    mp.setenv("CHDLITE_TRAIN_THREADS", "1")
    torch.set_num_threads(1)
    try:
        yield path
    finally:
        mp.undo()
