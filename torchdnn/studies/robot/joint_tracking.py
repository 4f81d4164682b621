"""What the joint-space controllers of the two-link arm share (book ch. 8): the split of a
(2n,) signal into positions and velocities, SPD gains, and the tracking error ``s``."""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.sim.component import Component, Signals
from torchdnn.sim.shapes import static_shape


def split_joints(v: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """``(v[..., :n], v[..., n:])``: positions and velocities of a (..., 2n) signal."""
    if static_shape(v)[-1] != 2 * n:
        raise ValueError(f"expected a (2n,) = ({2 * n},) signal (positions, velocities), got "
                         f"{tuple(v.shape)}")
    return v[..., :n], v[..., n:]


class JointTracking(Component):
    """Base of the joint-space controllers: inputs ``x`` (positions from ``x[:n]``), ``v``
    (velocities from ``v[n:]``), ``x_ref`` (2n,). ``tracking_error`` gives
    ``s = (x1 - x1d, v2 - x2d)`` (2n,)."""

    def __init__(self, n: int):
        super().__init__()
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"n: expected an int >= 1 joints, got {n!r}")
        self.n = n

    def joint_state(self, inputs: Signals) -> Tensor:
        """``(x1, v2)`` (2n,): the positions of ``x`` and the velocities of ``v`` (``x``
        itself where both inputs are wired to the same signal)."""
        if inputs["x"] is inputs["v"] and static_shape(inputs["x"])[-1] == 2 * self.n:
            return inputs["x"]
        x1, _ = split_joints(inputs["x"], self.n)
        _, v2 = split_joints(inputs["v"], self.n)
        return torch.cat([x1, v2], -1)

    def tracking_error(self, inputs: Signals) -> Tensor:
        split_joints(inputs["x_ref"], self.n)  # checks the width
        return self.joint_state(inputs) - inputs["x_ref"]
