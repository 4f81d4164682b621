"""Lyapunov monitoring: does a recorded ``V(t)`` behave as its theorem says?

The stability theorems of the on-line laws and observers (book Theorem 6.1, 6.66-6.68; the
dead-zone and Riccati laws of ch. 2; least squares, 9.31) all end in the same statement:
``G_t = [sqrt(V_t) - mu]_+^2`` is non-increasing, where ``mu >= 0`` is the radius the theorem
allows (``mu = 0`` for the exactly matched, disturbance-free case: then V itself must not
rise; ``mu = sqrt(beta / alpha)`` of 6.66 in general). :func:`rise_fraction` measures the
fraction of time that this is violated along a run.
"""

from __future__ import annotations

import torch
from torch import Tensor


def rise_fraction(t: Tensor, V: Tensor, *, mu: float = 0.0, rtol: float = 1e-6,
                  atol: float = 1e-12, t_min: float | None = None) -> float:
    """Fraction of time (dt-weighted) in which ``G = [sqrt(V) - mu]_+^2`` rises.

    ``t`` (T,) record times (s); ``V`` (T,) or (T, B) (batch: the fraction over all
    samples). A step ``k -> k+1`` counts as a rise when
    ``G_{k+1} - G_k > rtol * max(G) + atol`` (the tolerance absorbs integrator error and
    round-off; justify it where used). ``t_min``: ignore steps starting before it (e.g.
    the first delay interval, where the Krasovskii integral of 6.48 is still filling).
    Non-finite values of V count as rises. Returns a float in [0, 1].
    """
    t = torch.as_tensor(t, dtype=torch.float64).reshape(-1)
    V = torch.as_tensor(V, dtype=torch.float64)
    if V.shape[0] != t.shape[0]:
        raise ValueError(f"V: expected {t.shape[0]} records along dim 0 like t, "
                         f"got shape {tuple(V.shape)}")
    if not mu >= 0:
        raise ValueError(f"mu: expected a radius >= 0, got {mu}")
    if V.dim() == 1:
        V = V.unsqueeze(-1)
    V = V.reshape(V.shape[0], -1)
    G = (V.clamp_min(0).sqrt() - mu).clamp_min(0) ** 2
    finite = torch.isfinite(G)
    scale = float(G[finite].abs().max()) if bool(finite.any()) else 0.0
    tol = rtol * scale + atol
    dG = G[1:] - G[:-1]
    rising = (dG > tol) | ~torch.isfinite(dG)
    dt = (t[1:] - t[:-1]).unsqueeze(-1).expand_as(dG)
    keep = torch.ones_like(dt, dtype=torch.bool)
    if t_min is not None:
        keep = (t[:-1] >= t_min).unsqueeze(-1).expand_as(dG)
    total = float(dt[keep].sum())
    if total <= 0:
        return 0.0
    return float(dt[keep & rising].sum()) / total


__all__ = ["rise_fraction"]
