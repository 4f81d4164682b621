"""Small matrix helpers shared by the modules that take gains and weights."""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.sim.shapes import static_shape
from torchdnn.validation import finite_tensor


def as_matrix(name: str, value, n: int) -> Tensor:
    """A scalar ``a`` -> ``a I``, a vector -> ``diag``, an (n, n) matrix -> itself (float64).

    Raises a ``ValueError`` naming ``name`` for any other shape or a non-finite entry
    (checked here, before any caller takes eigenvalues of the result)."""
    try:
        v = torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{name}: expected a number, vector or matrix, got {value!r} "
                         f"({exc})") from None
    finite_tensor(name, v)
    if v.dim() == 0:
        return v * torch.eye(n, dtype=torch.float64)
    if v.shape == (n,):
        return torch.diag(v)
    if v.shape == (n, n):
        return v.clone()
    raise ValueError(f"{name}: expected a scalar, ({n},) or ({n}, {n}), got {tuple(v.shape)}")


def spd_matrix(name: str, value, n: int) -> Tensor:
    """:func:`as_matrix`, then required symmetric positive definite (gains, weights,
    covariances); a ``ValueError`` naming ``name`` otherwise."""
    M = as_matrix(name, value, n)
    if not torch.allclose(M, M.T) or bool((torch.linalg.eigvalsh(M) <= 0).any()):
        raise ValueError(f"{name}: expected a symmetric positive definite ({n}, {n}) matrix "
                         f"(or a positive scalar / vector), got {M.tolist()}")
    return M


def matvec(M: Tensor, x: Tensor) -> Tensor:
    """``M x`` for a small matrix ``M`` (n, k) or (B, n, k) and vectors ``x`` (B, k).

    Eagerly one ``matmul`` (a single dispatch; at B = 1024 the broadcast product and
    sum over a length-3 axis is ~50x slower than the GEMM); inside :func:`torch.compile`
    a broadcast product and a sum, which inductor fuses with the surrounding pointwise
    work instead of calling an external GEMM per stage (measured). Mixed or
    non-floating dtypes take the broadcast form too (it promotes)."""
    if torch.compiler.is_compiling() or M.dtype != x.dtype or not x.dtype.is_floating_point:
        return (M * x.unsqueeze(-2)).sum(-1)
    if M.dim() == 2:
        return x @ M.mT  # what ``linear(x, M)`` computes, ~0.5 us less per traced call
    return batched_matvec(M, x)


def batched_matvec(M: Tensor, x: Tensor) -> Tensor:
    """``(M @ x[..., None])[..., 0]`` for per-sample matrices ``M`` (B, n, k) and ``x``
    (B, k): for equal batches by ``torch.bmm``, the kernel that ``matmul`` calls, without
    its broadcasting bookkeeping (the same values, ~2 us less per call in a traced step);
    other shapes by ``matmul``."""
    if M.dim() == 3 and x.dim() == 2 and static_shape(M)[0] == static_shape(x)[0]:
        return torch.bmm(M, x.unsqueeze(-1)).squeeze(-1)
    return (M @ x.unsqueeze(-1)).squeeze(-1)


def cast(t: Tensor, like: Tensor) -> Tensor:
    """``t`` (a gain or buffer) in ``like``'s dtype and device: ``t`` itself when it already
    is. Inside a traced step a no-op ``t.to(...)`` is still an ``aten::to`` node run on every
    replay, and, ``to`` returning the same tensor, the trace then reads ``t`` through that
    node: equal computations on ``t`` (e.g. the same plant model evaluated by two blocks)
    no longer share their inputs, and common-subexpression elimination cannot merge them."""
    if t.dtype == like.dtype and t.device == like.device:
        return t
    return t.to(like)
