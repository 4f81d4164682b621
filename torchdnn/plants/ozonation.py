"""Semi-batch ozonation reactor for N organic compounds (book 9.2-9.14) and the
reconstruction of the dissolved ozone and of the total concentration from the measured
outlet gas concentration (book 9.5-9.11).

Physical units: concentrations c_i, c_gas in mol/l, dissolved ozone Q in mol, volumes in
l, gas flow w_gas in l/s, rate constants k_i in l/(mol s), Ksat in 1/s, time in s.
The quantities are 1e-9..1e-5, so the state is kept in **scaled units**
``x = (c_1/c_scale, ..., c_N/c_scale, Q/Q_scale, c_gas/cgas_scale)`` (all O(1));
:meth:`OzonationReactor.physical` and :meth:`OzonationReactor.scaled` convert.

Parameter choice (documented in ``PRESETS``): experiment 9.7.1 prints v_liq = 8e-3 l,
v_gas = 6e-3 l and w_gas = 1.84e-3 l/s. With that w_gas the inlet ozone flow
``w_gas c_gas_in = 1.84e-9 mol/s`` is smaller than the dissolution flow
``Ksat (Qmax - Q)`` (up to 3.36e-9 mol/s) during the fast initial reaction, and (9.3)
drives c_gas below zero. ``c_gas >= 0`` is invariant for every Q >= 0 if and only if
``w_gas c_gas_in >= Ksat Qmax`` (w_gas >= 3.36e-3 l/s). The default preset ``"9.7.1"``
keeps the printed volumes and takes **w_gas = 3.7e-3 l/s** (the bound plus 10 %, rounded);
``"9.7.1-literal"`` keeps the printed 1.84e-3; ``"9.7.2"`` is 9.7.1 with k = (1e6, 1e5).
c_gas(0) is not printed: we take c_gas(0) = c_gas_in (gas phase filled with inlet gas).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from torchdnn.plants.base import Plant, register_plant
from torchdnn.sim.component import Component, Signals, StateDict
from torchdnn.sim.signals import SignalGenerator
from torchdnn.validation import positive

_BASE: dict[str, Any]
_BASE = {"c0": (1e-5, 1e-5), "k": (1e5, 1e4), "Q0": 1e-8, "Qmax": 1.68e-8, "Ksat": 0.2,
         "c_gas_in": 1e-6, "v_liq": 8e-3, "v_gas": 6e-3}

#: Parameter sets of book 9.7 (physical units); see the module docstring for w_gas.
PRESETS: dict[str, dict] = {
    "9.7.1": {**_BASE, "w_gas": 3.7e-3},
    "9.7.1-literal": {**_BASE, "w_gas": 1.84e-3},
    "9.7.2": {**_BASE, "k": (1e6, 1e5), "w_gas": 3.7e-3},
}


@register_plant("ozonation")
class OzonationReactor(Plant):
    """Ozonation of N compounds, book (9.3), (9.4), (9.13) with stoichiometry n = 1:

    * (9.4) ``Q' = Ksat (Qmax - Q) - Q sum_i k_i c_i``
    * (9.13) ``c_i' = -k_i c_i Q / v_liq``
    * (9.3) ``v_gas c_gas' = w_gas (c_gas_in - c_gas) - Q' - Q sum_i k_i c_i``

    State (B, N+2) in scaled units (module docstring), no input (m = 0), measured output
    ``y = c_gas`` (B, 1) in scaled units. Defaults: preset ``"9.7.1"`` (w_gas = 3.7e-3 l/s,
    chosen so that c_gas stays >= 0). ``c_gas0`` defaults to ``c_gas_in``.
    """

    k: Tensor
    c0: Tensor

    m = 0

    def __init__(self, c0: Sequence[float] | Tensor = _BASE["c0"], k: Sequence[float] = _BASE["k"],
                 Q0: float = _BASE["Q0"], Qmax: float = _BASE["Qmax"],
                 Ksat: float = _BASE["Ksat"], c_gas_in: float = _BASE["c_gas_in"],
                 v_liq: float = _BASE["v_liq"], v_gas: float = _BASE["v_gas"],
                 w_gas: float = 3.7e-3, c_gas0: float | None = None,
                 c_scale: float = 1e-5, Q_scale: float = 1e-8, cgas_scale: float = 1e-6):
        c0 = torch.as_tensor(c0, dtype=torch.float64).reshape(-1)
        k_t = torch.as_tensor(k, dtype=torch.float64).reshape(-1)
        if c0.shape != k_t.shape or c0.numel() < 1:
            raise ValueError(f"c0 and k: expected the same length N >= 1, got {tuple(c0.shape)}"
                             f" and {tuple(k_t.shape)}")
        if (c0 < 0).any() or (k_t <= 0).any():
            raise ValueError("c0: expected >= 0 and k: expected > 0")
        self.N = int(c0.numel())
        self.n = self.N + 2
        self.c_scale, self.Q_scale = positive("c_scale", c_scale), positive("Q_scale", Q_scale)
        self.cgas_scale = positive("cgas_scale", cgas_scale)
        self.Qmax, self.Ksat = positive("Qmax", Qmax), positive("Ksat", Ksat)
        self.c_gas_in = positive("c_gas_in", c_gas_in)
        self.v_liq, self.v_gas, self.w_gas = (positive("v_liq", v_liq), positive("v_gas", v_gas),
                                              positive("w_gas", w_gas))
        self.Q0 = float(Q0)
        if self.Q0 < 0:
            raise ValueError(f"Q0: expected >= 0, got {Q0}")
        self.c_gas0 = self.c_gas_in if c_gas0 is None else float(c_gas0)
        x0 = torch.cat([c0 / self.c_scale, torch.tensor([self.Q0 / self.Q_scale,
                                                        self.c_gas0 / self.cgas_scale],
                                                       dtype=torch.float64)])
        super().__init__(x0)
        self.register_buffer("k", k_t)
        self.register_buffer("c0", c0)

    @classmethod
    def preset(cls, name: str = "9.7.1", **overrides) -> OzonationReactor:
        """Reactor with a parameter set of :data:`PRESETS` (``overrides`` replace entries)."""
        if name not in PRESETS:
            raise ValueError(f"preset {name!r} is unknown; presets: {sorted(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})

    def params(self) -> dict[str, float | list[float]]:
        """Physical parameters (for ``config.json``)."""
        return {"c0": self.c0.tolist(), "k": self.k.tolist(), "Q0": self.Q0,
                "Qmax": self.Qmax, "Ksat": self.Ksat, "c_gas_in": self.c_gas_in,
                "v_liq": self.v_liq, "v_gas": self.v_gas, "w_gas": self.w_gas,
                "c_gas0": self.c_gas0, "c_scale": self.c_scale, "Q_scale": self.Q_scale,
                "cgas_scale": self.cgas_scale}

    # ------------------------------------------------------------------ units
    def physical(self, x: Tensor) -> dict[str, Tensor]:
        """Scaled state (..., N+2) -> ``{"c": (..., N) mol/l, "Q": (...) mol,
        "c_gas": (...) mol/l}``."""
        return {"c": x[..., :self.N] * self.c_scale, "Q": x[..., self.N] * self.Q_scale,
                "c_gas": x[..., self.N + 1] * self.cgas_scale}

    def scaled(self, c: Tensor, Q: Tensor, c_gas: Tensor) -> Tensor:
        """Physical ``c`` (..., N), ``Q`` (...), ``c_gas`` (...) -> scaled state (..., N+2)."""
        return torch.cat([c / self.c_scale, (Q / self.Q_scale).unsqueeze(-1),
                          (c_gas / self.cgas_scale).unsqueeze(-1)], -1)

    def rates(self, x: Tensor) -> dict[str, Tensor]:
        """Physical time derivatives ``{"c": mol/(l s), "Q": mol/s, "c_gas": mol/(l s)}``
        of (9.13), (9.4), (9.3)."""
        p = self.physical(x)
        c, Q, cg = p["c"], p["Q"], p["c_gas"]
        kc = (self.k.to(x) * c).sum(-1)  # sum_i k_i c_i, 1/s
        dQ = self.Ksat * (self.Qmax - Q) - Q * kc
        dc = -self.k.to(x) * c * (Q / self.v_liq).unsqueeze(-1)
        dcg = (self.w_gas * (self.c_gas_in - cg) - dQ - Q * kc) / self.v_gas
        return {"c": dc, "Q": dQ, "c_gas": dcg}

    def equations(self, t: Tensor, x: Tensor, u: Tensor) -> Tensor:
        r = self.rates(x)
        return self.scaled(r["c"], r["Q"], r["c_gas"])

    def measure(self, x: Tensor) -> Tensor:
        """Measured outlet gas concentration ``c_gas`` (B, 1), scaled units."""
        return x[..., self.N + 1:self.N + 2]

    def ozone_holdup(self, x: Tensor) -> Tensor:
        """``v_gas c_gas + Q + v_liq sum_i (c_i(0) - c_i)`` (mol): ozone held in the gas and
        liquid plus ozone consumed; by (9.2) its increase equals
        ``int_0^t w_gas (c_gas_in - c_gas) ds``."""
        p = self.physical(x)
        return (self.v_gas * p["c_gas"] + p["Q"]
                + self.v_liq * (self.c0.to(x) - p["c"]).sum(-1))


class OzonationMeasurement(Component):
    """Reconstruction of ``Q`` and ``y = sum_i c_i`` from the measured c_gas (book 9.5-9.11):

    ``Qbar_t = Qmax + Ksat^{-1} [v_gas (c_gas_t - c_gas_{t-h}) / h - w_gas (c_gas_in - c_gas_t)]``
    (9.7, the backward difference 9.6), ``y_t = y_0 + (Qbar_t - Q0)/v_liq
    - (Ksat/v_liq) int_0^t (Qmax - Qbar_s) ds`` (9.10-9.11).

    Input ``x``: wire it to the reactor state (``"meas.x": "plant.x"``); only its c_gas
    column is read, now and ``h`` s ago through the loop's history buffer (``delays``).
    Before ``t0 + h`` the delayed value comes from the initial history (constant
    ``c_gas(0)`` by default), so Qbar is biased during the first ``h`` seconds.
    State ``I`` (B, 1) = ``int_0^t (Qmax - Qbar) ds`` (mol s, in units of Q_scale s).
    Outputs (scaled as the reactor): ``Qbar`` (B, 1) [Q_scale mol], ``y`` (B, 1)
    [c_scale mol/l]. Uses the reactor's parameters (the book assumes them known).

    ``noise``: optional measurement noise on c_gas, a :class:`SignalGenerator` (e.g.
    ``RandomSteps``) in c_gas scaled units (cgas_scale mol/l), evaluated at ``t`` and
    ``t - h``, so the backward difference sees it amplified by ``v_gas / (Ksat h)`` in Qbar.
    """

    input_names = ("x",)
    output_names = ("Qbar", "y")
    feedthrough = ("x",)

    def __init__(self, reactor: OzonationReactor, h: float = 1.0,
                 noise: SignalGenerator | None = None):
        super().__init__()
        self.r = reactor
        self.h = positive("h", h)
        if noise is not None and not isinstance(noise, SignalGenerator):
            raise TypeError(f"noise: expected a SignalGenerator or None, got {type(noise)}")
        self.noise = noise
        self.y0 = float(reactor.c0.sum())
        self.state_shapes = {"I": (1,)}
        self.delays = {"x": self.h}

    def _qbar(self, t: Tensor, inputs: Signals) -> Tensor:
        r = self.r
        j = r.N + 1
        cg = inputs["x"][..., j:j + 1] * r.cgas_scale
        cg_past = inputs.delayed("x", self.h)[..., j:j + 1] * r.cgas_scale
        if self.noise is not None:
            cg = cg + self.noise.value(t).to(cg).reshape(-1, 1) * r.cgas_scale
            cg_past = cg_past + self.noise.value(t - self.h).to(cg).reshape(-1, 1) \
                * r.cgas_scale
        dcg = (cg - cg_past) / self.h
        qbar = r.Qmax + (r.v_gas * dcg - r.w_gas * (r.c_gas_in - cg)) / r.Ksat
        return qbar / r.Q_scale

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        r = self.r
        qbar = self._qbar(t, inputs)
        y0 = self.y0
        y = (y0 + (qbar * r.Q_scale - r.Q0) / r.v_liq
             - r.Ksat / r.v_liq * state["I"] * r.Q_scale)
        return {"Qbar": qbar, "y": y / r.c_scale}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        return {"I": self.r.Qmax / self.r.Q_scale - self._qbar(t, inputs)}


class OzoneFeedIntegral(Component):
    """Net ozone fed, ``F(t) = int_0^t w_gas (c_gas_in - c_gas) ds`` (mol, state ``F`` (B, 1)
    in units of Q_scale): the left side of the integral balance (9.2), which equals
    ``ozone_holdup(x(t)) - ozone_holdup(x(0))``. Input ``x``: the reactor state."""

    input_names = ("x",)
    feedthrough = ()

    def __init__(self, reactor: OzonationReactor):
        super().__init__()
        self.r = reactor
        self.state_shapes = {"F": (1,)}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        r = self.r
        cg = r.measure(inputs["x"]) * r.cgas_scale
        return {"F": r.w_gas * (r.c_gas_in - cg) / r.Q_scale}
