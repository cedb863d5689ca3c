"""Inpainting keeps conditioned entries exact; value guidance raises the value."""
import pytest
import torch

from chdlite.diffusion import GaussianDiffusion
from chdlite.guidance import Inpaint, ValueGuide
from chdlite.nets import MLPDenoiser


def test_inpaint_overwrites_only_masked_entries():
    x = torch.randn(3, 6, 4)
    start, goal = torch.randn(3, 2), torch.randn(2)
    cond = Inpaint.at_indices(x.shape, {0: start, -1: goal}, dims=slice(0, 2))
    y = cond(x)
    assert torch.equal(y[:, 0, :2], start) and torch.equal(y[:, -1, :2], goal.expand(3, 2))
    assert torch.equal(y[:, 1:-1], x[:, 1:-1]) and torch.equal(y[:, 0, 2:], x[:, 0, 2:])


def test_inpainting_is_exact_through_the_whole_chain():
    torch.manual_seed(0)
    d = GaussianDiffusion(10, predict="eps")
    net = MLPDenoiser(8, 2, hidden=32, depth=1)  # untrained: any output must still respect the condition
    start, goal = torch.tensor([0.5, -0.5]), torch.tensor([-0.25, 0.75])
    cond = Inpaint.at_indices((4, 8, 2), {0: start, 7: goal})
    for step in d.reverse_steps(lambda x, t: net(x, t), (4, 8, 2), generator=torch.Generator().manual_seed(1),
                                condition=cond):
        assert torch.equal(step.x[:, 0], start.expand(4, 2))
        assert torch.equal(step.x[:, 7], goal.expand(4, 2))
    # and the loss ignores conditioned entries: a denoiser wrong only there has zero loss
    x0 = torch.randn(4, 8, 2)
    c = Inpaint.at_indices(x0.shape, {0: x0[:, 0], 7: x0[:, 7]})
    d_x0 = GaussianDiffusion(10, predict="x0")
    wrong_at_ends = lambda x, t: torch.where(c.mask, torch.full_like(x0, 9.0), x0)
    assert d_x0.training_loss(wrong_at_ends, x0, condition=c).item() == 0.0


def test_inpaint_rejects_bad_shapes():
    with pytest.raises(ValueError, match="outside a horizon"):
        Inpaint.at_indices((2, 4, 3), {4: torch.zeros(3)})
    with pytest.raises(ValueError, match="must have shape"):
        Inpaint.at_indices((2, 4, 3), {0: torch.zeros(2, 2)})
    with pytest.raises(ValueError, match="NaN"):
        Inpaint.at_indices((2, 4, 3), {0: torch.tensor([0.0, float("nan"), 0.0])})


def test_value_guidance_raises_the_value_on_a_toy():
    """Sampling an uninformative model with V(x) = -||x - target||^2 moves samples to the target."""
    d = GaussianDiffusion(20, predict="eps", clip_x0=False)
    target = torch.tensor([0.8, -0.4])
    value = lambda x, t: -((x - target) ** 2).sum(dim=(-1, -2))
    zero_eps = lambda x, t: torch.zeros_like(x)   # the prior is N(0, I) at every step
    vals = []
    for scale in (0.0, 0.5, 2.0):
        guide = ValueGuide(value, scale=scale, n_guide_steps=2)
        x = d.sample(zero_eps, (2000, 1, 2), generator=torch.Generator().manual_seed(0), guide=guide)
        vals.append(value(x, None).mean().item())
    assert vals[0] < vals[1] < vals[2]


def test_value_guide_cutoffs_and_shape_check():
    g = ValueGuide(lambda x, t: x.sum(dim=(1, 2)), scale=1.0, t_stopgrad=3, t_max=6)
    assert g.active(torch.tensor([1, 3, 6, 7])).tolist() == [0.0, 1.0, 1.0, 0.0]
    mean, var = torch.zeros(4, 2, 2), torch.ones(4, 2, 2)
    out = g(mean, var, torch.tensor([1, 3, 6, 7]))
    assert out[0].abs().sum() == 0 and out[3].abs().sum() == 0 and bool((out[1] == 1).all())
    bad = ValueGuide(lambda x, t: x.sum(dim=2), scale=1.0)
    with pytest.raises(ValueError, match="shape"):
        bad(mean, var, torch.tensor([5, 5, 5, 5]))
