"""Input signals and reference schedules as output-only components (output ``value``).

Every generator declares ``output_shapes = {"value": (m,)}`` (the loop checks wires from
it at build time) and produces ``value``: ``(1, m)`` (broadcast over the batch; the recorder
expands it to ``(B, m)``) when its parameters are per sample (``(m,)`` or ``(m, K)``), or
``(B, m)`` when they carry a leading batch dimension (one signal per scenario).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from torchdnn.sim.component import Component, Signals, StateDict


def _as_tensor(name: str, value, min_dim: int) -> Tensor:
    v = torch.as_tensor(value, dtype=torch.float64)
    while v.dim() < min_dim:
        v = v.unsqueeze(-1)
    if not torch.isfinite(v).all():
        raise ValueError(f"{name}: expected finite values")
    return v


class SignalGenerator(Component):
    """Base of the generators: no state, one output ``value`` (B, m)."""

    output_names = ("value",)

    def value(self, t: Tensor) -> Tensor:
        """``(m,)`` or ``(B, m)`` value at time ``t`` (a 0-d tensor)."""
        raise NotImplementedError

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        v = self.value(t)
        return {"value": v if v.dim() == 2 else v.unsqueeze(0)}

    def __call__(self, t) -> Tensor:  # convenient outside a loop: gen(t)
        t = torch.as_tensor(t, dtype=torch.float64)
        return self.value(t)


class Constant(SignalGenerator):
    """``value = c`` (m,) or (B, m)."""

    c: Tensor

    def __init__(self, value: Sequence[float] | Tensor | float):
        super().__init__()
        self.register_buffer("c", _as_tensor("value", value, 1))
        self.output_shapes = {"value": tuple(self.c.shape[-1:])}

    def value(self, t: Tensor) -> Tensor:
        return self.c.to(t.dtype) + 0 * t


class SumOfSines(SignalGenerator):
    """``value_i = offset_i + sum_k a_ik sin(2 pi f_ik t + phi_ik)``; a, f, phase: (m, K)."""

    a: Tensor
    f: Tensor
    ph: Tensor
    offset: Tensor

    def __init__(self, amplitude, frequency, phase=0.0, offset=0.0):
        super().__init__()
        a = _as_tensor("amplitude", amplitude, 2)
        f = _as_tensor("frequency", frequency, 2)
        if f.shape != a.shape:
            f = f.expand_as(a).clone()
        ph = _as_tensor("phase", phase, 2).expand_as(a).clone()
        if (f < 0).any():
            raise ValueError("frequency: expected >= 0 (Hz)")
        self.register_buffer("a", a)
        self.output_shapes = {"value": tuple(a.shape[-2:-1])}
        self.register_buffer("f", f)
        self.register_buffer("ph", ph)
        self.register_buffer("offset", torch.as_tensor(offset, dtype=torch.float64)
                             .expand(a.shape[:-1]).clone())

    def value(self, t: Tensor) -> Tensor:
        arg = 2 * math.pi * self.f.to(t.dtype) * t + self.ph.to(t.dtype)
        return self.offset.to(t.dtype) + (self.a.to(t.dtype) * torch.sin(arg)).sum(-1)


class Chirp(SignalGenerator):
    """Linear chirp ``a sin(2 pi (f0 t + (f1 - f0) t^2 / (2 T)))`` from f0 to f1 Hz over T s
    (the frequency stays at f1 after T)."""

    a: Tensor

    def __init__(self, amplitude, f0: float, f1: float, duration: float):
        super().__init__()
        if duration <= 0:
            raise ValueError(f"duration: expected > 0 s, got {duration}")
        self.register_buffer("a", _as_tensor("amplitude", amplitude, 1))
        self.output_shapes = {"value": tuple(self.a.shape[-1:])}
        self.f0, self.f1, self.T = float(f0), float(f1), float(duration)

    def value(self, t: Tensor) -> Tensor:
        tc = t.clamp(max=self.T)
        phase = self.f0 * tc + (self.f1 - self.f0) * tc**2 / (2 * self.T) + self.f1 * (t - tc)
        return self.a.to(t.dtype) * torch.sin(2 * math.pi * phase)


class RandomSteps(SignalGenerator):
    """Piecewise-constant random levels held for ``hold`` s (PRBS when ``binary``).

    Levels are drawn once, from ``torch.Generator().manual_seed(seed)``, uniform in
    ``[low, high]`` (or ``{low, high}`` when binary), for ``batch`` scenarios, ``m``
    channels and ``ceil(horizon / hold) + 1`` intervals: the same seed gives the same
    signal.
    """

    levels: Tensor

    def __init__(self, m: int, hold: float, horizon: float, low: float = -1.0,
                 high: float = 1.0, *, batch: int = 1, binary: bool = False, seed: int = 0):
        super().__init__()
        if hold <= 0:
            raise ValueError(f"hold: expected > 0 s, got {hold}")
        if high < low:
            raise ValueError(f"high: expected >= low={low}, got {high}")
        n = int(math.ceil(horizon / hold)) + 1
        g = torch.Generator().manual_seed(int(seed))
        r = torch.rand(batch, n, m, generator=g, dtype=torch.float64)
        if binary:
            r = (r > 0.5).to(torch.float64)
        self.register_buffer("levels", low + (high - low) * r)
        self.output_shapes = {"value": (m,)}
        self.hold = float(hold)

    def value(self, t: Tensor) -> Tensor:
        k = torch.floor(t / self.hold).clamp(0, self.levels.shape[1] - 1).to(torch.long)
        return self.levels.to(t.dtype).index_select(1, k.reshape(1)).squeeze(1)


class Piecewise(SignalGenerator):
    """Set-point schedule: ``values[k]`` on ``times[k] <= t < times[k+1]``.

    ``times``: (K,) increasing, ``times[0]`` is the start; ``values``: (K, m) or (B, K, m).
    ``smooth > 0`` replaces each jump by a logistic ramp of time constant ``smooth``
    (book 10.21: steps approximated by sigmoids, so references stay differentiable).
    """

    times: Tensor
    vals: Tensor

    def __init__(self, times: Sequence[float], values, smooth: float = 0.0):
        super().__init__()
        times_t = torch.as_tensor(times, dtype=torch.float64)
        vals = _as_tensor("values", values, 2)
        if times_t.dim() != 1 or (times_t.diff() <= 0).any():
            raise ValueError(f"times: expected an increasing 1-d sequence, got {times}")
        if vals.shape[-2] != times_t.shape[0]:
            raise ValueError(f"values: expected {times_t.shape[0]} rows (one per time), "
                             f"got shape {tuple(vals.shape)}")
        if smooth < 0:
            raise ValueError(f"smooth: expected >= 0 s, got {smooth}")
        self.register_buffer("times", times_t)
        self.register_buffer("vals", vals)
        self.output_shapes = {"value": tuple(vals.shape[-1:])}
        self.smooth = float(smooth)

    def value(self, t: Tensor) -> Tensor:
        times, vals = self.times.to(t.dtype), self.vals.to(t.dtype)
        jumps = vals[..., 1:, :] - vals[..., :-1, :]
        if self.smooth > 0:
            w = torch.sigmoid((t - times[1:]) / self.smooth)
        else:
            w = (t >= times[1:]).to(t.dtype)
        return vals[..., 0, :] + (w.unsqueeze(-1) * jumps).sum(-2)


class Switch(Component):
    """``value = before`` for ``t < t_on``, ``after`` from ``t_on`` on (e.g. "controller on
    at t = 5 s"). Inputs ``before`` (may stay unwired: zero) and ``after``."""

    input_names = ("before", "after")
    output_names = ("value",)

    def __init__(self, t_on: float):
        super().__init__()
        self.t_on = float(t_on)

    def has_default_input(self, name: str) -> bool:
        return name == "before"

    def default_input(self, name, batch, dtype, device):
        return torch.zeros((), dtype=dtype, device=device)

    def outputs(self, t, state, inputs):
        before, after = inputs["before"], inputs["after"]
        return {"value": torch.where(t >= self.t_on, after, before + 0 * after)}
