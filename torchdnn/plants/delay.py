"""Strict-feedback systems with unknown state delays (Ge, Hong & Lee, eq. 1).

``x_i' = g_i(xbar_i) x_{i+1} + f_i(xbar_i) + h_i(xbar_i(t - tau_i))`` (i < n),
``x_n' = g_n(x) u + f_n(x) + h_n(x(t - tau_n))``, ``y = x1``, ``xbar_i = (x_1..x_i)``.

The delayed states come from the simulator's history buffer: the plant reads its own
state through one input ``x_tau{i}`` per delay (i = 1..n), each wired to its own state
signal, e.g. ``ClosedLoop({"plant": p, ...}, {**p.self_wiring("plant"), ...})`` (or
:func:`delay_loop`), and declares ``delays = {"x_tau{i}": tau_i}``. One input per delay
(rather than one input declared with tau_max) matters: the simulator sizes its chunks by
the smallest *declared* delay, and reads at a shorter delay than declared would use
buffer rows not yet written.
The initial history ``phi(s)``, ``s in [-tau_max, 0]``, goes to
``simulate(..., initial_history=p.history_function("plant"))``. The loop's history
reads interpolate linearly between grid points, so a fixed-step run converges with
order 2 in dt for delays that are not multiples of dt/2 at the RK stages (rk4 included).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from torchdnn.plants.base import Plant, register_plant
from torchdnn.sim.component import Component, Signals, StateDict
from torchdnn.sim.loop import ClosedLoop
from torchdnn.sim.shapes import static_shape

#: ``fn(xbar_i (B, i)) -> (B,)``
Fn = Callable[[Tensor], Tensor]
#: ``phi(s) -> (n,) or (B, n)`` for ``s <= 0`` (a 0-d tensor), or a constant
History = Callable[[Tensor], Tensor] | float | Sequence[float] | None


class StrictFeedbackDelayPlant(Plant):
    """General n-th order strict-feedback plant with state delays (Ge eq. 1).

    ``g``, ``f``, ``h``: n callables each; ``g[i]``, ``f[i]`` take ``xbar_{i+1}`` (B, i+1)
    and ``h[i]`` takes the delayed ``xbar_{i+1}(t - tau[i])`` (B, i+1); all return (B,).
    ``tau``: n delays (s), each ``0 < tau_i <= tau_max`` (A2.5); ``tau_max`` (default
    ``max(tau)``) is the declared bound: the initial history lives on ``[-tau_max, 0]``
    and the loop's buffer (sized by the declared ``delays``) holds ``max(tau) <= tau_max``.
    ``history``: ``phi(s)`` on ``[-tau_max, 0]`` (callable of a 0-d tensor returning
    (n,) or (B, n)), a constant, or ``None`` (constant ``x0``); ``x0`` defaults to
    ``phi(0)``. State ``x`` (B, n), input ``u`` (B, 1), output ``y = x1`` (B, 1).
    """

    m = 1

    def __init__(self, g: Sequence[Fn], f: Sequence[Fn], h: Sequence[Fn],
                 tau: Sequence[float], *, tau_max: float | None = None,
                 history: History = None, x0=None):
        g, f, h = list(g), list(f), list(h)
        n = len(g)
        if n < 1 or len(f) != n or len(h) != n:
            raise ValueError(f"g, f, h: expected n >= 1 callables each, got {len(g)}, "
                             f"{len(f)}, {len(h)}")
        for name, fns in (("g", g), ("f", f), ("h", h)):
            for i, fn in enumerate(fns):
                if not callable(fn):
                    raise TypeError(f"{name}[{i}]: expected a callable, got {type(fn)}")
        tau = [float(v) for v in tau]
        if len(tau) != n:
            raise ValueError(f"tau: expected {n} delays (one per state), got {len(tau)}")
        for i, v in enumerate(tau):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"tau[{i}] = {v}: delays must be finite and > 0 "
                                 "(a zero delay is not a delay: put the term in f)")
        tau_max = max(tau) if tau_max is None else float(tau_max)
        if not (math.isfinite(tau_max) and tau_max > 0):
            raise ValueError(f"tau_max = {tau_max}: expected finite and > 0")
        for i, v in enumerate(tau):
            if v > tau_max * (1 + 1e-12):
                raise ValueError(
                    f"tau[{i}] = {v} s is longer than the history buffer tau_max = {tau_max} s "
                    "(A2.5 needs tau_i <= tau_max): raise tau_max")
        self.n = n
        self._phi = self._make_history(history, n)
        if x0 is None:
            x0 = (self._phi(torch.zeros((), dtype=torch.float64)) if self._phi is not None
                  else torch.zeros(n, dtype=torch.float64))
        super().__init__(x0)
        self.g_fns, self.f_fns, self.h_fns = g, f, h
        self.tau = tuple(tau)
        self.tau_max = tau_max
        self.delay_inputs = tuple(f"x_tau{i + 1}" for i in range(n))
        self.input_names = ("u", *self.delay_inputs)
        self.delays = dict(zip(self.delay_inputs, self.tau, strict=True))

    @staticmethod
    def _make_history(history: History, n: int):
        if history is None:
            return None
        if callable(history):
            return history
        const = torch.as_tensor(history, dtype=torch.float64)
        if const.numel() == 1:
            const = const.reshape(()).expand(n).clone()
        if const.shape != (n,):
            raise ValueError(f"history: expected a callable, a scalar or {n} values, "
                             f"got shape {tuple(const.shape)}")
        return lambda s: const

    # ------------------------------------------------------------------ wiring helpers
    def self_wiring(self, name: str = "plant") -> dict[str, str]:
        """The wiring entries feeding the plant's own state to its delayed inputs."""
        return {f"{name}.{i}": f"{name}.x" for i in self.delay_inputs}

    def history_function(self, name: str = "plant") -> Callable[[str, Tensor, Tensor], Tensor]:
        """``initial_history`` for :func:`~torchdnn.sim.simulate`: ``phi(s)`` for this plant's
        state ``"name.x"`` (constant ``x0`` when no history was given), and the constant
        current value for every other delayed signal of the loop."""
        own = f"{name}.x"

        def fn(signal: str, s: Tensor, now: Tensor) -> Tensor:
            if signal != own or self._phi is None:
                return now
            value = torch.as_tensor(self._phi(s), dtype=now.dtype, device=now.device)
            return value.expand_as(now)

        return fn

    def initial_history(self, s: Tensor) -> Tensor | None:
        """``phi(s)`` (or ``None`` for the constant default)."""
        return None if self._phi is None else self._phi(s)

    def has_default_input(self, name: str) -> bool:
        return name == "u"

    # ------------------------------------------------------------------ dynamics
    def vector_field(self, t: Tensor, x: Tensor, u: Tensor,
                     x_tau: Sequence[Tensor]) -> Tensor:
        """Ge eq. (1): ``x`` (B, n), ``u`` (B, 1), ``x_tau[i] = x(t - tau_i)`` (B, n)."""
        n = self.n
        cols = []
        for i in range(n):
            xb, xd = x[..., :i + 1], x_tau[i][..., :i + 1]
            drive = x[..., i + 1] if i < n - 1 else u[..., 0]
            cols.append(self.g_fns[i](xb) * drive + self.f_fns[i](xb) + self.h_fns[i](xd))
        return torch.stack(cols, -1)

    def equations(self, t: Tensor, x: Tensor, u: Tensor) -> Tensor:
        raise NotImplementedError(
            "a delay plant needs x(t - tau_i): simulate it in a ClosedLoop with "
            "self_wiring(), or call vector_field(t, x, u, x_tau)")

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        u = inputs["u"]
        if static_shape(u)[-1] != 1:
            raise ValueError(f"{type(self).__name__}: input u has {static_shape(u)[-1]} columns, "
                             "expected 1")
        x_tau = [inputs.delayed(i, tau) for i, tau in zip(self.delay_inputs, self.tau,
                                                          strict=True)]
        return {"x": self.vector_field(t, state["x"], u, x_tau)}

    def measure(self, x: Tensor) -> Tensor:
        return x[..., :1]

    def extra_repr(self) -> str:
        return f"n={self.n}, tau={self.tau}, tau_max={self.tau_max}"


