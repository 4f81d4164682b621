"""Generic blocks of a closed loop, independent of any plant or controller."""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.sim.component import Component, Signals, StateDict
from torchdnn.sim.shapes import static_shape


class SampleSelect(Component):
    """Per-sample switch ``value[b] = a[b] if mask[b] else b_in[b]`` (input ``b`` zero when
    unwired): runs several controller variants as one batch of the same loop (sample b
    uses variant ``mask[b]``), so they share every step of the simulator. ``mask`` (B,)
    booleans; the loop must be simulated with ``batch = len(mask)``."""

    input_names = ("a", "b")
    output_names = ("value",)

    def __init__(self, mask):
        super().__init__()
        m = torch.as_tensor(mask, dtype=torch.bool).reshape(-1)
        if m.numel() < 1:
            raise ValueError("mask: expected at least one sample")
        self.register_buffer("mask", m)

    def has_default_input(self, name: str) -> bool:
        return name == "b"

    def default_input(self, name, batch, dtype, device) -> Tensor:
        return torch.zeros((), dtype=dtype, device=device)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        a, b = inputs["a"], inputs["b"]
        if static_shape(a)[0] not in (1, static_shape(self.mask)[0]):
            raise ValueError(f"a: batch {a.shape[0]} does not match mask of "
                             f"{self.mask.shape[0]} samples")
        m = self.mask.to(a.device).reshape(-1, *([1] * (a.dim() - 1)))
        return {"value": torch.where(m, a, b.to(a.dtype))}
