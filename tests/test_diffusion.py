"""DDPM identities checked against their closed forms in float64."""
import math

import pytest
import torch

from chdlite.diffusion import GaussianDiffusion, cosine_beta_schedule, linear_beta_schedule

F64 = torch.float64


@pytest.fixture(params=["linear", "cosine"])
def diffusion(request):
    return GaussianDiffusion(20, schedule=request.param, predict="eps", dtype=F64)


def test_schedules_are_valid():
    for fn in (linear_beta_schedule, cosine_beta_schedule):
        b = fn(50)
        assert b.shape == (50,) and bool(((b > 0) & (b < 1)).all())
    abar = torch.cumprod(1 - cosine_beta_schedule(1000), 0)
    # cosine: abar(t) = cos^2((t/T + s)/(1 + s) * pi/2) / cos^2(s/(1+s) * pi/2)
    s = 0.008
    t = torch.tensor([250, 500, 750], dtype=F64)
    f = lambda u: torch.cos((u / 1000 + s) / (1 + s) * math.pi / 2) ** 2
    assert torch.allclose(abar[t.long() - 1], f(t) / f(torch.zeros(1, dtype=F64)), rtol=1e-6)
    with pytest.raises(ValueError, match="positive int"):
        linear_beta_schedule(0)


def test_padded_index_zero_is_clean(diffusion):
    assert diffusion.alphas_cumprod[0] == 1.0 and diffusion.betas[0] == 0.0
    x0 = torch.randn(4, 3, dtype=F64)
    assert torch.equal(diffusion.q_sample(x0, 0, torch.randn_like(x0)), x0)


def test_q_sample_moments_match_closed_form(diffusion):
    g = torch.Generator().manual_seed(0)
    x0 = torch.tensor([[0.7, -0.3]], dtype=F64).expand(200_000, 2).contiguous()
    t = 7
    xt = diffusion.q_sample(x0, t, generator=g)
    abar = diffusion.alphas_cumprod[t]
    assert torch.allclose(xt.mean(0), abar.sqrt() * x0[0], atol=5e-3)
    assert torch.allclose(xt.var(0), (1 - abar).expand(2), rtol=1e-2)


def test_q_sample_is_composition_of_q_steps(diffusion):
    """Chaining (DDPM-2) t times has the moments of (DDPM-4)."""
    g = torch.Generator().manual_seed(1)
    x = torch.full((200_000, 1), 0.5, dtype=F64)
    t = 6
    for k in range(1, t + 1):
        x = diffusion.q_step(x, k, generator=g)
    abar = diffusion.alphas_cumprod[t]
    assert abs(x.mean().item() - abar.sqrt().item() * 0.5) < 5e-3
    assert abs(x.var().item() - (1 - abar).item()) < 1e-2


def test_posterior_matches_bayes_rule(diffusion):
    """Posterior mean/var from the Gaussian product q(x_t|x_{t-1}) q(x_{t-1}|x_0)."""
    for t in (2, 5, 20):
        a, b = diffusion.alphas[t], diffusion.betas[t]
        abar_prev = diffusion.alphas_cumprod[t - 1]
        x0 = torch.randn(3, 4, dtype=F64)
        xt = torch.randn(3, 4, dtype=F64)
        # prior on x_{t-1}: N(sqrt(abar_prev) x0, 1 - abar_prev); likelihood of x_t: N(sqrt(a) x_{t-1}, b)
        prec = 1 / (1 - abar_prev) + a / b
        var = 1 / prec
        mean = var * (abar_prev.sqrt() * x0 / (1 - abar_prev) + a.sqrt() * xt / b)
        post = diffusion.q_posterior(x0, xt, t)
        assert torch.allclose(post.mean, mean, atol=1e-10)
        assert torch.allclose(post.var, var.expand_as(xt), atol=1e-12)
        assert torch.allclose(post.log_var, var.log().expand_as(xt), atol=1e-9)


def test_posterior_at_t1_is_x0(diffusion):
    x0, xt = torch.randn(2, 3, dtype=F64), torch.randn(2, 3, dtype=F64)
    post = diffusion.q_posterior(x0, xt, 1)
    assert torch.allclose(post.mean, x0) and float(post.var.max()) == 0.0


def test_eps_x0_conversions_invert_each_other(diffusion):
    x0 = torch.randn(5, 3, dtype=F64)
    eps = torch.randn(5, 3, dtype=F64)
    t = torch.tensor([1, 3, 8, 15, 20])
    xt = diffusion.q_sample(x0, t, eps)
    assert torch.allclose(diffusion.x0_from_eps(xt, t, eps), x0, atol=1e-9)
    assert torch.allclose(diffusion.eps_from_x0(xt, t, x0), eps, atol=1e-9)


