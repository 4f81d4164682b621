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

    mask: Tensor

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
        # casts only where needed: in a traced step a no-op ``to`` is still a node on
        # every replay, and it hides its input from common-subexpression elimination
        m = self.mask if self.mask.device == a.device else self.mask.to(a.device)
        b = b if b.dtype == a.dtype else b.to(a.dtype)
        return {"value": torch.where(m.reshape(-1, *([1] * (a.dim() - 1))), a, b)}


class StateTap(Component):
    """A copy ``z = x[index]`` of some plant states as a *state* of its own,
    ``z' = f(t, x, u)[index]``, ``z(0) = x0[index]``: integrated by the same stages as the
    plant, it equals the selected states to rounding, and being a state its past can be
    read through the loop's history (e.g. a sliding-mode law's derivative estimate of a
    part of the plant state). ``plant``: a :class:`~torchdnn.plants.base.Plant` (its
    ``equations(t, x, u)`` and ``x0``); ``index``: the tapped state entries. Inputs ``x``
    (plant state (B, n)), ``u`` (plant input (B, m)); state ``z`` (B, len(index)), in the
    plant's state units."""

    index: Tensor

    input_names = ("x", "u")

    def __init__(self, plant, index):
        super().__init__()
        self.plant = plant
        self.register_buffer("index", torch.as_tensor(list(index), dtype=torch.long))
        self.state_shapes = {"z": (len(index),)}

    def initial_state(self, batch, dtype, device):
        x0 = self.plant.x0.to(dtype=dtype, device=device).index_select(0, self.index)
        return {"z": x0.expand(batch, -1).clone()}

    def derivatives(self, t, state, inputs):
        f = self.plant.equations(t, inputs["x"], inputs["u"])
        return {"z": f.index_select(-1, self.index)}
