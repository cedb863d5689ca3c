"""Test-wide settings: one intra-op thread, so tests stay fast when the cores are shared
(two oversubscribed OpenMP threads can run an order of magnitude slower than one), and an
isolated model cache for tests that train tiny models."""
import pytest
import torch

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
