"""Activation functions of the source documents, as parameterised modules."""

from __future__ import annotations

import torch
from torch import Tensor, nn


class Sigmoid(nn.Module):
    """``sigma(x) = a / (1 + exp(-b x)) - c`` elementwise (book 7.3, 8.5.1, 10.14).

    Book ch. 7 prints an unreadable (7.3); we use the ch. 8/10 form a = 2, b = 2, c = 0.5
    by default (``docs/theory/identification.md``, reconstructions). Range ``(-c, a - c)``.
    """

    def __init__(self, a: float = 2.0, b: float = 2.0, c: float = 0.5):
        super().__init__()
        if a <= 0 or b <= 0:
            raise ValueError(f"Sigmoid: expected a > 0 and b > 0, got a={a}, b={b}")
        self.a, self.b, self.c = float(a), float(b), float(c)

    def forward(self, x: Tensor) -> Tensor:
        return self.a * torch.sigmoid(self.b * x) - self.c

    def derivative(self, x: Tensor) -> Tensor:
        s = torch.sigmoid(self.b * x)
        return self.a * self.b * s * (1 - s)

    def extra_repr(self) -> str:
        return f"a={self.a}, b={self.b}, c={self.c}"


class ShiftedLogistic(nn.Module):
    """``S(x) = 1 / (1 + exp(-beta x)) + eps`` (Ricalde & Sanchez, eq. 3)."""

    def __init__(self, beta: float = 1.0, eps: float = 0.0):
        super().__init__()
        if beta <= 0:
            raise ValueError(f"ShiftedLogistic: expected beta > 0, got {beta}")
        self.beta, self.eps = float(beta), float(eps)

    def forward(self, x: Tensor) -> Tensor:
        return torch.sigmoid(self.beta * x) + self.eps

    def derivative(self, x: Tensor) -> Tensor:
        s = torch.sigmoid(self.beta * x)
        return self.beta * s * (1 - s)


class TanhPower(nn.Module):
    """``tanh(x)^p`` elementwise (Ricalde §V high-order terms)."""

    def __init__(self, power: int = 1):
        super().__init__()
        if power < 1:
            raise ValueError(f"TanhPower: expected power >= 1, got {power}")
        self.power = int(power)

    def forward(self, x: Tensor) -> Tensor:
        return torch.tanh(x) ** self.power

    def derivative(self, x: Tensor) -> Tensor:
        t = torch.tanh(x)
        return self.power * t ** (self.power - 1) * (1 - t**2)


ACTIVATIONS: dict[str, type[nn.Module]] = {
    "sigmoid": Sigmoid, "logistic": ShiftedLogistic, "tanh_power": TanhPower,
}


def make_activation(spec: str | dict | nn.Module) -> nn.Module:
    """Build an activation from a module, a name or ``{"name": ..., **params}``."""
    if isinstance(spec, nn.Module):
        return spec
    if isinstance(spec, str):
        spec = {"name": spec}
    spec = dict(spec)
    name = spec.pop("name", None)
    if name not in ACTIVATIONS:
        raise ValueError(f"activation: unknown {name!r}; known: {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name](**spec)


def activation_derivative(act: nn.Module, v: Tensor) -> Tensor:
    """Elementwise derivative ``act'(v)``: the activation's own ``derivative`` where it has
    one, else by autograd (works inside the simulator's ``no_grad`` stepping)."""
    derivative = getattr(act, "derivative", None)
    if callable(derivative):
        return derivative(v)
    with torch.enable_grad():
        vv = v.detach().requires_grad_(True)
        (g,) = torch.autograd.grad(act(vv).sum(), vv)
    return g