@register_plant("ge-delay-example")
class GeExamplePlant(StrictFeedbackDelayPlant):
    """Second-order example of ``docs/theory/backstepping.md`` (satisfies Ge A2.2-A2.5):

    ``x1' = (1 + x1^2) x2 + x1 exp(-0.5 x1) + 0.2 x1(t - tau1) sin(x1(t - tau1))``,
    ``x2' = (3 + cos(x1 x2)) u + x1 x2^2 + 0.2 x2(t - tau2) sin(x1(t - tau2))``,
    tau1 = 1 s, tau2 = 2 s, tau_max = 3 s. Known bounds (for controllers):
    ``gbar1 = 1 + x1^2``, ``g10 = 1``, ``gbar2 = 4``, ``g20 = 2``, ``rho11 = 0.2``,
    ``rho21 = 0``, ``rho22 = 0.2`` (attribute ``bounds``). Default history: constant 0.1
    on ``[-tau_max, 0]`` and x(0) = (0.1, 0.1); with u = 0 it escapes in finite time
    shortly after t = 4 s.
    """

    def __init__(self, tau1: float = 1.0, tau2: float = 2.0, tau_max: float = 3.0,
                 history: History = 0.1, x0=None):
        super().__init__(
            g=[lambda xb: 1.0 + xb[..., 0] ** 2,
               lambda xb: 3.0 + torch.cos(xb[..., 0] * xb[..., 1])],
            f=[lambda xb: xb[..., 0] * torch.exp(-0.5 * xb[..., 0]),
               lambda xb: xb[..., 0] * xb[..., 1] ** 2],
            h=[lambda xd: 0.2 * xd[..., 0] * torch.sin(xd[..., 0]),
               lambda xd: 0.2 * xd[..., 1] * torch.sin(xd[..., 0])],
            tau=(tau1, tau2), tau_max=tau_max, history=history, x0=x0)
        self.bounds = {"g0": (1.0, 2.0), "gbar2": 4.0,
                       "rho": ((0.2, 0.0), (0.0, 0.2))}

    @staticmethod
    def gbar(i: int, xbar: Tensor) -> Tensor:
        """Upper bound ``gbar_i(xbar_i)`` of ``|g_i|`` (i = 1, 2), (B,)."""
        if i == 1:
            return 1.0 + xbar[..., 0] ** 2
        if i == 2:
            return torch.full_like(xbar[..., 0], 4.0)
        raise ValueError(f"i: expected 1 or 2, got {i}")


