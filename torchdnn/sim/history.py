"""History buffer for delayed signals ``x(t - tau)`` on a fixed step grid.

The buffer is a ring of the last ``L`` grid values ``x(t0 + k dt)`` of the delayed state
signals, pre-filled with the initial history on ``[t0 - (L-1) dt, t0]``. A query at any
time ``s = t - tau`` interpolates linearly between the two neighbouring grid values
(second-order accurate in dt; the buffer never needs values newer than the last written
one because the simulator advances in chunks of at most ``tau_min / dt`` steps).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from torchdnn.sim.loop import StateSlot

InitialHistory = Callable[[str, Tensor, Tensor], Tensor]


class HistoryBuffer:
    """Ring buffer of past values of selected state slots of a loop.

    ``slots``: the delayed state signals; ``x0``: flat initial loop state ``(B, N)``;
    ``initial_history(signal, s, value_at_t0) -> (B, *shape)`` gives ``x(s)`` for
    ``s <= t0`` (default: constant, equal to the initial state).
    """

    def __init__(self, slots: Sequence[StateSlot], x0: Tensor, t0: float, dt: float,
                 max_delay: float, initial_history: InitialHistory | None = None):
        self.slots = list(slots)
        self.t0, self.dt = float(t0), float(dt)
        self.size = int(math.ceil(max_delay / dt)) + 3
        self.columns = torch.cat([torch.arange(s.start, s.stop) for s in self.slots])
        offsets, start = {}, 0
        for s in self.slots:
            offsets[s.signal] = (start, start + (s.stop - s.start), s.shape)
            start += s.stop - s.start
        self.offsets = offsets
        batch = x0.shape[0]
        self.data = torch.empty(self.size, batch, start, dtype=x0.dtype, device=x0.device)
        self.count = 0  # grid index of the newest value
        times = self.t0 - self.dt * torch.arange(self.size - 1, -1, -1, dtype=x0.dtype)
        for k, s_time in enumerate(times):
            pos = (k - (self.size - 1)) % self.size
            self.data[pos] = self._initial_row(x0, s_time.to(x0.device), initial_history)

    def _initial_row(self, x0: Tensor, s: Tensor, fn: InitialHistory | None) -> Tensor:
        batch = x0.shape[0]
        cols = []
        for slot in self.slots:
            now = x0[:, slot.start:slot.stop].reshape(batch, *slot.shape)
            value = now if fn is None else fn(slot.signal, s, now)
            cols.append(torch.as_tensor(value, dtype=x0.dtype).expand_as(now).reshape(batch, -1))
        return torch.cat(cols, dim=-1)

    def write(self, xs: Tensor) -> None:
        """Append the flat states of the next ``K`` grid points, ``xs: (K, B, N)``."""
        k = xs.shape[0]
        pos = torch.arange(self.count + 1, self.count + k + 1, device=xs.device) % self.size
        self.data[pos] = xs[:, :, self.columns.to(xs.device)]
        self.count += k

    def reader(self, data: Tensor) -> Callable[[str, Tensor, Tensor], Tensor]:
        """A pure function ``read(signal, tau, t)`` over a snapshot ``data`` of the ring."""
        t0, dt, size, offsets = self.t0, self.dt, self.size, self.offsets

        def read(signal: str, tau: Tensor | float, t: Tensor) -> Tensor:
            a, b, shape = offsets[signal]
            pos = (t - tau - t0) / dt
            i0 = torch.floor(pos + 1e-9)
            w = (pos - i0).clamp(0.0, 1.0)
            i0 = i0.to(torch.long)
            lo = torch.remainder(i0, size).reshape(-1)
            hi = torch.remainder(i0 + 1, size).reshape(-1)
            if lo.shape[0] == 1:  # one delay for the whole batch
                v0, v1 = data[lo[0], :, a:b], data[hi[0], :, a:b]
                w_ = w.reshape(())
            else:  # a per-sample delay, shape (B,) or (B, 1): each sample its own row
                idx = torch.arange(lo.shape[0], device=data.device)
                v0, v1 = data[lo, idx, a:b], data[hi, idx, a:b]
                w_ = w.reshape(-1, 1)
            value = v0 + w_ * (v1 - v0)
            return value.reshape(value.shape[0], *shape)

        return read
