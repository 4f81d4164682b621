"""Small matrix helpers shared by the modules that take gains and weights."""

from __future__ import annotations

import torch
from torch import Tensor


def as_matrix(name: str, value, n: int) -> Tensor:
    """A scalar ``a`` -> ``a I``, a vector -> ``diag``, an (n, n) matrix -> itself (float64).

    Raises a ``ValueError`` naming ``name`` for any other shape."""
    v = torch.as_tensor(value, dtype=torch.float64)
    if v.dim() == 0:
        return v * torch.eye(n, dtype=torch.float64)
    if v.shape == (n,):
        return torch.diag(v)
    if v.shape == (n, n):
        return v.clone()
    raise ValueError(f"{name}: expected a scalar, ({n},) or ({n}, {n}), got {tuple(v.shape)}")


def matvec(M: Tensor, x: Tensor) -> Tensor:
    """``M x`` for a small matrix ``M`` (n, k) or (B, n, k) and vectors ``x`` (B, k).

    Written as a broadcast product and a sum rather than a matmul: for the small n of
    identifiers this is as fast in eager mode, and :func:`torch.compile` fuses it with
    the surrounding pointwise work instead of calling an external GEMM per stage."""
    return (M * x.unsqueeze(-2)).sum(-1)
