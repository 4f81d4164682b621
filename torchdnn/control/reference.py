"""Reference models ``x*' = phi(x*, t)`` (book 6.5) as loop components.

Both components expose the reference as ``x`` and its derivative ``phi(x*, t)`` as ``dx``,
so controllers read ``"ref.x"`` and ``"ref.dx"`` whatever the reference is.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from torchdnn.sim.component import Component, Signals, StateDict


class ReferenceModel(Component):
    """Autonomous reference ``x*' = phi(x*, t)`` (book 6.5) with state ``x`` (n,).

    ``phi(t, x) -> (B, n)``. Output ``dx`` = ``phi(t, x*)`` (the derivative the direct
    linearisation 6.9 needs).
    """

    x0: Tensor

    output_names = ("dx",)
    feedthrough = ()

    def __init__(self, phi: Callable[[Tensor, Tensor], Tensor], x0: Sequence[float]):
        super().__init__()
        self.phi = phi
        x0_t = torch.as_tensor(x0, dtype=torch.float64)
        self.register_buffer("x0", x0_t)
        self.state_shapes = {"x": (x0_t.shape[-1],)}

    def initial_state(self, batch, dtype, device) -> StateDict:
        x0 = self.x0.to(dtype=dtype, device=device)
        return {"x": x0.expand(batch, -1).clone() if x0.dim() == 1 else x0.clone()}

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        return {"dx": self.phi(t, state["x"])}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        return {"x": self.phi(t, state["x"])}


def circle_reference(n: int = 3, x0=(1.0, 0.0), held: Sequence[float] = (50.0,)) -> ReferenceModel:
    """Book 7.6 "circle" (reconstructed, ``docs/theory/control.md``): ``x1*' = x2*``,
    ``x2*' = -sin(x1*)``; states 3..n are held at ``held`` (x3* = 50 for Lorenz).
    x*(0) = (x0, held)."""
    extra = tuple(held)[: n - 2]
    if len(extra) != n - 2:
        raise ValueError(f"held: expected {n - 2} values for n={n}, got {held}")

    def phi(t: Tensor, x: Tensor) -> Tensor:
        out = torch.zeros_like(x)
        out[..., 0] = x[..., 1]
        out[..., 1] = -torch.sin(x[..., 0])
        return out

    return ReferenceModel(phi, tuple(x0) + extra)


class SetPointReference(Component):
    """Set-point schedule with sigmoid-smoothed switches (book 6.5 regulation, 10.21).

    ``x*(t) = v_0 + sum_k sigmoid((t - t_k) / smooth) (v_k - v_{k-1})`` for the switch times
    ``times[1:]``; ``dx`` is its exact time derivative. ``smooth`` (s) > 0 keeps ``x*``
    differentiable. ``values``: (K, n).
    """

    times: Tensor
    vals: Tensor

    output_names = ("x", "dx")
    feedthrough = ()

    def __init__(self, times: Sequence[float], values, smooth: float = 0.05):
        super().__init__()
        times_t = torch.as_tensor(times, dtype=torch.float64)
        vals = torch.stack([torch.as_tensor(v, dtype=torch.float64) for v in values])
        if vals.dim() != 2 or vals.shape[0] != times_t.shape[0]:
            raise ValueError(f"values: expected ({len(times_t)}, n), got {tuple(vals.shape)}")
        if (times_t.diff() <= 0).any():
            raise ValueError(f"times: expected increasing, got {list(times)}")
        if not smooth > 0:
            raise ValueError(f"smooth: expected > 0 s, got {smooth}")
        self.register_buffer("times", times_t)
        self.register_buffer("vals", vals)
        self.smooth = float(smooth)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        times, vals = self.times.to(t.dtype), self.vals.to(t.dtype)
        jumps = vals[1:] - vals[:-1]
        w = torch.sigmoid((t - times[1:]) / self.smooth)
        dw = w * (1 - w) / self.smooth
        x = vals[0] + (w.unsqueeze(-1) * jumps).sum(0)
        dx = (dw.unsqueeze(-1) * jumps).sum(0)
        return {"x": x.unsqueeze(0), "dx": dx.unsqueeze(0)}


class FilteredErrorReference(Component):
    """Reference for an under-actuated chain ``x_i' = x_j`` (input on ``x_j`` only).

    Direct linearisation steers only the actuated states; for the pair ``(i, j)`` with
    ``x_i' = x_j`` (Duffing, book Exp. 2.2: ``x1' = x2``, input on ``x2``) the reference of
    the actuated state is replaced by ``x_j^r = x_j* - c (x_i - x_i*)`` (a backstepping /
    sliding-variable choice, ours: the book gives no formula). The actuated error is then
    ``s = D_j + c D_i`` and, since ``x_i*' = x_j*`` too, ``D_i' = D_j = s - c D_i``: driving
    ``s -> 0`` (what the neuro-controller does in channel ``j``) gives ``D_i -> 0`` at rate
    ``c``. ``dx_j^r = x_j*' - c (x_j - x_j*)`` exactly.

    Inputs ``x`` (plant state), ``x_ref``, ``dx_ref`` (the original reference); outputs
    ``x``, ``dx`` (modified; other components unchanged). ``pairs``: ``[(i, j), ...]``.
    """

    input_names = ("x", "x_ref", "dx_ref")
    output_names = ("x", "dx")

    def __init__(self, pairs: Sequence[tuple[int, int]], c: float = 2.0):
        super().__init__()
        if not c > 0:
            raise ValueError(f"c: expected > 0 (1/s), got {c}")
        self.pairs = [(int(i), int(j)) for i, j in pairs]
        self.c = float(c)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        x = inputs["x"]
        xr = inputs["x_ref"].expand_as(x).clone()
        dxr = inputs["dx_ref"].expand_as(x).clone()
        x_orig, dx_orig = xr.clone(), dxr.clone()
        for i, j in self.pairs:
            xr[:, j] = x_orig[:, j] - self.c * (x[:, i] - x_orig[:, i])
            dxr[:, j] = dx_orig[:, j] - self.c * (x[:, j] - x_orig[:, j])
        return {"x": xr, "dx": dxr}
