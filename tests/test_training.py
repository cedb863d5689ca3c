"""Checkpoints round-trip, mismatches and corruption are clear errors, training is deterministic."""
import dataclasses

import pytest
import torch

from chdlite.diffusion import GaussianDiffusion
from chdlite.nets import MLPDenoiser
from chdlite.training import (TRAIN_THREADS_ENV, CheckpointError, cached, fit, load_checkpoint, lr_at,
                              save_checkpoint, seed_everything, train_threads)


@dataclasses.dataclass(frozen=True)
class ToyConfig:
    hidden: int = 32
    steps: int = 30
    seed: int = 0


def _toy_fit(cfg: ToyConfig, progress=False):
    gen = seed_everything(cfg.seed)
    net = MLPDenoiser(4, 2, hidden=cfg.hidden, depth=1)
    d = GaussianDiffusion(10, predict="eps")
    data = torch.randn(256, 4, 2, generator=torch.Generator().manual_seed(123)) * 0.3

    def loss_fn(step, g):
        idx = torch.randint(0, 256, (16,), generator=g)
        return {"loss": d.training_loss(net, data[idx], generator=g)}

    return fit({"net": net}, loss_fn, steps=cfg.steps, lr=1e-3, generator=gen, log_every=5, progress=progress)


def test_same_seed_gives_identical_losses_and_weights():
    a, b = _toy_fit(ToyConfig()), _toy_fit(ToyConfig())
    assert a.history["loss"] == b.history["loss"]
    for pa, pb in zip(a.ema["net"].parameters(), b.ema["net"].parameters()):
        assert torch.equal(pa, pb)
    c = _toy_fit(ToyConfig(seed=1))
    assert c.history["loss"] != a.history["loss"]


def test_fit_trains_on_train_threads_and_restores_the_callers_count(monkeypatch):
    monkeypatch.setenv(TRAIN_THREADS_ENV, "2")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        res = _toy_fit(ToyConfig(steps=3))
        assert res.threads == 2
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_lr_schedules_warm_up_then_hold_or_decay():
    # constant: the linear warm-up, then the base rate
    assert [lr_at(s, 10, 2.0, lr_warmup=4) for s in (1, 2, 4, 10)] == [0.5, 1.0, 2.0, 2.0]
    cos = [lr_at(s, 100, 1.0, lr_schedule="cosine") for s in range(1, 101)]
    assert cos[0] == 1.0 and abs(cos[50] - 0.5) < 1e-12 and 0 < cos[-1] < 1e-3
    assert all(a > b for a, b in zip(cos, cos[1:]))           # strictly decreasing
    # warm-up and decay multiply
    assert lr_at(2, 100, 1.0, lr_warmup=4, lr_schedule="cosine") == 0.5 * cos[1]
    with pytest.raises(ValueError, match="lr_schedule"):
        lr_at(1, 10, 1.0, lr_schedule="linear")


def test_fit_follows_the_cosine_schedule(monkeypatch):
    # record the rate each step runs with: the optimizer fit builds is wrapped to expose it
    made, seen = [], []
    adam = torch.optim.Adam
    monkeypatch.setattr(torch.optim, "Adam", lambda *a, **k: made.append(adam(*a, **k)) or made[-1])
    net = torch.nn.Linear(2, 1)

    def loss_fn(step, g):
        seen.append(made[0].param_groups[0]["lr"])
        return {"loss": net(torch.ones(1, 2)).pow(2).sum()}

    fit({"net": net}, loss_fn, steps=6, lr=1.0, generator=seed_everything(0), progress=False, lr_schedule="cosine")
    assert seen == [lr_at(s, 6, 1.0, lr_schedule="cosine") for s in range(1, 7)]
    with pytest.raises(ValueError, match="lr_schedule"):
        fit({"net": net}, loss_fn, steps=2, lr=1.0, generator=seed_everything(0), progress=False, lr_schedule="step")


@pytest.mark.parametrize("raw", ["0", "-1", "two", "1.5"])
def test_bad_train_threads_is_a_clear_error(monkeypatch, raw):
    monkeypatch.setenv(TRAIN_THREADS_ENV, raw)
    with pytest.raises(ValueError, match=TRAIN_THREADS_ENV):
        train_threads()


def test_train_threads_default_is_at_most_two(monkeypatch):
    monkeypatch.delenv(TRAIN_THREADS_ENV, raising=False)
    assert 1 <= train_threads() <= 2
    monkeypatch.setenv(TRAIN_THREADS_ENV, "3")
    assert train_threads() == 3