def test_eps_and_x0_parameterisations_agree_for_exact_estimates():
    d_eps = GaussianDiffusion(10, predict="eps", clip_x0=False, dtype=F64)
    d_x0 = GaussianDiffusion(10, predict="x0", clip_x0=False, dtype=F64)
    x0, eps = torch.randn(4, 2, dtype=F64), torch.randn(4, 2, dtype=F64)
    t = torch.tensor([2, 4, 6, 10])
    xt = d_eps.q_sample(x0, t, eps)
    a = d_eps.p_mean_variance(eps, xt, t)
    b = d_x0.p_mean_variance(x0, xt, t)
    assert torch.allclose(a.mean, b.mean, atol=1e-9) and torch.allclose(a.var, b.var)
    # and both equal the true posterior
    assert torch.allclose(a.mean, d_eps.q_posterior(x0, xt, t).mean, atol=1e-9)


def test_oracle_denoiser_recovers_a_point_mass():
    """With the exact x0 of a one-point dataset, the reverse chain lands on it."""
    d = GaussianDiffusion(16, predict="x0", dtype=F64)
    target = torch.tensor([[0.3, -0.6]], dtype=F64)
    x = d.sample(lambda x, t: target.expand_as(x), (64, 2), generator=torch.Generator().manual_seed(0))
    assert torch.allclose(x, target.expand(64, 2), atol=1e-9)


def test_stepping_api_equals_full_loop():
    d = GaussianDiffusion(8, predict="eps")
    net = lambda x, t: 0.1 * x
    full = d.sample(net, (3, 4, 2), generator=torch.Generator().manual_seed(3))
    steps = list(d.reverse_steps(net, (3, 4, 2), generator=torch.Generator().manual_seed(3)))
    assert [int(s.t[0]) for s in steps] == list(range(8, 0, -1))
    assert torch.equal(steps[-1].x, full)
    x, frames = d.sample(net, (3, 4, 2), generator=torch.Generator().manual_seed(3), return_frames=True)
    assert frames.shape == (9, 3, 4, 2) and torch.equal(frames[-1], full)


def test_bad_inputs_raise():
    d = GaussianDiffusion(8)
    x = torch.zeros(2, 3)
    with pytest.raises(ValueError, match="0..8"):
        d.q_sample(x, torch.tensor([1, 9]))
    with pytest.raises(ValueError, match=r"shape \[B\]"):
        d.q_sample(x, torch.tensor([1, 2, 3]))
    with pytest.raises(ValueError, match="t >= 1"):
        d.q_posterior(x, x, 0)
    with pytest.raises(ValueError, match="predict"):
        GaussianDiffusion(8, predict="v")
    with pytest.raises(ValueError, match="unknown schedule"):
        GaussianDiffusion(8, schedule="sigmoid")
    with pytest.raises(ValueError, match="expected"):
        d.training_loss(lambda x, t: x[:, :2], x)


def test_to_moves_the_schedule_and_keeps_values():
    d = GaussianDiffusion(8, predict="x0")
    before = d.betas.clone()
    assert d.to("cpu") is d and d.betas.device.type == "cpu"
    assert torch.equal(d.betas, before)


def test_step_index_is_checked_as_int_and_as_tensor():
    d = GaussianDiffusion(8, predict="x0")
    x = torch.zeros(3, 4, 2)
    assert torch.equal(d._t(5, x), torch.full((3,), 5, dtype=torch.long))
    for bad in (9, -1, torch.tensor([1, 2, 9])):
        with pytest.raises(ValueError, match="0..8"):
            d._t(bad, x)
    for bad in (True, torch.tensor([1.0, 2.0, 3.0]), torch.tensor([True, False, True])):
        with pytest.raises(TypeError, match="integers"):
            d._t(bad, x)


def test_drawn_noise_is_the_generators_and_lands_where_the_samples_are():
    """The samplers draw z from the generator on its own device and move it to the samples':
    with a CPU generator a seed gives the same noise on every device (checked here on the CPU)."""
    d = GaussianDiffusion(4)
    x0 = torch.zeros(2, 3)
    got = d.q_sample(x0, 4, generator=torch.Generator().manual_seed(5))
    z = torch.randn(2, 3, generator=torch.Generator().manual_seed(5))
    assert torch.equal(got, d.sqrt_one_minus_abar[4].to(x0.dtype) * z)
    assert got.device == x0.device
