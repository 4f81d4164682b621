"""The blocks around the adaptive NN backstepping controller (Ge, Hong & Lee; see
:mod:`torchdnn.control.backstepping`): the delay bounds of its design, the sine reference
and the state-derivative sensor."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from torchdnn.plants.delay import StrictFeedbackDelayPlant
from torchdnn.sim.component import Component, Signals, StateDict
from torchdnn.sim.signals import SignalGenerator

#: ``fn(xbar_i (..., i)) -> (...)``
Fn = Callable[[Tensor], Tensor]


@dataclass
class DelayBounds:
    """What the controller knows about the plant (Ge A2.2, A2.4): per step i (0-based here)
    ``sign[i]`` of ``g_i`` (+1 or -1), ``g0[i] > 0`` with ``g0 <= |g_i|``, the known bound
    ``gbar[i](xbar_i (..., i+1)) -> (...)`` of ``|g_i|`` and ``rho[i][j]`` (j <= i) with
    ``|h_i(xbar_i)| <= sum_j |x_j| rho_ij(xbar_i)`` (callables of ``xbar_i`` or constants).
    """

    gbar: Sequence[Fn | float]
    g0: Sequence[float]
    rho: Sequence[Sequence[Fn | float]]
    sign: Sequence[int] | None = None

    @classmethod
    def from_plant(cls, plant: StrictFeedbackDelayPlant) -> DelayBounds:
        """From a plant exposing ``bounds = {"g0", "rho"[, "sign"]}`` and ``gbar(i, xbar)``
        (1-based i), as :class:`~torchdnn.plants.delay.GeExamplePlant` does."""
        b = getattr(plant, "bounds", None)
        if not isinstance(b, dict) or not hasattr(plant, "gbar"):
            raise ValueError(f"plant {type(plant).__name__}: no `bounds`/`gbar` to read; "
                             "give DelayBounds(gbar=, g0=, rho=, sign=) explicitly")
        n = plant.n
        gbar = [(lambda xb, _i=i + 1: plant.gbar(_i, xb)) for i in range(n)]  # type: ignore[operator]  # hasattr
        rho = [list(row)[:i + 1] for i, row in enumerate(b["rho"])]
        return cls(gbar=gbar, g0=list(b["g0"]), rho=rho, sign=b.get("sign"))


class SineReference(SignalGenerator):
    """``y_d = sum_k a_k sin(w_k t + phi_k)`` and its derivatives up to ``order`` (A2.3):
    ``value = (y_d, y_d', ..., y_d^(order))`` (1, order+1), exact
    (``d^m/dt^m sin(w t + phi) = w^m sin(w t + phi + m pi/2)``). ``a``, ``w`` (rad/s),
    ``phase`` (rad): K values each."""

    a: Tensor
    w: Tensor
    ph: Tensor

    def __init__(self, amplitude: Sequence[float], omega: Sequence[float],
                 phase: Sequence[float] | float = 0.0, *, order: int):
        super().__init__()
        a = torch.as_tensor(amplitude, dtype=torch.float64).reshape(-1)
        w = torch.as_tensor(omega, dtype=torch.float64).reshape(-1)
        ph = torch.as_tensor(phase, dtype=torch.float64).reshape(-1).expand_as(a).clone()
        if a.shape != w.shape:
            raise ValueError(f"amplitude, omega: expected the same number of tones, got "
                             f"{a.numel()} and {w.numel()}")
        if not (isinstance(order, int) and order >= 0):
            raise ValueError(f"order: expected an int >= 0, got {order!r}")
        self.order = order
        self.register_buffer("a", a)
        self.register_buffer("w", w)
        self.register_buffer("ph", ph)

    def value(self, t: Tensor) -> Tensor:
        m = torch.arange(self.order + 1, dtype=t.dtype, device=t.device)[:, None]
        a, w, ph = self.a.to(t.dtype), self.w.to(t.dtype), self.ph.to(t.dtype)
        return (a * w ** m * torch.sin(w * t + ph + m * (math.pi / 2))).sum(-1)


class StateDerivativeSensor(Component):
    """The measured ``xbar_{n-1}'`` of A2.1 (output ``dx`` (B, n-1)): the plant's own
    vector field at the current and delayed states. It stands in for a physical sensor;
    the controller never sees ``f``, ``g`` or ``h``. Rows < n do not depend on ``u``
    (strict feedback), so it has no algebraic loop with the controller."""

    output_names = ("dx",)

    def __init__(self, plant: StrictFeedbackDelayPlant):
        super().__init__()
        if plant.n < 2:
            raise ValueError("plant: a derivative sensor needs n >= 2 (n = 1 needs none)")
        self.plant = plant
        self.input_names = ("x", *plant.delay_inputs)
        self.delays = dict(plant.delays)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        p = self.plant
        x = inputs["x"]
        x_tau = [inputs.delayed(i, tau) for i, tau in zip(p.delay_inputs, p.tau, strict=True)]
        u = torch.zeros(x.shape[0], 1, dtype=x.dtype, device=x.device)
        return {"dx": p.vector_field(t, x, u, x_tau)[:, :p.n - 1]}


ParamLike = float | Sequence[float] | Tensor


def const_fn(value: float) -> Fn:
    """The constant function ``value`` of the delayed states ``xb`` (B, ..., d)."""
    return lambda xb: torch.full_like(xb[..., 0], value)


def per_step_parameter(name: str, value: ParamLike, n: int, *, positive: bool = True,
              upper: float | None = None) -> Tensor:
    """A design parameter as a (Bp, n) float64 tensor (Bp = 1 or the batch)."""
    v = torch.as_tensor(value, dtype=torch.float64)
    if v.dim() == 0:
        v = v.expand(1, n)
    elif v.dim() == 1:
        if v.shape[0] != n:
            raise ValueError(f"{name}: expected a scalar, {n} values (one per step) or "
                             f"(B, {n}), got shape {tuple(v.shape)}")
        v = v[None]
    elif v.dim() == 2 and v.shape[1] in (1, n):
        v = v.expand(v.shape[0], n)
    else:
        raise ValueError(f"{name}: expected a scalar, ({n},) or (B, {n}), got shape "
                         f"{tuple(v.shape)}")
    if not bool(torch.isfinite(v).all()):
        raise ValueError(f"{name}: expected finite values")
    if positive and bool((v <= 0).any()):
        raise ValueError(f"{name}: expected all > 0, got {v.flatten().tolist()[:8]}")
    if upper is not None and bool((v > upper).any()):
        raise ValueError(f"{name}: expected all <= {upper}, got {v.flatten().tolist()[:8]}")
    return v.clone()


def sample_mask(name: str, value: bool | Sequence[bool] | Tensor) -> Tensor:
    """A per-sample switch as a (B,) float64 0/1 tensor (B = 1 for one bool)."""
    v = torch.as_tensor(value)
    if v.dim() > 1:
        raise ValueError(f"{name}: expected a bool or one bool per sample (B,), got shape "
                         f"{tuple(v.shape)}")
    return v.reshape(-1).to(torch.float64)