def test_checkpoint_round_trip_and_config_mismatch(tmp_path):
    cfg = ToyConfig()
    res = _toy_fit(cfg)
    path = save_checkpoint(tmp_path / "m.pt", kind="toy", config=cfg, modules=res.modules, ema=res.ema,
                           extra={"history": res.history})
    payload = load_checkpoint(path, kind="toy", config=cfg)
    net = MLPDenoiser(4, 2, hidden=32, depth=1)
    net.load_state_dict(payload["ema"]["net"])
    x, t = torch.randn(3, 4, 2), torch.tensor([1, 5, 9])
    assert torch.equal(net(x, t), res.ema["net"](x, t))
    assert payload["extra"]["history"]["loss"] == res.history["loss"]
    with pytest.raises(CheckpointError, match="different config.*hidden"):
        load_checkpoint(path, kind="toy", config=ToyConfig(hidden=64))
    with pytest.raises(CheckpointError, match="expected 'other'"):
        load_checkpoint(path, kind="other")


def test_corrupted_or_foreign_checkpoint_is_a_clear_error(tmp_path):
    cfg = ToyConfig()
    res = _toy_fit(cfg)
    path = save_checkpoint(tmp_path / "m.pt", kind="toy", config=cfg, modules=res.modules, ema=res.ema)
    raw = path.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="corrupted"):
        load_checkpoint(tmp_path / "trunc.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a chdlite checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_cache_trains_once_then_loads(tmp_path, monkeypatch):
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path))
    calls = []

    def train():
        calls.append(1)
        res = _toy_fit(ToyConfig())
        return dict(modules=res.modules, ema=res.ema, extra={"history": res.history})

    first = cached("toy", ToyConfig(), train)
    second = cached("toy", ToyConfig(), train)
    assert len(calls) == 1 and not first["from_cache"] and second["from_cache"]
    assert str(tmp_path) in second["path"]
    cached("toy", ToyConfig(steps=31), train)   # any config change retrains
    assert len(calls) == 2


def test_a_second_caller_waits_for_the_first_ones_training_and_loads_it(tmp_path, monkeypatch, capsys):
    """Two kernels needing one uncached model: the second waits on the cache's lock, and then
    finds the first one's checkpoint instead of training it again (flock locks conflict between
    two opens of the lock file, so two threads stand in for two processes)."""
    import threading
    import time
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path))
    inside, calls, results = threading.Event(), [], {}

    def slow_train():
        calls.append("first")
        inside.set()
        time.sleep(1.0)                 # the second caller arrives while this one trains
        res = _toy_fit(ToyConfig())
        return dict(modules=res.modules, ema=res.ema, extra={})

    def second_train():
        calls.append("second")
        return slow_train()

    first = threading.Thread(target=lambda: results.setdefault("first", cached("toy", ToyConfig(), slow_train)))
    first.start()
    assert inside.wait(30)
    results["second"] = cached("toy", ToyConfig(), second_train)
    first.join(60)
    assert calls == ["first"]
    assert not results["first"]["from_cache"] and results["second"]["from_cache"]
    assert "waiting for another process" in capsys.readouterr().err


def test_a_file_system_that_refuses_locks_runs_the_block_unlocked(tmp_path, monkeypatch):
    import errno
    import fcntl
    from chdlite.cache import locked

    def refuse(fd, op):
        raise OSError(errno.ENOLCK, "no locks available")

    monkeypatch.setattr(fcntl, "flock", refuse)
    ran = []
    with locked(tmp_path / "models" / "toy-abc.pt"):
        ran.append(1)
    assert ran == [1] and (tmp_path / "models" / "toy-abc.lock").exists()


def test_atomic_write_gives_a_new_file_the_mode_of_a_plain_open_and_keeps_an_old_files(tmp_path):
    import os
    import stat

    from chdlite.cache import atomic_write
    plain = tmp_path / "plain.json"
    plain.write_text("{}")
    with atomic_write(tmp_path / "new.json") as f:
        f.write("{}")
    mode = lambda p: stat.S_IMODE(os.stat(p).st_mode)
    assert mode(tmp_path / "new.json") == mode(plain)      # not the temporary file's private 0600
    os.chmod(plain, 0o640)
    with atomic_write(plain) as f:
        f.write("[]")
    assert mode(plain) == 0o640 and plain.read_text() == "[]"
