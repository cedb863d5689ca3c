"""The networks: Diffuser's temporal U-Net, a small MLP denoiser, and value / classifier nets.

Every denoiser maps ``(x_t [B, H, D], t [B], cond [B, C] or None) -> [B, H, D]``; every value
net maps ``(x_t [B, H, D], t [B], cond) -> [B]``. ``cond`` is an optional flat vector (the other
level's variables in JDM, a segment's noisy subgoal pair in CHD) added to the time embedding.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from torch import nn

Tensor = torch.Tensor


class SinusoidalEmbedding(nn.Module):
    """Transformer-style sinusoidal features of the diffusion step: [B] -> [B, dim]."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"embedding dim must be even, got {dim}")
        self.dim = dim

    def forward(self, t: Tensor) -> Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / max(half - 1, 1))
        arg = t.float()[:, None] * freqs[None]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


def _tanh_softplus(x: Tensor) -> Tensor:
    """tanh(softplus(x)) = n / (n + 2) with e = exp(x) and n = e (e + 2) = (1 + e)^2 - 1.

    For x > 20 the ratio is 1 in float32 and float64 alike, so x is clamped there before exp
    (no overflow)."""
    e = x.clamp(max=20.0).exp_()
    n = (e + 2.0).mul_(e)
    return n.div_(n + 2.0)


class _MishFunction(torch.autograd.Function):
    """mish(x) = x s with s = tanh(softplus(x)); d mish / dx = s + x sigmoid(x) (1 - s^2)."""

    @staticmethod
    def forward(ctx, x):
        s = _tanh_softplus(x)
        ctx.save_for_backward(x, s)
        return x * s

    @staticmethod
    def backward(ctx, grad):
        x, s = ctx.saved_tensors
        return (1.0 - s * s).mul_(torch.sigmoid(x)).mul_(x).add_(s).mul_(grad)


class Mish(nn.Module):
    """Mish (Misra 2019), x tanh(softplus(x)), the activation of Diffuser's U-Net; no weights.

    The same function as ``torch.nn.Mish`` up to float32 rounding. On a tensor of at least
    ``small`` elements (a training batch) it is computed through one exponential and a few
    multiply-adds, where ATen's CPU kernel evaluates three transcendental functions per element
    (tanh, log1p, exp) and its backward as many again: in a small U-Net on a CPU the activation
    is a large share of a training step. On smaller tensors (a plan's batch of one) those few
    extra ops cost more in per-call overhead than they save, so ATen's kernel runs there.
    ``benchmarks/activation.py`` times both. A drop-in replacement: a network's
    ``state_dict`` is the same with either.
    """

    def __init__(self, small: int = 8192):
        super().__init__()
        if isinstance(small, bool) or not isinstance(small, int) or small < 0:
            raise ValueError(f"small must be a non-negative integer (elements), got {small!r}")
        self.small = small

    def forward(self, x: Tensor) -> Tensor:
        if x.numel() < self.small:
            return nn.functional.mish(x)
        if torch.is_grad_enabled() and x.requires_grad:
            return _MishFunction.apply(x)
        return x * _tanh_softplus(x)


def with_torch_mish(net: nn.Module) -> nn.Module:
    """``net`` with every :class:`Mish` replaced by ``torch.nn.Mish``, in place (the reference
    that ``benchmarks/activation.py`` and the tests compare against); returns ``net``."""
    for module in net.modules():
        for name, child in list(module.named_children()):
            if isinstance(child, Mish):
                setattr(module, name, nn.Mish())
    return net


def _time_mlp(dim: int, out: int) -> nn.Module:
    return nn.Sequential(SinusoidalEmbedding(dim), nn.Linear(dim, 4 * dim), Mish(), nn.Linear(4 * dim, out))


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish over [B, C, H]."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int = 8):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(min(n_groups, c_out), c_out),
            Mish(),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.block(x)


