"""Chaotic oscillators of book ch. 7 and the oscillators of Ricalde & Sanchez §V."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchdnn.plants.base import Plant, register_plant
from torchdnn.validation import finite, positive


@register_plant("lorenz")
class Lorenz(Plant):
    """Controlled Lorenz system (book 7.1, 7.4), fully actuated:

    ``x1' = s (x2 - x1) + u1``, ``x2' = r x1 - x2 - x1 x3 + u2``, ``x3' = -b x3 + x1 x2 + u3``.
    Defaults s = 10, b = 8/3, r = 28 (chaotic); x(0) = (10, 10, 10) (book Exp. 1).
    """

    n, m = 3, 3
    x0_default = (10.0, 10.0, 10.0)

    def __init__(self, s: float = 10.0, r: float = 28.0, b: float = 8.0 / 3.0, x0=None):
        super().__init__(x0)
        self.s, self.r, self.b = finite("s", s), finite("r", r), positive("b", b)

    def equations(self, t: Tensor, x: Tensor, u: Tensor) -> Tensor:
        x1, x2, x3 = x.unbind(-1)
        return torch.stack([
            self.s * (x2 - x1),
            self.r * x1 - x2 - x1 * x3,
            -self.b * x3 + x1 * x2,
        ], dim=-1) + u

    def equilibria(self) -> Tensor:
        """The origin and ``(±sqrt(b(r-1)), ±sqrt(b(r-1)), r-1)`` (3, 3)."""
        c = math.sqrt(self.b * (self.r - 1)) if self.r > 1 else float("nan")
        return torch.tensor([[0.0, 0.0, 0.0], [c, c, self.r - 1], [-c, -c, self.r - 1]],
                            dtype=torch.float64)


@register_plant("duffing")
class Duffing(Plant):
    """Forced Duffing oscillator (book 7.7), input on the second state:

    ``x1' = x2``, ``x2' = sign_linear p1 x1 - p2 x1^3 - p x2 + q cos(w t) + u``.

    The extracted text lost the signs; only the double-well choice ``sign_linear = +1``
    (``+p1 x1 - p2 x1^3``) is chaotic for p1 = 1.1, p2 = 1, p = 0.4, q = 2.1, w = 1.8 as
    the book claims (largest Lyapunov exponent about 0.28); ``sign_linear = -1`` gives
    the hardening spring, which is periodic here. Default x(0) = (1, 1).
    """

    n, m = 2, 1
    x0_default = (1.0, 1.0)

    def __init__(self, p1: float = 1.1, p2: float = 1.0, p: float = 0.4, q: float = 2.1,
                 w: float = 1.8, sign_linear: float = 1.0, x0=None):
        super().__init__(x0)
        if sign_linear not in (1.0, -1.0, 1, -1):
            raise ValueError(f"sign_linear: expected +1 (double well) or -1, got {sign_linear}")
        self.p1, self.p2, self.p = finite("p1", p1), finite("p2", p2), finite("p", p)
        self.q, self.w, self.sign_linear = finite("q", q), finite("w", w), float(sign_linear)

    def equations(self, t: Tensor, x: Tensor, u: Tensor) -> Tensor:
        x1, x2 = x.unbind(-1)
        dx2 = (self.sign_linear * self.p1 * x1 - self.p2 * x1**3 - self.p * x2
               + self.q * torch.cos(self.w * t))
        return torch.stack([x2, dx2 + u[..., 0]], dim=-1)


@register_plant("chua")
class Chua(Plant):
    """Chua's circuit (book 7.8), fully actuated, with the Chen & Dong (1993) parameters:

    ``C1 x1' = G (x2 - x1) - g(x1) + u1``, ``C2 x2' = G (x1 - x2) + x3 + u2``,
    ``L x3' = -x2 + u3``, ``g(x) = m0 x + (m1 - m0)/2 (|x + Bp| - |x - Bp|)``.
    1/C1 = 9, 1/C2 = 1, 1/L = 7, G = 0.7, m0 = -0.5, m1 = -0.8, Bp = 1 (double scroll).
    The inputs enter divided by the capacitances/inductance, as in the circuit equations.
    """

    n, m = 3, 3
    x0_default = (0.1, 0.1, 0.1)

    def __init__(self, inv_c1: float = 9.0, inv_c2: float = 1.0, inv_l: float = 7.0,
                 G: float = 0.7, m0: float = -0.5, m1: float = -0.8, Bp: float = 1.0,
                 x0=None):
        super().__init__(x0)
        self.inv_c1 = positive("inv_c1", inv_c1)
        self.inv_c2 = positive("inv_c2", inv_c2)
        self.inv_l = positive("inv_l", inv_l)
        self.G, self.m0, self.m1 = finite("G", G), finite("m0", m0), finite("m1", m1)
        self.Bp = positive("Bp", Bp)

    def g(self, x: Tensor) -> Tensor:
        """Piecewise-linear Chua diode characteristic."""
        return self.m0 * x + 0.5 * (self.m1 - self.m0) * ((x + self.Bp).abs() - (x - self.Bp).abs())

    def equations(self, t: Tensor, x: Tensor, u: Tensor) -> Tensor:
        x1, x2, x3 = x.unbind(-1)
        u1, u2, u3 = u.unbind(-1)
        return torch.stack([
            self.inv_c1 * (self.G * (x2 - x1) - self.g(x1) + u1),
            self.inv_c2 * (self.G * (x1 - x2) + x3 + u2),
            self.inv_l * (-x2 + u3),
        ], dim=-1)


@register_plant("van-der-pol")
class ModifiedVanDerPol(Plant):
    """Plant of Ricalde & Sanchez §V, eq. 32 (a forced, modified Van der Pol oscillator):

    ``xp1' = xp2 + sat(u1)``, ``xp2' = (0.5 - xp1^2) xp2 - xp1 + 0.5 cos(1.1 t) + sat(u2)``,
    xp(0) = (0, 0.5), componentwise saturation ``|u_i| <= umax`` (umax = 5).
    """

    n, m = 2, 2
    x0_default = (0.0, 0.5)

    def __init__(self, mu: float = 0.5, a: float = 0.5, w: float = 1.1, umax: float = 5.0,
                 x0=None):
        super().__init__(x0)
        self.mu, self.a, self.w = finite("mu", mu), finite("a", a), finite("w", w)
        self.umax = positive("umax", umax)

    def equations(self, t: Tensor, x: Tensor, u: Tensor) -> Tensor:
        x1, x2 = x.unbind(-1)
        us = u.clamp(-self.umax, self.umax)
        return torch.stack([
            x2 + us[..., 0],
            (self.mu - x1**2) * x2 - x1 + self.a * torch.cos(self.w * t) + us[..., 1],
        ], dim=-1)


@register_plant("duffing-reference")
class DuffingReference(Plant):
    """Reference of Ricalde & Sanchez §V, eq. 33 (an unforced-input Duffing oscillator):

    ``xr1' = xr2``, ``xr2' = (1 - xr1^2) xr1 - 0.15 xr2 + 0.3 cos(t)``, xr(0) = (1, 0).
    (The paper's figure captions swap the names of plant and reference; the equations
    stand.) It has no input (m = 0).
    """

    n, m = 2, 0
    x0_default = (1.0, 0.0)

    def __init__(self, damping: float = 0.15, q: float = 0.3, w: float = 1.0, x0=None):
        super().__init__(x0)
        self.damping, self.q, self.w = finite("damping", damping), finite("q", q), finite("w", w)

    def equations(self, t: Tensor, x: Tensor, u: Tensor) -> Tensor:
        x1, x2 = x.unbind(-1)
        return torch.stack([x2, (1 - x1**2) * x1 - self.damping * x2
                            + self.q * torch.cos(self.w * t)], dim=-1)
