"""Steady state of the distillation column
(:class:`~torchdnn.plants.distillation.DistillationColumn`) by Newton with pseudo-transient
continuation."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from torchdnn.plants.distillation import DistillationColumn


@torch.no_grad()
def steady_state(column: DistillationColumn, u=None, feed=None, z=None, x_guess=None, *,
                 tol: float = 1e-12, max_iter: int = 300) -> Tensor:
    """Steady state ``f(x) = 0`` (75,) of ``column`` (a
    :class:`~torchdnn.plants.distillation.DistillationColumn`) at constant inputs (default: its
    nominal ones), by Newton with pseudo-transient
    continuation (a root finder, not a simulator: each iterate solves
    ``(I / tau - J) dx = f`` on the 60 independent fractions ``x_ij, j < 5``, with
    ``x_i5 = 1 - sum_{j<5} x_ij``; ``tau`` doubles after each accepted iterate, so the
    iteration turns into Newton's method). ``J`` by forward differences evaluated as
    one batched right-hand side (61 samples). Converged when ``max |f| < tol`` (1/s).
    Raises ``RuntimeError`` if it does not converge or the fractions leave [0, 1]."""
    dt = column.A_vp.dtype
    u = column.u_nominal if u is None else torch.as_tensor(u, dtype=dt)
    feed = column.feed_nominal if feed is None else torch.as_tensor(feed, dtype=dt)
    z = column.z_nominal if z is None else torch.as_tensor(z, dtype=dt)
    x = (column.x0 if x_guess is None else torch.as_tensor(x_guess, dtype=dt)).reshape(-1)
    x = x.reshape(column.stages, 5)[:, :4].reshape(-1).clone()
    nv = x.numel()
    t0 = torch.tensor(0.0, dtype=dt)

    def full(v: Tensor) -> Tensor:  # (K, 60) -> (K, 75)
        v4 = v.reshape(v.shape[0], column.stages, 4)
        return torch.cat([v4, 1 - v4.sum(-1, keepdim=True)], -1).reshape(v.shape[0], -1)

    def rhs(v: Tensor, check: bool = False) -> Tensor:
        k = v.shape[0]
        f = column.solve(t0, full(v), u.expand(k, 2), feed.expand(k, 2), z.expand(k, 5),
                       check=check)["dx"]
        return f.reshape(k, column.stages, 5)[:, :, :4].reshape(k, -1)

    tau, eps = 10.0, 1e-7
    for _ in range(max_iter):
        f = rhs(x[None])[0]
        if float(f.abs().max()) < tol:
            rhs(x[None], check=True)
            return full(x[None])[0]
        h = eps * torch.clamp(x.abs(), min=1e-6)
        X = torch.cat([x[None], x[None] + torch.diag(h)])
        F = rhs(X)
        J = ((F[1:] - F[0]) / h[:, None]).T
        step = torch.linalg.solve(torch.eye(nv, dtype=dt) / tau - J, f)
        if not bool(torch.isfinite(step).all()):
            tau = tau / 4
            continue
        # the iterate (not the model) is projected on the simplex: dilute fractions
        # overshoot below 0 in the early, large pseudo-time steps
        xf = full((x + step)[None])[0].reshape(column.stages, 5).clamp_min(0)
        xf = xf / xf.sum(-1, keepdim=True)
        x, tau = xf[:, :4].reshape(-1), min(tau * 2, 1e12)
    raise RuntimeError(f"steady_state: no convergence in {max_iter} iterations "
                       f"(max |f| = {float(f.abs().max()):.3g} 1/s, tau = {tau:.3g} s)")
