"""Performance indices of the tracking problem, logged over time (book 6.20, 6.71)."""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.linalg.matrices import as_matrix
from torchdnn.sim.component import Component, Signals, StateDict


class PerformanceIndex(Component):
    """``J_D(T) = 1/T int D*^T Qc D* dt`` and ``J_u(T) = 1/T int u^T Rc u dt`` (6.20, 6.71).

    ``D* = x - x*``. States ``int_D``, ``int_u`` (scalars per sample, the integrals from
    ``t0``); outputs ``J_D``, ``J_u`` (the time averages; 0 at ``t = t0``). Inputs ``x``,
    ``x_ref`` (n,), ``u`` (m,).
    """

    Qc: Tensor
    Rc: Tensor

    input_names = ("x", "x_ref", "u")
    output_names = ("J_D", "J_u")
    state_shapes = {"int_D": (), "int_u": ()}
    feedthrough = ()

    def __init__(self, n: int, m: int, *, Qc=1.0, Rc=1.0, t0: float = 0.0):
        super().__init__()
        self.register_buffer("Qc", as_matrix("Qc", Qc, n))
        self.register_buffer("Rc", as_matrix("Rc", Rc, m))
        self.t0 = float(t0)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        T = (t - self.t0).clamp_min(torch.finfo(t.dtype).tiny)
        return {"J_D": state["int_D"] / T, "J_u": state["int_u"] / T}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        D = inputs["x"] - inputs["x_ref"]
        u = inputs["u"]
        qd = ((D @ self.Qc.to(D.dtype)) * D).sum(-1)
        ru = ((u @ self.Rc.to(u.dtype)) * u).sum(-1)
        return {"int_D": qd.expand(state["int_D"].shape), "int_u": ru.expand(state["int_u"].shape)}
