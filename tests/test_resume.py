"""chdlite.resume: a training run stopped and continued gives the checkpoint of one that never stopped."""
import pytest
import torch
from torch import nn

from chdlite import resume
from chdlite.training import cached, checkpoint_path, fit, seed_everything


class Stop(Exception):
    """Stands for a run killed part-way (a session that ends, a Ctrl-C)."""


def toy_trainer(steps: int, stop_at: int = None, lr: float = 1e-2):
    def train():
        gen = seed_everything(0)
        net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 3))

        def loss_fn(step, g):
            if step == stop_at:
                raise Stop
            x = torch.randn(16, 3, generator=g)
            wobble = 1e-3 * torch.randn(1).sum()          # torch's global RNG is part of the state too
            return {"loss": ((net(x) - x.flip(-1)) ** 2).mean() + wobble}

        res = fit({"net": net}, loss_fn, steps=steps, lr=lr, generator=gen, snapshot_every=4, log_every=3,
                  lr_warmup=3, progress=False)
        return dict(modules=res.modules, ema=res.ema, snapshots=res.snapshots,
                    extra={"history": res.history, "train_seconds": res.seconds})
    return train


def same_tensors(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def stopped_run(monkeypatch, cfg: dict, stop_at: int):
    """A 20-step run of ``cfg`` writing its state every 5 steps, stopped at step ``stop_at``;
    returns the path of the state it left."""
    monkeypatch.setenv(resume.RESUME_ENV, "5")
    with pytest.raises(Stop):
        cached("toy", cfg, toy_trainer(20, stop_at=stop_at))
    return resume.resume_path(checkpoint_path("toy", cfg))


def test_a_stopped_run_resumes_to_the_same_checkpoint_bit_for_bit(isolated_cache, monkeypatch):
    cfg = {"toy": "stopped"}
    state = stopped_run(monkeypatch, cfg, stop_at=13)
    assert state.exists() and not checkpoint_path("toy", cfg).exists()
    assert torch.load(state, weights_only=True)["step"] == 10            # the last multiple of 5 before the stop
    resumed = cached("toy", cfg, toy_trainer(20))
    assert not state.exists()                                            # the finished model replaced it
    monkeypatch.delenv(resume.RESUME_ENV)
    straight = cached("toy", {"toy": "straight"}, toy_trainer(20))
    assert same_tensors(resumed["state"]["net"], straight["state"]["net"])
    assert same_tensors(resumed["ema"]["net"], straight["ema"]["net"])
    assert resumed["snapshots"].keys() == straight["snapshots"].keys() == {"4", "8", "12", "16", "20"}
    assert all(same_tensors(resumed["snapshots"][k]["net"], straight["snapshots"][k]["net"]) for k in straight["snapshots"])
    assert resumed["extra"]["history"] == straight["extra"]["history"]


def test_a_state_from_other_arguments_is_refused_and_retrain_starts_over(isolated_cache, monkeypatch):
    cfg = {"toy": "mismatch"}
    state = stopped_run(monkeypatch, cfg, stop_at=7)
    with pytest.raises(resume.ResumeError, match=r"lr: 0.01 \(file\) vs 0.02"):
        cached("toy", cfg, toy_trainer(20, lr=2e-2))
    assert state.exists()                                                # refused, not overwritten
    state.write_bytes(b"not a torch file")
    with pytest.raises(resume.ResumeError, match="cannot read"):
        cached("toy", cfg, toy_trainer(20))
    cached("toy", cfg, toy_trainer(20, lr=2e-2), retrain=True)          # retrain deletes it first
    assert not state.exists() and checkpoint_path("toy", cfg).exists()
    monkeypatch.setenv(resume.RESUME_ENV, "0")
    with pytest.raises(ValueError, match=resume.RESUME_ENV):
        cached("toy", {"toy": "bad setting"}, toy_trainer(20))