@register_plant("ge-delay-third-order")
class GeThirdOrderPlant(StrictFeedbackDelayPlant):
    """Third-order example (ours, for the order-n backstepping; A2.2-A2.5 hold
    with the bounds below, one control coefficient negative):

    ``x1' = (1.5 + sin x1) x2 + 0.5 x1 + 0.1 x1(t - tau1) sin(x1(t - tau1))``,
    ``x2' = -(2 + cos(x1 x2)) x3 + x1 x2 + 0.1 x2(t - tau2) cos(x1(t - tau2))``,
    ``x3' = (2 + sin(x2 x3)) u + x1 x2 - x3 + 0.1 x1(t - tau3)
    + 0.1 x3(t - tau3) sin(x2(t - tau3))``,
    tau = (0.5, 1, 1.5) s, tau_max = 2 s. Bounds (attribute ``bounds``): signs (+, -, +),
    ``g0 = (0.5, 1, 1)``, ``gbar = (2.5, 3, 3)`` (constants), ``rho = ((0.1,), (0, 0.1),
    (0.1, 0, 0.1))``. Default history: constant (0.1, 0, 0). With u = 0 the open loop is
    unstable (``x1' ~ 0.5 x1`` near 0).
    """

    def __init__(self, tau: Sequence[float] = (0.5, 1.0, 1.5), tau_max: float = 2.0,
                 history: History = (0.1, 0.0, 0.0), x0=None):
        super().__init__(
            g=[lambda xb: 1.5 + torch.sin(xb[..., 0]),
               lambda xb: -(2.0 + torch.cos(xb[..., 0] * xb[..., 1])),
               lambda xb: 2.0 + torch.sin(xb[..., 1] * xb[..., 2])],
            f=[lambda xb: 0.5 * xb[..., 0],
               lambda xb: xb[..., 0] * xb[..., 1],
               lambda xb: xb[..., 0] * xb[..., 1] - xb[..., 2]],
            h=[lambda xd: 0.1 * xd[..., 0] * torch.sin(xd[..., 0]),
               lambda xd: 0.1 * xd[..., 1] * torch.cos(xd[..., 0]),
               lambda xd: 0.1 * xd[..., 0] + 0.1 * xd[..., 2] * torch.sin(xd[..., 1])],
            tau=tau, tau_max=tau_max, history=history, x0=x0)
        self.bounds = {"g0": (0.5, 1.0, 1.0), "sign": (1, -1, 1),
                       "rho": ((0.1,), (0.0, 0.1), (0.1, 0.0, 0.1))}

    @staticmethod
    def gbar(i: int, xbar: Tensor) -> Tensor:
        """Upper bound ``gbar_i`` of ``|g_i|`` (i = 1, 2, 3): 2.5, 3, 3, shape (...)."""
        if i not in (1, 2, 3):
            raise ValueError(f"i: expected 1, 2 or 3, got {i}")
        return torch.full_like(xbar[..., 0], (2.5, 3.0, 3.0)[i - 1])


