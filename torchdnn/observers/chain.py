r"""Chain (observability) form of the DNN observer, ours: ``A`` and the output injection
placed from the measured bandwidth of ``y`` (used by ``observer-estimation``).

For a plant in chain form with the measured state first, ``x_i' = x_{i+1} + (known input)``
(i < n), ``x_n' = f(x, t) + (known input)``, ``y = x_1`` (the Van der Pol of
``observer-estimation``; also book 8.10 for n = 2), write ``A0`` for the shift matrix
(ones on the superdiagonal) and ``L = (c_1 w, c_2 w^2, ..., c_n w^n)`` with ``c_i`` the
binomial coefficients of ``(s + w)^n``. The observer 6.36 with

    A = A0 - L C  (Hurwitz: all poles at -w),   Ly = L   (the ``+ Ly y`` term of
    :class:`~torchdnn.observers.DNNObserver`),  network in the last row only,

is ``x_hat' = A0 x_hat + L (y - C x_hat) + B u + e_n w1^T sigma(V1 x_hat)``: the plant is
``x' = A x + Ly y + B u + e_n f~`` exactly (``Ly y = L C x``), so 6.36's structure holds
with ``A`` Hurwitz and the residual entering through ``e_n``. Frozen weights: the error
``Delta = x_hat - x`` obeys ``Delta' = A Delta - e_n d`` with ``d = f - w1^T sigma`` and for
n = 2, slowly varying ``d``: ``Delta_1 = -d / w^2``, ``Delta_2 = -2 d / w``. For a residual
of frequency ``w_d`` the relative error of the unmeasured state is ``|Delta_2| / |x2| ~
2 w_d / w`` (``d ~ x2'``), which sets ``w = bandwidth_factor * w_y`` from the measured RMS
frequency ``w_y`` of ``y`` (:func:`output_bandwidth`); learning lowers ``d`` and so the
error at a given ``w`` (the law must see the error of the last row: ``error_map=
"quasi_static"`` of :class:`~torchdnn.observers.ObserverLaw`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def chain_gains(bandwidth: float, n: int) -> tuple[Tensor, Tensor]:
    """``(A, L)``: ``A = A0 - L C`` (n, n) with every pole at ``-bandwidth`` (rad/s) and
    ``L`` (n,) the binomial gains (module docstring); ``C = (1, 0, ..., 0)``."""
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n: expected an int >= 1, got {n!r}")
    if not (isinstance(bandwidth, (int, float)) and math.isfinite(bandwidth) and bandwidth > 0):
        raise ValueError(f"bandwidth: expected a finite number > 0 (rad/s), got {bandwidth!r}")
    w = float(bandwidth)
    L = torch.tensor([math.comb(n, i) * w**i for i in range(1, n + 1)], dtype=torch.float64)
    A = torch.diag(torch.ones(n - 1, dtype=torch.float64), 1)
    A[:, 0] -= L
    return A, L


def output_bandwidth(t: Tensor, y: Tensor) -> float:
    """RMS frequency ``w_y = RMS(y') / RMS(y - mean y)`` (rad/s) of a record ``y`` (T,) or
    (T, p) sampled at increasing times ``t`` (T,) (s), ``y'`` by central differences
    (:func:`torch.gradient`); for a sine of frequency w it is w. The spectral form
    ``sqrt(sum w^2 |Y|^2 / sum |Y|^2)`` is the same quantity but leaks on a window whose
    ends do not match. Meant for a clean (or low-pass filtered) record: white noise
    inflates it."""
    t = torch.as_tensor(t, dtype=torch.float64)
    y = torch.as_tensor(y, dtype=torch.float64)
    if t.dim() != 1 or t.numel() < 8:
        raise ValueError(f"t: expected a 1-d record of >= 8 sample times, got shape "
                         f"{tuple(t.shape)}")
    if y.dim() not in (1, 2) or y.shape[0] != t.numel():
        raise ValueError(f"y: expected shape ({t.numel()},) or ({t.numel()}, p), got "
                         f"{tuple(y.shape)}")
    if not bool((t.diff() > 0).all()):
        raise ValueError("t: expected increasing sample times")
    y = y.reshape(t.numel(), -1)
    dy = torch.gradient(y, spacing=(t,), dim=0)[0]
    power = float((y - y.mean(0)).pow(2).sum())
    if not power > 0:
        raise ValueError("y: a constant record has no bandwidth")
    return math.sqrt(float(dy.pow(2).sum()) / power)


__all__ = ["chain_gains", "output_bandwidth"]
