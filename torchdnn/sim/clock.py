"""Simulated time of a fixed step grid, derived from an integer step count in one place.

The time of stage ``frac`` (a fraction of a step, e.g. RK4's 0.5) of step ``step`` is
``t0 + (step + frac) dt``: with ``step`` a Python int (eager stepping) in Python floats,
with ``step`` a 0-d integer tensor (traced or compiled stepping, where the step index is
an input) in float64 tensor operations, the same IEEE operations in the same order, so
every stepper sees bit-identical times.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class GridClock:
    """``t0`` (s) and the step ``dt`` (s) of a run's grid."""

    t0: float
    dt: float

    def time(self, step: int, frac: float = 0.0) -> float:
        """``t0 + (step + frac) dt`` (s) as a Python float."""
        return self.t0 + (step + frac) * self.dt

    def tensor(self, step: int | Tensor, frac: float, like: Tensor) -> Tensor:
        """The same time as a 0-d tensor of ``like``'s dtype and device."""
        if isinstance(step, Tensor):
            t = (step.to(torch.float64) + frac) * self.dt + self.t0
            return t.to(dtype=like.dtype, device=like.device)
        return torch.tensor(self.time(step, frac), dtype=like.dtype, device=like.device)
