"""Continuous Lyapunov equation ``A^T P + P A = -Q`` (book 6.14, 8.20)."""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.sim.shapes import static_shape

__all__ = ["solve_lyapunov"]


def check_square(name: str, M: Tensor) -> None:
    if not isinstance(M, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(M).__name__}")
    if M.ndim < 2 or static_shape(M)[-1] != static_shape(M)[-2]:
        raise ValueError(f"{name} must have shape (..., n, n), got {tuple(M.shape)}")
    if not (M.dtype.is_floating_point or M.dtype.is_complex):
        raise ValueError(f"{name} must be a floating tensor, got dtype {M.dtype}")


def check_finite_nonempty(name: str, M: Tensor) -> None:
    """``ValueError`` naming ``name`` for a 0x0 matrix or a NaN/inf entry (checked before
    any eigenvalue routine: LAPACK's ``geev`` on non-finite input hangs or crashes)."""
    if M.shape[-1] == 0:
        raise ValueError(f"{name} must be (..., n, n) with n >= 1, got {tuple(M.shape)}")
    if M.numel() and not bool(torch.isfinite(M.detach()).all()):
        bad = torch.nonzero(~torch.isfinite(M.detach()))[0].tolist()
        raise ValueError(f"{name} must have finite entries; {name}{bad} = "
                         f"{M.detach()[tuple(bad)].item()}")


def _kron_operator(A: Tensor) -> Tensor:
    """Matrix of ``X -> A^T X + X A`` acting on row-major ``vec X``: ``A^T (x) I + I (x) A^T``."""
    n = A.shape[-1]
    At = A.transpose(-1, -2)
    eye = torch.eye(n, dtype=A.dtype, device=A.device)
    op = torch.einsum("...ik,jl->...ijkl", At, eye) + torch.einsum("ik,...jl->...ijkl", eye, At)
    return op.reshape(*A.shape[:-2], n * n, n * n)


def solve_lyapunov(A: Tensor, Q: Tensor, *, check: bool = True) -> Tensor:
    """Solve ``A^T P + P A = -Q`` for ``P`` (book 6.14, 8.20).

    Args:
        A: ``(..., n, n)`` real matrix. For ``Q > 0`` the solution is positive definite
            iff ``A`` is Hurwitz.
        Q: ``(..., n, n)``, broadcastable against ``A``.
        check: raise ``ValueError`` when ``A`` or ``Q`` is 0x0 or has a NaN/inf entry
            (naming it), or when the equation is (numerically) singular, i.e. ``A`` has
            eigenvalues with ``lambda_i + lambda_j = 0``.

    Returns:
        ``P`` of the broadcast batch shape. When ``Q`` is symmetric up to round-off
        (``max |Q - Q^T| <= 100 n eps max |Q|``, e.g. ``Q = M @ M.T``, which is not
        bit-symmetric in floating point) the equation is solved for ``(Q + Q^T) / 2`` and the
        returned ``P`` is exactly symmetric (``(P + P^T) / 2``, bit-equal to its transpose);
        for a genuinely non-symmetric ``Q`` the unsymmetrised solution is returned.

    Solved by vectorisation, ``(A^T (x) I + I (x) A^T) vec P = -vec Q``, with
    ``torch.linalg.solve`` (cost ``O(n^6)``: meant for small ``n``, say ``n <= 20``).
    Differentiable with respect to ``A`` and ``Q``.
    """
    check_square("A", A)
    check_square("Q", Q)
    if check:
        check_finite_nonempty("A", A)
        check_finite_nonempty("Q", Q)
    if A.shape[-1] != Q.shape[-1]:
        raise ValueError(
            f"Q must have the same size n as A: A is {tuple(A.shape)}, Q is {tuple(Q.shape)}"
        )
    try:
        batch = torch.broadcast_shapes(A.shape[:-2], Q.shape[:-2])
    except RuntimeError as exc:
        raise ValueError(
            f"batch shapes of A {tuple(A.shape)} and Q {tuple(Q.shape)} do not broadcast"
        ) from exc
    dtype = torch.promote_types(A.dtype, Q.dtype)
    n = A.shape[-1]
    A = A.to(dtype).expand(*batch, n, n)
    Q = Q.to(dtype).expand(*batch, n, n)
    if check:
        with torch.no_grad():
            lam = torch.linalg.eigvals(A.detach().to(torch.complex128))
            sums = (lam.unsqueeze(-1) + lam.unsqueeze(-2)).abs().amin(dim=(-1, -2))
            scale = A.detach().to(torch.float64).abs().amax(dim=(-1, -2)).clamp_min(1.0)
            eps = torch.finfo(dtype).eps
            bad = sums <= 100 * n * eps * scale
            if bool(bad.any()):
                idx = [tuple(i) for i in torch.nonzero(bad).tolist()] if batch else []
                where = f" at batch indices {idx[:10]}" if batch else ""
                raise ValueError(
                    "solve_lyapunov: A has eigenvalues with lambda_i + lambda_j = 0 "
                    f"(min |lambda_i + lambda_j| = {sums.min().item():.3e}); the Lyapunov "
                    f"equation is singular{where}"
                )
    symmetric = _symmetric_up_to_roundoff(Q)
    if symmetric:
        Q = 0.5 * (Q + Q.transpose(-1, -2))
    op = _kron_operator(A)
    p = torch.linalg.solve(op, -Q.reshape(*batch, n * n, 1))
    P = p.reshape(*batch, n, n)
    if symmetric:
        P = 0.5 * (P + P.transpose(-1, -2))
    return P


def _symmetric_up_to_roundoff(Q: Tensor) -> bool:
    """Whether every matrix of the batch ``Q`` is symmetric to ``100 n eps`` relative."""
    Qd = Q.detach()
    asym = (Qd - Qd.transpose(-1, -2)).abs().amax(dim=(-1, -2))
    scale = Qd.abs().amax(dim=(-1, -2))
    tol = 100 * Q.shape[-1] * torch.finfo(Qd.dtype).eps
    return bool((asym <= tol * scale).all())
