"""The networks' activation: chdlite.nets.Mish is torch's Mish, value and gradient, on both of
its paths (its own formula from ``small`` elements up, ATen's kernel below)."""
import pytest
import torch

from chdlite import nets

OWN = nets.Mish(small=0)       # always its own formula


def wide_range(dtype):
    # far tails included: exp would overflow past x = 88 (float32) without the clamp
    return torch.cat([torch.linspace(-120.0, 120.0, 20_001, dtype=dtype),
                      torch.tensor([0.0, 19.99, 20.0, 20.01, -1e4, 1e4], dtype=dtype)])


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 3e-6), (torch.float64, 1e-12)])
def test_own_formula_matches_torch_in_value_and_gradient(dtype, tol):
    x = wide_range(dtype).requires_grad_(True)
    y = OWN(x)
    (g,) = torch.autograd.grad(y.sum(), x)
    y_ref = torch.nn.functional.mish(x)
    (g_ref,) = torch.autograd.grad(y_ref.sum(), x)
    assert torch.isfinite(y).all() and torch.isfinite(g).all()
    assert torch.allclose(y, y_ref, atol=tol, rtol=tol)
    assert torch.allclose(g, g_ref, atol=tol, rtol=tol)
    with torch.no_grad():           # the path without autograd bookkeeping
        assert torch.allclose(OWN(x), y_ref, atol=tol, rtol=tol)


def test_own_gradient_is_the_derivative_of_its_value():
    x = (torch.randn(64, dtype=torch.float64) * 4).requires_grad_(True)
    assert torch.autograd.gradcheck(OWN, (x,))


def test_small_tensors_take_atens_kernel_and_large_ones_the_own_formula():
    m = nets.Mish(small=100)
    small, large = torch.randn(99) * 5, torch.randn(100) * 5
    assert torch.equal(m(small), torch.nn.functional.mish(small))
    assert torch.equal(m(large), OWN(large))
    assert torch.allclose(m(large), torch.nn.functional.mish(large), atol=3e-6)


@pytest.mark.parametrize("bad", [-1, 1.5, True, None])
def test_bad_threshold_is_a_clear_error(bad):
    with pytest.raises(ValueError, match="small"):
        nets.Mish(small=bad)


def test_own_formula_keeps_the_input_and_the_backward_grad_untouched():
    # its in-place steps act on fresh tensors only
    x = torch.randn(3, 5, requires_grad=True)
    x_before = x.detach().clone()
    grad = torch.randn(3, 5)
    grad_before = grad.clone()
    OWN(x).backward(grad)
    assert torch.equal(x.detach(), x_before) and torch.equal(grad, grad_before)


def test_a_unet_loads_weights_saved_with_torchs_mish():
    torch.manual_seed(0)
    ours = nets.TemporalUnet(horizon=16, transition_dim=6, dim=8, dim_mults=(1, 2), cond_dim=4)
    theirs = nets.TemporalUnet(horizon=16, transition_dim=6, dim=8, dim_mults=(1, 2), cond_dim=4)
    assert any(isinstance(m, nets.Mish) for m in theirs.modules())
    nets.with_torch_mish(theirs)
    assert not any(isinstance(m, nets.Mish) for m in theirs.modules())
    assert any(isinstance(m, torch.nn.Mish) for m in theirs.modules())
    theirs.load_state_dict(ours.state_dict(), strict=True)
    x, t, c = torch.randn(2, 16, 6), torch.tensor([1, 7]), torch.randn(2, 4)
    with torch.no_grad():
        assert torch.allclose(ours(x, t, c), theirs(x, t, c), atol=1e-5)