class ResidualTemporalBlock(nn.Module):
    """Two conv blocks with the (time + cond) embedding added after the first, plus a skip."""

    def __init__(self, c_in: int, c_out: int, emb_dim: int, kernel_size: int = 5, n_groups: int = 8):
        super().__init__()
        self.b0 = Conv1dBlock(c_in, c_out, kernel_size, n_groups)
        self.b1 = Conv1dBlock(c_out, c_out, kernel_size, n_groups)
        self.emb = nn.Sequential(Mish(), nn.Linear(emb_dim, c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor, emb: Tensor) -> Tensor:
        h = self.b0(x) + self.emb(emb)[:, :, None]
        return self.b1(h) + self.skip(x)


class _Embedding(nn.Module):
    """Time embedding, plus an optional linear embedding of a flat condition vector."""

    def __init__(self, dim: int, cond_dim: int):
        super().__init__()
        self.time = _time_mlp(dim, dim)
        self.cond_dim = cond_dim
        self.cond = nn.Sequential(nn.Linear(cond_dim, 4 * dim), Mish(), nn.Linear(4 * dim, dim)) if cond_dim else None

    def forward(self, t: Tensor, cond: Optional[Tensor], batch: int) -> Tensor:
        if t.shape != (batch,):
            raise ValueError(f"t must have shape [B]=[{batch}], got {tuple(t.shape)}")
        e = self.time(t)
        if self.cond is not None:
            if cond is None or cond.shape != (batch, self.cond_dim):
                got = None if cond is None else tuple(cond.shape)
                raise ValueError(f"this network needs cond of shape [{batch}, {self.cond_dim}], got {got}")
            e = e + self.cond(cond)
        elif cond is not None:
            raise ValueError("this network was built with cond_dim=0 but received a cond tensor")
        return e


def _check_x(x: Tensor, horizon: int, dim: int, who: str):
    if x.dim() != 3 or x.shape[1] != horizon or x.shape[2] != dim:
        raise ValueError(f"{who} expects x of shape [B, {horizon}, {dim}], got {tuple(x.shape)}")


class TemporalUnet(nn.Module):
    """Diffuser's temporal U-Net (Janner et al. 2022) over a trajectory ``[B, H, D]``.

    1-D convolutions along time, GroupNorm, Mish, the diffusion-step embedding added inside every
    residual block, stride-2 downsampling and transposed-conv upsampling with skip connections.

    Args:
        horizon: H; if not divisible by 2**(len(dim_mults) - 1) it is padded inside (replicating
            the last step) and the output cropped back to H.
        transition_dim: D, features per time step (state + action).
        dim: base channel count; level k has ``dim * dim_mults[k]`` channels.
        cond_dim: size of an optional flat condition vector (0: none).
        in_dim: features per input step, if not D (2 D for a self-conditioned network, which also
            reads its previous estimate: :mod:`chdlite.self_conditioning`); the output has D.
    """

    def __init__(self, horizon: int, transition_dim: int, dim: int = 32, dim_mults: Sequence[int] = (1, 2, 4),
                 cond_dim: int = 0, kernel_size: int = 5, n_groups: int = 8, in_dim: Optional[int] = None):
        super().__init__()
        down = 2 ** (len(dim_mults) - 1)
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.horizon, self.transition_dim = horizon, transition_dim
        self.in_dim = transition_dim if in_dim is None else int(in_dim)
        # a horizon that the stride-2 levels cannot halve exactly (5 HL subgoals, say) is
        # padded at the end by repeating the last step, and the output is cropped back
        self.padded_horizon = -(-horizon // down) * down
        dims = [self.in_dim] + [dim * m for m in dim_mults]
        self.embed = _Embedding(dim, cond_dim)
        self.downs = nn.ModuleList()
        self.ups = nn.ModuleList()
        n = len(dims) - 1
        for k, (ci, co) in enumerate(zip(dims[:-1], dims[1:])):
            last = k == n - 1
            self.downs.append(nn.ModuleList([
                ResidualTemporalBlock(ci, co, dim, kernel_size, n_groups),
                ResidualTemporalBlock(co, co, dim, kernel_size, n_groups),
                nn.Conv1d(co, co, 3, stride=2, padding=1) if not last else nn.Identity(),
            ]))
        mid = dims[-1]
        self.mid1 = ResidualTemporalBlock(mid, mid, dim, kernel_size, n_groups)
        self.mid2 = ResidualTemporalBlock(mid, mid, dim, kernel_size, n_groups)
        for k, (ci, co) in enumerate(reversed(list(zip(dims[1:-1], dims[2:])))):
            self.ups.append(nn.ModuleList([
                ResidualTemporalBlock(co * 2, ci, dim, kernel_size, n_groups),
                ResidualTemporalBlock(ci, ci, dim, kernel_size, n_groups),
                nn.ConvTranspose1d(ci, ci, 4, stride=2, padding=1),
            ]))
        self.final = nn.Sequential(Conv1dBlock(dims[1], dims[1], kernel_size, n_groups),
                                   nn.Conv1d(dims[1], transition_dim, 1))

    def forward(self, x: Tensor, t: Tensor, cond: Optional[Tensor] = None) -> Tensor:
        _check_x(x, self.horizon, self.in_dim, "TemporalUnet")
        e = self.embed(t, cond, x.shape[0])
        h = x.transpose(1, 2)
        pad = self.padded_horizon - self.horizon
        if pad:
            h = torch.nn.functional.pad(h, (0, pad), mode="replicate")
        skips = []
        for r1, r2, down in self.downs:
            h = r2(r1(h, e), e)
            skips.append(h)
            h = down(h)
        h = self.mid2(self.mid1(h, e), e)
        for r1, r2, up in self.ups:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(r2(r1(h, e), e))
        return self.final(h)[:, :, :self.horizon].transpose(1, 2)


class MLPDenoiser(nn.Module):
    """A residual MLP denoiser for short sequences (the HL subgoals): [B, K, D] -> [B, K, D]."""

    def __init__(self, horizon: int, transition_dim: int, hidden: int = 256, depth: int = 3, cond_dim: int = 0,
                 emb_dim: int = 32):
        super().__init__()
        self.horizon, self.transition_dim = horizon, transition_dim
        n = horizon * transition_dim
        self.embed = _Embedding(emb_dim, cond_dim)
        self.inp = nn.Linear(n + emb_dim, hidden)
        self.blocks = nn.ModuleList([nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden), Mish(),
                                                   nn.Linear(hidden, hidden)) for _ in range(depth)])
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, n))

    def forward(self, x: Tensor, t: Tensor, cond: Optional[Tensor] = None) -> Tensor:
        _check_x(x, self.horizon, self.transition_dim, "MLPDenoiser")
        e = self.embed(t, cond, x.shape[0])
        h = self.inp(torch.cat([x.flatten(1), e], dim=-1))
        for blk in self.blocks:
            h = h + blk(h)
        return self.out(h).reshape(x.shape)


