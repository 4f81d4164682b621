r"""Continuous-time extended Kalman filter (Kalman-Bucy filter of the linearised model).

Not from the book: a *reference* observer that knows the plant's equations. For
``x' = f(t, x, u) + w``, ``y = C x + v`` with white noises of intensities ``Q`` (n, n) and
``R`` (p, p):

    x_hat' = f(t, x_hat, u) + K (y - C x_hat),      K = P C^T R^-1,
    P'     = F P + P F^T + Q - P C^T R^-1 C P,      F = df/dx (t, x_hat, u),

(Jazwinski, *Stochastic Processes and Filtering Theory*, 1970, 8.3; for linear ``f = A x``
it is the Kalman-Bucy filter and ``P`` tends to the stabilising solution of the filter
Riccati equation ``A P + P A^T + Q - P C^T R^-1 C P = 0``). ``F`` is the model's
``jacobian(t, x, u)`` when it has one, else central differences of ``equations`` with
steps ``eps^(1/3) (1 + |x_j|)`` (``eps`` the dtype's machine epsilon, 6e-6 in float64:
truncation and round-off both ~eps^(2/3) ~ 4e-11 relative for smooth ``f``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.linalg.matrices import matvec, spd_matrix
from torchdnn.observers.dnn_observer import output_matrix
from torchdnn.plants.base import Plant
from torchdnn.sim.component import Component, Signals, StateDict


def model_jacobian(model: Plant, t: Tensor, x: Tensor, u: Tensor) -> Tensor:
    """``df/dx`` (B, n, n) of ``model.equations`` at ``(t, x, u)`` (see module docstring)."""
    if hasattr(model, "jacobian"):
        return model.jacobian(t, x, u)  # type: ignore[operator]  # hasattr above
    B, n = x.shape
    step = torch.finfo(x.dtype).eps ** (1 / 3) * (1.0 + x.abs())  # (B, n)
    E = torch.eye(n, dtype=x.dtype, device=x.device)
    dx = step.unsqueeze(-2) * E  # (B, n, n): row j perturbs x_j
    xs = torch.cat([(x.unsqueeze(-2) + dx), (x.unsqueeze(-2) - dx)], 1).reshape(2 * B * n, n)
    us = u.unsqueeze(1).expand(B, 2 * n, u.shape[-1]).reshape(2 * B * n, -1)
    f = model.equations(t, xs, us).reshape(B, 2, n, n)  # [b, +/-, j, i] = f_i(x +/- h e_j)
    return ((f[:, 0] - f[:, 1]) / (2 * step.unsqueeze(-1))).transpose(-1, -2)


class ExtendedKalmanFilter(Component):
    """The extended Kalman-Bucy filter (module docstring) as a loop component.

    ``model``: a :class:`~torchdnn.plants.base.Plant` whose ``equations`` are the
    filter's model (the true plant for a reference filter); ``C`` (p, n); ``Q`` (n, n)
    and ``R`` (p, p) SPD noise intensities (scalar or vector accepted); ``P0`` (n, n) SPD
    initial covariance; ``x_hat0`` (n,) (default 0). States ``x_hat`` (n,), ``P`` (n, n).
    Inputs ``y`` (p,) the measurement, ``u`` (m,) (zero when unwired). Outputs
    ``y_hat = C x_hat`` and ``e = y_hat - y``.
    """

    C: Tensor
    Q: Tensor
    R_inv: Tensor
    P0: Tensor
    x_hat0: Tensor

    def __init__(self, model: Plant, C, *, Q=1e-3, R=1e-2, P0=1.0, x_hat0=None):
        super().__init__()
        if not isinstance(model, Plant):
            raise TypeError(f"model: expected a Plant (its equations are the filter's "
                            f"model), got {type(model).__name__}")
        self.model, n = model, model.n
        self.n, self.m = n, model.m
        self.register_buffer("C", output_matrix(C, n))
        p = self.p = self.C.shape[0]
        self.register_buffer("Q", spd_matrix("Q", Q, n))
        self.register_buffer("R_inv", torch.linalg.inv(spd_matrix("R", R, p)))
        self.register_buffer("P0", spd_matrix("P0", P0, n))
        x0 = torch.zeros(n, dtype=torch.float64) if x_hat0 is None else \
            torch.as_tensor(x_hat0, dtype=torch.float64)
        if x0.shape != (n,):
            raise ValueError(f"x_hat0: expected shape ({n},), got {tuple(x0.shape)}")
        self.register_buffer("x_hat0", x0)
        self.state_shapes = {"x_hat": (n,), "P": (n, n)}
        self.input_names = ("y", "u")
        self.output_names = ("y_hat", "e")
        self.feedthrough = ("y",)

    def initial_state(self, batch, dtype, device) -> StateDict:
        return {"x_hat": self.x_hat0.to(dtype=dtype, device=device).expand(batch, self.n)
                .clone(),
                "P": self.P0.to(dtype=dtype, device=device).expand(batch, self.n, self.n)
                .clone()}

    def has_default_input(self, name: str) -> bool:
        return name == "u"

    def default_input(self, name, batch, dtype, device) -> Tensor:
        return torch.zeros(batch, self.m, dtype=dtype, device=device)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        y_hat = matvec(self.C.to(state["x_hat"].dtype), state["x_hat"])
        return {"y_hat": y_hat, "e": y_hat - inputs["y"]}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        x_hat, P = state["x_hat"], state["P"]
        dt = x_hat.dtype
        C, R_inv, Q = self.C.to(dt), self.R_inv.to(dt), self.Q.to(dt)
        u = inputs["u"].expand(x_hat.shape[0], self.m)
        F = model_jacobian(self.model, t, x_hat, u)
        PCt = P @ C.T  # (B, n, p)
        K = PCt @ R_inv
        innov = inputs["y"] - matvec(C, x_hat)
        dx = self.model.equations(t, x_hat, u) + matvec(K, innov)
        dP = F @ P + P @ F.transpose(-1, -2) + Q - K @ PCt.transpose(-1, -2)
        return {"x_hat": dx, "P": 0.5 * (dP + dP.transpose(-1, -2))}


__all__ = ["ExtendedKalmanFilter", "model_jacobian"]
