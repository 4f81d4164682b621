"""An identifier as the right-hand side of ``torchdiffeq.odeint``: :func:`odefunc`.

>>> f = odefunc(model, u, t=t)         # u (K, m) or (K, B, m) samples at times t (K,)
>>> x_hat = torchdiffeq.odeint(f, x0, t)   # (K, B, n)

The input between samples is interpolated linearly (the default, as the library's own
training and :func:`torchdnn.load_model`'s reported fit do, see
:func:`torchdnn.training.module.interp_linear`) or held (``interpolation="hold"``, a
zero-order hold); before the first and after the last sample it is held constant.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

__all__ = ["ODEFunc", "odefunc"]

INTERPOLATIONS = ("linear", "hold")


class ODEFunc(nn.Module):
    """``f(t, x_hat) = model(x_hat, u(t))`` (B, n), a ``torchdiffeq`` ``func``; ``nfe``
    counts its calls. Built by :func:`odefunc`; the model is a submodule, so
    ``f.parameters()`` are the model's and gradients flow through ``odeint``."""

    def __init__(self, model: nn.Module, u: Callable[[Tensor], Tensor] | None):
        super().__init__()
        self.model = model
        self.u = u
        self.nfe = 0

    def forward(self, t: Tensor, x_hat: Tensor) -> Tensor:
        self.nfe += 1
        if self.u is None:
            return self.model(x_hat)
        u = self.u(t)
        if u.dim() == 1 and x_hat.dim() == 2:
            u = u.expand(x_hat.shape[0], -1)
        return self.model(x_hat, u)


class SampledInput(nn.Module):
    """``u(t)`` from samples ``values`` (K, ...) at increasing times ``times`` (K,) s,
    linear between samples or held (``"hold"``), constant outside ``[t_0, t_K-1]``."""

    values: Tensor
    times: Tensor

    def __init__(self, values: Tensor, times: Tensor, interpolation: str = "linear"):
        super().__init__()
        self.register_buffer("values", values)
        self.register_buffer("times", times)
        self.interpolation = interpolation

    def forward(self, t: Tensor) -> Tensor:
        K = self.values.shape[0]
        if K == 1:
            return self.values[0]
        s = float(t.detach())  # time is not differentiated (as in the library's training)
        times = self.times
        i = int(torch.searchsorted(times, torch.tensor(s, dtype=times.dtype), right=True))
        i = min(max(i - 1, 0), K - 2)
        v0 = self.values[i]
        if self.interpolation == "hold":
            return v0 if s < float(times[i + 1]) else self.values[i + 1]
        t0, t1 = float(times[i]), float(times[i + 1])
        w = min(max((s - t0) / (t1 - t0), 0.0), 1.0)
        return v0 + w * (self.values[i + 1] - v0)


def odefunc(model: nn.Module, u: Tensor | Callable[[Tensor], Tensor] | None = None,
            t: Tensor | None = None, *, interpolation: str = "linear") -> ODEFunc:
    """The function ``f(t, x_hat)`` that ``torchdiffeq.odeint(f, x0, t)`` integrates:
    ``model(x_hat, u(t))``, ``dx_hat/dt`` (B, n) in state units per second.

    ``model``: an identifier (any module called as ``model(x_hat, u)``). ``u``: None
    (no input: ``model(x_hat)``), a callable of the time ``t`` (0-d tensor, s) returning
    (B, m) or (m,), or samples ``(K, m)`` (shared by the batch) or ``(K, B, m)`` at the
    increasing times ``t`` (K,) s, interpolated by ``interpolation``: ``"linear"``
    (default) or ``"hold"`` (zero-order hold); held constant outside the samples.
    """
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation: expected one of {INTERPOLATIONS}, got "
                         f"{interpolation!r}")
    if not isinstance(model, nn.Module):
        raise TypeError(f"model: expected an nn.Module, got {type(model).__name__}")
    if u is None or (callable(u) and not isinstance(u, Tensor)):
        if t is not None:
            raise ValueError("t: sample times go with sampled u, not with a callable or None")
        return ODEFunc(model, u)
    if not isinstance(u, Tensor):
        raise TypeError(f"u: expected a tensor of samples, a callable of t or None, got "
                        f"{type(u).__name__}")
    if u.dim() not in (2, 3):
        raise ValueError(f"u: expected samples of shape (K, m) or (K, B, m), got "
                         f"{tuple(u.shape)}")
    if t is None:
        raise ValueError("t: sampled u needs its sample times t of shape (K,) in s")
    times = torch.as_tensor(t).detach()
    if times.shape != (u.shape[0],):
        raise ValueError(f"t: expected shape ({u.shape[0]},) (one time per sample of u), "
                         f"got {tuple(times.shape)}")
    if times.numel() > 1 and not bool((times[1:] > times[:-1]).all()):
        raise ValueError("t: expected strictly increasing sample times")
    return ODEFunc(model, SampledInput(u, times.to(torch.float64), interpolation))