class ValueNet(nn.Module):
    """Diffuser-style value function: a downsampling conv encoder, then an MLP -> [B].

    Reads a noisy trajectory ``[B, H, D]`` and the step t (and an optional cond vector).
    """

    def __init__(self, horizon: int, transition_dim: int, dim: int = 32, dim_mults: Sequence[int] = (1, 2, 4),
                 cond_dim: int = 0, kernel_size: int = 5, n_groups: int = 8):
        super().__init__()
        self.horizon, self.transition_dim = horizon, transition_dim
        dims = [transition_dim] + [dim * m for m in dim_mults]
        self.embed = _Embedding(dim, cond_dim)
        self.blocks = nn.ModuleList()
        h = horizon
        for ci, co in zip(dims[:-1], dims[1:]):
            self.blocks.append(nn.ModuleList([
                ResidualTemporalBlock(ci, co, dim, kernel_size, n_groups),
                nn.Conv1d(co, co, 3, stride=2, padding=1),
            ]))
            h = (h + 1) // 2
        self.head = nn.Sequential(nn.Linear(dims[-1] * h + dim, 256), Mish(), nn.Linear(256, 1))

    def forward(self, x: Tensor, t: Tensor, cond: Optional[Tensor] = None) -> Tensor:
        _check_x(x, self.horizon, self.transition_dim, "ValueNet")
        e = self.embed(t, cond, x.shape[0])
        h = x.transpose(1, 2)
        for res, down in self.blocks:
            h = down(res(h, e))
        return self.head(torch.cat([h.flatten(1), e], dim=-1)).squeeze(-1)


class MLPValue(nn.Module):
    """A small MLP value / classifier over a short sequence [B, K, D] (and t, cond) -> [B]."""

    def __init__(self, horizon: int, transition_dim: int, hidden: int = 256, depth: int = 2, cond_dim: int = 0,
                 emb_dim: int = 32):
        super().__init__()
        self.horizon, self.transition_dim = horizon, transition_dim
        self.embed = _Embedding(emb_dim, cond_dim)
        layers, n = [], horizon * transition_dim + emb_dim
        for _ in range(depth):
            layers += [nn.Linear(n, hidden), Mish()]
            n = hidden
        self.net = nn.Sequential(*layers, nn.Linear(n, 1))

    def forward(self, x: Tensor, t: Tensor, cond: Optional[Tensor] = None) -> Tensor:
        _check_x(x, self.horizon, self.transition_dim, "MLPValue")
        e = self.embed(t, cond, x.shape[0])
        return self.net(torch.cat([x.flatten(1), e], dim=-1)).squeeze(-1)


def n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
