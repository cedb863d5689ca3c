"""Analog Bits' self-conditioning: the wider network, the training call, the sampling chain, the
configs that allow it and the planners that use it (tiny kitchen configs: wiring, not quality)."""

import dataclasses

import numpy as np
import pytest
import torch

import chdlite
from conftest import TINY_KITCHEN as TINY
from chdlite import configs
from chdlite.envs.kitchen import sample_problem
from chdlite.kitchen_data import KitchenDataConfig, TokenPlan
from chdlite.nets import TemporalUnet
from chdlite.self_conditioning import SelfConditionedChain, training_denoiser
from chdlite.training import checkpoint_path, config_to_dict



@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path))


def previous_plus_one(z, t, *cond):
    """A fake x0 network over D = 3 features: its estimate is the fed-back estimate plus one."""
    return z[..., 3:] + 1.0


def test_a_self_conditioned_unet_reads_twice_the_width_and_returns_one():
    net = TemporalUnet(8, 3, dim=8, dim_mults=(1, 2), in_dim=6)
    assert net(torch.zeros(2, 8, 6), torch.ones(2, dtype=torch.long)).shape == (2, 8, 3)
    with pytest.raises(ValueError, match=r"\[B, 8, 6\]"):
        net(torch.zeros(2, 8, 3), torch.ones(2, dtype=torch.long))


def test_the_chain_feeds_each_step_the_previous_estimate_and_restarts_at_T():
    chain = SelfConditionedChain(previous_plus_one, T=3)
    x = torch.zeros(1, 4, 3)
    outs = [chain(x, torch.tensor([t]))[0, 0, 0].item() for t in (3, 2, 1)]
    assert outs == [1.0, 2.0, 3.0]                      # zeros at t = T, then its own estimates
    assert chain(x, torch.tensor([3]))[0, 0, 0].item() == 1.0     # a new plan starts over
    with pytest.raises(RuntimeError, match="T..1 in order"):
        chain(x, torch.tensor([1]))                     # skipped level 2
    with pytest.raises(RuntimeError, match="T..1 in order"):
        SelfConditionedChain(previous_plus_one, T=3)(x, torch.tensor([2]))


def test_training_reads_zeros_or_the_detached_estimate():
    x = torch.zeros(4, 2, 3)
    t = torch.ones(4, dtype=torch.long)
    assert torch.equal(training_denoiser(previous_plus_one, None, p=0.0)(x, t), torch.ones_like(x))
    assert torch.equal(training_denoiser(previous_plus_one, None, p=1.0)(x, t), 2 * torch.ones_like(x))
    # the first pass carries no gradient: only the second call's input reaches the weights
    net = TemporalUnet(2, 3, dim=8, dim_mults=(1,), in_dim=6)
    calls = []
    net.register_forward_hook(lambda m, i, o: calls.append(torch.is_grad_enabled()))
    training_denoiser(net, torch.Generator().manual_seed(0), p=1.0)(x, t).sum().backward()
    assert calls == [False, True]
    with pytest.raises(ValueError, match="probability"):
        training_denoiser(net, None, p=1.5)


def test_the_option_is_refused_where_the_fed_back_estimate_would_be_ambiguous():
    with pytest.raises(ValueError, match="predict='x0'"):
        configs.get("bhd-kitchen-easy-single", self_condition=True, predict="eps")
    with pytest.raises(ValueError, match="ll_resample"):
        configs.get("chd-kitchen-easy-single", self_condition=True, ll_resample=2)
    with pytest.raises(ValueError, match="predict='x0'"):
        configs.get("diffuser-kitchen-easy-single", self_condition=True, predict="eps")


def test_the_option_off_leaves_every_cache_key_as_it_was():
    hier = configs.get("chd-kitchen-easy-single")
    on = dataclasses.replace(hier, self_condition=True)
    for part in ("hl", "ll"):
        assert "self_condition" not in hier.key(part) and on.key(part)["self_condition"] is True
    assert hier.key("classifier") == on.key("classifier")      # the classifier never reads the denoiser
    flat = configs.get("diffuser-kitchen-easy-single")
    assert "self_condition" not in config_to_dict(flat)
    flat_on = dataclasses.replace(flat, self_condition=True)
    assert config_to_dict(flat_on)["self_condition"] is True
    assert checkpoint_path("diffuser", flat) != checkpoint_path("diffuser", flat_on)


@pytest.mark.parametrize("kind", ["bhd", "chd", "diffuser"])
def test_self_conditioned_planners_train_and_plan_reproducibly(cache, kind):
    extra = {} if kind == "diffuser" else TINY
    if kind == "diffuser":
        extra = dict(train_steps=4, n_diffusion_steps=3, dim=8, batch_size=4, lr_warmup=0,
                     data=KitchenDataConfig("easy", "single", n_demos=12))
    planner = chdlite.train(configs.get(f"{kind}-kitchen-easy-single", self_condition=True, **extra), progress=False)
    p = sample_problem(np.random.default_rng(1_000_000), "single")
    plan = planner.plan(p.initial, p.goal, seed=0)
    assert isinstance(plan, TokenPlan)
    # a plan's first step restarts the chains, so a second plan with the same seed is the same
    assert np.array_equal(planner.plan(p.initial, p.goal, seed=0).actions, plan.actions)
    if kind != "diffuser":
        assert planner.hl.in_dim == 2 * planner.hl.transition_dim
        assert planner.ll.in_dim == 2 * planner.ll.transition_dim
