"""Gaussian radial-basis-function networks ``W^T S(Z)`` (Ge et al. eq. 2; book 8.24-8.25).

``s_i(Z) = exp(-|Z - mu_i|^2 / eta_i^2)``, centres ``mu_i`` on a grid over a box or given.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from torchdnn.identifiers.base import place
from torchdnn.sim.shapes import static_shape


def grid_centres(low: Sequence[float] | float, high: Sequence[float] | float,
                 per_dim: Sequence[int] | int, dim: int | None = None) -> Tensor:
    """Centres on a regular grid over the box ``[low, high]`` ((prod per_dim), d), float64.

    ``low``/``high``/``per_dim`` are per dimension or scalars (then ``dim`` gives d). The
    last dimension varies fastest. ``per_dim = 1`` puts the centre mid-box.
    """
    def seq(v, name):
        if isinstance(v, (int, float)):
            if dim is None:
                raise ValueError(f"{name}: a scalar needs dim=")
            return [v] * dim
        return list(v)

    lo, hi = seq(low, "low"), seq(high, "high")
    counts = seq(per_dim, "per_dim")
    if not len(lo) == len(hi) == len(counts):
        raise ValueError(f"low, high, per_dim: lengths differ ({len(lo)}, {len(hi)}, "
                         f"{len(counts)})")
    axes = []
    for i, (a, b, c) in enumerate(zip(lo, hi, counts, strict=True)):
        if int(c) < 1:
            raise ValueError(f"per_dim[{i}]: expected >= 1, got {c}")
        if not b >= a:
            raise ValueError(f"high[{i}] = {b} < low[{i}] = {a}")
        axes.append(torch.linspace(a, b, int(c), dtype=torch.float64) if c > 1
                    else torch.tensor([(a + b) / 2], dtype=torch.float64))
    return torch.tensor(list(itertools.product(*[ax.tolist() for ax in axes])),
                        dtype=torch.float64)


class RBFNetwork(nn.Module):
    """``f(Z) = W^T S(Z)``: ``Z`` (B, d) -> (B, q); ``S`` (B, N) Gaussian basis.

    ``centres`` (N, d); ``widths`` ``eta_i`` scalar or (N,), > 0; ``W`` (N, q) parameter
    (default zeros). ``trainable_centres`` makes centres and widths parameters too.
    ``forward(Z, W=None)`` accepts per-sample weights ``W`` (B, N, q) from a learning law.
    ``dtype`` (default: torch's default dtype) and ``device`` (default cpu) of the
    parameters and buffers.
    """

    centres: Tensor
    widths: Tensor

    def __init__(self, centres, widths=1.0, q: int = 1, *, W=None,
                 trainable_centres: bool = False, dtype: torch.dtype | None = None,
                 device: torch.device | str | None = None):
        super().__init__()
        c = torch.as_tensor(centres, dtype=torch.float64)
        if c.dim() != 2:
            raise ValueError(f"centres: expected shape (N, d), got {tuple(c.shape)}")
        N = c.shape[0]
        w = torch.as_tensor(widths, dtype=torch.float64)
        w = w.expand(N).clone() if w.dim() == 0 else w
        if w.shape != (N,):
            raise ValueError(f"widths: expected a scalar or shape ({N},), got {tuple(w.shape)}")
        if bool((w <= 0).any()):
            raise ValueError("widths: expected all > 0")
        if q < 1:
            raise ValueError(f"q: expected >= 1 outputs, got {q}")
        W0 = torch.zeros(N, q, dtype=torch.float64) if W is None else \
            torch.as_tensor(W, dtype=torch.float64)
        if W0.shape != (N, q):
            raise ValueError(f"W: expected shape {(N, q)}, got {tuple(W0.shape)}")
        self.N, self.d, self.q = N, c.shape[1], q
        if trainable_centres:
            self.centres, self.widths = nn.Parameter(c), nn.Parameter(w)
        else:
            self.register_buffer("centres", c)
            self.register_buffer("widths", w)
        self.W = nn.Parameter(W0)
        place(self, dtype, device)

    @classmethod
    def on_grid(cls, low, high, per_dim, widths=None, q: int = 1, **kwargs) -> RBFNetwork:
        """Centres from :func:`grid_centres`; default width = the largest grid spacing."""
        c = grid_centres(low, high, per_dim)
        if widths is None:
            lo, hi = c.min(0).values, c.max(0).values
            counts = torch.as_tensor([per_dim] * c.shape[1] if isinstance(per_dim, int)
                                     else list(per_dim), dtype=torch.float64)
            spacing = (hi - lo) / (counts - 1).clamp_min(1)
            widths = float(spacing.max()) if float(spacing.max()) > 0 else 1.0
        return cls(c, widths, q, **kwargs)

    def basis(self, Z: Tensor) -> Tensor:
        """``S(Z)`` (B, N), ``s_i = exp(-|Z - mu_i|^2 / eta_i^2)``."""
        if static_shape(Z)[-1] != self.d:
            raise ValueError(f"Z: expected last dimension {self.d}, got {tuple(Z.shape)}")
        c = self.centres.to(Z.dtype)
        d2 = ((Z.unsqueeze(-2) - c) ** 2).sum(-1)
        return torch.exp(-d2 / self.widths.to(Z.dtype) ** 2)

    def forward(self, Z: Tensor, W: Tensor | None = None) -> Tensor:
        S = self.basis(Z)
        W = self.W if W is None else W
        if W.dim() == 2:
            return S @ W.to(Z.dtype)
        return (S.unsqueeze(-1) * W).sum(-2)

    def extra_repr(self) -> str:
        return f"N={self.N}, d={self.d}, q={self.q}"
