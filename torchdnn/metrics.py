"""Root-mean-square figures of recorded signals, shared by the experiments' metrics."""

from __future__ import annotations

from torch import Tensor


def rms(v: Tensor, dim: int | None = None, *, norm_dim: int | None = None) -> Tensor:
    """``sqrt(mean(v^2))`` over ``dim`` (``None``: all entries). With ``norm_dim`` the
    squares are summed over that dimension first: the RMS of the Euclidean norm."""
    sq = v.pow(2)
    if norm_dim is not None:
        sq = sq.sum(norm_dim)
    return (sq.mean() if dim is None else sq.mean(dim)).sqrt()


def rms_after(t: Tensor, v: Tensor, t0: float, *, norm: bool = False) -> float:
    """RMS of ``v`` (T, ...) over the records with ``t >= t0`` (``norm``: of the norm over
    the last dimension); NaN when a diverged run stopped before ``t0``."""
    return float(rms(v[t >= t0], norm_dim=-1 if norm else None))
