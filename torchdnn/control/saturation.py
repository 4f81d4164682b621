"""Input saturation as a reusable loop block."""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.sim.component import Component, Signals, StateDict


class Saturation(Component):
    """``u_sat = clamp(u, lower, upper)`` componentwise (bounds (m,) or scalars; ``None``:
    unbounded on that side). Input ``u``; outputs ``u`` (saturated) and ``active``
    (number of saturated components per sample)."""

    lower: Tensor
    upper: Tensor

    input_names = ("u",)
    output_names = ("u", "active")

    def __init__(self, lower=None, upper=None):
        super().__init__()
        lo = None if lower is None else torch.as_tensor(lower, dtype=torch.float64)
        hi = None if upper is None else torch.as_tensor(upper, dtype=torch.float64)
        if lo is not None and hi is not None and bool((lo > hi).any()):
            raise ValueError(f"lower {lower} > upper {upper}")
        self.register_buffer("lower", lo)
        self.register_buffer("upper", hi)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        u = inputs["u"]
        lo = None if self.lower is None else self.lower.to(u.dtype)
        hi = None if self.upper is None else self.upper.to(u.dtype)
        us = torch.clamp(u, min=lo, max=hi)
        return {"u": us, "active": (us != u).to(u.dtype).sum(-1)}
