"""Recorded signals as a plant: on-line laws run on logged data (:class:`Playback`)."""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.sim.component import Component, Signals, StateDict


def _hermite_slopes(t: Tensor, x: Tensor) -> Tensor:
    """Finite-difference node slopes (B, T, n) of samples ``x`` (B, T, n) at ``t`` (T,):
    central ``(x_{k+1} - x_{k-1}) / (t_{k+1} - t_{k-1})`` inside, one-sided at the ends."""
    if t.shape[0] == 2:
        s = (x[:, 1] - x[:, 0]) / (t[1] - t[0])
        return torch.stack([s, s], 1)
    inner = (x[:, 2:] - x[:, :-2]) / (t[2:] - t[:-2])[:, None]
    first = (x[:, 1:2] - x[:, :1]) / (t[1] - t[0])
    last = (x[:, -1:] - x[:, -2:-1]) / (t[-1] - t[-2])
    return torch.cat([first, inner, last], 1)


class Playback(Component):
    """A recorded plant: state ``x`` follows the recorded ``x`` samples, output ``u`` the
    recorded input, so that identifiers and learning laws wire to it exactly as to a
    simulated plant (``"plant.x"``, ``"plant.u"``).

    ``t`` (T,) s increasing; ``x`` (B, T, n) or (T, n); ``u`` (B, T, m) or (T, m) (optional).
    ``x`` is a *state* (so that laws reading its past, e.g. the sliding-mode law's
    ``x(t - tau)``, find it in the loop's history): its derivative is that of the C1
    cubic Hermite interpolant of the samples (finite-difference node slopes) and its
    initial state the first sample, so the integrated ``x(t)`` equals the interpolant up
    to the integrator's error (choice: a C1 interpolant, because with a piecewise-linear
    one the derivative jumps at the samples and Runge-Kutta stages on a sample time take
    the wrong side). The interpolation error against the signal the samples came from
    is O(T_s^2) for smooth signals (T_s the sampling period); noise in the samples is
    kept. ``u``: ``input_interp="linear"`` (default, as gradient training reads inputs)
    or ``"zoh"`` (the last sample at or before t). Outside ``[t_0, t_end]`` both are held.
    The batch of the simulation must be B (or 1 recorded run, broadcast).
    """

    t: Tensor
    x: Tensor
    slopes: Tensor
    u: Tensor

    output_names: tuple[str, ...] = ("u",)
    input_names = ()
    feedthrough = ()

    def __init__(self, t, x, u=None, *, input_interp: str = "linear"):
        super().__init__()
        f64 = torch.float64
        t = torch.as_tensor(t, dtype=f64)
        x = torch.as_tensor(x, dtype=f64)
        x = x.unsqueeze(0) if x.dim() == 2 else x
        if t.dim() != 1 or t.shape[0] < 2 or not bool((t[1:] > t[:-1]).all()):
            raise ValueError(f"t: expected (T,) strictly increasing times, T >= 2, got shape "
                             f"{tuple(t.shape)}")
        if x.dim() != 3 or x.shape[1] != t.shape[0]:
            raise ValueError(f"x: expected (B, T, n) or (T, n) with T = {t.shape[0]}, got "
                             f"{tuple(x.shape)}")
        u = torch.zeros(*x.shape[:2], 0, dtype=f64) if u is None else torch.as_tensor(u, dtype=f64)
        u = u.unsqueeze(0) if u.dim() == 2 else u
        if u.dim() != 3 or u.shape[:2] != x.shape[:2]:
            raise ValueError(f"u: expected (B, T, m) with B, T = {tuple(x.shape[:2])}, got "
                             f"{tuple(u.shape)}")
        if input_interp not in ("linear", "zoh"):
            raise ValueError(f"input_interp: expected linear or zoh, got {input_interp!r}")
        for name, v in (("t", t), ("x", x), ("u", u)):
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"{name}: expected finite values (fill or drop NaNs first)")
        self.n, self.m, self.input_interp = x.shape[-1], u.shape[-1], input_interp
        self.register_buffer("t", t)
        self.register_buffer("x", x)
        self.register_buffer("slopes", _hermite_slopes(t, x))
        self.register_buffer("u", u)
        self.state_shapes = {"x": (self.n,)}
        self.output_names = ("u",) if self.m else ()  # no recorded input: no output
        self.output_shapes = {"u": (self.m,)}

    @property
    def t_end(self) -> float:
        return float(self.t[-1])

    def _segment(self, t: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Segment index (1,), its length, the position ``s`` in [0, 1] of ``t`` and
        whether ``t`` lies inside the record (to 1e-6 of a sampling interval)."""
        tt = self.t.to(t.dtype)
        k = (torch.searchsorted(tt, t.reshape(1), right=True) - 1).clamp(0, tt.shape[0] - 2)
        t0 = tt.index_select(0, k)
        h = tt.index_select(0, k + 1) - t0
        s = (t - t0) / h
        return k, h, s.clamp(0.0, 1.0), (s >= -1e-6) & (s <= 1.0 + 1e-6)

    def _at(self, v: Tensor, k: Tensor, dtype) -> tuple[Tensor, Tensor]:
        return (v.to(dtype).index_select(1, k).squeeze(1),
                v.to(dtype).index_select(1, k + 1).squeeze(1))

    def initial_state(self, batch, dtype, device) -> StateDict:
        return {"x": self._batch(self.x[:, 0].to(dtype=dtype, device=device), batch)}

    def _batch(self, v: Tensor, batch: int) -> Tensor:
        if v.shape[0] not in (1, batch):
            raise ValueError(f"batch: the playback holds {v.shape[0]} recorded runs, the "
                             f"simulation asks for batch = {batch}")
        return v.expand(batch, *v.shape[1:]).clone() if v.shape[0] == 1 else v

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        """``x' = dp/dt`` of the cubic Hermite interpolant (zero outside the record)."""
        dt = state["x"].dtype
        k, h, s, inside = self._segment(t)
        x0, x1 = self._at(self.x, k, dt)
        m0, m1 = self._at(self.slopes, k, dt)
        s2 = s * s
        d = ((6 * s2 - 6 * s) * (x0 - x1) / h + (3 * s2 - 4 * s + 1) * m0
             + (3 * s2 - 2 * s) * m1)
        d = torch.where(inside, d, torch.zeros_like(d))
        return {"x": d + torch.zeros_like(state["x"])}  # one recorded run: broadcast

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        dt = state["x"].dtype
        k, _, s, _ = self._segment(t)
        u0, u1 = self._at(self.u, k, dt)
        # zero-order hold: the sample at or before t (the next one at s = 1)
        u = u0 + s * (u1 - u0) if self.input_interp == "linear" else \
            torch.where(s >= 1.0, u1, u0)
        return {"u": u + torch.zeros_like(state["x"][:, :1])}
