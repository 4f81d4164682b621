"""Simulated time of a fixed step grid, derived from integer step counts in one place.

The stepping advances in chunks of ``chunk`` steps from grid points ``s`` that are
multiples of ``chunk``; grid point ``s + k`` of a chunk is stepped at
``(t0 + s dt) + k dt`` and its stage ``frac`` (a fraction of a step, e.g. RK4's 0.5) at
that time ``+ frac dt``; the record times are ``t0 + step dt``. All of them are
:meth:`GridClock.at` of a start and a count, in this order of operations (the one of
earlier versions: a time rounded differently by one ulp moves a switching law's
chattering, and with it the metrics of e.g. ``ricalde-tracking``). A start given as a
0-d tensor (the input of a traced or compiled graph) gives the same IEEE operations in
float64 tensors, so every stepper sees bit-identical times.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import overload

from torch import Tensor


@dataclass(frozen=True)
class GridClock:
    """``t0`` (s), the step ``dt`` (s) and the steps per chunk of a run's grid."""

    t0: float
    dt: float
    chunk: int = 1

    @overload
    def at(self, start: float, k: float) -> float: ...
    @overload
    def at(self, start: Tensor, k: float) -> Tensor: ...
    def at(self, start: float | Tensor, k: float) -> float | Tensor:
        """``start + k dt``: ``k`` steps (or a stage fraction) after time ``start``."""
        return start + k * self.dt

    def time(self, step: int) -> float:
        """The record time of grid point ``step``: ``t0 + step dt``."""
        return self.at(self.t0, step)

    def step_time(self, step: int, *, end: bool = False) -> float:
        """The time at which grid point ``step`` is stepped, counted from the start of
        its chunk; ``end``: ``step`` ends a chunk (the outputs recorded after it), and
        the count is from the start of that chunk."""
        start = step - ((step - 1) % self.chunk + 1) if end else step - step % self.chunk
        return self.at(self.time(start), step - start)
