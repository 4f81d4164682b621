"""History buffer for delayed signals ``x(t - tau)`` on a fixed step grid.

The buffer is a ring of the last ``L`` grid values ``x(t0 + k dt)`` of the delayed state
signals, pre-filled with the initial history on ``[t0 - (L-1) dt, t0]``. A query at any
time ``s = t - tau`` in the grid cell ``[k, k+1]`` interpolates with the cubic Lagrange
polynomial through the grid values ``k-2 .. k+1`` (``interpolation="cubic"``, error
O(dt^4), so RK4 keeps its fourth order on smooth delay equations) or linearly between
``k`` and ``k+1`` (``"linear"``, O(dt^2)). The nodes lean backwards so that a query never
needs a value newer than the last written one: the simulator advances in chunks of at
most ``tau_min / dt`` steps. Outside compiled code every read checks that it falls
inside the written part of the ring and raises otherwise.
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
                 max_delay: float, initial_history: InitialHistory | None = None,
                 interpolation: str = "cubic"):
        if interpolation not in ("cubic", "linear"):
            raise ValueError(f"interpolation: expected 'cubic' or 'linear', got {interpolation!r}")
        self.slots = list(slots)
        self.t0, self.dt = float(t0), float(dt)
        self.cubic = interpolation == "cubic"
        self.size = int(math.ceil(max_delay / dt)) + 5
        self.columns = torch.cat([torch.arange(s.start, s.stop) for s in self.slots])
        offsets, start = {}, 0
        for s in self.slots:
            offsets[s.signal] = (start, start + (s.stop - s.start), s.shape)
            start += s.stop - s.start
        self.offsets = offsets
        self.width = start  # all delayed columns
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
            cols.append(torch.as_tensor(value, dtype=x0.dtype, device=x0.device)
                        .expand_as(now).reshape(batch, -1))
        return torch.cat(cols, dim=-1)

    def write(self, xs: Tensor) -> None:
        """Append the flat states of the next ``K`` grid points, ``xs: (K, B, N)``."""
        k = xs.shape[0]
        pos = torch.arange(self.count + 1, self.count + k + 1, device=xs.device) % self.size
        self.data[pos] = xs[:, :, self.columns.to(xs.device)]
        self.count += k

    def reader(self, data: Tensor, near_t0: set[int] | None = None
               ) -> Callable[[str, Tensor | float, int | Tensor, float], Tensor]:
        """A pure function ``read(signal, tau, step, frac)`` over a snapshot ``data`` of the
        ring: ``signal`` at ``t - tau`` where ``t`` is stage ``frac`` of grid step ``step``
        (``t = t0 + (step + frac) dt``): the read's grid position is ``step + frac -
        tau / dt``.

        ``step`` is a Python int (eager stepping: a read at a number ``tau`` is O(1) index
        arithmetic, checked against the written part of the ring) or a 0-d integer tensor
        (traced or compiled stepping: the cell is ``step`` plus a constant, the weights are
        constants). In the two cells after t0 the cubic read falls back to linear: a
        tensor ``step`` picks the weights by the cell index, or, given the set
        ``near_t0`` (a traced step), keeps the cubic weights and adds to ``near_t0`` the
        grid steps whose reads fall there, which the caller then steps eagerly (no extra
        operation in the graph). A tensor ``tau`` (per-sample delays) is the same
        interpolation in tensor operations. The buffer itself is only read."""
        t0, dt, size, offsets, cubic = self.t0, self.dt, self.size, self.offsets, self.cubic
        width = self.width
        eps = torch.finfo(data.dtype).eps

        def check_range(signal: str, lo: float, hi: float) -> None:
            newest = self.count  # grid index of the last written row
            tol = 1e-6 + 8 * eps * max(abs(hi), 1.0)  # rounding
            if hi > newest + tol or lo < newest - size + 4 - tol:
                raise ValueError(
                    f"history of {signal!r}: read at t - tau = {t0 + hi * dt:.6g} s is "
                    f"outside the buffered [{t0 + (newest - size + 4) * dt:.6g}, "
                    f"{t0 + newest * dt:.6g}] s; declare the delay range in `delays`")

        def read_at_grid_offset(signal: str, tau: float, step: int | Tensor,
                                frac: float) -> Tensor:
            """``tau`` a number: the cell is ``step + floor(frac - tau / dt)``, the weights
            are Python numbers (eager: at most four rows, rows of weight 0 skipped) or
            constants of a trace (tensor ``step``: the stencil or, in the two cells after
            t0, the linear one, picked by the cell index)."""
            a, b, shape = offsets[signal]
            rel = frac - tau / dt  # the read's position is step + rel
            i_rel = math.floor(rel + 1e-9)
            w = min(max(rel - i_rel, 0.0), 1.0)
            if not isinstance(step, Tensor):
                check_range(signal, step + rel, step + rel)
                i0 = step + i_rel
                offs, weights = stencil(w, cubic and not 0 <= i0 < 2)
                value = None
                for o, wt in zip(offs, weights, strict=True):
                    if wt == 0.0:
                        continue
                    v = data[(i0 + o) % size, :, a:b]
                    value = v * wt if value is None else torch.add(value, v, alpha=wt)
                if value is None:
                    value = torch.zeros_like(data[0, :, a:b])
                return value.reshape(value.shape[0], *shape)
            i0 = step + i_rel
            offs, weights = stencil(w, cubic)
            if cubic and near_t0 is not None:
                near_t0.update((-i_rel, 1 - i_rel))  # steps with 0 <= i0 < 2
                weights = data.new_tensor(weights)
            elif cubic:  # rows: cell index i0 <= -1, 0, 1, >= 2 (linear in the two after t0)
                lin = (0.0, 0.0, 1 - w, w)
                table = data.new_tensor((weights, lin, lin, weights))
                weights = table.index_select(0, (i0 + 1).clamp(0, 3).reshape(1))[0]
            else:
                weights = data.new_tensor(weights)
            part = data if (a, b) == (0, width) else data[:, :, a:b]
            value = torch.tensordot(weights, part.index_select(
                0, torch.remainder(i0 + data.new_tensor(offs, dtype=torch.long), size)), dims=1)
            return value if len(shape) == 1 else value.reshape(value.shape[0], *shape)

        def read(signal: str, tau: Tensor | float, step: int | Tensor, frac: float) -> Tensor:
            if isinstance(tau, (int, float)):
                return read_at_grid_offset(signal, float(tau), step, frac)
            a, b, shape = offsets[signal]
            pos = step + (frac - tau / dt)
            if not isinstance(pos, Tensor):
                pos = torch.tensor(pos, dtype=data.dtype, device=data.device)
            # one delay for the whole batch, or one per sample (decided from the rank, which
            # a trace sees as a constant, unlike the sizes)
            shared = pos.dim() == 0 or (not torch.jit.is_tracing() and pos.numel() == 1)
            pos = pos.reshape(-1)
            if not (torch.compiler.is_compiling() or torch.jit.is_tracing()):
                check_range(signal, float(pos.min()), float(pos.max()))
            i0 = torch.floor(pos + 1e-9)
            w = (pos - i0).clamp(0.0, 1.0)
            i0 = i0.to(torch.long)
            offs, weights = stencil(w, cubic)
            if cubic:
                # the solution joins the history at t0 with a kink: in the two cells after
                # t0 the stencil would straddle it, so interpolate linearly there
                near = (i0 >= 0) & (i0 < 2)
                zero = torch.zeros_like(w)
                weights = tuple(torch.where(near, lin, cub) for lin, cub in
                                zip((zero, zero, 1 - w, w), weights, strict=True))
            value = 0
            for o, wt in zip(offs, weights, strict=True):
                rows = torch.remainder(i0 + o, size)
                if shared:  # one delay for the whole batch
                    v, wt_ = data[rows[0], :, a:b], wt.reshape(())
                else:  # a per-sample delay, shape (B,) or (B, 1): each sample its own row
                    v = data[rows, torch.arange(rows.shape[0], device=data.device), a:b]
                    wt_ = wt.reshape(-1, 1)
                value = value + wt_ * v
            return value.reshape(value.shape[0], *shape)  # type: ignore[union-attr]  # rows >= 2

        return read


def stencil(w, cubic: bool) -> tuple[tuple[int, ...], tuple]:
    """Offsets from the cell's left node and weights at the fraction ``w`` in [0, 1] of
    the cell (a Python number or a tensor): the cubic Lagrange basis on the nodes -2, -1,
    0, 1 (error O(dt^4)), or linear between 0 and 1 (O(dt^2))."""
    if cubic:
        return (-2, -1, 0, 1), (-(w + 1) * w * (w - 1) / 6, (w + 2) * w * (w - 1) / 2,
                                -(w + 2) * (w + 1) * (w - 1) / 2, (w + 2) * (w + 1) * w / 6)
    return (0, 1), (1 - w, w)
