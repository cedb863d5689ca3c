"""Self-conditioning (Chen, Zhang & Hinton 2022, "Analog Bits", Sec. 3): the denoiser also reads
its own clean estimate from the previous reverse step.

Key equations (x0-prediction, the kitchen's):

* sampling, step t:   x0_hat_t = f([x_t, x0_hat_{t+1}], t),   with x0_hat_{T+1} = 0
* training:           x0_tilde = stopgrad f([x_t, 0], t) with probability p (else 0),
                      loss = || x0 - f([x_t, x0_tilde], t) ||^2

So the network's input is twice as wide as a row (``TemporalUnet(..., in_dim=2 D)``); its output
is unchanged. Pseudocode of one chain (``SelfConditionedChain``)::

    previous = 0
    for t = T .. 1:
        out = net(cat(x_t, previous), t, cond)     # the x0 estimate
        previous = out                             # read by the next step
        x_{t-1} = step(out, x_t, t)                # chdlite.diffusion, unchanged

The estimate fed back is the network's raw output, as in training (the sampler's clipping acts
on its own copy). A call at t = T starts a new chain, so the state never leaks between plans.

=========  ===========  ===================================================
Symbol     Shape        Description
=========  ===========  ===================================================
x_t        [B, H, D]    the noisy sample at level t
x0_hat     [B, H, D]    the previous step's clean estimate (zeros at t = T)
cond       [B, C]       the network's optional cond vector, passed through
=========  ===========  ===================================================
"""
from __future__ import annotations

from typing import Callable, Optional

import torch

Tensor = torch.Tensor


def check_supported(name: str, predict: str, **refused) -> None:
    """Refuse configs whose sampler would call the network more than once per step (the fed-back
    estimate would then be ambiguous) or whose output is not an x0 estimate."""
    if predict != "x0":
        raise ValueError(f"{name}: self_condition feeds back the network's x0 estimate; it needs "
                         f"predict='x0', got {predict!r}")
    bad = [k for k, on in refused.items() if on]
    if bad:
        raise ValueError(f"{name}: self_condition is not supported together with {', '.join(bad)} "
                         "(those call the network more than once per step)")


def training_denoiser(net: Callable, generator: Optional[torch.Generator], p: float = 0.5) -> Callable:
    """f(x_t, t, *cond) for :meth:`GaussianDiffusion.training_loss`: with probability ``p`` per
    sample the network first makes an estimate from [x_t, 0] (no gradient), which it then reads;
    otherwise it reads zeros, as at the first sampling step."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"self-conditioning probability must be in [0, 1], got {p}")

    def f(x_t: Tensor, t: Tensor, *cond: Tensor) -> Tensor:
        zeros = torch.zeros_like(x_t)
        with torch.no_grad():
            estimate = net(torch.cat([x_t, zeros], dim=-1), t, *cond)
        use = torch.rand(x_t.shape[0], generator=generator) < p
        previous = torch.where(use.to(x_t.device).reshape(-1, *([1] * (x_t.dim() - 1))), estimate, zeros)
        return net(torch.cat([x_t, previous], dim=-1), t, *cond)

    return f


class SelfConditionedChain:
    """A sampling-time denoiser f(x_t, t, *cond) that feeds the network its previous estimate.

    One object per chain (the HL chain, the LL chain); each call must be the chain's next step:
    T, T-1, ..., 1. A call at t = T (``T`` given here) starts over from zeros.
    """

    def __init__(self, net: Callable, T: int):
        self.net, self.T = net, int(T)
        self.previous: Optional[Tensor] = None
        self.last_t: Optional[int] = None

    def __call__(self, x_t: Tensor, t: Tensor, *cond: Tensor) -> Tensor:
        level = int(t.max()) if torch.is_tensor(t) else int(t)
        if level == self.T:
            self.previous = torch.zeros_like(x_t)
        elif self.previous is None or self.last_t != level + 1:
            raise RuntimeError(f"a self-conditioned chain steps T..1 in order; got level {level} after "
                               f"{self.last_t} (a chain starts at t = {self.T})")
        elif self.previous.shape != x_t.shape:
            raise RuntimeError(f"the chain's sample changed shape from {tuple(self.previous.shape)} to "
                               f"{tuple(x_t.shape)} mid-chain")
        out = self.net(torch.cat([x_t, self.previous], dim=-1), t, *cond)
        self.previous, self.last_t = out.detach(), level
        return out