def delay_loop(plant: StrictFeedbackDelayPlant, name: str = "plant",
               others: Mapping[str, Component] | None = None,
               wiring: Mapping[str, str] | None = None) -> ClosedLoop:
    """A :class:`ClosedLoop` with ``plant`` under ``name`` wired to its own history."""
    return ClosedLoop({name: plant, **dict(others or {})},
                      {**plant.self_wiring(name), **dict(wiring or {})})


def method_of_steps(plant: StrictFeedbackDelayPlant, t_end: float, *,
                    u: Callable[[float], float] | None = None, rtol: float = 1e-12,
                    atol: float = 1e-14) -> Callable[[float], Any]:
    """Reference solution by the method of steps (scipy ``DOP853``, one solve per interval of
    length ``min(tau)``, delayed values from the dense output of the earlier intervals or
    the initial history). Single sample; ``u(t)`` scalar input (default 0). Returns
    ``x(s)`` for ``s <= t_end`` as a numpy array (n,)."""
    import numpy as np
    from scipy.integrate import solve_ivp

    x0 = plant.x0.reshape(-1, plant.n)[0].detach().cpu().numpy()
    phi = plant._phi
    pieces: list[tuple[float, float, Callable]] = []

    def x_at(s: float) -> np.ndarray:
        if s <= 0.0:
            if phi is None:
                return x0
            return torch.as_tensor(phi(torch.tensor(s, dtype=torch.float64)),
                                   dtype=torch.float64).reshape(-1).numpy()
        for a, b, sol in pieces:
            if a <= s <= b:
                return sol(s)
        raise ValueError(f"method_of_steps: x({s}) is not computed yet")

    def rhs(t: float, y):
        x = torch.as_tensor(y, dtype=torch.float64).reshape(1, -1)
        xt = [torch.as_tensor(x_at(t - tau), dtype=torch.float64).reshape(1, -1)
              for tau in plant.tau]
        uu = torch.full((1, 1), 0.0 if u is None else float(u(t)), dtype=torch.float64)
        return plant.vector_field(torch.tensor(t, dtype=torch.float64), x, uu, xt)[0].numpy()

    a, y0, step = 0.0, x0, min(plant.tau)
    while a < t_end - 1e-12:
        b = min(a + step, t_end)
        sol = solve_ivp(rhs, (a, b), y0, method="DOP853", rtol=rtol, atol=atol,
                        dense_output=True)
        if not sol.success:
            raise RuntimeError(f"method_of_steps: solve_ivp failed on [{a}, {b}]: "
                               f"{sol.message}")
        pieces.append((a, b, sol.sol))
        y0, a = sol.y[:, -1], b
    return x_at
