"""Baseline controllers that do not use the identifier (for honest comparisons).

* :class:`PIDController`: model-free PID on the tracking error, filtered derivative.
* :class:`LQRController`: model-based LQR on the plant's Jacobian at an operating point
  plus the model feedforward ``B^+ (x*' - f(t, x*, 0))`` (knows the plant equations, so it
  is an upper reference, not a fair model-free competitor).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import torch
from torch import Tensor

from torchdnn.linalg.matrices import as_matrix
from torchdnn.plants.base import Plant
from torchdnn.sim.component import Component, Signals, StateDict


class PIDController(Component):
    """``u = B^+ (-Kp e - Ki int e - Kd e_f')``, ``e = x - x*`` (n,).

    The derivative is filtered: ``z' = N (e - z)``, ``e_f' = N (e - z)`` (first-order filter
    of bandwidth ``N`` rad/s). ``input_matrix`` B (n, m) maps the state-space action to the
    inputs by its pseudo-inverse (default identity). States ``integral`` and ``z`` (n,)
    (``z(0) = 0``: a derivative kick at t = 0 is avoided by setting ``z0 = e(0)`` through
    ``overrides``). Inputs ``x``, ``x_ref``; output ``u`` (m,).
    """

    Kp: Tensor
    Ki: Tensor
    Kd: Tensor
    B_pinv: Tensor

    input_names = ("x", "x_ref")
    output_names = ("u",)

    def __init__(self, n: int, *, Kp=1.0, Ki=0.0, Kd=0.0, N: float = 50.0, input_matrix=None,
                 z0=None):
        super().__init__()
        self.n = n
        for name, val in (("Kp", Kp), ("Ki", Ki), ("Kd", Kd)):
            self.register_buffer(name, as_matrix(name, val, n))
        B = torch.eye(n, dtype=torch.float64) if input_matrix is None else \
            torch.as_tensor(input_matrix, dtype=torch.float64)
        self.register_buffer("B_pinv", torch.linalg.pinv(B))
        self.N = float(N)
        self.z0 = None if z0 is None else torch.as_tensor(z0, dtype=torch.float64)
        self.state_shapes = {"integral": (n,), "z": (n,)}

    def initial_state(self, batch, dtype, device) -> StateDict:
        out = super().initial_state(batch, dtype, device)
        if self.z0 is not None:
            out["z"] = self.z0.to(dtype=dtype, device=device).expand(batch, -1).clone()
        return out

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        e = inputs["x"] - inputs["x_ref"]
        d = e.dtype
        de = self.N * (e - state["z"])
        v = -(e @ self.Kp.to(d).T + state["integral"] @ self.Ki.to(d).T + de @ self.Kd.to(d).T)
        return {"u": v @ self.B_pinv.to(d).T}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        e = inputs["x"] - inputs["x_ref"]
        return {"integral": e, "z": self.N * (e - state["z"])}


class LQRController(Component):
    """LQR on the linearisation ``x' ~ f(x_op) + J (x - x_op) + B u`` at ``x_op``:
    ``u = B^+ (x*' - f(t, x*, 0)) - K (x - x*)``, ``K = R^{-1} B^T X`` from the standard
    CARE ``J^T X + X J - X B R^{-1} B^T X + Q = 0`` (scipy). ``B = df/du`` at ``x_op``.
    Inputs ``x``, ``x_ref``, ``dx_ref``; output ``u`` (m,).
    """

    K: Tensor
    B_pinv: Tensor
    J: Tensor

    input_names = ("x", "x_ref", "dx_ref")
    output_names = ("u",)

    def __init__(self, plant: Plant, x_op, *, Q=1.0, R=1.0, t_op: float = 0.0):
        super().__init__()
        self.plant = plant
        n, m = plant.n, plant.m
        xo = torch.as_tensor(x_op, dtype=torch.float64).reshape(1, n)
        uo = torch.zeros(1, m, dtype=torch.float64)
        t = torch.tensor(float(t_op), dtype=torch.float64)
        J = torch.autograd.functional.jacobian(lambda x: plant.equations(t, x, uo), xo)
        J = J.reshape(n, n).numpy()
        B = torch.autograd.functional.jacobian(lambda u: plant.equations(t, xo, u), uo)
        B = B.reshape(n, m).numpy()
        Qm, Rm = as_matrix("Q", Q, n).numpy(), as_matrix("R", R, m).numpy()
        X = scipy.linalg.solve_continuous_are(J, B, Qm, Rm)
        K = np.linalg.solve(Rm, B.T @ X)
        self.register_buffer("K", torch.as_tensor(K))
        self.register_buffer("B_pinv", torch.linalg.pinv(torch.as_tensor(B)))
        self.register_buffer("J", torch.as_tensor(J))

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        x, x_ref, dx_ref = inputs["x"], inputs["x_ref"], inputs["dx_ref"]
        x_ref = x_ref.expand_as(x)
        d = x.dtype
        u0 = torch.zeros(x.shape[0], self.plant.m, dtype=d, device=x.device)
        ff = (dx_ref - self.plant.equations(t, x_ref, u0)) @ self.B_pinv.to(d).T
        return {"u": ff - (x - x_ref) @ self.K.to(d).T}
