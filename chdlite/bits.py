"""Analog bits (Chen, Zhang & Hinton 2022): discrete tokens as real vectors a diffusion model can denoise.

A token id ``k < 2^n`` becomes its ``n`` binary digits, most significant first, each scaled to
``{-b, +b}`` (``b = 1`` here). A sample is read back by thresholding every value at 0, so any
real vector decodes to *some* n-bit code; a code that is not in the vocabulary is simply not a
token, and the domain that executes it reports it as infeasible.

=========  ===============  ==============================================
Function   Shape            Meaning
=========  ===============  ==============================================
to_bits    ids [...]        -> float [..., n] in {-b, b}
from_bits  x [..., n]       -> int64 ids [...], each bit = (x > 0)
=========  ===============  ==============================================
"""
from __future__ import annotations

import numpy as np
import torch

N_BITS = 8


def _weights(n_bits):
    return 2 ** np.arange(n_bits - 1, -1, -1)


def to_bits(ids, n_bits: int = N_BITS, scale: float = 1.0):
    """Token ids -> analog bits; a torch tensor in gives a float32 tensor out, else numpy."""
    is_torch = isinstance(ids, torch.Tensor)
    a = ids.detach().cpu().numpy() if is_torch else np.asarray(ids)
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"token ids must be integers, got dtype {a.dtype}")
    if a.size and (a.min() < 0 or a.max() >= 2 ** n_bits):
        bad = a[(a < 0) | (a >= 2 ** n_bits)].ravel()[0]
        raise ValueError(f"token id {int(bad)} does not fit in {n_bits} bits (0..{2 ** n_bits - 1})")
    bits = (a[..., None] // _weights(n_bits)) % 2
    out = (2.0 * bits - 1.0) * scale
    return torch.as_tensor(out, dtype=torch.float32, device=ids.device) if is_torch else out.astype(np.float32)


def from_bits(x, n_bits: int = N_BITS):
    """Analog bits [..., n] -> token ids [...] by thresholding at 0 (torch in, torch out)."""
    is_torch = isinstance(x, torch.Tensor)
    a = x.detach().cpu().numpy() if is_torch else np.asarray(x, dtype=np.float64)
    if a.shape[-1:] != (n_bits,):
        raise ValueError(f"the last axis must hold {n_bits} bits, got shape {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise ValueError("analog bits contain NaN or inf")
    ids = ((a > 0).astype(np.int64) * _weights(n_bits)).sum(-1)
    return torch.as_tensor(ids, device=x.device) if is_torch else ids
